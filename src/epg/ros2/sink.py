"""Where the participant's frames go and where its answers come from: a live map opened in
this process (`--live-dir`) or a running `epg serve --live-dir` (`--to`).

Both give the same JSON: the local sink calls the tasks-level functions the API's routes call
(`navigate` + `navigate_answer`, `locate_bundle(...).to_json()`, `nodes_answer`) on
`LiveMap.search()`, the remote one asks the API for them, so `/epg/status` carries exactly
what `POST /api/navigate` answers.
"""

from __future__ import annotations

import json
import threading
import urllib.parse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from epg.data.frame import Frame
from epg.errors import EpgError
from epg.io.images import encode_image, millimetre_png
from epg.serve.client import LiveClient, multipart
from epg.tasks.live import LiveBusyError, LiveFrame, LiveMap, create_live_map

BUNDLE_MIN = 3
"""Frames a re-localization bundle needs (more is steadier; `locate_bundle` needs 2)."""


class MapSink(Protocol):
    """What the participant needs from a live map, wherever it runs."""

    def add(self, frames: Sequence[LiveFrame]) -> list[str | None]:
        """Feed frames in order; per frame None (taken) or why it was refused. LiveBusyError
        when the map's queue is full (nothing taken)."""

    def navigate(self, text: str, start: Sequence[float], yaw_deg: float | None) -> dict[str, Any]: ...

    def locate(self, frames: Sequence[LiveFrame]) -> dict[str, Any]: ...

    def nodes(self) -> dict[str, Any]: ...

    def status(self) -> dict[str, Any]: ...

    def cell_m(self) -> float:
        """The map's position cell (metres): the scale of a pose's covariance."""

    def close(self) -> None: ...


class LocalSink:
    """A live map in this process: FOLDER/NAME.epg, created when it does not exist."""

    def __init__(self, folder: str | Path, name: str, log: Callable[[str], None], **create: Any) -> None:
        path = Path(folder) / f"{name}.epg"
        if path.exists():
            self.live = LiveMap(path, log=log)
        else:
            self.live = create_live_map(folder, name, log=log, **create)
            log(f"created live map '{name}' in {folder}")

    def add(self, frames: Sequence[LiveFrame]) -> list[str | None]:
        try:
            self.live.add_many(frames)
            return [None] * len(frames)
        except LiveBusyError:
            raise
        except EpgError:
            if len(frames) == 1:
                raise
        return [_one(self.live, f) for f in frames]

    def navigate(self, text: str, start: Sequence[float], yaw_deg: float | None) -> dict[str, Any]:
        from epg.tasks.answers import navigate_answer
        from epg.tasks.extract import extract_query
        from epg.tasks.navigate import navigate

        nav = navigate(self.live.search(), extract_query(text), list(start), yaw_deg)
        return dict(navigate_answer(nav))

    def locate(self, frames: Sequence[LiveFrame]) -> dict[str, Any]:
        from epg.tasks.locate import locate_bundle

        return dict(locate_bundle(self.live.search(), [_frame(i, f) for i, f in enumerate(frames)]).to_json())

    def nodes(self) -> dict[str, Any]:
        from epg.tasks.answers import nodes_answer

        return dict(nodes_answer(self.live.search()))

    def status(self) -> dict[str, Any]:
        return dict(self.live.status())

    def cell_m(self) -> float:
        return float(self.live.search().graph.grid.dl)

    def close(self) -> None:
        self.live.close()


def _one(live: LiveMap, frame: LiveFrame) -> str | None:
    try:
        live.add_many([frame])
        return None
    except LiveBusyError:
        raise
    except EpgError as exc:
        return str(exc)


def _frame(index: int, frame: LiveFrame) -> Frame:
    """An in-memory Frame of a LiveFrame (RGB array), for `locate_bundle`."""
    image = np.asarray(frame.colour)
    assert frame.intrinsics is not None
    return Frame(
        index,
        frame.frame_id or f"bus{index}",
        float(frame.stamp),
        np.asarray(frame.pose, np.float64),
        frame.intrinsics,
        Path(frame.frame_id or f"bus{index}"),
        image_loader=lambda: image,
    )


class RemoteSink:
    """A live map on a running `epg serve --live-dir` (created there when it does not exist)."""

    def __init__(
        self, url: str, name: str, log: Callable[[str], None], token: str | None = None, **create: Any
    ) -> None:
        self.client, self.name = LiveClient(url, token), name
        self.asker = LiveClient(url, token)
        """Answers go over a connection of their own: a question never waits behind frames."""
        self._ask_lock = threading.Lock()
        self._quoted = urllib.parse.quote(name)
        if self.client.status(name) is None:
            self.client.create_map(
                name,
                create.get("semantic"),
                create.get("localization"),
                create.get("environment"),
                create.get("vocab"),
                create.get("up"),
                create.get("scene_cloud"),
            )
            log(f"created live map '{name}' on {url}")

    def add(self, frames: Sequence[LiveFrame]) -> list[str | None]:
        try:
            self.client.send_frames(self.name, [live_record(f, f"f{k}") for k, f in enumerate(frames)])
            return [None] * len(frames)
        except EpgError:
            if len(frames) == 1:
                raise
        return [self._one(f) for f in frames]

    def _one(self, frame: LiveFrame) -> str | None:
        try:
            self.client.send_frames(self.name, [live_record(frame, "f0")])
            return None
        except EpgError as exc:
            return str(exc)

    def _call(
        self, method: str, path: str, body: bytes | None = None, kind: str = "application/json"
    ) -> dict[str, Any]:
        with self._ask_lock:
            status, answer, _ = self.asker.request(method, path, body, kind)
        if status >= 400:
            return {"error": answer.get("error", f"HTTP {status}")}
        return answer

    def navigate(self, text: str, start: Sequence[float], yaw_deg: float | None) -> dict[str, Any]:
        x, y, z = (float(v) for v in start)
        body = {"map": self.name, "goal": text, "from": {"x": x, "y": y, "z": z, "yaw_deg": yaw_deg}}
        return self._call("POST", "/api/navigate", json.dumps(body).encode())

    def locate(self, frames: Sequence[LiveFrame]) -> dict[str, Any]:
        files = [("images", _png(np.asarray(f.colour))) for f in frames]
        poses = json.dumps([np.asarray(f.pose, np.float64).tolist() for f in frames])
        body, kind = multipart({"map": self.name, "poses": poses}, files)
        return self._call("POST", "/api/locate", body, kind)

    def nodes(self) -> dict[str, Any]:
        return self._call("GET", f"/api/maps/{self._quoted}/nodes")

    def status(self) -> dict[str, Any]:
        with self._ask_lock:
            info = self.asker.status(self.name) or {}
        return dict(info.get("live", {}))

    def cell_m(self) -> float:
        with self._ask_lock:
            info = self.asker.status(self.name) or {}
        return float(info.get("grid", {}).get("dl", 0.0))

    def close(self) -> None:
        self.client.close()
        self.asker.close()


def _png(rgb: Any) -> bytes:
    return encode_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])


def live_record(frame: LiveFrame, part: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A LiveFrame (RGB array, float32 metres depth) as a wire record and its file parts
    (docs/format.md "Live maps"): the colour as JPEG bytes as sent or PNG, depth as 16-bit mm PNG."""
    colour = frame.colour if isinstance(frame.colour, bytes) else _png(np.asarray(frame.colour))
    assert frame.intrinsics is not None
    parts = {f"{part}c": colour}
    record: dict[str, Any] = {
        "stamp": float(frame.stamp),
        "pose": np.asarray(frame.pose, np.float64).tolist(),
        "image": f"{part}c",
        "intrinsics": frame.intrinsics.to_dict(),
        "frame_id": frame.frame_id,
    }
    if frame.depth is not None:
        parts[f"{part}d"] = millimetre_png(np.asarray(frame.depth, np.float32))
        record |= {"depth": f"{part}d", "depth_scale": 0.001}
    return record, parts

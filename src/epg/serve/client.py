"""A robot's side of a live map: `LiveClient` speaks the wire protocol of `epg serve --live-dir`
(docs/api.md, "Live maps" in docs/format.md) and `stream_dataset` replays a recorded dataset or
bag through it at its recorded rate, as a robot's bridge would (what `epg live` runs).

Standard library only (http.client), so a bridge needs nothing but epg's readers.
"""

from __future__ import annotations

import http.client
import json
import secrets
import time
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from epg.data.detect import detect_format, open_sequence
from epg.data.frame import Frame
from epg.data.options import ReaderOptions
from epg.errors import EpgError
from epg.io.images import encode_image

MAX_BATCH = 16
"""Frames per request when the stream is behind (one frame per request when on time)."""
RETRY_TIMEOUT_S = 60.0


def multipart(fields: dict[str, str], files: Sequence[tuple[str, bytes]]) -> tuple[bytes, str]:
    """A multipart/form-data body of text `fields` and (name, bytes) file parts."""
    boundary = secrets.token_hex(16)
    chunks: list[bytes] = []
    for name, value in fields.items():
        chunks += [f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n".encode(),
                   value.encode(), b"\r\n"]
    for name, data in files:
        chunks += [f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n"
                   "Content-Type: application/octet-stream\r\n\r\n".encode(), data, b"\r\n"]
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


class LiveClient:
    """Calls to one server (`url`, e.g. http://127.0.0.1:8765) over one kept-alive connection."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 30.0) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise EpgError(f"'{url}' is not an http(s) URL")
        self.parts = parts
        self.token = token
        self.timeout_s = timeout_s
        self._conn: http.client.HTTPConnection | None = None

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            kind = http.client.HTTPSConnection if self.parts.scheme == "https" else http.client.HTTPConnection
            self._conn = kind(self.parts.hostname or "", self.parts.port, timeout=self.timeout_s)
        return self._conn

    def request(self, method: str, path: str, body: bytes | None = None,
                content_type: str = "application/json") -> tuple[int, dict[str, Any], dict[str, str]]:
        """(status, JSON answer, headers); a connection that fails is retried (a server that is
        restarting) for RETRY_TIMEOUT_S, then EpgError."""
        headers = {"Content-Type": content_type} if body is not None else {}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        deadline = time.monotonic() + RETRY_TIMEOUT_S
        while True:
            try:
                conn = self._connection()
                conn.request(method, path, body=body, headers=headers)
                response = conn.getresponse()
                data = response.read()
                break
            except (OSError, http.client.HTTPException) as exc:
                self.close()
                if time.monotonic() > deadline:
                    raise EpgError(f"cannot reach {self.parts.geturl()} ({exc})") from None
                time.sleep(0.2)
        try:
            answer = json.loads(data) if data else {}
        except ValueError:
            answer = {"error": data[:200].decode("utf-8", "replace")}
        return response.status, answer, {k.lower(): v for k, v in response.getheaders()}

    def _ok(self, status: int, answer: dict[str, Any], what: str) -> dict[str, Any]:
        if status >= 400:
            raise EpgError(f"{what}: HTTP {status}: {answer.get('error', answer)}")
        return answer

    def status(self, name: str) -> dict[str, Any] | None:
        """GET /api/maps/NAME (None when there is no such map)."""
        status, answer, _ = self.request("GET", f"/api/maps/{urllib.parse.quote(name)}")
        return None if status == 404 else self._ok(status, answer, f"map '{name}'")

    def create_map(self, name: str, semantic: str | None = None, localization: str | None = None,
                   environment: str | None = None, vocab: str | Path | None = None,
                   up: Sequence[float] | None = None, scene_cloud: float | None = None,
                   close_loops: bool = False) -> dict[str, Any]:
        """POST /api/maps (multipart with the vocabulary file when one is given)."""
        fields = {k: v for k, v in {"name": name, "semantic": semantic, "localization": localization,
                                    "environment": environment,
                                    "scene_cloud": None if scene_cloud is None else repr(float(scene_cloud)),
                                    "close_loops": "true" if close_loops else None,
                                    }.items() if v is not None}
        if up is not None:
            fields["up"] = json.dumps([float(v) for v in up])
        files = [("vocab", Path(vocab).read_bytes())] if vocab is not None else []
        body, kind = multipart(fields, files)
        return self._ok(*self.request("POST", "/api/maps", body, kind)[:2], f"creating map '{name}'")

    def send_frames(self, name: str, frames: Sequence[tuple[dict[str, Any], dict[str, bytes]]]
                    ) -> dict[str, Any]:
        """POST /api/maps/NAME/frames with (record, parts) pairs; on 429 waits Retry-After and
        sends the same batch again."""
        records = [record for record, _ in frames]
        files = [item for _, parts in frames for item in parts.items()]
        body, kind = multipart({"frames": json.dumps(records)}, files)
        deadline = time.monotonic() + RETRY_TIMEOUT_S
        while True:
            status, answer, headers = self.request("POST", f"/api/maps/{urllib.parse.quote(name)}/frames",
                                                   body, kind)
            if status != 429 or time.monotonic() > deadline:
                return self._ok(status, answer, f"frames for map '{name}'")
            time.sleep(min(float(headers.get("retry-after", "1")), 5.0))

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def frame_record(frame: Frame, part: str) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A dataset frame as a wire record and its file parts: the colour file's bytes as stored
    (JPEG/PNG) and a 16-bit PNG depth when the dataset has one."""
    path = frame.image_path
    if frame.image_loader is None and path.suffix.lower() in (".jpg", ".jpeg", ".png") and path.is_file():
        colour = path.read_bytes()
    else:
        colour = encode_image(cv2.cvtColor(frame.image(), cv2.COLOR_RGB2BGR), ".png")
    parts = {f"{part}c": colour}
    record: dict[str, Any] = {"stamp": float(frame.timestamp), "pose": frame.pose.tolist(),
                              "image": f"{part}c", "intrinsics": frame.intrinsics.to_dict(),
                              "frame_id": frame.frame_id}
    depth = frame.depth_path
    if depth is not None and depth.suffix.lower() == ".png" and depth.is_file():
        parts[f"{part}d"] = depth.read_bytes()
        record |= {"depth": f"{part}d", "depth_scale": frame.depth_scale}
    return record, parts


@dataclass
class StreamReport:
    """What `stream_dataset` did."""

    frames: int
    acknowledged: int
    seconds: float
    nodes: int
    max_lag_s: float
    last_status: dict[str, Any]


def stream_dataset(dataset: str | Path, url: str, name: str, semantic: str | None = None,
                   localization: str | None = None, vocab: str | Path | None = None,
                   environment: str | None = None, rate: float = 1.0, token: str | None = None,
                   format: str = "auto", frames: slice | None = None,
                   reader_options: ReaderOptions | None = None,
                   log: Callable[[str], None] | None = None, report_every_s: float = 2.0,
                   on_batch: Callable[[int, dict[str, Any]], None] | None = None,
                   scene_cloud: float | None = None, close_loops: bool = False) -> StreamReport:
    """Replay `dataset` into live map `name` on the server at `url`: create the map if it does
    not exist (its encoders, the dataset's environment and up vector, `scene_cloud`: fuse its
    nodes' depth at that voxel, `close_loops`: close its loops as it grows), send each frame at its
    recorded time / `rate` (0: as fast as the server accepts), batching frames that are due,
    and wait until every frame is acknowledged and encoded. `on_batch(sent, answer)` sees
    every answer (tests query the map there)."""
    say = log or (lambda _m: None)
    sequence = open_sequence(Path(dataset), detect_format(Path(dataset)) if format == "auto" else format,
                             reader_options)
    table = sequence.pose_table().select(frames)
    client = LiveClient(url, token)
    try:
        if client.status(name) is None:
            up = sequence.up.tolist() if sequence.up is not None else None
            client.create_map(name, semantic, localization, environment or sequence.environment, vocab, up,
                              scene_cloud, close_loops)
            say(f"created live map '{name}' on {url}")
        start = time.monotonic()
        t0 = float(table.timestamps[0]) if len(table) else 0.0
        sent, max_lag, last = 0, 0.0, {}
        next_report = start + report_every_s
        while sent < len(table):
            due_at = start + (float(table.timestamps[sent]) - t0) / rate if rate > 0 else start
            wait = due_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now = time.monotonic()
            count = 1
            while (count < MAX_BATCH and sent + count < len(table)
                   and (rate <= 0 or start + (float(table.timestamps[sent + count]) - t0) / rate <= now)):
                count += 1
            batch = [frame_record(sequence.frame(int(i)), f"f{k}")
                     for k, i in enumerate(table.indices[sent:sent + count])]
            answer = client.send_frames(name, batch)
            sent += len(answer["acks"])
            last = answer["live"]
            max_lag = max(max_lag, float(last["lag_s"]))
            if on_batch is not None:
                on_batch(sent, answer)
            if time.monotonic() >= next_report:
                behind = time.monotonic() - due_at
                say(f"sent {sent}/{len(table)} frames; {last['nodes']} nodes; queue {last['queue_depth']}; "
                    f"ingest lag {last['lag_s']:.2f} s; stream {max(behind, 0):.2f} s behind")
                next_report += report_every_s
        last = _wait_encoded(client, name, last)
        return StreamReport(len(table), sent, time.monotonic() - start, int(last.get("nodes", 0)), max_lag,
                            last)
    finally:
        client.close()


def _wait_encoded(client: LiveClient, name: str, last: dict[str, Any], timeout_s: float = 120.0
                  ) -> dict[str, Any]:
    """The map's live status once no node waits for its encoders (or `timeout_s` passed)."""
    deadline = time.monotonic() + timeout_s
    while last.get("queue_depth", 0) and time.monotonic() < deadline:
        time.sleep(0.1)
        info = client.status(name) or {}
        last = info.get("live", last)
    return last

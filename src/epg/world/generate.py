"""Write a synthetic world as two posed RGB-D sequences in epg's generic folder layout.

    DIR/world.json     seed, rooms, generator version, frames, room and door layout, timings
    DIR/labels.json    label id -> name, and every object (name, label, room, box, centre)
    DIR/mesh.ply       the scene mesh with a per-face label id and object index
    DIR/walk1/         the map walk; DIR/walk2/ the query walk (another route), each with
        camera.json    intrinsics, depth_scale 0.001, up [0, 0, 1], rate_hz, mesh ../mesh.ply
        poses.csv      image,timestamp,depth,tx,ty,tz,qx,qy,qz,qw (T_world_cam, OpenCV axes)
        images/000000.jpg   colour (JPEG quality 90, or PNG)
        depth/000000.png    uint16 z-depth in millimetres, 0 = nothing
        labels/000000.png   uint8 label ids (labels.json)

Everything except the timings in world.json is the same byte for byte for the same
arguments. The dataset is written to a temporary sibling folder that is renamed at the end,
so the output folder is never left half-written.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from epg import __version__
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import tum_to_matrix
from epg.io.atomic import process_alive
from epg.io.images import write_image_bytes
from epg.world import (
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_JPEG_QUALITY,
    DEFAULT_ROOMS,
    DEFAULT_SEED,
    DEFAULT_WIDTH,
    MAX_ROOMS,
)
from epg.world.render import RenderedFrame, Renderer
from epg.world.scene import LABELS, Scene, build_scene, move_objects, write_mesh_ply
from epg.world.trajectory import RATE_HZ, Walk, plan_walks

GENERATOR_VERSION = 1
WALKS = (("walk1", "map"), ("walk2", "queries"))
POSES_HEADER = "image,timestamp,depth,tx,ty,tz,qx,qy,qz,qw"


def default_intrinsics(width: int, height: int) -> Intrinsics:
    """A Kinect-like pinhole camera (fx = fy = 525 px at 640 wide, about 63 x 49 degrees)."""
    f = 525.0 * width / 640.0
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


@dataclass
class WorldInfo:
    """What `generate_world` wrote."""

    path: Path
    seed: int
    rooms: int
    frames: int
    width: int
    height: int
    walks: dict[str, Path]
    labels: dict[int, str]
    objects: list[dict[str, Any]]
    timings: dict[str, float] = field(default_factory=dict)


def pose_rows(walk: Walk, image_ext: str) -> tuple[list[str], NDArray[np.float64]]:
    """poses.csv lines (without header) and the poses parsed back from them.

    Rendering from the parsed poses keeps images and the file consistent to the last digit.
    """
    R = walk.poses[:, :3, :3]
    quats = Rotation.from_matrix(R).as_quat(canonical=True)
    rows, values = [], []
    for i, (t, p, q) in enumerate(zip(walk.timestamps, walk.poses[:, :3, 3], quats, strict=True)):
        nums = [f"{p[0]:.6f}", f"{p[1]:.6f}", f"{p[2]:.6f}",
                f"{q[0]:.9f}", f"{q[1]:.9f}", f"{q[2]:.9f}", f"{q[3]:.9f}"]
        rows.append(f"images/{i:06d}.{image_ext},{t:.6f},depth/{i:06d}.png," + ",".join(nums))
        values.append([float(v) for v in nums])
    return rows, tum_to_matrix(np.array(values)).reshape(-1, 4, 4)


def _png_params(filter_name: str) -> list[int]:
    """Fast zlib level 1 with a fixed PNG row filter (where this OpenCV has the option):
    about 3x smaller depth files than OpenCV's default at the same speed."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):
        params += [cv2.IMWRITE_PNG_FILTER, getattr(cv2, filter_name)]
    return params


_DEPTH_PNG = _png_params("IMWRITE_PNG_FILTER_UP")
_LABEL_PNG = _png_params("IMWRITE_PNG_FILTER_SUB")


def _write_frame(folder: Path, index: int, frame: RenderedFrame, image_ext: str,
                 jpeg_quality: int) -> None:
    """Encode and write one frame's colour, depth (mm) and labels."""
    name = f"{index:06d}"
    bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if image_ext == "jpg" else []
    depth_mm = np.round(frame.depth * 1000.0)
    depth_mm[(depth_mm < 0) | (depth_mm > 65535)] = 0
    label_dtype = np.uint8 if len(LABELS) < 256 else np.uint16
    jobs = ((folder / "images" / f"{name}.{image_ext}", bgr, params),
            (folder / "depth" / f"{name}.png", depth_mm.astype(np.uint16), _DEPTH_PNG),
            (folder / "labels" / f"{name}.png", frame.labels.astype(label_dtype), _LABEL_PNG))
    for path, image, p in jobs:
        write_image_bytes(path, image, p)


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def _render_walk(renderer: Renderer, walk: Walk, folder: Path, image_ext: str,
                 jpeg_quality: int, pool: ThreadPoolExecutor, bar: tqdm,
                 timings: dict[str, float], mesh: str = "../mesh.ply") -> None:
    """Render and write all frames of a walk (encoding overlaps with the next renders)."""
    for sub in ("images", "depth", "labels"):
        (folder / sub).mkdir(parents=True)
    rows, poses = pose_rows(walk, image_ext)
    pending: deque[Future[None]] = deque()
    for i, T in enumerate(poses):
        t0 = time.perf_counter()
        frame = renderer.render(T)
        timings["render_s"] += time.perf_counter() - t0
        pending.append(pool.submit(_write_frame, folder, i, frame, image_ext, jpeg_quality))
        while len(pending) > 8 or (pending and pending[0].done()):
            pending.popleft().result()
        bar.update(1)
    while pending:
        pending.popleft().result()
    (folder / "poses.csv").write_text("\n".join([POSES_HEADER, *rows]) + "\n", encoding="utf-8")
    K = renderer.intrinsics
    _write_json(folder / "camera.json", {
        "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height,
        "depth_scale": 0.001, "up": [0, 0, 1], "rate_hz": RATE_HZ, "mesh": mesh})


class _Renderers:
    """One renderer at a time, made again only when the scene changes: walks of one scene share
    its GL context, uploaded textures and mipmaps (the same frames, made once instead of per
    walk)."""

    def __init__(self, intrinsics: Intrinsics) -> None:
        self.intrinsics = intrinsics
        self.current: tuple[Scene, Renderer] | None = None

    def of(self, scene: Scene) -> Renderer:
        if self.current is None or self.current[0] is not scene:
            self.close()
            self.current = (scene, Renderer(scene, self.intrinsics).__enter__())
        return self.current[1]

    def close(self) -> None:
        if self.current is not None:
            self.current[1].__exit__(None, None, None)
            self.current = None

    def __enter__(self) -> _Renderers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_output(out_dir: Path, overwrite: bool) -> None:
    """Refuse to replace anything but an empty folder or an earlier world (with overwrite)."""
    if not out_dir.parent.is_dir():
        raise EpgError(f"folder '{out_dir.parent}' does not exist", out_dir)
    if out_dir.is_file():
        raise EpgError("is a file, expected a folder to create", out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise EpgError("already exists (use --overwrite to replace it)", out_dir)
        if not (out_dir / "world.json").is_file():
            raise EpgError("exists and is not a generated world; not replacing it", out_dir)


def generate_world(out_dir: str | Path, seed: int = DEFAULT_SEED, rooms: int = DEFAULT_ROOMS,
                   frames: int = DEFAULT_FRAMES, width: int = DEFAULT_WIDTH,
                   height: int = DEFAULT_HEIGHT, image_format: str = "jpg",
                   jpeg_quality: int = DEFAULT_JPEG_QUALITY, ceiling: bool = True,
                   overwrite: bool = False, progress: bool = False, isolate: bool = True,
                   moved_objects: int = 0) -> WorldInfo:
    """Generate a world of `rooms` rooms and two walks of `frames` frames each into `out_dir`.

    Raises EpgError for bad arguments, an existing output (unless `overwrite` and it is an
    earlier world or empty) or a missing EGL/OpenGL driver. With `isolate` (default) the
    rendering runs in a fresh child process: Mesa's EGL/llvmpipe in a process crashes later
    imports of torch-based libraries there (segmentation fault seen with sentence-transformers).
    `moved_objects`: that many pieces of furniture stand elsewhere (0.5-0.9 m away) during
    walk2, which then has its own mesh (`walk2/mesh.ply`); `world.json` lists what moved (a
    place that changed between two sessions, docs/design.md section 26).
    """
    if isolate:
        return _generate_in_child(Path(out_dir), seed=seed, rooms=rooms, frames=frames, width=width,
                                  height=height, image_format=image_format, jpeg_quality=jpeg_quality,
                                  ceiling=ceiling, overwrite=overwrite, progress=progress,
                                  moved_objects=moved_objects)
    return _generate(out_dir, seed, rooms, frames, width, height, image_format, jpeg_quality, ceiling,
                     overwrite, progress, moved_objects)


def _generate_in_child(out_dir: Path, **options: Any) -> WorldInfo:
    """Run `_generate` in a fresh interpreter (`python -m epg.world.generate OPTIONS_JSON`) and
    read back what it wrote."""
    args = [sys.executable, "-m", "epg.world.generate", json.dumps({"out_dir": str(out_dir), **options})]
    done = subprocess.run(args, stdout=subprocess.DEVNULL, stderr=None if options["progress"] else
                          subprocess.PIPE, text=True)
    if done.returncode != 0:
        lines = (done.stderr or "").strip().splitlines()
        message = lines[-1].split(": error: ", 1)[-1] if lines else f"exit status {done.returncode}"
        if done.returncode == 130:
            raise KeyboardInterrupt
        raise EpgError(message)
    meta = json.loads((out_dir / "world.json").read_text())
    labels = json.loads((out_dir / "labels.json").read_text())
    return WorldInfo(out_dir, meta["seed"], meta["rooms"], meta["frames"], meta["width"], meta["height"],
                     {name: out_dir / w["folder"] for name, w in meta["walks"].items()},
                     {int(i): n for i, n in labels["labels"].items()}, labels["objects"],
                     meta.get("timings", {}))


def _check_options(rooms: int, frames: int, width: int, height: int, image_format: str,
                   jpeg_quality: int, moved_objects: int) -> None:
    """One line naming the first generation option out of range."""
    if not 1 <= rooms <= MAX_ROOMS:
        raise EpgError(f"rooms must be between 1 and {MAX_ROOMS}, got {rooms}")
    if frames < 1:
        raise EpgError(f"frames must be at least 1, got {frames}")
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise EpgError(f"image size must be 16 to 4096 pixels a side, got {width}x{height}")
    if image_format not in ("jpg", "png"):
        raise EpgError(f"image format must be jpg or png, got '{image_format}'")
    if not 0 <= moved_objects <= 100:
        raise EpgError(f"moved objects must be 0 to 100, got {moved_objects}")
    if not 1 <= jpeg_quality <= 100:
        raise EpgError(f"JPEG quality must be 1 to 100, got {jpeg_quality}")


def _generate(out_dir: str | Path, seed: int, rooms: int, frames: int, width: int, height: int,
              image_format: str, jpeg_quality: int, ceiling: bool, overwrite: bool,
              progress: bool, moved_objects: int = 0) -> WorldInfo:
    out_dir = Path(out_dir)
    _check_options(rooms, frames, width, height, image_format, jpeg_quality, moved_objects)
    _check_output(out_dir, overwrite)
    start = time.perf_counter()
    timings = {"render_s": 0.0}

    t0 = time.perf_counter()
    scene = build_scene(seed, rooms, ceiling)
    timings["scene_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    walks = dict(zip((name for name, _ in WALKS), plan_walks(scene, frames, seed), strict=True))
    timings["trajectory_s"] = time.perf_counter() - t0
    intrinsics = default_intrinsics(width, height)

    tmp = out_dir.with_name(f"{out_dir.name}.partial-{os.getpid()}")
    for stale in out_dir.parent.glob(f"{out_dir.name}.partial-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if stale == tmp or (pid.isdigit() and not process_alive(int(pid))):
            shutil.rmtree(stale, ignore_errors=True)  # left by a killed generation
    try:
        tmp.mkdir()
        t0 = time.perf_counter()
        write_mesh_ply(scene, tmp / "mesh.ply")
        labels = scene.labels_json()
        _write_json(tmp / "labels.json", labels)
        later, moved = move_objects(scene, moved_objects, seed) if moved_objects else (scene, [])
        with ThreadPoolExecutor(2) as pool, \
                tqdm(total=frames * len(walks), desc="rendering", unit="frame", file=sys.stderr,
                     disable=not progress, leave=False) as bar, _Renderers(intrinsics) as renderers:
            for name, walk in walks.items():
                seen = later if moved and name == "walk2" else scene
                _render_walk(renderers.of(seen), walk, tmp / name, image_format, jpeg_quality, pool,
                             bar, timings, "mesh.ply" if seen is later and moved else "../mesh.ply")
                if seen is later and moved:
                    write_mesh_ply(later, tmp / name / "mesh.ply")
        timings["write_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - start
        timings["frames_per_s"] = frames * len(walks) / timings["write_s"]
        _write_json(tmp / "world.json", _world_json(scene, walks, seed, frames, intrinsics,
                                                    image_format, timings) | {"moved_objects": moved})
        _replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return WorldInfo(out_dir, seed, rooms, frames, width, height,
                     {name: out_dir / name for name in walks},
                     {i: n for i, n in enumerate(LABELS)}, labels["objects"], timings)


def _world_json(scene: Scene, walks: dict[str, Walk], seed: int, frames: int,
                intrinsics: Intrinsics, image_format: str, timings: dict[str, float]
                ) -> dict[str, Any]:
    lo, hi = scene.bounds
    roles = dict(WALKS)
    return {
        "generator": "epg.world", "generator_version": GENERATOR_VERSION,
        "epg_version": __version__, "seed": seed, "rooms": len(scene.rooms), "frames": frames,
        "width": intrinsics.width, "height": intrinsics.height, "rate_hz": RATE_HZ,
        "image_format": image_format, "up": [0, 0, 1], "mesh": "mesh.ply",
        "labels": "labels.json",
        "bounds": {"min": [round(float(v), 4) for v in lo], "max": [round(float(v), 4) for v in hi]},
        "walks": {name: {"folder": name, "role": roles[name], "frames": len(w.timestamps),
                         "duration_s": round(w.duration_s, 4),
                         "stops": [[round(float(v), 4) for v in s] for s in w.stops],
                         "stop_rooms": w.stop_rooms} for name, w in walks.items()},
        "room_layout": [r.to_json() for r in scene.rooms],
        "doors": [d.to_json() for d in scene.doors],
        "timings": {k: round(v, 3) for k, v in timings.items()},
    }


def _replace(tmp: Path, out_dir: Path) -> None:
    """Move the finished folder into place; an earlier world there is removed after."""
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f"{out_dir.name}.old-{os.getpid()}")
        out_dir.rename(old)
    tmp.rename(out_dir)
    if old is not None:
        shutil.rmtree(old)


def _child_main(options_json: str) -> int:
    """The child side of `_generate_in_child`: one line on stderr and exit 2 for a user error."""
    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    options = json.loads(options_json)
    try:
        _generate(Path(options.pop("out_dir")), **options)
    except EpgError as exc:
        print(f"epg world generate: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1]))

"""Human-like camera walks through a `Scene`: collision-free, smooth, with look-arounds.

A walk tours the rooms (depth-first over the doors, then back to the first room through
the others, so places are revisited well after 10 s), stops at a few spots per room (often
in front of a picture), turns to look at a picture and walks on.
Paths between stops are minimum-cost paths on a 2-D free-space grid (cost grows near walls
and furniture, so paths keep to the middle of passages and go through doors), smoothed and
turned into cubic splines over arc length. Walking speed ramps smoothly from and to rest
(about 1 m/s cruising); the head yaw follows the path with a look-ahead plus slow
look-around motion, pitch varies a little, and the eye height bobs with the steps.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.interpolate import BSpline, make_interp_spline

from epg.world.scene import BODY_RADIUS, DUPLICATED_PICTURE, FreeSpace, Scene, SceneObject, free_space

RATE_HZ = 30.0
EYE_HEIGHT = 1.5


@dataclass
class Walk:
    """A camera trajectory sampled at `rate_hz`."""

    poses: NDArray[np.float64]
    """[N, 4, 4] T_world_cam, OpenCV camera axes."""
    timestamps: NDArray[np.float64]
    stops: NDArray[np.float64]
    """[K, 2] floor positions where the walker stood and looked around, in order (those
    reached before the last frame)."""
    stop_rooms: list[int]
    path_length_m: float

    @property
    def duration_s(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if len(self.timestamps) else 0.0


def room_order(scene: Scene, start: int, rng: np.random.Generator) -> list[int]:
    """Rooms in depth-first order over the doors from `start` (neighbours in random order).

    A walk stops in the rooms in this order and then heads back to `start` to begin again;
    the way back passes through the rooms in between, so they are revisited.
    """
    neighbours: dict[int, list[int]] = {r.index: [] for r in scene.rooms}
    for door in scene.doors:
        a, b = door.rooms
        neighbours[a].append(b)
        neighbours[b].append(a)
    order: list[int] = []

    def visit(r: int) -> None:
        order.append(r)
        for nb in (neighbours[r][int(k)] for k in rng.permutation(len(neighbours[r]))):
            if nb not in order:
                visit(nb)

    visit(start)
    return order


def _smoothstep(u: NDArray[np.float64]) -> NDArray[np.float64]:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float, dims: int = 1
                  ) -> NDArray[np.float64]:
    """Gaussian-filtered white noise with unit standard deviation, [n] or [n, dims]."""
    pad = int(4 * sigma) + 1
    white = rng.standard_normal((n + 2 * pad, dims))
    smooth = ndimage.gaussian_filter1d(white, sigma, axis=0, mode="wrap")[pad: pad + n]
    smooth *= np.sqrt(2 * np.sqrt(np.pi) * sigma)
    return smooth[:, 0] if dims == 1 else smooth


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class _Path:
    """A smoothed path between two stops, parametrised by arc length."""

    spline: BSpline
    length: float

    def heading(self, s: NDArray[np.float64], ahead: float = 0.5) -> NDArray[np.float64]:
        """Direction of the path over the next `ahead` metres (a walker looks ahead)."""
        d = min(ahead, self.length)
        s0 = np.clip(s, 0.0, self.length - d)
        step = self.spline(s0 + d) - self.spline(s0)
        return np.arctan2(step[..., 1], step[..., 0])


@dataclass
class _Phase:
    """Part of a walk: standing and turning (`path` None) or walking along `path`."""

    t0: float
    duration: float
    xy: NDArray[np.float64]
    yaw_times: NDArray[np.float64]
    yaw_keys: NDArray[np.float64]
    path: _Path | None = None
    speed: float = 0.0
    ramp: float = 0.0
    yaw0: float = 0.0

    def distance(self, tau: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Arc length and speed after `tau` seconds: raised-cosine ramps around a cruise."""
        a, v, T = self.ramp, self.speed, self.duration
        length = self.path.length if self.path is not None else 0.0

        def acc(x: NDArray[np.float64]) -> NDArray[np.float64]:
            return v / 2 * (x - a / np.pi * np.sin(np.pi * x / a))

        s = np.where(tau < a, acc(tau), np.where(tau > T - a, length - acc(T - tau),
                                                 v * a / 2 + v * (tau - a)))
        edge = np.minimum(tau, T - tau)
        speed = v * np.where(edge < a, (1 - np.cos(np.pi * np.clip(edge, 0, a) / a)) / 2, 1.0)
        return np.clip(s, 0.0, length), speed


class _WalkPlanner:
    """Builds one walk; all randomness comes from `rng`."""

    def __init__(self, scene: Scene, space: FreeSpace, rng: np.random.Generator) -> None:
        self.scene, self.space, self.rng = scene, space, rng
        from skimage.graph import MCP_Geometric

        cost = np.where(space.walkable,
                        1.0 + 3.0 * np.exp(-(space.clearance - BODY_RADIUS) / 0.3), np.inf)
        self.mcp = MCP_Geometric(cost)
        self.spots = {r.index: np.argwhere(space.walkable & (space.room == r.index)
                                           & (space.clearance >= 0.55)) for r in scene.rooms}
        for r, cells in self.spots.items():
            if len(cells) == 0:
                self.spots[r] = np.argwhere(space.walkable & (space.room == r))
        self.pictures = {r.index: [o for o in scene.objects
                                   if o.room == r.index and o.label.startswith("picture:")]
                         for r in scene.rooms}
        self.looked: set[str] = set()

    def stop_in(self, room: int, previous: NDArray[np.float64] | None,
                used: list[NDArray[np.float64]]) -> tuple[NDArray[np.float64], SceneObject | None]:
        """A free spot in `room` and what to look at there.

        Often a spot 1.3-2 m in front of a picture not looked at yet (people walk up to
        pictures; it also gives close views of each photo), always so for the duplicated
        picture so that both copies are seen up close; else a spot away from the previous
        stop and from spots used before.
        """
        cells = self.spots[room]
        fresh = [p for p in self.pictures[room] if p.name not in self.looked]
        twin = [p for p in fresh if p.label == f"picture:{DUPLICATED_PICTURE}"]
        if twin or (fresh and self.rng.random() < 0.6):
            target = twin[0] if twin else fresh[int(self.rng.integers(len(fresh)))]
            normal = np.asarray(target.normal, dtype=np.float64)[:2]
            want = target.centre[:2] + normal * self.rng.uniform(1.3, 2.0)
            spots = self.space.centre(cells)
            d = np.linalg.norm(spots - want, axis=1)
            best = int(np.argmin(d))
            if d[best] < 0.6 and (previous is None or np.linalg.norm(spots[best] - previous) > 0.5):
                self.looked.add(target.name)
                return spots[best], target
        picks = self.space.centre(cells[self.rng.integers(len(cells), size=24)])
        score = self.rng.uniform(0, 0.5, len(picks))
        if previous is not None:
            score += np.minimum(np.linalg.norm(picks - previous, axis=1), 3.0)
        if used:
            d = np.linalg.norm(picks[:, None] - np.array(used)[None], axis=2).min(axis=1)
            score += np.minimum(d, 2.0)
        return picks[int(np.argmax(score))], None

    def path(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> _Path:
        """The smoothed minimum-cost path from stop `a` to stop `b`."""
        start, end = self.space.cell(a), self.space.cell(b)
        self.mcp.find_costs([start], [end])
        cells = np.array(self.mcp.traceback(end))
        points = np.vstack([a, self.space.centre(cells)[1:-1], b])
        step = 0.05
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(int(np.ceil(s[-1] / step)) + 1, 4)
        grid = np.linspace(0.0, s[-1], n)
        dense = np.column_stack([np.interp(grid, s, points[:, k]) for k in range(2)])
        lam = (grid / grid[-1])[:, None]
        smooth = dense
        for sigma in (0.45, 0.3, 0.15, 0.0):
            smooth = dense
            if sigma > 0:
                smooth = ndimage.gaussian_filter1d(dense, sigma / step, axis=0, mode="nearest")
                smooth = smooth + (dense[0] - smooth[0]) * (1 - lam) + (dense[-1] - smooth[-1]) * lam
            if self.space.clearance_at(smooth).min() >= BODY_RADIUS - 0.05:
                break
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(smooth, axis=0), axis=1))])
        keep = np.concatenate([[True], np.diff(arc) > 1e-6])
        return _Path(make_interp_spline(arc[keep], smooth[keep], k=3), float(arc[keep][-1]))

    def look_direction(self, room: int, xy: NDArray[np.float64],
                       target: SceneObject | None) -> float:
        """Yaw towards `target`, else a picture of the room (one not looked at yet, if any)
        or sometimes anywhere."""
        if target is None:
            pictures = self.pictures[room]
            fresh = [p for p in pictures if p.name not in self.looked] or pictures
            if not fresh or self.rng.random() < 0.2:
                return float(self.rng.uniform(-np.pi, np.pi))
            target = fresh[int(self.rng.integers(len(fresh)))]
            self.looked.add(target.name)
        d = target.centre[:2] - xy
        return float(np.arctan2(d[1], d[0]))

    def dwell(self, t0: float, xy: NDArray[np.float64], room: int, target: SceneObject | None,
              yaw_in: float, yaw_out: float) -> _Phase:
        """Stand at `xy`: turn to something in the room, look at it, turn to leave."""
        rate = self.rng.uniform(1.5, 2.0)
        look = yaw_in + _wrap(self.look_direction(room, xy, target) - yaw_in)
        out = look + _wrap(yaw_out - look)
        turn1 = abs(look - yaw_in) / rate + 0.2
        hold = float(self.rng.uniform(0.5, 1.2))
        turn2 = abs(out - look) / rate + 0.2
        times = np.cumsum([0.0, turn1, hold, turn2])
        return _Phase(t0, float(times[-1]), xy, times, np.array([yaw_in, look, look, out]))

    def move(self, t0: float, path: _Path, yaw0: float) -> _Phase:
        """Walk along `path` starting with head yaw `yaw0` (unwrapped)."""
        ramp = 0.8
        speed = min(float(self.rng.uniform(0.85, 1.15)), path.length / ramp)
        duration = path.length / speed + ramp
        return _Phase(t0, duration, np.zeros(2), np.zeros(0), np.zeros(0), path, speed, ramp,
                      yaw0)


def plan_walk(scene: Scene, frames: int, seed: int | list[int], start_room: int = 0,
              rate_hz: float = RATE_HZ, eye_height: float = EYE_HEIGHT,
              space: FreeSpace | None = None) -> Walk:
    """A walk of exactly `frames` poses starting in `start_room` (deterministic for `seed`).

    The walker stops in the rooms in depth-first order (`room_order`), walks back to the
    first room and starts over; the stops per room are as many as fit the duration. A short
    walk ends wherever the walker is at its last frame.
    """
    rng = np.random.default_rng(seed)
    space = space or free_space(scene)
    planner = _WalkPlanner(scene, space, rng)
    order = room_order(scene, start_room, rng)
    duration = (frames - 1) / rate_hz
    per_room = 1
    while _loop_seconds(len(order), per_room + 1) <= duration:
        per_room += 1
    used: dict[int, list[NDArray[np.float64]]] = {r.index: [] for r in scene.rooms}

    def stops() -> Iterator[int]:
        while True:
            for room in order:
                for _ in range(per_room):
                    yield room

    rooms = stops()
    room = next(rooms)
    here, target = planner.stop_in(room, None, used[room])
    used[room].append(here)
    stop_list, stop_rooms = [here], [room]
    phases: list[_Phase] = []
    t, yaw = 0.0, None
    while t <= duration:
        nxt_room = next(rooms)
        nxt, nxt_target = planner.stop_in(nxt_room, here, used[nxt_room])
        if np.linalg.norm(nxt - here) < 0.5:
            continue
        path = planner.path(here, nxt)
        yaw_out = float(path.heading(np.array([0.0]))[0])
        if yaw is None:
            yaw = yaw_out + float(rng.uniform(-1.5, 1.5))
        yaw_out = yaw + _wrap(yaw_out - yaw)
        dwell = planner.dwell(t, here, room, target, yaw, yaw_out)
        phases.append(dwell)
        t += dwell.duration
        walk = planner.move(t, path, float(dwell.yaw_keys[-1]))
        phases.append(walk)
        t += walk.duration
        yaw = _unwrapped_path_yaw(walk, np.array([walk.duration]))[0]
        used[nxt_room].append(nxt)
        here, room, target = nxt, nxt_room, nxt_target
        if t <= duration:
            stop_list.append(here)
            stop_rooms.append(room)
    return _sample(phases, frames, rate_hz, eye_height, rng, np.array(stop_list), stop_rooms)


def _loop_seconds(rooms: int, per_room: int) -> float:
    """Rough time to stop `per_room` times in each room and walk back to the first room."""
    return rooms * per_room * 6.5 + (rooms - 1) * 5.0


def _unwrapped_path_yaw(phase: _Phase, tau: NDArray[np.float64]) -> NDArray[np.float64]:
    """Head yaw along a walking phase at times `tau`, continuous from `phase.yaw0`."""
    assert phase.path is not None
    taus = np.concatenate([[0.0], np.linspace(0, phase.duration, 64), tau])
    order = np.argsort(taus, kind="stable")
    s, _ = phase.distance(taus[order])
    heading = np.unwrap(phase.path.heading(s))
    heading += phase.yaw0 - heading[np.flatnonzero(order == 0)[0]]
    out = np.empty_like(heading)
    out[order] = heading
    return out[65:]


def _sample(phases: list[_Phase], frames: int, rate_hz: float, eye_height: float,
            rng: np.random.Generator, stops: NDArray[np.float64], stop_rooms: list[int]) -> Walk:
    """Evaluate the phases at `frames` times and add head motion; poses in OpenCV axes."""
    times = np.arange(frames) / rate_hz
    starts = np.array([p.t0 for p in phases])
    which = np.searchsorted(starts, times, side="right") - 1
    xy = np.zeros((frames, 2))
    yaw = np.zeros(frames)
    speed = np.zeros(frames)
    walking = np.zeros(frames)
    for k in np.unique(which):
        phase, idx = phases[int(k)], np.flatnonzero(which == k)
        tau = times[idx] - phase.t0
        if phase.path is None:
            xy[idx] = phase.xy
            seg = np.clip(np.searchsorted(phase.yaw_times, tau, side="right") - 1, 0,
                          len(phase.yaw_times) - 2)
            ta, tb = phase.yaw_times[seg], phase.yaw_times[seg + 1]
            ya, yb = phase.yaw_keys[seg], phase.yaw_keys[seg + 1]
            yaw[idx] = ya + (yb - ya) * _smoothstep((tau - ta) / np.maximum(tb - ta, 1e-9))
        else:
            s, v = phase.distance(tau)
            xy[idx] = phase.path.spline(s)
            speed[idx] = v
            yaw[idx] = _unwrapped_path_yaw(phase, tau)
            walking[idx] = _smoothstep(np.minimum(tau, phase.duration - tau) / 0.8)
    sigma = rate_hz
    yaw = np.unwrap(yaw) + 0.22 * walking * _smooth_noise(rng, frames, 0.8 * sigma)
    yaw = ndimage.gaussian_filter1d(yaw, 0.12 * sigma, mode="nearest")
    pitch = np.clip(-0.06 + 0.06 * _smooth_noise(rng, frames, 1.0 * sigma), -0.35, 0.35)
    xy = xy + 0.006 * _smooth_noise(rng, frames, 1.5 * sigma, dims=2)
    step_phase = 2 * np.pi * np.cumsum(1.9 * speed) / rate_hz
    z = eye_height + 0.012 * np.minimum(speed, 1.3) * np.sin(step_phase)
    forward = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                               np.sin(pitch)])
    right = np.column_stack([np.sin(yaw), -np.cos(yaw), np.zeros(frames)])
    down = np.cross(forward, right)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, down, forward
    poses[:, :3, 3] = np.column_stack([xy, z])
    length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    return Walk(poses, times, stops, stop_rooms, length)


def plan_walks(scene: Scene, frames: int, seed: int) -> tuple[Walk, Walk]:
    """The map walk (from the first room) and a different query walk (from the last room).

    The query walk tours the rooms in another order and direction, stops elsewhere, and is
    taken by a slightly taller walker (eye height 1.55 m instead of 1.5 m).
    """
    space = free_space(scene)
    first = plan_walk(scene, frames, [seed, 1], 0, space=space)
    second = plan_walk(scene, frames, [seed, 2], len(scene.rooms) - 1, eye_height=1.55,
                       space=space)
    return first, second

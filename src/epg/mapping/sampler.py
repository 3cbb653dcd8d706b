"""Which frames become nodes: the streaming cell sampler (paper Sec. III-B, docs/design.md section 5).

Frames arrive in time order. A *visit* is a maximal run of consecutive frames in the same
cell; it ends when the trajectory leaves the cell. Each visit proposes its best-centred frame.
The cell table accepts a proposal as a *write* unless the cell was written less than
`min_revisit_s` ago (the write time of a cell is the time its accepted visit ended). On a later
revisit the `latest` policy replaces the node (the map follows the world); `keep-best` replaces
it only when the new frame is better centred. The open visit is flushed by `close()`.

Keys and scores are computed per chunk with numpy; only the visit-level logic is a Python loop,
so the sampler runs at millions of poses per second.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.geometry.grid import Grid

Policy = Literal["latest", "keep-best"]
MIN_REVISIT_S = 10.0
"""A cell written less than this ago is not rewritten (a revisit needs time away)."""
DEFAULT_POLICY: Policy = "latest"
POLICIES: tuple[Policy, ...] = ("latest", "keep-best")
POSE_CHUNK = 65536
"""Poses per `push` when a whole sequence is streamed (bounded memory, vectorised)."""
Key = tuple[int, int, int, int, int]


class Write(NamedTuple):
    """A visit's best frame accepted for cell `key` (replacing the node of `replaces`, if any)."""

    key: Key
    frame: int
    """Caller's frame number (e.g. the frame index in its sequence)."""
    score: float
    time: float
    """Timestamp of the chosen frame."""
    exit_time: float
    """Timestamp of the visit's last frame: when the cell counts as written."""
    replaces: int | None
    """Frame number of the node this write replaces, None for a new cell."""


@dataclass
class SamplerStats:
    frames: int = 0
    visits: int = 0
    writes: int = 0
    replaced: int = 0
    skipped_recent: int = 0
    """Visits dropped because their cell was written less than min_revisit_s before."""
    skipped_worse: int = 0
    """Visits dropped by keep-best because the stored node is better centred."""


class CellSampler:
    """Streams poses chunk by chunk and emits the writes of finished visits."""

    def __init__(self, grid: Grid, min_revisit_s: float = MIN_REVISIT_S,
                 policy: Policy = DEFAULT_POLICY) -> None:
        if policy not in POLICIES:
            raise ValueError(f"unknown policy '{policy}', expected one of {POLICIES}")
        if min_revisit_s < 0:
            raise ValueError(f"min_revisit_s must be >= 0, got {min_revisit_s}")
        self.grid = grid
        self.min_revisit_s = float(min_revisit_s)
        self.policy = policy
        self.cells: dict[Key, tuple[int, float, float]] = {}
        """Cell -> (node frame, its score, time the cell was written)."""
        self.stats = SamplerStats()
        self._open: tuple[Key, int, float, float, float] | None = None
        """Visit in progress: (key, best frame, best score, best time, last time)."""
        self._last_time = -np.inf

    def push(self, poses: ArrayLike, times: ArrayLike, frames: ArrayLike | None = None) -> list[Write]:
        """Add the next poses [N, 4, 4] with timestamps [N] (and frame numbers, default a running
        count); returns the writes of visits that these poses ended."""
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        n = T.shape[0]
        if t.shape[0] != n:
            raise ValueError(f"{n} poses but {t.shape[0]} timestamps")
        if n == 0:
            return []
        if frames is None:
            f = np.arange(self.stats.frames, self.stats.frames + n, dtype=np.int64)
        else:
            f = np.asarray(frames, dtype=np.int64).reshape(-1)
        if t[0] < self._last_time or (n > 1 and np.any(np.diff(t) < 0)):
            raise ValueError("timestamps must be non-decreasing (frames in time order)")
        self._last_time = float(t[-1])
        self.stats.frames += n

        positions, directions = T[:, :3, 3], T[:, :3, 2]
        keys = self.grid.keys(positions, directions)
        scores = self.grid.centering_scores(positions, directions, keys)

        change = np.flatnonzero(np.any(keys[1:] != keys[:-1], axis=1)) + 1
        starts = np.concatenate(([0], change))
        ends = np.concatenate((change, [n]))
        best = _argmax_per_run(scores, starts)

        writes: list[Write] = []
        keys_list = keys[starts].tolist()
        best_frame = f[best].tolist()
        best_score = scores[best].tolist()
        best_time = t[best].tolist()
        last_time = t[ends - 1].tolist()
        first = 0
        if self._open is not None and self._open[0] == tuple(keys_list[0]):
            okey, oframe, oscore, otime, _ = self._open
            if best_score[0] > oscore:
                oframe, oscore, otime = best_frame[0], best_score[0], best_time[0]
            self._open = (okey, oframe, oscore, otime, last_time[0])
            first = 1
        finish = self._finish
        for r in range(first, len(keys_list)):
            if self._open is not None:
                finish(*self._open, writes)
            self._open = (tuple(keys_list[r]), best_frame[r], best_score[r], best_time[r],
                          last_time[r])
        return writes

    @property
    def open_best_frame(self) -> int | None:
        """Frame number of the best-centred frame of the visit in progress, if any."""
        return None if self._open is None else self._open[1]

    @property
    def open_key(self) -> Key | None:
        """Cell of the visit in progress, if any."""
        return None if self._open is None else self._open[0]

    @property
    def open_best_score(self) -> float:
        """Centering score of the open visit's best frame (-inf without one)."""
        return -np.inf if self._open is None else self._open[2]

    @property
    def last_time(self) -> float:
        """Timestamp of the last frame pushed (-inf before any)."""
        return self._last_time

    def close(self) -> list[Write]:
        """End the stream: flush the visit in progress."""
        writes: list[Write] = []
        if self._open is not None:
            self._finish(*self._open, writes)
            self._open = None
        return writes

    def reset_visit(self) -> list[Write]:
        """Flush the open visit without forgetting cells (between sequences of one map)."""
        return self.close()

    def _finish(self, key: Key, frame: int, score: float, time: float, exit_time: float,
                writes: list[Write]) -> None:
        """Apply the revisit rule and the policy to a finished visit."""
        stats = self.stats
        stats.visits += 1
        record = self.cells.get(key)
        replaces = None
        if record is not None:
            if exit_time - record[2] < self.min_revisit_s:
                stats.skipped_recent += 1
                return
            if self.policy == "keep-best" and score <= record[1]:
                stats.skipped_worse += 1
                return
            stats.replaced += 1
            replaces = record[0]
        stats.writes += 1
        writes.append(Write(key, frame, score, time, exit_time, replaces))
        self.cells[key] = (frame, score, exit_time)


def _argmax_per_run(values: NDArray[np.float64], starts: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index of the first maximum of `values` within each run beginning at `starts` (O(n))."""
    lengths = np.diff(np.concatenate((starts, [values.size])))
    run_max = np.maximum.reduceat(values, starts)
    hits = np.flatnonzero(values == np.repeat(run_max, lengths))
    return hits[np.searchsorted(hits, starts)]


def final_selection(writes: list[Write]) -> dict[Key, Write]:
    """The write that holds each cell at the end of the stream."""
    table: dict[Key, Write] = {}
    for w in writes:
        table[w.key] = w
    return table


def one_per_cell(keys: NDArray[Any], rank: NDArray[Any]) -> NDArray[np.int64]:
    """Indices (sorted) of the one entry kept per cell: the highest `rank` of each key
    (the sampler's rule applied afterwards: rank by time for `latest`, by centering score for
    `keep-best`); ties keep the first."""
    keys = np.asarray(keys)
    order = np.lexsort((-np.asarray(rank), *keys.T[::-1]))
    sorted_keys = keys[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    return np.sort(order[first])

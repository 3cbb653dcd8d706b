"""Held-out frames: a few frames of the build that the grid did not keep, encoded so the map
can calibrate its known/unknown thresholds on what live queries of its own places look like
(`epg.tasks.verdict`), rather than on its nodes compared with each other.

They are the frames halfway (in time) between consecutive nodes of a sequence, in runs of
`HELD_OUT_WIDTH` (a held-out bundle, the frames' own poses as odometry); up to
`HELD_OUT_BUNDLES` runs spread over the build. Stored in the map's extras under
`HELD_OUT_PREFIX`: the localization embeddings, the poses and the run of each frame.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import PosedSequence
from epg.geometry.poses import translation
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE

HELD_OUT_BUNDLES = 8
HELD_OUT_WIDTH = 5
"""Frames per held-out bundle (what a short `epg locate` bundle holds)."""
RECENT_FRAMES = 512
"""Frames a live build keeps to pick its held-out frames from (`OnlineHeldOut`)..."""
RECENT_BYTES = 64 * 2 ** 20
"""... and at most this many bytes of them (raw VGA frames are 0.9 MB each)."""


@dataclass(frozen=True)
class HeldOutRun:
    """Consecutive held-out frames of one input sequence."""

    sequence: int
    frame_index: NDArray[np.int64]
    poses: NDArray[np.float64]
    """[W, 4, 4] T_world_cam, the sequence's world offset applied (as for its nodes)."""


def pick_held_out(sequences: Sequence[tuple[PosedSequence, slice | None, tuple[float, float, float]]],
                  node_sequence: NDArray[Any], node_frame: NDArray[Any], bundles: int = HELD_OUT_BUNDLES,
                  width: int = HELD_OUT_WIDTH) -> list[HeldOutRun]:
    """Up to `bundles` runs of `width` frames halfway between consecutive nodes (none when the
    sequences are too short to hold one run). `sequences`: each input's sequence, frame range
    and world offset; `node_sequence`, `node_frame`: the input and frame index of each node."""
    runs: list[HeldOutRun] = []
    for s, (sequence, frames, offset) in enumerate(sequences):
        mine = node_frame[node_sequence == s]
        if len(mine) < width + 1:
            continue
        table = sequence.pose_table().select(frames)
        node_rows = np.flatnonzero(np.isin(table.indices, mine))
        before, after = node_rows[:-1], node_rows[1:]
        middles = ((before + after) // 2)[after - before >= 2]
        poses = translation(offset) @ table.poses
        for k in range(0, len(middles) - width + 1, width):
            rows = middles[k:k + width]
            runs.append(HeldOutRun(s, table.indices[rows].astype(np.int64), poses[rows]))
    return spread_runs(runs, bundles)


T = TypeVar("T")


def spread_indices(total: int, count: int) -> NDArray[np.int64]:
    """Up to `count` of the indices 0 .. `total` - 1, evenly spread (first and last included)."""
    return np.unique(np.linspace(0, total - 1, min(total, count)).astype(np.int64))


def spread_runs(runs: Sequence[T], bundles: int = HELD_OUT_BUNDLES) -> list[T]:
    """Up to `bundles` of `runs`, evenly spread over them (first and last included)."""
    if not runs:
        return []
    return [runs[i] for i in spread_indices(len(runs), bundles).tolist()]


class OnlineHeldOut(Generic[T]):
    """Held-out frames of a live build, chosen as frames arrive: the frame halfway between
    consecutive node writes, as `pick_held_out` takes the frames halfway between consecutive
    nodes of a finished build. It keeps the last `limit` frames' items (at most `limit_bytes`
    of them, by the sizes `seen` is given) to pick from: a visit longer than that loses its
    gap's frame. `written` returns the item of the frame a write makes held out, or None."""

    def __init__(self, limit: int = RECENT_FRAMES, limit_bytes: int = RECENT_BYTES) -> None:
        self.limit, self.limit_bytes = limit, limit_bytes
        self.recent: OrderedDict[int, tuple[T, int]] = OrderedDict()
        self.recent_bytes = 0
        self.last_write: int | None = None

    def seen(self, index: int, item: T, size: int = 0) -> None:
        self.recent[index] = (item, size)
        self.recent_bytes += size
        while self.recent and (len(self.recent) > self.limit or self.recent_bytes > self.limit_bytes):
            self.recent_bytes -= self.recent.popitem(last=False)[1][1]

    def written(self, index: int) -> tuple[int, T] | None:
        """The write of frame `index` (a node): the held-out frame of its gap, if any."""
        previous, self.last_write = self.last_write, index
        middle = (previous + index) // 2 if previous is not None and index - previous >= 2 else None
        kept = self.recent.get(middle) if middle is not None else None
        for old in [i for i in self.recent if i < index]:
            self.recent_bytes -= self.recent.pop(old)[1]
        return None if middle is None or kept is None else (middle, kept[0])


def held_out_arrays(runs: Sequence[HeldOutRun], embeddings: NDArray[Any]) -> dict[str, NDArray[Any]]:
    """The map extras of `runs` given their frames' final localization `embeddings` (in run order)."""
    return {
        HELD_OUT_EMBEDDING: np.asarray(embeddings, np.float32).astype(np.float16),
        HELD_OUT_POSE: np.concatenate([run.poses for run in runs]).astype(np.float64),
        HELD_OUT_BUNDLE: np.concatenate([np.full(len(run.frame_index), b, np.int32)
                                         for b, run in enumerate(runs)]),
    }

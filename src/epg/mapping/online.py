"""Build a map while the robot drives: frames in, nodes encoded when the camera leaves a cell.

`OnlineBuilder.add(frame)` feeds the CellSampler one frame at a time (pixels kept only for the
best-centred frame of the visit in progress); when a visit ends and its frame is accepted, the
frame is queued and encoded in batches of `batch_size`, replacing the cell's previous node
under `latest`. `finish()` flushes the last visit, fits map-level projections (PCA) on the
nodes' raw features and returns the same graph `build_map` gives for the recorded sequence,
except that replaced frames were encoded too (`frames_encoded` counts them).

Encoders with a vocabulary must have it already (`load_vocabulary`, e.g. from
`epg fit-vocab`): a live build cannot look at frames it has not seen yet.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import Frame
from epg.encoders.base import Encoder
from epg.errors import EncoderError
from epg.geometry.grid import Grid
from epg.graph.assemble import assemble_graph
from epg.graph.epg import EmbeddingPoseGraph
from epg.mapping.builder import BuildConfig
from epg.mapping.sampler import CellSampler, Key, Write


class OnlineBuilder:
    """Incremental EPG construction for one live sequence."""

    def __init__(self, encoders: Mapping[str, Encoder], config: BuildConfig | None = None,
                 batch_size: int = 8, sequence: dict[str, Any] | None = None) -> None:
        config = config or BuildConfig()
        for modality, encoder in encoders.items():
            if encoder.needs_prior_fit and not encoder.is_fitted:
                raise EncoderError(f"encoder '{encoder.name}' needs its vocabulary before a live build "
                                   "(load one fitted with 'epg fit-vocab')")
            if encoder.modality != modality:
                raise ValueError(f"encoder '{encoder.name}' is not a {modality} encoder")
        self.encoders = dict(encoders)
        self.config = config
        self.batch_size = batch_size
        self.sequence = sequence or {"name": "live", "format": "live", "root": "", "offset": [0, 0, 0]}
        self.grid = Grid(config.grid)
        self.sampler = CellSampler(self.grid, config.min_revisit_s, config.policy)
        self.frames: dict[int, Frame] = {}
        """Frames that may still become nodes: the open visit's best and queued writes."""
        self.arc: dict[int, float] = {}
        self.nodes: dict[Key, tuple[Frame, dict[str, NDArray[np.float32]]]] = {}
        self.pending: list[Write] = []
        self.frames_encoded = 0
        self._last_position: NDArray[np.float64] | None = None
        self._distance = 0.0

    def add(self, frame: Frame) -> None:
        """The next frame in time order (its image is only read if it gets encoded)."""
        p = frame.pose[:3, 3]
        if self._last_position is not None:
            self._distance += float(np.linalg.norm(p - self._last_position))
        self._last_position = p
        self.frames[frame.index] = frame
        self.arc[frame.index] = self._distance
        self._take(self.sampler.push(frame.pose[None], [frame.timestamp], [frame.index]))
        keep = {w.frame for w in self.pending} | {self.sampler.open_best_frame}
        for index in [i for i in self.frames if i not in keep]:
            del self.frames[index]

    def _take(self, writes: list[Write]) -> None:
        self.pending += writes
        if len(self.pending) >= self.batch_size:
            self._encode_pending()

    def _encode_pending(self) -> None:
        if not self.pending:
            return
        frames = [self.frames[w.frame] for w in self.pending]
        images = [f.image() for f in frames] if self.encoders else []
        raw = {m: np.asarray(e.map_features(images), np.float32) for m, e in self.encoders.items()}
        for n, (write, frame) in enumerate(zip(self.pending, frames)):
            self.nodes[write.key] = (frame, {m: r[n] for m, r in raw.items()})
        self.frames_encoded += len(frames) if self.encoders else 0
        self.pending = []

    def finish(self) -> EmbeddingPoseGraph:
        """Flush the last visit, encode what is queued and return the map."""
        self._take(self.sampler.close())
        self._encode_pending()
        order = sorted(self.nodes, key=lambda k: self.nodes[k][0].index)
        frames = [self.nodes[k][0] for k in order]
        poses = np.stack([f.pose for f in frames]) if frames else np.zeros((0, 4, 4))
        embeddings = {}
        for modality, encoder in self.encoders.items():
            final = (encoder.fit_map(np.stack([self.nodes[k][1][modality] for k in order])) if order
                     else np.zeros((0, encoder.dim), np.float32))
            embeddings[modality] = np.asarray(final, dtype=np.float16)
        times = np.array([f.timestamp for f in frames], dtype=np.float64)
        sequence = np.zeros(len(frames), np.int16)
        arc = np.array([self.arc[f.index] for f in frames])
        stats = asdict(self.sampler.stats) | {"frames_seen": self.sampler.stats.frames,
                                              "frames_with_pose": self.sampler.stats.frames,
                                              "frames_encoded": self.frames_encoded, "prior_fit_frames": 0}
        intrinsics = frames[0].intrinsics.to_dict() if frames else None
        return assemble_graph(
            self.config.grid, poses, times, np.array([f.index for f in frames], np.int32), sequence,
            arc, [f.frame_id for f in frames], embeddings,
            {m: e.describe() for m, e in self.encoders.items()},
            {m: e.state_dict() for m, e in self.encoders.items()},
            [self.sequence | {"intrinsics": intrinsics}],
            {"config": self.config.to_dict(), "stats": stats, "online": True}, self.config.edge_angle_deg)

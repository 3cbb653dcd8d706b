"""Build a map while the robot drives: frames in, nodes encoded when the camera leaves a cell.

`OnlineBuilder.add(frame)` feeds the CellSampler one frame at a time (pixels kept only for the
best-centred frame of the visit in progress); when a visit ends and its frame is accepted, the
frame is queued and encoded in batches of `batch_size`, replacing the cell's previous node
under `latest`. `finish()` flushes the last visit, fits map-level projections (PCA) on the
nodes' raw features and returns the same graph `build_map` gives for the recorded sequence,
except that replaced frames were encoded too (`frames_encoded` counts them).

Encoders with a vocabulary must have it already (`load_vocabulary`, e.g. from
`epg fit-vocab`): a live build cannot look at frames it has not seen yet.

With `final=True` every encoder must be fitted whole (vocabulary and PCA), each node gets its
final embedding when it is encoded (`Encoder.encode`, which for a fitted encoder equals what
`fit_map` gives offline) and `snapshot()` is the map of the nodes encoded so far; that is what
a live map (`epg.tasks.live`) serves. With `encode_inline=False` nothing is encoded in `add`:
the caller takes the queue with `pop_pending()` and hands the embeddings back with `store()`
(encoding in a background thread). `resume(graph, ...)` continues a map with a new sequence,
as a multi-sequence offline build would (each sequence starts after the previous one's
`min_revisit_s`, so every earlier cell may be rewritten).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import Frame
from epg.encoders.base import Encoder
from epg.errors import EncoderError
from epg.geometry.grid import Grid, GridConfig
from epg.graph.assemble import assemble_graph
from epg.graph.epg import EmbeddingPoseGraph
from epg.mapping.builder import BuildConfig
from epg.mapping.merge import arc_lengths
from epg.mapping.revisit import (
    CHANGED,
    CHANGED_NEVER,
    CONFIRMATIONS,
    DEFAULT_CHANGE_COSINE,
    FIRST_SEEN,
    LAST_SEEN,
    ChangeRule,
    change_rule,
    node_life,
)
from epg.mapping.sampler import CellSampler, Key, Write


@dataclass
class OnlineNode:
    """A node of a live build: its frame, sequence, arc length, embeddings and life record
    (`epg.mapping.revisit`: first and last seen, confirmations, last change; stamps are the
    frames')."""

    frame: Frame
    sequence: int
    arc: float
    embeddings: dict[str, NDArray[np.float32]]
    first_seen: float = 0.0
    last_seen: float = 0.0
    confirmations: int = 0
    changed: float = CHANGED_NEVER

    def revisited(self, new: OnlineNode, rule: ChangeRule, grid: GridConfig) -> OnlineNode:
        """`new`, the revisit that replaces this node in its cell, with the cell's life record
        carried on: a change (its localization view below `rule`'s threshold for its pose
        offset) or one more confirmation."""
        mine, theirs = self.embeddings.get("localization"), new.embeddings.get("localization")
        changed = mine is not None and theirs is not None and bool(
            rule.changed(grid, mine[None], theirs[None], self.frame.pose[None], new.frame.pose[None])[0])
        new.first_seen, new.last_seen = self.first_seen, new.frame.timestamp
        new.confirmations = self.confirmations + (0 if changed else 1)
        new.changed = new.frame.timestamp if changed else self.changed
        return new


class Pending(NamedTuple):
    """A queued write with its frame and arc length, taken off the queue for encoding."""

    write: Write
    frame: Frame
    arc: float


class OnlineBuilder:
    """Incremental EPG construction for one live sequence (more after `resume`)."""

    def __init__(self, encoders: Mapping[str, Encoder], config: BuildConfig | None = None,
                 batch_size: int = 8, sequence: dict[str, Any] | None = None, final: bool = False,
                 encode_inline: bool = True) -> None:
        config = config or BuildConfig()
        for modality, encoder in encoders.items():
            if encoder.needs_prior_fit and not encoder.is_fitted:
                raise EncoderError(f"encoder '{encoder.name}' needs its vocabulary before a live build "
                                   "(load one fitted with 'epg fit-vocab')")
            if final and not encoder.is_fitted:
                raise EncoderError(f"encoder '{encoder.name}' needs its fitted state (vocabulary and PCA) "
                                   "before a live map: fit them with 'epg fit-vocab'")
            if encoder.modality != modality:
                raise ValueError(f"encoder '{encoder.name}' is not a {modality} encoder")
        self.encoders = dict(encoders)
        self.config = config
        self.batch_size = batch_size
        self.final = final
        self.encode_inline = encode_inline
        self.sequence = sequence or {"name": "live", "format": "live", "root": "", "offset": [0, 0, 0]}
        self.sequences: list[dict[str, Any]] = [dict(self.sequence)]
        self.session = 0
        """Index of the sequence new frames belong to."""
        self.grid = Grid(config.grid)
        self.sampler = CellSampler(self.grid, config.min_revisit_s, config.policy)
        self.frames: dict[int, Frame] = {}
        """Frames that may still become nodes: the open visit's best and queued writes."""
        self.arc: dict[int, float] = {}
        self.nodes: dict[Key, OnlineNode] = {}
        self.change_rule = ChangeRule(DEFAULT_CHANGE_COSINE, 0.0,
                                      "default (a new map has no held-out frames)")
        """When a revisit's view counts as changed (`epg.mapping.revisit`; measured on the map's
        held-out frames when it is resumed)."""
        self.pending: list[Write] = []
        self.frames_encoded = 0
        self._last_position: NDArray[np.float64] | None = None
        self._distance = 0.0

    @classmethod
    def resume(cls, graph: EmbeddingPoseGraph, encoders: Mapping[str, Encoder], config: BuildConfig,
               sequence: dict[str, Any], **options: Any) -> OnlineBuilder:
        """A builder holding `graph`'s nodes (final embeddings) whose new frames form a new
        sequence `sequence`; every cell of `graph` may be rewritten at once."""
        builder = cls(encoders, config, sequence=sequence, final=True, **options)
        builder.sequences = [dict(s) for s in graph.sequences] + [dict(sequence)]
        builder.session = len(graph.sequences)
        arcs = arc_lengths(graph)
        stored = {m: np.asarray(graph.embedding(m), np.float32) for m in encoders}
        life = node_life(graph)
        if "localization" in graph.embeddings:
            builder.change_rule = change_rule(graph)
        for n in range(len(graph)):
            a, b, c, d, e = (int(v) for v in graph.keys[n])
            key: Key = (a, b, c, d, e)
            frame = Frame(int(graph.frame_index[n]), graph.frame_paths[n], float(graph.timestamps[n]),
                          np.asarray(graph.poses[n]), graph.intrinsics(n), graph.image_path(n))
            builder.nodes[key] = OnlineNode(frame, int(graph.sequence[n]), float(arcs[n]),
                                            {m: e[n] for m, e in stored.items()},
                                            float(life[FIRST_SEEN][n]), float(life[LAST_SEEN][n]),
                                            int(life[CONFIRMATIONS][n]), float(life[CHANGED][n]))
            builder.sampler.cells[key] = (frame.index, float(graph.scores[n]), -np.inf)
        return builder

    def add(self, frame: Frame) -> list[Write]:
        """The next frame in time order (its image is only read if it gets encoded); returns
        the writes of the visit it ended, if any."""
        p = frame.pose[:3, 3]
        if self._last_position is not None:
            self._distance += float(np.linalg.norm(p - self._last_position))
        self._last_position = p
        if self.sequences[self.session].get("intrinsics") is None:
            self.sequences[self.session]["intrinsics"] = frame.intrinsics.to_dict()
        self.frames[frame.index] = frame
        self.arc[frame.index] = self._distance
        writes = self.sampler.push(frame.pose[None], [frame.timestamp], [frame.index])
        self._take(writes)
        self._forget()
        return writes

    def _forget(self) -> None:
        keep = {w.frame for w in self.pending} | {self.sampler.open_best_frame}
        for index in [i for i in self.frames if i not in keep]:
            del self.frames[index]
            self.arc.pop(index, None)

    def _take(self, writes: list[Write]) -> None:
        self.pending += writes
        if self.encode_inline and len(self.pending) >= self.batch_size:
            self._encode_pending()

    def pop_pending(self, limit: int | None = None) -> list[Pending]:
        """Up to `limit` queued writes with their frames, oldest first, off the queue."""
        taken = self.pending[:limit] if limit else list(self.pending)
        self.pending = self.pending[len(taken):]
        return [Pending(w, self.frames[w.frame], self.arc[w.frame]) for w in taken]

    def encode(self, frames: list[Frame]) -> dict[str, NDArray[np.float32]]:
        """Embeddings of `frames` per modality (final ones with `final`, else raw features)."""
        images = [f.image() for f in frames] if self.encoders else []
        run: Callable[[Encoder], Any] = ((lambda e: e.encode(images)) if self.final
                                         else (lambda e: e.map_features(images)))
        return {m: np.asarray(run(e), np.float32) for m, e in self.encoders.items()}

    def store(self, items: list[Pending], embeddings: Mapping[str, NDArray[np.float32]]) -> None:
        """Make the popped writes `items` nodes with their `embeddings` (rows in item order)."""
        for n, item in enumerate(items):
            stamp = item.frame.timestamp
            node = OnlineNode(item.frame, self.session, item.arc, {m: r[n] for m, r in embeddings.items()},
                              stamp, stamp)
            old = self.nodes.get(item.write.key)
            self.nodes[item.write.key] = node if old is None else old.revisited(node, self.change_rule,
                                                                                self.config.grid)
        self.frames_encoded += len(items) if self.encoders else 0
        self._forget()

    def _encode_pending(self) -> None:
        items = self.pop_pending()
        if items:
            self.store(items, self.encode([p.frame for p in items]))

    def close_visit(self) -> list[Write]:
        """Flush the visit in progress (its write joins the queue)."""
        writes = self.sampler.close()
        self._take(writes)
        return writes

    def finish(self) -> EmbeddingPoseGraph:
        """Flush the last visit, encode what is queued and return the map."""
        self.close_visit()
        self._encode_pending()
        return self._graph(fit=not self.final)

    def snapshot(self) -> EmbeddingPoseGraph:
        """The map of the nodes encoded so far (final embeddings: `final=True` only)."""
        if not self.final:
            raise EncoderError("a snapshot needs final embeddings (OnlineBuilder(final=True))")
        return self._graph(fit=False)

    def _graph(self, fit: bool) -> EmbeddingPoseGraph:
        order = sorted(self.nodes, key=lambda k: (self.nodes[k].sequence, self.nodes[k].frame.index))
        nodes = [self.nodes[k] for k in order]
        frames = [n.frame for n in nodes]
        poses = np.stack([f.pose for f in frames]) if frames else np.zeros((0, 4, 4))
        embeddings = {}
        for modality, encoder in self.encoders.items():
            rows = (np.stack([n.embeddings[modality] for n in nodes]) if nodes
                    else np.zeros((0, encoder.dim), np.float32))
            embeddings[modality] = np.asarray(encoder.fit_map(rows) if fit and nodes else rows, np.float16)
        stats = asdict(self.sampler.stats) | {"frames_seen": self.sampler.stats.frames,
                                              "frames_with_pose": self.sampler.stats.frames,
                                              "frames_encoded": self.frames_encoded, "prior_fit_frames": 0}
        return assemble_graph(
            self.config.grid, poses, np.array([f.timestamp for f in frames], np.float64),
            np.array([f.index for f in frames], np.int32), np.array([n.sequence for n in nodes], np.int16),
            np.array([n.arc for n in nodes]), [f.frame_id for f in frames], embeddings,
            {m: e.describe() for m, e in self.encoders.items()},
            {m: e.state_dict() for m, e in self.encoders.items()}, [dict(s) for s in self.sequences],
            {"config": self.config.to_dict(), "stats": stats, "online": True}, self.config.edge_angle_deg,
            {FIRST_SEEN: np.array([n.first_seen for n in nodes], np.float64),
             LAST_SEEN: np.array([n.last_seen for n in nodes], np.float64),
             CONFIRMATIONS: np.array([n.confirmations for n in nodes], np.int32),
             CHANGED: np.array([n.changed for n in nodes], np.float64)})

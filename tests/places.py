"""Synthetic places for lifelong-map tests: an appearance field over poses, and walks through it.

A frame's "image" carries its true pose (packed bytes); `FieldEncoder` turns it into the field's
embedding there (random Fourier features of position and viewing direction: nearby, alike
views have a cosine near 1, distant or differently facing ones near 0). Walks of one field are
sessions of one place; another seed is another place. No image is rendered or decoded, so a
map builds in well under a second.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from epg.data.memory import InMemorySequence
from epg.encoders.base import Encoder, l2_normalize
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.geometry.trajectory import random_walk
from epg.graph.epg import EmbeddingPoseGraph
from epg.mapping.builder import BuildConfig, SequenceInput, build_map

INTRINSICS = Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)
LENGTH_M = 0.6
DIRECTION_SCALE = 2.0


def pose_image(pose: NDArray[np.float64]) -> NDArray[np.uint8]:
    """A small image carrying `pose` (its 128 bytes) for `FieldEncoder`."""
    image = np.zeros((48, 64, 3), np.uint8)
    image.reshape(-1)[:128] = np.frombuffer(np.asarray(pose, np.float64).tobytes(), np.uint8)
    return image


def image_pose(image: NDArray[np.uint8]) -> NDArray[np.float64]:
    return np.frombuffer(np.ascontiguousarray(image).reshape(-1)[:128].tobytes(), np.float64).reshape(4, 4)


class FieldEncoder(Encoder):
    """Localization embeddings of a place field (`seed`); `changed`: (centre, radius) spheres
    where the place looks different (objects moved), drawn from field `seed + 1000`."""

    name = "place-field"
    modality = "localization"

    def __init__(self, seed: int = 0, dim: int = 48,
                 changed: Sequence[tuple[Sequence[float], float]] = ()) -> None:
        self.seed, self._dim, self.changed = seed, dim, list(changed)
        self._w, self._phase = self._features(seed)
        self._w2, self._phase2 = self._features(seed + 1000)

    def _features(self, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        rng = np.random.default_rng(seed)
        return rng.normal(size=(6, self._dim)), rng.uniform(0, 2 * np.pi, self._dim)

    @property
    def dim(self) -> int:
        return self._dim

    def config(self) -> dict:
        return {"seed": self.seed}

    def embed_poses(self, poses: NDArray[np.float64]) -> NDArray[np.float32]:
        P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        x = np.hstack([P[:, :3, 3] / LENGTH_M, DIRECTION_SCALE * P[:, :3, 2]])
        out = np.cos(x @ self._w + self._phase)
        for centre, radius in self.changed:
            inside = np.linalg.norm(P[:, :3, 3] - np.asarray(centre), axis=1) < radius
            out[inside] = np.cos(x[inside] @ self._w2 + self._phase2)
        return l2_normalize(out.astype(np.float32))

    def encode(self, images: Sequence[np.ndarray]) -> np.ndarray:
        return self.embed_poses(np.stack([image_pose(im) for im in images]))


def walk(n: int, seed: int, true_poses: NDArray[np.float64] | None = None, name: str = "walk",
         poses: NDArray[np.float64] | None = None, rows: slice = slice(None)) -> InMemorySequence:
    """Frames `rows` of a random walk of `n` frames at 30 Hz in a 3 m box (seed `seed`); its
    frames carry `true_poses` (default the walk's), its pose table `poses` (default the walk's).
    Two row ranges of one walk are two sessions that overlap where the ranges do."""
    walked, times = random_walk(n, seed=seed, bound=3.0)
    walked, times = walked[rows], times[rows]
    truth = walked if true_poses is None else true_poses
    return InMemorySequence(walked if poses is None else poses, times, lambda i: pose_image(truth[i]),
                            INTRINSICS, up=(0, 0, 1), name=name)


def build(sequence: InMemorySequence, encoder: FieldEncoder) -> EmbeddingPoseGraph:
    """The map of `sequence` as `epg build` builds it, on a 0.4 m / 30 deg grid."""
    graph, _ = build_map([SequenceInput(sequence)], {"localization": encoder},
                         BuildConfig(grid=GridConfig(0.4, 30, 30)), progress=False)
    return graph



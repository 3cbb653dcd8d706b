"""`rootsift-vlad`: weight-free localization baseline, dense RootSIFT (OpenCV) -> VLAD -> PCA.

SIFT descriptors on a regular grid (step 8 px at 640x480: 4800 per image, keypoint diameter
8 px), made RootSIFT (L1-normalise, square root: the Hellinger kernel, Arandjelovic &
Zisserman 2012), then the shared VLAD + PCA of `epg.encoders.vlad`. Needs no weights and no
torch. Diameter 8 was as good as 12 on 7-Scenes recall and is 2x (vs 12) to 5x (vs 16) faster:
OpenCV's SIFT cost grows with the keypoint size.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.encoders.device import check_images, resize_rgb
from epg.encoders.vlad import DEFAULT_CLUSTERS, DEFAULT_PCA_DIM, VladPcaEncoder


def rootsift(descriptors: NDArray[Any], eps: float = 1e-12) -> NDArray[np.float32]:
    """SIFT [n, 128] -> RootSIFT: L1-normalise, square root (rows come out with unit L2 norm)."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), eps)
    return np.sqrt(d)


class RootSiftVladEncoder(VladPcaEncoder):
    """Dense RootSIFT on a grid of `step` pixels, keypoint diameter `patch`, at `image_size`."""

    name = "rootsift-vlad"

    def __init__(self, image_size: Sequence[int] = (640, 480), step: int = 8, patch: int = 8,
                 clusters: int = DEFAULT_CLUSTERS, pca_dim: int = DEFAULT_PCA_DIM,
                 whiten: bool = False, vocab_descriptors: int = 200_000, seed: int = 0,
                 batch_size: int = 8, device: str | None = None) -> None:
        super().__init__(clusters, pca_dim, whiten, vocab_descriptors, seed, batch_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.step = int(step)
        self.patch = int(patch)
        w, h = self.image_size
        half = self.step / 2
        self._keypoints = [cv2.KeyPoint(float(x), float(y), float(self.patch))
                           for y in np.arange(half, h, self.step)
                           for x in np.arange(half, w, self.step)]
        self._sift = cv2.SIFT.create()

    @property
    def descriptor_dim(self) -> int:
        return 128

    def descriptor_config(self) -> dict[str, Any]:
        return {"image_size": list(self.image_size), "step": self.step, "patch": self.patch}

    def local_descriptors(self, images: Sequence[NDArray[np.uint8]]) -> list[NDArray[np.float32]]:
        check_images(images)
        out = []
        for image in images:
            grey = cv2.cvtColor(resize_rgb(np.asarray(image), *self.image_size),
                                cv2.COLOR_RGB2GRAY)
            _, desc = self._sift.compute(grey, self._keypoints)
            out.append(rootsift(desc if desc is not None else np.zeros((0, 128))))
        return out

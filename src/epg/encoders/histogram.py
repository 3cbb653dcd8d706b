"""`color-histogram`: a tiny weight-free localization encoder (HSV colour histogram).

It is not a foundation model: it exists so a map can be built and tested anywhere, in
milliseconds, through the same interface as the real encoders. Retrieval with it only works
where colours differ between places.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.encoders.base import Encoder, l2_normalize


class ColorHistogramEncoder(Encoder):
    """Square-rooted, L2-normalised joint HSV histogram on a 2x2 spatial grid."""

    name = "color-histogram"
    modality = "localization"

    def __init__(self, bins: Sequence[int] = (8, 4, 4), grid: int = 2, size: int = 128) -> None:
        self.bins = tuple(int(b) for b in bins)
        self.grid = int(grid)
        self.size = int(size)

    @property
    def dim(self) -> int:
        return int(np.prod(self.bins)) * self.grid * self.grid

    def config(self) -> dict[str, Any]:
        return {"bins": list(self.bins), "grid": self.grid, "size": self.size}

    def encode(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        out = np.zeros((len(images), self.dim), dtype=np.float32)
        ranges = [0, 180, 0, 256, 0, 256]
        for n, image in enumerate(images):
            small = cv2.resize(image, (self.size, self.size), interpolation=cv2.INTER_AREA)
            hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)
            step = self.size // self.grid
            parts = []
            for gy in range(self.grid):
                for gx in range(self.grid):
                    tile = hsv[gy * step:(gy + 1) * step, gx * step:(gx + 1) * step]
                    hist = cv2.calcHist([tile], [0, 1, 2], None, list(self.bins), ranges)
                    parts.append(hist.ravel())
            out[n] = np.sqrt(np.concatenate(parts))
        return l2_normalize(out)

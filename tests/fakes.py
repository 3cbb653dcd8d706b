"""Stand-ins shared by the tests: a text-capable semantic encoder with a fixed vocabulary."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from epg.encoders.base import Encoder, l2_normalize


class WordEncoder(Encoder):
    """One dimension per known word: a text scores 1 on the words it contains, 0.05 elsewhere.

    Subclass with other `words` (and `name`) for another vocabulary."""

    name = "words"
    modality = "semantic"
    words: ClassVar[tuple[str, ...]] = ("cat", "car", "sofa", "sink", "plant", "door")

    @property
    def dim(self) -> int:
        return len(self.words)

    def config(self) -> dict:
        return {}

    def encode(self, images: Sequence[np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        rows = [[1.0 if w in t else 0.05 for w in self.words] for t in texts]
        return l2_normalize(np.array(rows, np.float32))

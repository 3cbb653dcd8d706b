"""Real-image properties of the offline encoders (7-Scenes RedKitchen, scikit-image photos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from epg.data.frame import read_rgb
from epg.encoders.base import Encoder, create_encoder

pytestmark = [pytest.mark.realdata, pytest.mark.usefixtures("no_network")]

FIT_FRAMES = list(range(10, 1000, 50))
ANCHORS = (100, 400, 500)
"""Frames whose +300 frame lies more than 1 m away (the camera loops around one table)."""


def frame(root: Path, i: int) -> np.ndarray:
    return read_rgb(root / f"frame-{i:06d}.color.jpg")


def near_beats_far(root: Path, encoder: Encoder) -> None:
    """Fit on a sparse map of the room; each anchor is closer to frame +5 than to frame +300."""
    fit = [frame(root, i) for i in FIT_FRAMES]
    encoder.fit_prior(fit)
    nodes = encoder.fit_map(encoder.map_features(fit))
    again = encoder.encode(fit[::7])
    assert np.array_equal(np.argmax(again @ nodes.T, axis=1), np.arange(len(fit))[::7])
    for a in ANCHORS:
        e = encoder.encode([frame(root, a), frame(root, a + 5), frame(root, a + 300)])
        near, far = float(e[0] @ e[1]), float(e[0] @ e[2])
        assert near > far, f"{encoder.name}: frame {a}: +5 {near:.3f} <= +300 {far:.3f}"


@pytest.mark.parametrize("name", ["effnet-vlad", "rootsift-vlad"])
def test_near_frame_beats_far_frame(redkitchen: Path, name: str) -> None:
    near_beats_far(redkitchen, create_encoder(name, device="cpu"))


def test_conse_cat_photo() -> None:
    skimage_data = pytest.importorskip("skimage.data")
    enc = create_encoder("conse", device="cpu")
    image = enc.encode([skimage_data.chelsea()])
    texts = enc.encode_text(["a cat", "a car", "a cup of coffee", "a rocket"])
    scores = texts @ image[0]
    assert scores[0] > scores[1], f"'a cat' {scores[0]:.3f} <= 'a car' {scores[1]:.3f}"
    assert int(np.argmax(scores)) == 0
    coffee = enc.encode([skimage_data.coffee()])[0]
    assert int(np.argmax(texts @ coffee)) == 2

"""Contact sheets: the images of ranked results with their scores, in one picture."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.errors import EpgError
from epg.io.images import read_image_file, write_image_file

TILE = (320, 240)
"""Default tile (width, height) for 4:3 images; other shapes keep the height and their aspect."""


def write_image(image_rgb: NDArray[np.uint8], path: str | Path) -> Path:
    """Write an RGB image atomically; the format follows the extension (.jpg, .png)."""
    return write_image_file(path, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))


def tile_size(images: Sequence[NDArray[np.uint8] | None], height: int = TILE[1]) -> tuple[int, int]:
    """(width, height) of tiles that fit `images` at their median aspect ratio (portrait photos
    get portrait tiles), `height` pixels high."""
    aspects = [im.shape[1] / im.shape[0] for im in images if im is not None and im.shape[0]]
    aspect = float(np.median(aspects)) if aspects else TILE[0] / TILE[1]
    return int(np.clip(round(height * aspect), height // 2, 2 * height)), height


def fit_into(image: NDArray[np.uint8], w: int, h: int) -> NDArray[np.uint8]:
    """`image` scaled to fit a w x h box without distortion, centred on white."""
    scale = min(w / image.shape[1], h / image.shape[0])
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    scaled = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    out = np.full((h, w, 3), 255, np.uint8)
    y, x = (h - size[1]) // 2, (w - size[0]) // 2
    out[y:y + size[1], x:x + size[0]] = scaled
    return out


def contact_sheet(images: Sequence[NDArray[np.uint8] | None], labels: Sequence[str],
                  columns: int = 4, tile: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """Tiles of `images` (None draws a grey 'missing' tile) captioned with `labels`; each image
    keeps its aspect ratio (tiles follow the images' median shape unless `tile` is given)."""
    w, h = tile or tile_size(images)
    rows = max(1, -(-len(images) // columns))
    cols = min(columns, max(1, len(images)))
    sheet = np.full((rows * (h + 28), cols * w, 3), 255, np.uint8)
    for n, (image, label) in enumerate(zip(images, labels)):
        r, c = divmod(n, cols)
        y, x = r * (h + 28), c * w
        tile_img: NDArray[np.uint8]
        if image is None:
            tile_img = np.full((h, w, 3), 200, np.uint8)
            cv2.putText(tile_img, "image not found", (10, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (80, 80, 80), 1, cv2.LINE_AA)
        else:
            tile_img = fit_into(image, w, h)
        sheet[y:y + h, x:x + w] = tile_img
        cv2.putText(sheet, label, (x + 6, y + h + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1,
                    cv2.LINE_AA)
    return sheet


def read_image_or_none(path: Path) -> NDArray[np.uint8] | None:
    """An RGB image, or None when the file is missing (the dataset moved)."""
    try:
        image = read_image_file(path)
    except EpgError:
        return None
    return cast(NDArray[np.uint8], cv2.cvtColor(image, cv2.COLOR_BGR2RGB))

"""Image files read and written as bytes and decoded by OpenCV in memory.

`cv2.imread`/`cv2.imwrite` take a C string path: a file name that is not valid UTF-8 crashes
OpenCV. Reading the bytes with Python and decoding them with `cv2.imdecode` works for any
name, and writing goes through the atomic writer. OpenCV's own logger is silenced: every
problem becomes one EpgError naming the file.

Every image that enters epg (a dataset frame, `--image`, an upload, a bag's CompressedImage)
is decoded by `decode_image_bytes`: its pixel count is read from the header first (Pillow's
lazy open parses PNG IHDR, JPEG SOF and the other formats' headers without decoding), so a
decompression bomb (a 389 kB PNG of 20000x20000 pixels decodes to 1.2 GB) is refused before
any pixel is allocated.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import stat
import struct
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError

from epg.errors import EpgError
from epg.io.atomic import OutputError, atomic_output, check_output

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
READABLE_IMAGE_SUFFIXES = (*IMAGE_SUFFIXES, ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm",
                           ".jp2", ".exr", ".hdr", ".pfm")
"""What OpenCV decodes: a name ending in one of these names an image."""
PLOT_SUFFIXES = (".png", ".pdf", ".svg")
"""What matplotlib plots may be saved as."""


def quiet_opencv() -> None:
    """Silence OpenCV's logger (its warnings would print beside our one-line errors)."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    with contextlib.suppress(AttributeError):  # an OpenCV build without the logging module
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


quiet_opencv()
warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)
"""`image_size` enforces epg's own, lower cap (MAX_IMAGE_PIXELS) with an error instead."""

MAX_IMAGE_PIXELS = 40_000_000
"""Largest image (width x height) epg decodes: 40 MP is 120 MB as RGB, far above any camera
frame a map is built from, far below the gigabytes a small bomb file asks for."""


def image_size(data: bytes | NDArray[np.uint8], what: str = "image", error: type[EpgError] = EpgError,
               path: str | Path | None = None) -> tuple[int, int]:
    """(width, height) of encoded image bytes, read from the header without decoding the
    pixels; data that no image format recognises raises `error`."""
    try:
        with Image.open(io.BytesIO(data if isinstance(data, bytes) else data.data)) as image:
            width, height = image.size
    except Image.DecompressionBombError as exc:
        found = re.search(r"\((\d+) pixels\)", str(exc))
        pixels = f"{int(found.group(1)):,} pixels" if found else "too many pixels"
        raise error(f"{what} has {pixels}, more than the limit of {MAX_IMAGE_PIXELS:,}", path) from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, struct.error):
        raise error(f"cannot decode {what} (not a PNG, JPEG or other image format)", path) from None
    return int(width), int(height)


def decode_image_bytes(data: bytes | NDArray[np.uint8], flags: int = cv2.IMREAD_COLOR,
                       what: str = "image", error: type[EpgError] = EpgError,
                       path: str | Path | None = None, max_pixels: int = MAX_IMAGE_PIXELS) -> NDArray[Any]:
    """Decode encoded image bytes (OpenCV `flags`) after checking from the header that the
    image has at most `max_pixels`; empty, undecodable or too large images raise `error`."""
    buffer = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    if buffer.size == 0:
        raise error(f"cannot decode {what}: it is empty", path)
    width, height = image_size(buffer, what, error, path)
    if width * height > max_pixels:
        raise error(f"{what} is {width}x{height} pixels, more than the limit of {max_pixels:,}", path)
    try:
        image = cv2.imdecode(buffer, flags)
    except cv2.error:
        image = None
    if image is None or image.size == 0:
        raise error(f"cannot decode {what}", path)
    return image


def read_image_bytes(path: str | Path, error: type[EpgError] = EpgError, what: str = "image",
                     size: int = -1) -> bytes:
    """The bytes of an image file (its first `size` bytes when given). Only a regular file is
    read: it is opened without blocking and checked, so a FIFO, a device or a socket named as
    an image is one `error`, never a read that waits forever."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{what} file is missing", path) from None
    except IsADirectoryError:
        raise error(f"{what} path is a folder", path) from None
    except OSError as exc:
        raise error(f"cannot read {what} ({exc.strerror or exc})", path) from None
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(f.fileno()).st_mode
        if stat.S_ISDIR(mode):
            raise error(f"{what} path is a folder", path)
        if not stat.S_ISREG(mode):
            kind = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else \
                "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file"
            raise error(f"{what} path is {kind}; images are read from regular files only", path)
        try:
            return f.read(size)
        except OSError as exc:
            raise error(f"cannot read {what} ({exc.strerror or exc})", path) from None


def read_image_file(path: str | Path, flags: int = cv2.IMREAD_COLOR,
                    error: type[EpgError] = EpgError, what: str = "image") -> NDArray[Any]:
    """Decode an image file (OpenCV `flags`); missing, empty, special (`read_image_bytes`) or
    undecodable files raise `error`."""
    path = Path(path)
    data = np.frombuffer(read_image_bytes(path, error, what), dtype=np.uint8)
    if data.size == 0:
        raise error(f"{what} file is empty", path)
    return decode_image_bytes(data, flags, what, error, path)


def encode_image(image: NDArray[Any], suffix: str, params: Sequence[int] = ()) -> bytes:
    """The bytes of `image` (BGR, or one channel) in the format of `suffix` (.png, .jpg)."""
    try:
        ok, data = cv2.imencode(suffix, image, list(params))
    except cv2.error:
        ok, data = False, None
    if not ok or data is None:
        raise EpgError(f"cannot encode an image as '{suffix}'")
    return bytes(data.tobytes())


def millimetre_png(metres: NDArray[Any]) -> bytes:
    """Depth in metres as a 16-bit millimetre PNG (0 where invalid or not positive): how live
    maps journal depth and how the wire sends it."""
    metres = np.asarray(metres, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        mm = np.where(np.isfinite(metres) & (metres > 0), np.clip(metres * 1000.0 + 0.5, 0, 65535), 0)
    return encode_image(mm.astype(np.uint16), ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])


def write_image_file(path: str | Path, image: NDArray[Any], params: Sequence[int] = (),
                     inputs: Iterable[str | Path] = ()) -> Path:
    """Encode `image` (BGR or one channel) by the extension of `path` and write it atomically."""
    path = check_output(path, inputs, IMAGE_SUFFIXES, "image")
    data = encode_image(image, path.suffix.lower(), params)
    with atomic_output(path, inputs, IMAGE_SUFFIXES) as tmp:
        tmp.write_bytes(data)
    return path


def write_image_bytes(path: str | Path, image: NDArray[Any], params: Sequence[int] = ()) -> Path:
    """Encode and write an image inside a folder that is itself written atomically (a
    generated dataset): no per-file rename, but any file name works."""
    path = Path(path)
    data = encode_image(image, path.suffix.lower(), params)
    try:
        path.write_bytes(data)
    except OSError as exc:
        raise OutputError(f"cannot be written ({exc.strerror or exc})", path) from None
    return path

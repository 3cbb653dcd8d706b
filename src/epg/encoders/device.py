"""Torch runtime helpers shared by the neural encoders: device choice, batching, fp16, offline.

Device and batch size are runtime options (never part of an encoder's config): the same map
can be queried on a laptop CPU and built on a GPU. Torch is imported only by the functions
that need it, so weight-free encoders work without it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext, suppress
from types import ModuleType
from typing import TYPE_CHECKING, Any, TypeVar, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.errors import EncoderError

if TYPE_CHECKING:
    import torch

T = TypeVar("T")
DEVICE_ENV = "EPG_DEVICE"
DEFAULT_BATCH_SIZE = 8


TORCH_MISSING = ("needs torch, which is not installed: pip install 'epg[offline]' ('epg[paper]' for "
                 "clip and dinov2-vlad; the README says which torch wheel to take)")


def import_torch() -> ModuleType:
    """The torch module, or an EncoderError saying how to install it (an optional dependency)."""
    try:
        import torch
    except ImportError:
        raise EncoderError(f"this encoder {TORCH_MISSING}") from None
    return torch


def select_device(device: str | torch.device | None = None) -> torch.device:
    """`device` if given, else $EPG_DEVICE, else the best available: cuda > mps > cpu."""
    torch = import_torch()

    choice = device if device is not None else os.environ.get(DEVICE_ENV) or None
    if choice is None:
        if torch.cuda.is_available():
            return torch.device("cuda")
        mps = getattr(torch.backends, "mps", None)
        if mps is not None and mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        dev = torch.device(choice)
    except (RuntimeError, TypeError) as exc:
        raise EncoderError(f"invalid device '{choice}': {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise EncoderError(f"device '{choice}' requested but CUDA is not available here")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise EncoderError(f"device '{choice}' requested but MPS is not available here")
    return dev


def autocast(device: torch.device) -> AbstractContextManager[object]:
    """fp16 autocast on CUDA; full precision elsewhere (CPU fp16/bf16 is slower or inexact)."""
    torch = import_torch()

    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.float16)
    return nullcontext()


def batches(items: Sequence[T], size: int) -> Iterator[Sequence[T]]:
    """Consecutive slices of at most `size` items."""
    size = max(1, int(size))
    for start in range(0, len(items), size):
        yield items[start:start + size]


def check_images(images: Sequence[NDArray[np.uint8]]) -> None:
    """Raise EncoderError unless every image is RGB uint8 [H, W, 3]."""
    for n, image in enumerate(images):
        a = np.asarray(image)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise EncoderError(f"image {n}: expected RGB uint8 [H, W, 3], got {a.dtype} {a.shape}")


def resize_rgb(image: NDArray[np.uint8], width: int, height: int) -> NDArray[np.uint8]:
    """Resize with area averaging when shrinking and bicubic when enlarging."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    shrink = width * height < w * h
    return cast(NDArray[np.uint8], cv2.resize(image, (width, height),
                interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC))


def square_tiles(image: NDArray[np.uint8]) -> list[NDArray[np.uint8]]:
    """The largest squares at the start, centre and end of the long side (1 to 3 distinct):
    together they cover the whole image without distorting it (ImageNet models see squares)."""
    h, w = image.shape[:2]
    s = min(h, w)
    starts = sorted({0, (max(h, w) - s) // 2, max(h, w) - s})
    if w >= h:
        return [image[(h - s) // 2:(h - s) // 2 + s, x:x + s] for x in starts]
    return [image[y:y + s, (w - s) // 2:(w - s) // 2 + s] for y in starts]


def to_array(images: Sequence[NDArray[np.uint8]], width: int, height: int,
             mean: Sequence[float], std: Sequence[float]) -> NDArray[np.float32]:
    """Resize RGB images to `width` x `height`, scale to [0, 1], normalise: [n, 3, H, W] float32."""
    batch = np.stack([resize_rgb(np.asarray(im), width, height) for im in images])
    x = batch.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
    m = np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
    s = np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
    return np.ascontiguousarray((x - m) / s)


def to_tensor(images: Sequence[NDArray[np.uint8]], width: int, height: int,
              mean: Sequence[float], std: Sequence[float],
              device: torch.device) -> torch.Tensor:
    """`to_array` as a torch tensor on `device`."""
    torch = import_torch()

    return torch.from_numpy(to_array(images, width, height, mean, std)).to(device)


@contextmanager
def hf_offline() -> Iterator[None]:
    """Forbid Hugging Face Hub network access inside the block (cache-only look-ups)."""
    saved = {k: os.environ.get(k) for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"
    constants: Any = None  # huggingface_hub.constants when huggingface_hub is installed
    with suppress(ImportError):
        from huggingface_hub import constants
    old = getattr(constants, "HF_HUB_OFFLINE", None)
    if constants is not None:
        constants.HF_HUB_OFFLINE = True
    try:
        yield
    finally:
        if constants is not None:
            constants.HF_HUB_OFFLINE = old
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def hf_cached_file(repo_id: str, filenames: Sequence[str]) -> str | None:
    """Path of the first of `filenames` already in the local Hugging Face cache, else None."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    for filename in filenames:
        found = try_to_load_from_cache(repo_id, filename)
        if isinstance(found, str) and os.path.isfile(found):
            return found
    return None


def peak_memory_bytes(device: torch.device) -> int | None:
    """Peak torch allocation on a CUDA device since the last reset; None elsewhere."""
    torch = import_torch()

    if device.type == "cuda":
        return int(torch.cuda.max_memory_allocated(device))
    return None

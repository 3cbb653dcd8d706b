"""`dinov2-vlad`: the paper's localization encoder (AnyLoc recipe).

DINOv2 ViT-g/14 with registers (timm `vit_giant_patch14_reg4_dinov2`, 40 blocks, 1536-d,
tokens `[CLS, 4 registers, patches]`). A forward hook on `blocks[31].attn.qkv` keeps the last
third of its output channels (the *value* facet); the prefix tokens (`num_prefix_tokens`) are
dropped and each patch is L2-normalised. Images are resized to `image_size` (default 640x480)
and centre-cropped to multiples of 14 (630x476, AnyLoc's crop), giving 45 x 34 = 1530 patches.
Then the shared VLAD (32 clusters -> 49152-d) + whitened PCA (512) of `epg.encoders.vlad`.
The forward pass stops at the hooked layer (the later blocks are dropped from memory).

Weights are never downloaded. They come from `weights=PATH` (runtime option) or
$EPG_DINOV2_WEIGHTS (a timm `.safetensors` or the original `dinov2_vitg14_reg4_pretrain.pth`),
else a warm Hugging Face cache of `timm/<model>.lvd142m`, else the torch hub cache that timm
downloads into. `weights="random"` builds a randomly initialised model for tests and speed
measurements; it is recorded in the config, so a map built that way says so.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from epg.encoders.device import (
    autocast,
    check_images,
    hf_cached_file,
    hf_offline,
    import_torch,
    resize_rgb,
    select_device,
)
from epg.encoders.vlad import DEFAULT_CLUSTERS, DEFAULT_PCA_DIM, VladPcaEncoder
from epg.errors import EncoderError

if TYPE_CHECKING:
    import torch
    from torch import Tensor
    from torch.nn import Module

WEIGHTS_ENV = "EPG_DINOV2_WEIGHTS"
DEFAULT_MODEL = "vit_giant_patch14_reg4_dinov2"
RANDOM = "random"
FACETS = ("query", "key", "value")
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class _StopForwardError(Exception):
    """Raised by the hook once the wanted features are captured: skips the rest of the net."""


def _timm() -> Any:
    try:
        import timm
    except ImportError:
        raise EncoderError("dinov2-vlad needs timm and torch: pip install timm "
                           "(or epg[paper])") from None
    return timm


@lru_cache(maxsize=8)
def architecture(model: str) -> tuple[int, int, int, int]:
    """(embed_dim, depth, num_prefix_tokens, patch_size) of a timm ViT, built on the meta device."""
    torch = import_torch()

    timm = _timm()
    try:
        with torch.device("meta"):
            net = timm.create_model(model, pretrained=False, num_classes=0)
    except RuntimeError as exc:
        raise EncoderError(f"dinov2-vlad: unknown timm model '{model}': {exc}") from None
    patch = net.patch_embed.patch_size
    return (int(net.embed_dim), len(net.blocks), int(net.num_prefix_tokens),
            int(patch[0] if isinstance(patch, tuple | list) else patch))


def _pretrained_cfg(model: str) -> Any:
    try:
        return _timm().models.get_pretrained_cfg(model if "." in model else f"{model}.lvd142m")
    except (RuntimeError, KeyError):
        return None


def hub_file(model: str = DEFAULT_MODEL) -> tuple[str, str]:
    """(Hugging Face repository, file) holding the timm weights of `model`."""
    return getattr(_pretrained_cfg(model), "hf_hub_id", None) or f"timm/{model}", "model.safetensors"


def resolve_weights(model: str, weights: str | os.PathLike[str] | None) -> str:
    """A local weights file for `model`, or RANDOM; EncoderError naming how to get one."""
    given = weights if weights is not None else os.environ.get(WEIGHTS_ENV) or None
    if given is not None:
        if str(given) == RANDOM:
            return RANDOM
        p = Path(given).expanduser()
        if not p.is_file():
            origin = "weights=" if weights is not None else f"${WEIGHTS_ENV}="
            raise EncoderError(f"dinov2-vlad: weights file {p} ({origin}) does not exist")
        return str(p)
    cfg = _pretrained_cfg(model)
    repo = hub_file(model)[0]
    found = hf_cached_file(repo, ("model.safetensors", "pytorch_model.bin"))
    if found:
        return found
    url = getattr(cfg, "url", None)
    if url:
        torch = import_torch()

        cached = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(url)
        if cached.is_file():
            return str(cached)
    fetch = f"`hf download {repo} model.safetensors` (fills the Hugging Face cache)"
    if model == DEFAULT_MODEL:
        fetch = f"`epg weights download dinov2-vlad` (or {fetch})"
    raise EncoderError(f"dinov2-vlad: no local weights for {model}; get them with {fetch}, "
                       f"or pass weights=PATH / set ${WEIGHTS_ENV} to a timm .safetensors or "
                       "the original DINOv2 .pth")


class DinoV2VladEncoder(VladPcaEncoder):
    """DINOv2 facet features of block `layer` -> VLAD -> PCA; see module docstring."""

    name = "dinov2-vlad"

    def __init__(self, model: str = DEFAULT_MODEL, layer: int = 31, facet: str = "value",
                 image_size: Sequence[int] = (640, 480), clusters: int = DEFAULT_CLUSTERS,
                 pca_dim: int = DEFAULT_PCA_DIM, whiten: bool = True,
                 vocab_descriptors: int = 200_000, seed: int = 0,
                 weights: str | os.PathLike[str] | None = None, batch_size: int = 4,
                 device: str | None = None) -> None:
        super().__init__(clusters, pca_dim, whiten, vocab_descriptors, seed, batch_size)
        if facet not in FACETS:
            raise EncoderError(f"dinov2-vlad: facet must be one of {FACETS}, got '{facet}'")
        self.model_name = str(model)
        self.embed_dim, depth, self.num_prefix_tokens, self.patch = architecture(self.model_name)
        if not 0 <= int(layer) < depth:
            raise EncoderError(f"dinov2-vlad: {self.model_name} has blocks 0-{depth - 1}, "
                               f"not {layer}")
        self.layer = int(layer)
        self.facet = facet
        self.image_size = (int(image_size[0]), int(image_size[1]))
        w, h = self.image_size
        self.crop_size = (w // self.patch * self.patch, h // self.patch * self.patch)
        if min(self.crop_size) < self.patch:
            raise EncoderError(f"dinov2-vlad: image_size {w}x{h} is smaller than one "
                               f"{self.patch}-px patch")
        self.weights = weights
        self.device = select_device(device)
        self._model: torch.nn.Module | None = None

    @property
    def random_weights(self) -> bool:
        given = self.weights if self.weights is not None else os.environ.get(WEIGHTS_ENV)
        return str(given) == RANDOM

    @property
    def descriptor_dim(self) -> int:
        return self.embed_dim

    @property
    def patches_per_image(self) -> int:
        return (self.crop_size[0] // self.patch) * (self.crop_size[1] // self.patch)

    def descriptor_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {"model": self.model_name, "layer": self.layer,
                               "facet": self.facet, "image_size": list(self.image_size)}
        if self.random_weights:
            out["weights"] = RANDOM
        return out

    @classmethod
    def weights_available(cls) -> bool:
        try:
            resolve_weights(DEFAULT_MODEL, None)
        except EncoderError:
            return False
        return True

    def weights_source(self) -> str:
        try:
            found = resolve_weights(self.model_name, self.weights)
        except EncoderError as exc:
            return f"missing: {exc}"
        return "RANDOM initialisation (tests / speed only)" if found == RANDOM else found

    @property
    def model(self) -> torch.nn.Module:
        """The timm ViT cut after block `layer`, in eval mode on the device."""
        if self._model is None:
            timm = _timm()
            found = resolve_weights(self.model_name, self.weights)
            w, h = self.crop_size
            kwargs: dict[str, Any] = {"num_classes": 0, "img_size": (h, w)}
            if found != RANDOM:
                kwargs.update(pretrained=True, pretrained_cfg_overlay={"file": found})
            try:
                with hf_offline():
                    net = timm.create_model(self.model_name, **kwargs)
            except (RuntimeError, OSError, KeyError, ValueError) as exc:
                raise EncoderError(f"dinov2-vlad: cannot load {found}: {exc}") from None
            net.blocks = net.blocks[:self.layer + 1]
            self._model = net.eval().to(self.device)
        return self._model

    def patch_features(self, images: Sequence[NDArray[np.uint8]]) -> torch.Tensor:
        """Facet features [n, patches, D] of the hooked layer (not normalised), on the device."""
        torch = import_torch()

        check_images(images)
        net: Any = self.model  # a timm ViT: nn.Module's types know neither `blocks` nor `forward_features`
        w, h = self.image_size
        cw, ch = self.crop_size
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        batch = np.stack([resize_rgb(np.asarray(im), w, h)[y0:y0 + ch, x0:x0 + cw]
                          for im in images])
        x = torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        x = (x - torch.tensor(MEAN, device=self.device).view(1, 3, 1, 1)) / \
            torch.tensor(STD, device=self.device).view(1, 3, 1, 1)
        part = FACETS.index(self.facet)
        captured: list[Tensor] = []

        def hook(_: Module, __: Any, out: Tensor) -> None:
            c = out.shape[-1] // 3
            captured.append(out[:, self.num_prefix_tokens:, part * c:(part + 1) * c])
            raise _StopForwardError

        handle = net.blocks[self.layer].attn.qkv.register_forward_hook(hook)
        try:
            with torch.inference_mode(), autocast(self.device):
                net.forward_features(x)
        except _StopForwardError:
            pass
        finally:
            handle.remove()
        if not captured:
            raise EncoderError(f"dinov2-vlad: the hook on blocks[{self.layer}].attn.qkv never ran")
        return captured[0].float()

    def local_descriptors(self, images: Sequence[NDArray[np.uint8]]) -> list[NDArray[np.float32]]:
        torch = import_torch()

        if not images:
            return []
        f = torch.nn.functional.normalize(self.patch_features(images), dim=2)
        return list(f.cpu().numpy())

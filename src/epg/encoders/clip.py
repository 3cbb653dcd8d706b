"""`clip`: the paper's semantic encoder, OpenCLIP ViT-L/14 trained on DataComp-1B (768-d).

Images and texts go through the same model's two towers, so a text query is scored against
node embeddings by cosine. Weights are never downloaded unless `allow_download=True`; they
come from, in order:

1. `weights=PATH` (runtime option) or $EPG_CLIP_WEIGHTS: a checkpoint file for `model`, or an
   open_clip model folder (`open_clip_config.json` + weights, as saved by open_clip /
   `hf download`), or a folder holding `open_clip_model.safetensors` /
   `open_clip_pytorch_model.bin`;
2. a warm Hugging Face cache of the tag's hub repository (or of an `hf-hub:org/repo` model),
   read with HF_HUB_OFFLINE;
3. open_clip's own cache for URL-hosted tags (~/.cache/clip).

Anything else raises EncoderError saying what is missing and the command that fetches it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from epg.encoders.base import Encoder, RelevanceRecipe, l2_normalize
from epg.encoders.device import (
    DEFAULT_BATCH_SIZE,
    autocast,
    batches,
    check_images,
    hf_cached_file,
    hf_offline,
    import_torch,
    select_device,
)
from epg.errors import EncoderError

if TYPE_CHECKING:
    import torch

WEIGHTS_ENV = "EPG_CLIP_WEIGHTS"
DEFAULT_MODEL = "ViT-L-14"
DEFAULT_PRETRAINED = "datacomp_xl_s13b_b90k"
CHECKPOINT_NAMES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin",
                    "open_clip_pytorch_model.safetensors", "open_clip_pytorch_model.pth")
LOCAL_DIR, HF_HUB = "local-dir:", "hf-hub:"


class ClipModel(Protocol):
    """The part of an open_clip model that the encoder calls (open_clip ships no type hints)."""

    def encode_image(self, image: torch.Tensor) -> torch.Tensor: ...

    def encode_text(self, text: torch.Tensor) -> torch.Tensor: ...


def _open_clip() -> Any:
    try:
        import open_clip
    except ImportError:
        raise EncoderError("the clip encoder needs open_clip: pip install open_clip_torch "
                           "(or epg[paper])") from None
    return open_clip


@dataclass(frozen=True)
class ClipSource:
    """Where a CLIP model comes from: what to pass to `open_clip.create_model`."""

    model_name: str
    """A built-in config name, or `local-dir:PATH` / `hf-hub:REPO`."""
    checkpoint: str | None
    """A checkpoint file for a built-in config (None for schema names or downloads)."""
    description: str
    download_tag: str | None = None
    """Set only when the weights will be downloaded (allow_download=True)."""


def _checkpoint_in(folder: Path) -> Path | None:
    for name in CHECKPOINT_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def _hub_repo(pretrained_cfg: dict[str, Any]) -> tuple[str, str | None]:
    """(repo id, file name or None) of a tag's `hf_hub` entry ('org/repo/' or 'org/repo/file')."""
    parts = str(pretrained_cfg.get("hf_hub") or "").split("/")
    return "/".join(parts[:2]), "/".join(parts[2:]) or None


def hub_file(model: str = DEFAULT_MODEL, pretrained: str = DEFAULT_PRETRAINED) -> tuple[str, str]:
    """(Hugging Face repository, file) holding the weights of an open_clip model and tag."""
    cfg = _open_clip().get_pretrained_cfg(model, pretrained) or {}
    repo, filename = _hub_repo(cfg)
    if not repo:
        raise EncoderError(f"clip: {model} / {pretrained} is not hosted on the Hugging Face hub")
    return repo, filename or CHECKPOINT_NAMES[1]


def resolve_weights(model: str, pretrained: str | None, weights: str | os.PathLike[str] | None,
                    allow_download: bool = False) -> ClipSource:
    """Find local weights for `model`/`pretrained` without touching the network."""
    given = weights if weights is not None else os.environ.get(WEIGHTS_ENV) or None
    if given is not None:
        p = Path(given).expanduser()
        origin = "weights=" if weights is not None else f"${WEIGHTS_ENV}="
        if p.is_dir():
            if (p / "open_clip_config.json").is_file():
                return ClipSource(f"{LOCAL_DIR}{p}", None, f"open_clip folder {p} ({origin})")
            ckpt_file = _checkpoint_in(p)
            if ckpt_file is None:
                names = ", ".join(CHECKPOINT_NAMES)
                raise EncoderError(f"clip: folder {p} ({origin}) has neither "
                                   f"open_clip_config.json nor one of {names}")
            return ClipSource(model, str(ckpt_file), f"checkpoint {ckpt_file} ({origin})")
        if p.is_file():
            return ClipSource(model, str(p), f"checkpoint {p} ({origin})")
        raise EncoderError(f"clip: weights path {p} ({origin}) does not exist")
    if model.startswith(HF_HUB):
        repo = model[len(HF_HUB):]
        found = hf_cached_file(repo, ("open_clip_config.json",))
        ckpt = hf_cached_file(repo, CHECKPOINT_NAMES)
        if found and ckpt:
            return ClipSource(model, None, f"Hugging Face cache ({repo})")
        if allow_download:
            return ClipSource(model, None, f"download from Hugging Face ({repo})", repo)
        raise EncoderError(f"clip: {repo} is not in the Hugging Face cache; get it with "
                           f"`hf download {repo}` or pass weights=PATH")
    if model.startswith(LOCAL_DIR):
        return ClipSource(model, None, f"open_clip folder {model[len(LOCAL_DIR):]}")
    open_clip = _open_clip()
    if model not in open_clip.list_models():
        raise EncoderError(f"clip: unknown open_clip model '{model}'")
    cfg = open_clip.get_pretrained_cfg(model, pretrained) if pretrained else {}
    if pretrained and not cfg:
        known = ", ".join(open_clip.list_pretrained_tags_by_model(model)) or "none"
        raise EncoderError(f"clip: unknown pretrained tag '{pretrained}' for {model} "
                           f"(known: {known})")
    repo, filename = _hub_repo(cfg)
    if repo:
        ckpt = hf_cached_file(repo, (filename,) if filename else CHECKPOINT_NAMES)
        if ckpt:
            return ClipSource(model, ckpt, f"Hugging Face cache ({repo})")
    url = str(cfg.get("url") or "")
    if url:
        cached = Path.home() / ".cache" / "clip" / os.path.basename(url)
        if cached.is_file():
            return ClipSource(model, str(cached), f"open_clip cache {cached}")
    if allow_download and pretrained:
        return ClipSource(model, None, f"download of open_clip tag {pretrained}", pretrained)
    fetch = (f"`hf download {repo} {filename or CHECKPOINT_NAMES[1]}` (fills the Hugging Face "
             "cache)" if repo else f"downloading {url}")
    if (model, pretrained) == (DEFAULT_MODEL, DEFAULT_PRETRAINED):
        fetch = f"`epg weights download clip` ({fetch[1:].split('`')[0]})"
    raise EncoderError(f"clip: no local weights for {model} / {pretrained or 'no tag'}; get "
                       f"them with {fetch}, or pass weights=PATH (or set ${WEIGHTS_ENV}), or "
                       "allow_download=True")


class ClipEncoder(Encoder):
    """OpenCLIP image + text towers; embeddings L2-normalised (768-d for ViT-L-14)."""

    name = "clip"
    modality = "semantic"
    relevance_recipe = RelevanceRecipe(
        source="LERF's recipe as published for CLIP (canonical phrases, temperature 10, margin 0, "
               "found at 0.5); not re-measured here (no CLIP weights on the development machine)")

    def __init__(self, model: str = DEFAULT_MODEL, pretrained: str | None = DEFAULT_PRETRAINED,
                 weights: str | os.PathLike[str] | None = None, allow_download: bool = False,
                 batch_size: int = DEFAULT_BATCH_SIZE, device: str | None = None) -> None:
        self.model_name = str(model)
        self.pretrained = str(pretrained) if pretrained else None
        self.weights = weights
        self.allow_download = bool(allow_download)
        self.batch_size = max(1, int(batch_size))
        self.device = select_device(device)
        self._model: ClipModel | None = None
        self._preprocess: Any = None
        self._tokenizer: Any = None
        self._dim: int | None = None

    def config(self) -> dict[str, Any]:
        return {"model": self.model_name, "pretrained": self.pretrained}

    @classmethod
    def weights_available(cls) -> bool:
        try:
            cls().source()
        except EncoderError:
            return False
        return True

    def source(self) -> ClipSource:
        return resolve_weights(self.model_name, self.pretrained, self.weights,
                               self.allow_download)

    def weights_source(self) -> str:
        try:
            return self.source().description
        except EncoderError as exc:
            return f"missing: {exc}"

    @property
    def dim(self) -> int:
        if self._dim is None:
            self._dim = self._config_dim() or self._load()[1]
        return self._dim

    @property
    def image_size(self) -> tuple[int, int] | None:
        """Input size of the image tower (after loading), e.g. (224, 224) for ViT-L-14."""
        size = getattr(getattr(self._model, "visual", None), "image_size", None)
        if size is None:
            return None
        return (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))

    def _config_dim(self) -> int | None:
        """embed_dim from the model config, without loading weights."""
        cfg: dict[str, Any] | None = None
        if self.model_name.startswith(LOCAL_DIR):
            path = Path(self.model_name[len(LOCAL_DIR):]) / "open_clip_config.json"
            if path.is_file():
                cfg = json.loads(path.read_text()).get("model_cfg")
        elif self.model_name.startswith(HF_HUB):
            found = hf_cached_file(self.model_name[len(HF_HUB):], ("open_clip_config.json",))
            if found:
                cfg = json.loads(Path(found).read_text()).get("model_cfg")
        else:
            try:
                source = self.source()
            except EncoderError:
                source = None
            if source is not None and source.model_name.startswith(LOCAL_DIR):
                path = Path(source.model_name[len(LOCAL_DIR):]) / "open_clip_config.json"
                cfg = json.loads(path.read_text()).get("model_cfg")
            else:
                cfg = _open_clip().get_model_config(self.model_name)
        return int(cfg["embed_dim"]) if cfg and "embed_dim" in cfg else None

    def _load(self) -> tuple[ClipModel, int]:
        if self._model is not None:
            return self._model, int(self._dim or 0)
        open_clip = _open_clip()
        source = self.source()
        kwargs: dict[str, Any] = {"device": self.device, "precision": "fp32"}
        if source.download_tag is None and not source.model_name.startswith((LOCAL_DIR, HF_HUB)):
            tag_cfg = (open_clip.get_pretrained_cfg(self.model_name, self.pretrained)
                       if self.pretrained else {})
            kwargs["pretrained"] = source.checkpoint
            kwargs["force_quick_gelu"] = bool(tag_cfg.get("quick_gelu", False))
            kwargs.update({f"image_{k}": tag_cfg[k]
                           for k in ("mean", "std", "interpolation", "resize_mode")
                           if tag_cfg.get(k)})
        elif source.download_tag is not None and not source.model_name.startswith(HF_HUB):
            kwargs["pretrained"] = source.download_tag
        try:
            if source.download_tag is not None:
                model, _, preprocess = open_clip.create_model_and_transforms(
                    source.model_name, **kwargs)
                tokenizer = open_clip.get_tokenizer(source.model_name)
            else:
                with hf_offline():
                    model, _, preprocess = open_clip.create_model_and_transforms(
                        source.model_name, **kwargs)
                    tokenizer = open_clip.get_tokenizer(source.model_name)
        except (RuntimeError, ValueError, OSError, KeyError) as exc:
            raise EncoderError(f"clip: cannot load {source.description}: {exc}") from None
        self._model = model.eval()
        self._preprocess, self._tokenizer = preprocess, tokenizer
        self._dim = self._config_dim()
        if self._dim is None:
            torch = import_torch()

            with torch.inference_mode():
                self._dim = int(model.encode_text(tokenizer(["a"]).to(self.device)).shape[-1])
        return self._model, self._dim

    def encode(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        torch = import_torch()
        from PIL import Image

        check_images(images)
        model, dim = self._load()
        out = [np.zeros((0, dim), dtype=np.float32)]
        for batch in batches(images, self.batch_size):
            x = torch.stack([self._preprocess(Image.fromarray(np.asarray(im))) for im in batch])
            with torch.inference_mode(), autocast(self.device):
                out.append(model.encode_image(x.to(self.device)).float().cpu().numpy())
        return l2_normalize(np.concatenate(out))

    def encode_text(self, texts: Sequence[str]) -> NDArray[np.float32]:
        torch = import_torch()

        model, dim = self._load()
        out = [np.zeros((0, dim), dtype=np.float32)]
        for batch in batches(list(texts), self.batch_size * 8):
            tokens = self._tokenizer(list(batch)).to(self.device)
            with torch.inference_mode(), autocast(self.device):
                out.append(model.encode_text(tokens).float().cpu().numpy())
        return l2_normalize(np.concatenate(out))

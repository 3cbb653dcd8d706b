"""The encoder plugin interface and its registry (entry point group `epg.encoders`).

An encoder turns RGB images (and, for semantic encoders, texts) into L2-normalised float32
rows. Maps store the encoder's name, config and fitted state, so a query rebuilds exactly the
encoder the map was built with (`Encoder.from_saved`).

Encoders whose output depends on the map itself (a VLAD vocabulary, a PCA) take part in the
build in three steps: `fit_prior(sample)` before encoding (vocabulary), `map_features(batch)`
for every batch of node images (raw descriptors), and `fit_map(raw)` once all nodes are in
(fits the projection and returns the final node embeddings).
"""

from __future__ import annotations

import importlib
import inspect
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import EncoderError, EpgError

Modality = Literal["semantic", "localization"]
ENTRY_POINT_GROUP = "epg.encoders"


@dataclass(frozen=True)
class RelevanceRecipe:
    """How a semantic encoder turns a text query's cosine into a relevance in [0, 1] that
    means the same across queries and maps (after LERF, Kerr et al. 2023).

    relevance = min over canonical embeddings c of sigmoid(temperature * (cos(x, q) - cos(x, c)
    + margin)): LERF's pairwise softmax of the query against phrases that name nothing in
    particular ("object", "things", "stuff", "texture"; margin 0). An encoder may compare
    against other canonical embeddings (`Encoder.canonical_embeddings`) and shift the scale
    with `margin` so that, for every encoder, a query is *found* when a result's relevance
    reaches `threshold` (0.5).
    """

    canonical: tuple[str, ...] = ("object", "things", "stuff", "texture")
    temperature: float = 10.0
    """LERF's: softmax of 10 x the cosines."""
    margin: float = 0.0
    """Cosine by which the query may trail the canonical embeddings and still count as found."""
    threshold: float = 0.5
    source: str = "LERF's recipe (canonical phrases, temperature 10, margin 0), not measured here"

    def relevance(self, query_scores: ArrayLike, canonical_scores: ArrayLike) -> NDArray[np.float32]:
        """[n] relevance of nodes with cosines `query_scores` [n] and `canonical_scores` [n, C]."""
        q = np.asarray(query_scores, dtype=np.float64).reshape(-1, 1)
        if q.shape[0] == 0:  # no hits: a map without nodes yet
            return np.zeros(0, np.float32)
        c = np.asarray(canonical_scores, dtype=np.float64).reshape(q.shape[0], -1)
        if c.shape[1] == 0:
            return np.ones(q.shape[0], np.float32)
        worst = (q - c).min(axis=1)
        return (1.0 / (1.0 + np.exp(-self.temperature * (worst + self.margin)))).astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        return {"canonical": list(self.canonical), "temperature": self.temperature,
                "margin": self.margin, "threshold": self.threshold, "source": self.source}


def l2_normalize(x: NDArray[Any], axis: int = -1, eps: float = 1e-12) -> NDArray[np.float32]:
    """Rows scaled to unit L2 norm (zero rows stay zero), as float32."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, eps)


class Encoder(ABC):
    """Images (RGB uint8 [H, W, 3]) in, L2-normalised float32 [n, dim] out."""

    name: ClassVar[str]
    """Registry name (`epg build --localization NAME`)."""
    modality: ClassVar[Modality]
    """Which embedding of a node it fills: `semantic` (text + image) or `localization`."""
    relevance_recipe: ClassVar[RelevanceRecipe] = RelevanceRecipe()
    """How text-query cosines become a relevance with a "not found" threshold (semantic
    encoders set their measured one)."""
    reads_english_only: ClassVar[bool] = True
    """Its text tower reads English only (CLIP, ConSE): a text in another language is "not
    found" without a search (`epg.tasks.extract.unreadable_reason`); a multilingual plugin
    sets False."""

    @property
    @abstractmethod
    def dim(self) -> int:
        """Length of the final embedding."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """JSON-able settings that, with `state_dict()`, rebuild this encoder exactly."""

    @abstractmethod
    def encode(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        """Final embeddings [n, dim] of `images`; requires the fitted state when there is one."""

    def encode_text(self, texts: Sequence[str]) -> NDArray[np.float32]:
        """Embeddings [n, dim] of `texts` in the image embedding space (semantic encoders)."""
        raise EncoderError(f"encoder '{self.name}' has no text tower; use a semantic encoder")

    def canonical_embeddings(self) -> NDArray[np.float32]:
        """[C, dim] what a text query is compared with for its relevance (`RelevanceRecipe`):
        by default the recipe's canonical phrases through the text tower."""
        return self.encode_text(list(self.relevance_recipe.canonical))

    @property
    def supports_text(self) -> bool:
        return type(self).encode_text is not Encoder.encode_text

    def weights_source(self) -> str:
        """Where the weights come from (a path, a package), for the CLI to print."""
        return "none (weight-free)"

    # --- map-fitted state -------------------------------------------------------------------
    @property
    def needs_prior_fit(self) -> bool:
        """True when `fit_prior` must run before `map_features` (e.g. a VLAD vocabulary)."""
        return False

    @property
    def is_fitted(self) -> bool:
        return True

    def fit_prior(self, images: Sequence[NDArray[np.uint8]]) -> None:
        """Fit state that encoding needs (vocabulary) on a sample of the map's images."""

    def map_features(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        """Raw features of node images, before any projection fitted on the whole map."""
        return self.encode(images)

    def fit_map(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Fit the map-level projection (PCA) on all node features; return final embeddings."""
        return features

    def project(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Final embeddings of raw `map_features` with the fitted projection (so a frame is
        encoded once and compared with several databases)."""
        return features

    def state_dict(self) -> dict[str, NDArray[Any]]:
        """Fitted arrays saved in the map (empty for encoders without fitted state)."""
        return {}

    def load_state_dict(self, state: dict[str, NDArray[Any]]) -> None:
        """Restore what `state_dict` returned."""
        if state:
            raise EncoderError(f"encoder '{self.name}' has no fitted state but the map has some")

    # --- construction -----------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict[str, Any], **runtime: Any) -> Encoder:
        """Rebuild from `config()` plus runtime-only options (`device`, `batch_size`) that never
        enter a map; runtime options the encoder does not take (a weight-free encoder has no
        device) are dropped."""
        accepted = inspect.signature(cls.__init__).parameters
        takes_any = any(p.kind is p.VAR_KEYWORD for p in accepted.values())
        return cls(**config, **{k: v for k, v in runtime.items() if takes_any or k in accepted})

    @classmethod
    def weights_available(cls) -> bool:
        """Whether this machine has what the encoder needs to run (without downloading)."""
        return True

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "modality": self.modality, "dim": self.dim,
                "config": self.config()}


@dataclass
class EncoderTimer:
    """Counts images and seconds spent in an encoder during a build."""

    images: int = 0
    seconds: float = 0.0
    _start: float = field(default=0.0, repr=False)

    def __enter__(self) -> EncoderTimer:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds += time.perf_counter() - self._start


def registered_encoders() -> dict[str, type[Encoder]]:
    """All encoders installed through the `epg.encoders` entry point group, by name."""
    from importlib.metadata import entry_points

    found: dict[str, type[Encoder]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            cls = ep.load()
        except ImportError as exc:  # a plugin whose optional dependency is missing
            found.setdefault(ep.name, _missing_encoder(ep.name, str(exc)))
            continue
        found[ep.name] = cls
    return found


def _missing_encoder(name: str, reason: str) -> type[Encoder]:
    def fail(*_: object, **__: object) -> None:
        raise EncoderError(f"encoder '{name}' is not usable here: {reason}")

    return type(f"Missing_{name}", (), {"name": name, "__init__": fail, "missing": reason,
                                        "weights_available": classmethod(lambda cls: False)})


BUILTIN_ENCODERS = {
    "color-histogram": "epg.encoders.histogram:ColorHistogramEncoder",
    "rootsift-vlad": "epg.encoders.rootsift:RootSiftVladEncoder",
    "effnet-vlad": "epg.encoders.effnet:EffNetVladEncoder",
    "conse": "epg.encoders.conse:ConseEncoder",
    "dinov2-vlad": "epg.encoders.dinov2:DinoV2VladEncoder",
    "clip": "epg.encoders.clip:ClipEncoder",
}
"""epg's own encoders, as pyproject.toml registers them (a test checks): opening a map finds
its encoder here without scanning every installed package's entry points (importlib.metadata
and the scan took 0.1-0.3 s of every cold query, docs/design.md section 23)."""


def encoder_class(name: str) -> type[Encoder]:
    """The encoder class registered as `name`; unknown names list the known ones."""
    if name in BUILTIN_ENCODERS:
        module, attribute = BUILTIN_ENCODERS[name].split(":")
        try:
            cls: type[Encoder] = getattr(importlib.import_module(module), attribute)
        except ImportError as exc:  # an optional dependency is missing
            return _missing_encoder(name, str(exc))
        return cls
    known = registered_encoders()
    if name not in known:
        raise EncoderError(f"unknown encoder '{name}'; installed: {', '.join(sorted(known))}")
    return known[name]


ENCODER_NOTES = {
    "clip": "paper semantic encoder (OpenCLIP ViT-L/14, DataComp-1B); text queries",
    "dinov2-vlad": "paper localization encoder (DINOv2 ViT-g/14-reg values, AnyLoc VLAD + PCA)",
    "conse": "offline semantic encoder; its image side only knows ImageNet's 1000 classes",
    "effnet-vlad": "offline localization encoder (ImageNet EfficientNet-Lite0 features, VLAD)",
    "rootsift-vlad": "weight-free localization baseline (dense RootSIFT, VLAD)",
    "color-histogram": "weight-free toy localization encoder (HSV histogram)",
}


def describe_encoders() -> list[dict[str, Any]]:
    """One description per registered encoder (default settings), never loading weights."""
    rows = []
    for name, cls in sorted(registered_encoders().items()):
        row: dict[str, Any] = {"name": name, "modality": getattr(cls, "modality", None),
                               "dim": None, "text": False, "map_fitted": False,
                               "weights_available": False, "weights": None,
                               "note": ENCODER_NOTES.get(name, "")}
        missing = getattr(cls, "missing", None)
        if missing is not None:
            row["weights"] = f"not usable: {missing}"
            rows.append(row)
            continue
        try:
            encoder = cls()
            row.update(dim=encoder.dim, text=encoder.supports_text,
                       map_fitted=encoder.needs_prior_fit or not encoder.is_fitted,
                       weights_available=bool(cls.weights_available()),
                       weights=encoder.weights_source(), config=encoder.config())
        except EpgError as exc:
            row["weights"] = f"not usable: {exc}"
        rows.append(row)
    return rows


RUNTIME_OPTIONS = ("device", "batch_size", "backend")
"""Options that say how to run an encoder, not what it computes; they never enter a map."""


def create_encoder(name: str, **options: Any) -> Encoder:
    """An encoder by registry name with the given settings and runtime options."""
    config = {k: v for k, v in options.items() if k not in RUNTIME_OPTIONS}
    runtime = {k: v for k, v in options.items() if k in RUNTIME_OPTIONS}
    cls = encoder_class(name)
    try:
        return cls.from_config(config, **runtime)
    except EpgError:
        raise
    except (TypeError, ValueError) as exc:
        raise EncoderError(f"encoder '{name}' does not accept these settings "
                           f"({type(exc).__name__}: {str(exc)[:200]})") from None


def encoder_from_saved(description: dict[str, Any], state: dict[str, NDArray[Any]],
                       **runtime: Any) -> Encoder:
    """The encoder a map was built with, from its saved description and fitted state."""
    cls = encoder_class(description["name"])
    try:
        encoder = cls.from_config(dict(description.get("config", {})), **runtime)
        encoder.load_state_dict(state)
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise EncoderError(f"the map's {description['name']} encoder settings or fitted state "
                           f"are unusable ({type(exc).__name__}: {str(exc)[:200]})") from None
    if encoder.dim != int(description["dim"]):
        raise EncoderError(
            f"encoder '{description['name']}' now gives {encoder.dim}-d embeddings but the map "
            f"stores {description['dim']}-d ones")
    return encoder

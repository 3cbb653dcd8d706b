"""Which encoders a map gets when nobody names them: the best this machine can run.

Per modality, the paper's encoder when it is installed and its weights are on this machine
(`clip`, `dinov2-vlad`), else the offline one whose weights ship in PyPI packages (`conse`,
`effnet-vlad`); without torch, the weight-free `rootsift-vlad` and no semantic encoder (said
so: such a map answers no text query). Nothing is downloaded to decide. The toy
`color-histogram` is used only when named. `epg build`, `epg.mapping.builder.build_map` and
anything else that builds a map decide here, and say why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from epg.encoders.base import Encoder, create_encoder, registered_encoders
from epg.errors import EncoderError, EpgError

PREFERRED: dict[str, tuple[str, ...]] = {
    "semantic": ("clip", "conse"),
    "localization": ("dinov2-vlad", "effnet-vlad", "rootsift-vlad"),
}
"""Default encoders per modality, best first."""
DOWNLOADABLE = ("clip", "dinov2-vlad")
"""Encoders whose weights `epg weights download NAME` fetches."""
NONE = "none"


def download_command(name: str) -> str:
    return f"epg weights download {name}"


@dataclass(frozen=True)
class EncoderChoice:
    """The encoder picked for a modality and why (printed by the build)."""

    modality: str
    name: str
    reason: str


def _why_not(name: str) -> str | None:
    """None when `name` is installed with its weights here, else what is missing."""
    cls = registered_encoders().get(name)
    if cls is None:
        return f"{name} is not installed"
    missing = getattr(cls, "missing", None)
    if missing is not None:
        return f"{name} is not usable ({missing})"
    try:
        ok = cls.weights_available()
    except EncoderError as exc:
        return f"{name} is not usable ({exc})"
    if not ok:
        if name in DOWNLOADABLE:
            return f"{name} weights are not on this machine: `{download_command(name)}`"
        try:
            source = cls().weights_source()
        except EpgError as exc:
            source = str(exc)
        return f"{name} is not usable here ({source})"
    return None


def default_encoder(modality: str) -> EncoderChoice:
    """The default encoder of `modality` with the reason (module doc): "none" for a semantic
    encoder when no candidate can run here, EncoderError for a localization one."""
    skipped: list[str] = []
    for rank, name in enumerate(PREFERRED[modality]):
        problem = _why_not(name)
        if problem is None:
            why = ("default: the paper's encoder, weights found" if rank == 0 else
                   f"default: {'; '.join(skipped)}, so the "
                   + ("offline encoder (weights ship in PyPI packages)" if rank == 1 else
                      "weight-free baseline"))
            return EncoderChoice(modality, name, why)
        skipped.append(problem)
    if modality == "semantic":
        return EncoderChoice(modality, NONE, f"default: {'; '.join(skipped)}; the map will answer no "
                                              "text query")
    raise EncoderError(f"no {modality} encoder can run here: {'; '.join(skipped)}")


def default_encoder_names() -> dict[str, EncoderChoice]:
    """The default encoder of each modality (`default_encoder`)."""
    return {modality: default_encoder(modality) for modality in PREFERRED}


def choose_encoders(semantic: str | None = None, localization: str | None = None,
                    **runtime: Any) -> tuple[dict[str, Encoder], list[EncoderChoice]]:
    """Encoders by modality: a name, "none" (leave the modality out) or None (the default).
    `runtime` options (`device`, `batch_size`) go to every encoder."""
    encoders: dict[str, Encoder] = {}
    choices: list[EncoderChoice] = []
    for modality, name in (("semantic", semantic), ("localization", localization)):
        if name == NONE:
            continue
        choice = default_encoder(modality) if name is None else EncoderChoice(modality, name, "named")
        if choice.name == NONE:
            choices.append(choice)
            continue
        encoder = create_encoder(choice.name, **runtime)
        if encoder.modality != modality:
            raise EncoderError(f"'{choice.name}' is a {encoder.modality} encoder; it cannot be the "
                               f"{modality} one")
        encoders[modality] = encoder
        choices.append(choice)
    return encoders, choices

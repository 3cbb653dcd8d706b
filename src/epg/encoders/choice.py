"""Which encoders a map gets when nobody names them: the best this machine can run.

Per modality, the paper's encoder when it is installed and its weights are on this machine
(`clip`, `dinov2-vlad`), else the offline one whose weights ship in PyPI packages (`conse`,
`effnet-vlad`). Nothing is downloaded to decide. The weight-free toys (`color-histogram`,
`rootsift-vlad`) are used only when named. `epg build`, `epg.mapping.builder.build_map` and
anything else that builds a map decide here, and say why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from epg.encoders.base import Encoder, create_encoder, registered_encoders
from epg.errors import EncoderError

PREFERRED: dict[str, tuple[str, ...]] = {
    "semantic": ("clip", "conse"),
    "localization": ("dinov2-vlad", "effnet-vlad"),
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
        hint = f": `{download_command(name)}`" if name in DOWNLOADABLE else ""
        return f"{name} weights are not on this machine{hint}"
    return None


def default_encoder(modality: str) -> EncoderChoice:
    """The default encoder of `modality` with the reason (module doc); EncoderError when no
    candidate can run here."""
    skipped: list[str] = []
    for rank, name in enumerate(PREFERRED[modality]):
        problem = _why_not(name)
        if problem is None:
            why = ("default: the paper's encoder, weights found" if rank == 0 else
                   f"default: {'; '.join(skipped)}, so the offline encoder (weights ship in PyPI "
                   "packages)")
            return EncoderChoice(modality, name, why)
        skipped.append(problem)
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
        encoder = create_encoder(choice.name, **runtime)
        if encoder.modality != modality:
            raise EncoderError(f"'{choice.name}' is a {encoder.modality} encoder; it cannot be the "
                               f"{modality} one")
        encoders[modality] = encoder
        choices.append(choice)
    return encoders, choices

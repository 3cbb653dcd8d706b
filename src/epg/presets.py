"""Environment presets: the numbers that differ between indoor and outdoor maps, in one place.

docs/design.md section 12: indoor (ScanNet-like rooms) and outdoor (KITTI-like drives) are one named
preset each, chosen by the dataset and overridable; modules read them from here and never copy
the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from epg.errors import EpgError


@dataclass(frozen=True)
class Environment:
    """Grid cell, bundle vote sigma, recall thresholds and query thinning of one environment."""

    name: str
    dl: float
    """Position cell size, metres."""
    sigma_xyz: float
    """Bundle vote position sigma, metres (paper Sec. IV-C)."""
    coarse_m: float
    fine_m: float
    """Recall thresholds, metres (paper Sec. V-D)."""
    thin_distance_m: float
    thin_angle_deg: float
    """Queries are thinned to at least this far apart (distance or angle)."""

    def sigma_for_cell(self, dl: float) -> float:
        """The bundle vote sigma for a grid of cell `dl`: the preset's sigma scaled to the cell
        (both presets vote with ~1.1 cells), so a coarser grid votes with a wider kernel."""
        return round(self.sigma_xyz * dl / self.dl, 6)


INDOOR = Environment("indoor", dl=0.4, sigma_xyz=0.45, coarse_m=0.8, fine_m=0.3,
                     thin_distance_m=0.3, thin_angle_deg=20.0)
OUTDOOR = Environment("outdoor", dl=2.0, sigma_xyz=2.2, coarse_m=15.0, fine_m=3.0,
                      thin_distance_m=3.0, thin_angle_deg=10.0)
ENVIRONMENTS: dict[str, Environment] = {e.name: e for e in (INDOOR, OUTDOOR)}

OUTDOOR_DL_FROM_M = 1.5
"""A map whose position cell is at least this large (metres) was built with outdoor settings."""


def environment(name: str) -> Environment:
    """The preset called `name` ('indoor' or 'outdoor'); anything else is a user error."""
    try:
        return ENVIRONMENTS[name]
    except KeyError:
        raise EpgError(f"unknown environment '{name}' (expected {' or '.join(ENVIRONMENTS)})") from None


def resolve_environment(declared: list[str], override: str | None = None) -> tuple[Environment, str]:
    """The preset of a build and where it came from: `override` (`--environment`), else what
    the datasets declare (they must agree). `declared` holds each dataset's environment name."""
    if override is not None:
        return environment(override), "--environment"
    names = list(dict.fromkeys(declared))
    if len(names) > 1:
        raise EpgError(f"the datasets declare different environments ({', '.join(names)}); "
                       "pass --environment indoor|outdoor")
    if not names:
        return INDOOR, "default"
    return environment(names[0]), "dataset"


def environment_of_grid(dl: float) -> Environment:
    """The preset a map's grid cell says it was built for (for maps that do not store it)."""
    return OUTDOOR if dl >= OUTDOOR_DL_FROM_M else INDOOR


def environment_of_build(build: dict[str, Any], dl: float) -> Environment:
    """The preset a map was built for: the one its build config records, else by its cell."""
    name = build.get("config", {}).get("environment")
    return environment(name) if name in ENVIRONMENTS else environment_of_grid(dl)

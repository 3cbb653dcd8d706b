"""Environment presets: the numbers that differ between indoor and outdoor maps, in one place.

DESIGN.md section 12: indoor (ScanNet-like rooms) and outdoor (KITTI-like drives) are one named
preset each, chosen by the dataset and overridable; modules read them from here and never copy
the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def environment_of_grid(dl: float) -> Environment:
    """The preset a map's grid cell says it was built for (maps store dl, not the preset)."""
    return OUTDOOR if dl >= OUTDOOR_DL_FROM_M else INDOOR

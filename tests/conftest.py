"""Shared fixtures: where the real datasets are (EPG_DATA, default ../shared/data)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The shared data folder: $EPG_DATA, else ../shared/data beside the repository."""
    return Path(os.environ.get("EPG_DATA", REPO_ROOT.parent / "shared" / "data"))


def dataset_path(name: str) -> Path:
    """Path of a shared dataset, or skip the test cleanly when it is not on this machine."""
    path = data_root() / name
    if not path.is_dir():
        pytest.skip(f"dataset '{name}' not found under {data_root()} (set EPG_DATA)")
    return path


@pytest.fixture
def redkitchen() -> Path:
    """7-Scenes RedKitchen, 1000 RGB-D frames (skips when absent)."""
    return dataset_path("7scenes-redkitchen")


@pytest.fixture
def nerf_fox() -> Path:
    """instant-ngp fox, 67 photos with NeRF poses (skips when absent)."""
    return dataset_path("nerf-fox")

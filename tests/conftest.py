"""Shared fixtures: where the real datasets are (EPG_DATA, default ../shared/data)."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# Maps record the day their verdict was calibrated; a fixed day keeps builds made on either side
# of midnight byte-identical (the reproducible-builds convention, honoured by epg.tasks.verdict).
os.environ.setdefault("SOURCE_DATE_EPOCH", "1767225600")


def data_root() -> Path:
    """The shared data folder: $EPG_DATA, else ../shared/data beside the repository."""
    return Path(os.environ.get("EPG_DATA", REPO_ROOT.parent / "shared" / "data"))


def dataset_path(name: str) -> Path:
    """Path of a shared dataset, or skip the test cleanly when it is not on this machine."""
    path = data_root() / name
    if not path.is_dir():
        pytest.skip(f"dataset '{name}' not found under {data_root()} (set EPG_DATA)")
    return path


@pytest.fixture(scope="session", autouse=True)
def epg_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The epg cache (class-sentence tables, ONNX exports) in a folder of this test session,
    never the user's: shared by the session's tests and the CLI processes they start."""
    from epg.encoders.cache import CACHE_ENV

    path = tmp_path_factory.mktemp("epg-cache")
    before = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(path)
    yield path
    if before is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = before


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    """7-Scenes RedKitchen, 1000 RGB-D frames (skips when absent)."""
    return dataset_path("7scenes-redkitchen")


@pytest.fixture(scope="session")
def nerf_fox() -> Path:
    """instant-ngp fox, 67 photos with NeRF poses (skips when absent)."""
    return dataset_path("nerf-fox")


def generated_world(tmp_path_factory: pytest.TempPathFactory, name: str, seed: int) -> Path:
    """A generated 2-room world (two walks of 400 frames at 160x120); skips without EGL."""
    pytest.importorskip("moderngl")
    from epg.errors import EpgError
    from epg.world.generate import generate_world

    out = tmp_path_factory.mktemp("worlds") / name
    try:
        generate_world(out, seed=seed, rooms=2, frames=400, width=160, height=120)
    except EpgError as exc:
        if "EGL" in str(exc):
            pytest.skip(f"no EGL here: {exc}")
        raise
    return out


@pytest.fixture(scope="session")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated 2-room world (two walks of 400 frames at 160x120); skips without EGL."""
    return generated_world(tmp_path_factory, "small", seed=1)


@pytest.fixture(scope="session")
def second_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another generated world like `small_world` (seed 2): a place a map of the first never saw."""
    return generated_world(tmp_path_factory, "second", seed=2)


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any socket connection fails the test: nothing may be downloaded."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"network access attempted: {args[1:] or kwargs}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)

"""Embedding Pose Graphs: compact maps of visited camera poses carrying foundation-model embeddings."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    """`epg.__version__`, looked up on first use: importing importlib.metadata costs 80 ms of
    CPU, a tenth of a cold query, which most commands never need (docs/design.md section 23)."""
    if name != "__version__":
        raise AttributeError(f"module 'epg' has no attribute '{name}'")
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = version("epg")
    except PackageNotFoundError:  # running from a source tree without installation
        found = "0.0.0+unknown"
    globals()["__version__"] = found
    return found

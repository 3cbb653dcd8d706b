"""Embedding Pose Graphs: compact maps of visited camera poses carrying foundation-model embeddings."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("epg")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

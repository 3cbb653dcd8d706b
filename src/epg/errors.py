"""Errors that mean the user gave bad input; the CLI prints them as one line and exits with 2."""

from __future__ import annotations

from pathlib import Path


class EpgError(Exception):
    """A user-facing error: bad input, missing file, mismatched map. Never a bug."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class DatasetError(EpgError):
    """A dataset folder or one of its files cannot be read or is malformed."""


class MapFileError(EpgError):
    """A map file is missing, corrupt, of another version, or does not fit the request."""


class EncoderError(EpgError):
    """An encoder is unknown, not installed, or its weights are missing."""


class CloudFileError(EpgError):
    """A scene cloud file is missing, of an unknown type, or holds no usable points."""


class ConfigError(EpgError, ValueError):
    """A configuration value is out of its range (a ValueError for Python callers)."""

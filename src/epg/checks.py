"""The rules for user numbers, in one place: the CLI's argparse types and the Python API's
config dataclasses both use them, so `--dl -1` and `BuildConfig(grid=GridConfig(dl=-1))` fail
with the same message naming the field. NaN and infinities never reach the math.

Each check returns the value (as float or int) or raises ConfigError, a ValueError.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

from epg.errors import ConfigError

HUGE_COUNT = 1 << 31
"""Counts above this are refused (no array of 2**31 rows fits a machine we run on)."""
STAMP_RANGE_S = (0.0, float(2**32 - 1))
"""Plausible frame stamps, seconds: what a ROS header stamp can carry (unsigned 32-bit
seconds, up to the year 2106). A stamp of 1e308 would otherwise end a live session: every real
stamp after it is "before the previous frame"."""


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return number


def finite(name: str, value: Any) -> float:
    """A finite number."""
    return _as_float(name, value)


def positive(name: str, value: Any, maximum: float | None = None) -> float:
    """A finite number > 0 (and <= maximum)."""
    number = _as_float(name, value)
    if not number > 0:
        raise ConfigError(f"{name} must be positive, got {value!r}")
    if maximum is not None and number > maximum:
        raise ConfigError(f"{name} must be at most {maximum:g}, got {value!r}")
    return number


def non_negative(name: str, value: Any, maximum: float | None = None) -> float:
    """A finite number >= 0 (and <= maximum)."""
    number = _as_float(name, value)
    if not number >= 0:
        raise ConfigError(f"{name} must be 0 or more, got {value!r}")
    if maximum is not None and number > maximum:
        raise ConfigError(f"{name} must be at most {maximum:g}, got {value!r}")
    return number


def in_range(name: str, value: Any, low: float, high: float, low_open: bool = False,
             high_open: bool = False) -> float:
    """A finite number in [low, high] (open ends where asked)."""
    number = _as_float(name, value)
    if number < low or number > high or (low_open and number == low) or (high_open and number == high):
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        raise ConfigError(f"{name} must be in {left}{low:g}, {high:g}{right}, got {value!r}")
    return number


def stamp(name: str, value: Any) -> float:
    """A frame stamp in seconds, within STAMP_RANGE_S."""
    return in_range(name, value, *STAMP_RANGE_S)


def count(name: str, value: Any, minimum: int = 1, maximum: int = HUGE_COUNT) -> int:
    """An integer in [minimum, maximum]."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name} must be an integer, got {value!r}")
    number = int(value)
    if number < minimum or number > maximum:
        bound = f"between {minimum} and {maximum}" if maximum < HUGE_COUNT else f"at least {minimum}"
        raise ConfigError(f"{name} must be {bound}, got {number}")
    return number


def finite_vector(name: str, values: Sequence[Any], length: int | None = None) -> tuple[float, ...]:
    """A tuple of finite numbers (of `length` when given)."""
    try:
        items = list(values)
    except TypeError:
        raise ConfigError(f"{name} must be a list of numbers, got {values!r}") from None
    if length is not None and len(items) != length:
        raise ConfigError(f"{name} must have {length} numbers, got {len(items)}")
    return tuple(_as_float(name, v) for v in items)

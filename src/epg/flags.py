"""Settings declared once: a settings dataclass's fields carry their command-line flag.

A field declared with `setting(default, help=..., type=...)` is the one declaration of that
setting: the Python call reads the dataclass, `epg.cli.args.add_flags` generates its argparse
flag (name, type, choices, metavar, help with its default, the default itself) from the
field, `epg.cli.args.settings_from_args` builds the dataclass back from the parsed flags, and
`settings_record` is what a map saves of the settings it was built with (`epg info` prints
it, as the flags that differ from the defaults). tests/test_defaults.py fails when the CLI
default, the dataclass default and the saved record of a setting differ (docs/design.md
section 34).

The flag types below parse a flag's text with argparse's own error messages. Numbers follow
the rules of `epg.checks` (the same the config dataclasses apply): every numeric flag is one of
`finite`, `positive`, `non_negative`, `in_range` or `count`, so 0, -1, nan, inf and huge values
are refused by argparse (exit 2) or are valid.
"""

from __future__ import annotations

import builtins
import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from epg import checks
from epg.errors import ConfigError
from epg.io.text import printable

DEVICE_HELP = "torch device for the encoders (default: $EPG_DEVICE, else cuda > mps > cpu)"
"""The help of `--device`, one spelling in every command (`epg.cli.args.add_device`)."""
SETTING_KEY = "epg.setting"
"""The key of a field's `Setting` in its dataclass field metadata."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """What a settings field declares beyond its type and default: its flag (None: the field
    has no flag of its own) and how the map's saved record holds it."""

    flag: str | None
    """The long option, e.g. `--dtheta-deg`; the parsed value lands on the field's name."""
    help: str | None = None
    """The flag's help; `{default}` (with a format spec, e.g. `{default:g}`) shows the default."""
    aliases: tuple[str, ...] = ()
    parse: Callable[[str], Any] | None = None
    """The flag's type: its text to a value (a flag type of this module)."""
    choices: Sequence[str] | None = None
    metavar: str | None = None
    nargs: str | int | None = None
    const: Any = None
    action: str | None = None
    """`store_true` for a switch, `append` for a flag given once per item."""
    saved: bool = True
    """False for a setting that decides how the work runs, not what it makes (a device, a
    cluster address): the map does not record it, so maps made either way are the same bytes."""
    record: Callable[[Any], Any] | None = None
    """The saved form of a value when `record_value`'s is not the flag's spelling."""
    nested: type | None = None
    """A settings dataclass this field holds (its own fields are flags and are saved nested)."""


def setting(default: Any = None, *, flag: str | bool | None = True, help: str | None = None,
            aliases: tuple[str, ...] = (), type: Callable[[str], Any] | None = None,
            choices: Sequence[str] | None = None, metavar: str | None = None,
            nargs: str | int | None = None, const: Any = None, action: str | None = None,
            saved: bool = True, record: Callable[[Any], Any] | None = None,
            nested: builtins.type | None = None, factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field with its default and its `Setting`: `flag` True derives the option
    from the field's name (`dtheta_deg` -> `--dtheta-deg`), a string names it, False gives the
    field no flag; `factory` makes the default of a mutable field, as `default_factory`."""
    declared = Setting(flag if isinstance(flag, str) else ("" if flag else None), help, aliases, type,
                       choices, metavar, nargs, const, action, saved, record, nested)
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata={SETTING_KEY: declared})
    return dataclasses.field(default=default, metadata={SETTING_KEY: declared})


def declared(field: dataclasses.Field[Any]) -> Setting:
    """The field's `Setting` (a plain field: saved, without a flag)."""
    found = field.metadata.get(SETTING_KEY)
    return found if isinstance(found, Setting) else Setting(None)


def option_name(field: dataclasses.Field[Any]) -> str | None:
    """The field's long option (`--dtheta-deg`), or None when it has no flag."""
    flag = declared(field).flag
    if flag is None:
        return None
    return flag or "--" + field.name.replace("_", "-")


def flag_help(field: dataclasses.Field[Any]) -> str | None:
    """The field's help text with its default filled in."""
    text = declared(field).help
    return text.format(default=field.default) if text and "{default" in text else text


def record_value(value: Any) -> Any:
    """A setting's value as JSON holds it, in the spelling its flag takes: a frame slice as
    `A:B`, paths as text, vectors as lists of floats, a nested settings dataclass as its record."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, slice):
        return f"{'' if value.start is None else value.start}:{'' if value.stop is None else value.stop}"
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return settings_record(value)
    if hasattr(value, "tolist"):
        return record_value(value.tolist())
    if isinstance(value, (list, tuple)):
        return [record_value(v) for v in value]
    return str(value)


def settings_record(settings: Any) -> dict[str, Any]:
    """The saved fields of a settings dataclass as a JSON object (field name -> `record_value`);
    a nested settings field left None is recorded as its class's defaults, so a Python call
    and the CLI (which always fills it) save the same record."""
    out: dict[str, Any] = {}
    for field in dataclasses.fields(settings):
        meta = declared(field)
        if not meta.saved:
            continue
        value = getattr(settings, field.name)
        if value is None and meta.nested is not None:
            value = meta.nested()
        out[field.name] = meta.record(value) if meta.record and value is not None else record_value(value)
    return out


def changed_flags(cls: type, record: dict[str, Any]) -> list[str]:
    """The command-line flags that a saved `record` of settings class `cls` differs from the
    defaults by (`epg info`: how the map was built), e.g. `['--dl 0.5', '--policy best']`;
    settings without a flag show as `name=value`."""
    defaults = settings_record(cls())
    shown: list[str] = []
    for field in dataclasses.fields(cls):
        meta = declared(field)
        if field.name not in record or record[field.name] == defaults.get(field.name):
            continue
        value = record[field.name]
        if meta.nested is not None and isinstance(value, dict):
            shown += changed_flags(meta.nested, value)
        else:
            shown += _spelled(option_name(field), field.name, meta, value)
    return shown


def _spelled(option: str | None, name: str, meta: Setting, value: Any) -> list[str]:
    """One saved value as its flag(s) (`--offset` once per item), or `name=value` without one."""
    if option is None:
        return [f"{name}={value}"]
    if meta.action in ("store_true", "store_false"):
        return [option]  # a switch is shown only where it differs from its default
    items = value if meta.action == "append" and isinstance(value, list) else [value]
    return [f"{option} {_text(item)}" for item in items]


def _text(value: Any) -> str:
    if isinstance(value, list):
        return ",".join(_text(v) for v in value)
    return printable(str(value))


# --- flag types: parse a flag's text; a FlagError says what is wrong in one line ------------------

class FlagError(ValueError):
    """A flag's text is not a value of its type (`epg.cli.args.argparse_type` makes it
    argparse's one-line error, exit 2)."""


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise FlagError(f"expected a number, got '{printable(text)}'") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise FlagError(f"expected an integer, got '{printable(text)}'") from None


def _typed(name: str, parse: Callable[[str], Any], check: Callable[[Any], Any]) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return check(parse(text))
        except ConfigError as exc:
            raise FlagError(str(exc).replace("value ", "", 1)) from None

    convert.__name__ = name  # argparse names the type in its messages
    return convert


def finite_float() -> Callable[[str], float]:
    """Flag type: any finite number."""
    return _typed("finite number", _number, lambda v: checks.finite("value", v))


def positive_float(maximum: float | None = None) -> Callable[[str], float]:
    """Flag type: a finite number > 0 (and <= maximum)."""
    return _typed("positive number", _number, lambda v: checks.positive("value", v, maximum))


def non_negative_float(maximum: float | None = None) -> Callable[[str], float]:
    """Flag type: a finite number >= 0 (and <= maximum)."""
    return _typed("non-negative number", _number, lambda v: checks.non_negative("value", v, maximum))


def float_in(low: float, high: float, low_open: bool = False,
             high_open: bool = False) -> Callable[[str], float]:
    """Flag type: a finite number in [low, high] (open ends where asked)."""
    return _typed("number in range", _number,
                  lambda v: checks.in_range("value", v, low, high, low_open, high_open))


def count(minimum: int = 1, maximum: int = checks.HUGE_COUNT) -> Callable[[str], int]:
    """Flag type: an integer in [minimum, maximum]."""
    return _typed("integer", _integer, lambda v: checks.count("value", v, minimum, maximum))


def port_number(text: str) -> int:
    """Flag type: a TCP port, 1..65535 (0: any free port)."""
    return _typed("port", _integer, lambda v: checks.count("port", v, 0, 65535))(text)


NUMERIC_TYPES = ("finite number", "positive number", "non-negative number", "number in range",
                 "integer", "port", "numbers")
"""`__name__` of the argparse types above: how tests find every numeric flag."""


def float_list(n: int | tuple[int, ...]) -> Callable[[str], tuple[float, ...]]:
    """Flag type: comma-separated floats, e.g. `0,0,1` (n values, or one of the counts)."""
    counts = (n,) if isinstance(n, int) else n

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise FlagError(
                f"expected comma-separated numbers, got '{printable(text)}'") from None
        if len(values) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise FlagError(
                f"expected {want} comma-separated numbers, got '{printable(text)}'")
        if not all(math.isfinite(v) for v in values):
            raise FlagError(f"expected finite numbers, got '{printable(text)}'")
        return values

    parse.__name__ = "numbers"
    parse.counts = counts  # type: ignore[attr-defined]
    return parse


def frame_range(text: str) -> slice:
    """Flag type: `A:B` (B exclusive; either may be empty) selecting frame indices."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else None
        stop = int(parts[1]) if parts[1] else None
        if any(v is not None and abs(v) > checks.HUGE_COUNT for v in (start, stop)):
            raise ValueError
    except ValueError:
        raise FlagError(f"expected a frame range A:B, got '{printable(text)}'") from None
    if start is not None and stop is not None and stop <= start:
        raise FlagError(f"empty frame range '{text}'")
    return slice(start, stop)


def existing_path(text: str) -> Path:
    """Flag type: a file or folder that must exist."""
    path = Path(text)
    if not path.exists():
        raise FlagError(f"{path}: no such file or folder")
    return path



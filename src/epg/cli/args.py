"""The flags shared by the commands, and the generator of a settings dataclass's flags.

The flag types (`count`, `positive_float`, ...) live in `epg.flags` beside the `setting`
fields that name them and are imported from here by the commands; `add_flags` adds a
settings dataclass's flags from its fields and `settings_from_args` builds it back.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from epg import flags
from epg.flags import DEVICE_HELP, NUMERIC_TYPES, FlagError, declared, flag_help, option_name
from epg.io.text import printable

T = TypeVar("T")

__all__ = ["NUMERIC_TYPES"]


def argparse_type(parse: Callable[[str], T]) -> Callable[[str], T]:
    """`parse` (an `epg.flags` type) for argparse: its `FlagError` becomes argparse's one-line
    error (exit 2); the name argparse shows and the value counts the tests read are kept.
    Another type (`Path`, an argparse type) is returned as it is."""
    if getattr(parse, "__module__", None) != flags.__name__ or hasattr(parse, "__wrapped__"):
        return parse

    def convert(text: str) -> T:
        try:
            return parse(text)
        except FlagError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return functools.update_wrapper(convert, parse)


def finite_float() -> Callable[[str], float]:
    """argparse type: any finite number."""
    return argparse_type(flags.finite_float())


def positive_float(maximum: float | None = None) -> Callable[[str], float]:
    """argparse type: a finite number > 0 (and <= maximum)."""
    return argparse_type(flags.positive_float(maximum))


def non_negative_float(maximum: float | None = None) -> Callable[[str], float]:
    """argparse type: a finite number >= 0 (and <= maximum)."""
    return argparse_type(flags.non_negative_float(maximum))


def float_in(low: float, high: float, low_open: bool = False,
             high_open: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in [low, high] (open ends where asked)."""
    return argparse_type(flags.float_in(low, high, low_open, high_open))


def count(minimum: int = 1, maximum: int = flags.checks.HUGE_COUNT) -> Callable[[str], int]:
    """argparse type: an integer in [minimum, maximum]."""
    return argparse_type(flags.count(minimum, maximum))


def float_list(n: int | tuple[int, ...]) -> Callable[[str], tuple[float, ...]]:
    """argparse type: comma-separated floats, e.g. `0,0,1` (n values, or one of the counts)."""
    return argparse_type(flags.float_list(n))


port_number = argparse_type(flags.port_number)
frame_range = argparse_type(flags.frame_range)
existing_path = argparse_type(flags.existing_path)


def http_url(text: str) -> str:
    """argparse type: an http:// or https:// address with a host."""
    try:
        parts = urllib.parse.urlsplit(text)
        parts.port  # noqa: B018 (raises ValueError for a bad port)
    except ValueError:
        parts = None
    if parts is None or parts.scheme not in ("http", "https") or not parts.hostname:
        raise argparse.ArgumentTypeError(f"expected an http:// or https:// URL, got '{printable(text)}'")
    return text


def output_path(text: str) -> Path:
    """argparse type: a file to write whose folder must exist. The commands check the rest
    (special files, inputs as outputs, extensions) with `epg.io.atomic.check_output`."""
    path = Path(text)
    if not path.parent.exists():
        raise argparse.ArgumentTypeError(
            f"{printable(path)}: folder '{printable(path.parent)}' does not exist")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{printable(path)}: is a folder, expected a file name")
    return path


def output_folder(text: str) -> Path:
    """argparse type: a folder to create whose parent folder must exist."""
    path = Path(text)
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: folder '{path.parent}' does not exist")
    if path.is_file():
        raise argparse.ArgumentTypeError(f"{path}: is a file, expected a folder to create")
    return path


def json_safe(data: Any) -> Any:
    """`data` with NaN and infinities as null (JSON has no such numbers)."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: json_safe(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [json_safe(v) for v in data]
    return data


def print_json(data: Any) -> None:
    """Strict JSON on stdout (NaN -> null; control characters escaped)."""
    json.dump(json_safe(data), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def add_reader_options(parser: argparse.ArgumentParser) -> None:
    """The flags that tell a reader what to take from a dataset (ROS bags: topics and frames;
    TUM: the camera), from `ReaderOptions`' fields."""
    from epg.data.options import ReaderOptions

    g = parser.add_argument_group("ROS bags (chosen automatically when the bag leaves no doubt)")
    add_flags(g, ReaderOptions, "image_topic", "depth_topic", "camera_info_topic", "pose_topic",
              "pose_frame", "fixed_frame", "camera_frame_is_body", "depth_tolerance_s")
    add_flags(parser, ReaderOptions, "camera")


def reader_options(args: argparse.Namespace) -> Any:
    """The `ReaderOptions` of the flags added by `add_reader_options`."""
    from epg.data.options import ReaderOptions

    return settings_from_args(ReaderOptions, args)


# --- one flag vocabulary: the same spelling and meaning in every command ----------------------

def add_quiet(parser: argparse.ArgumentParser) -> None:
    """`-q/--quiet`: no progress bars or progress lines (results and errors still print)."""
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress output")


def add_json(parser: argparse.ArgumentParser, what: str = "the result") -> None:
    """`--json`: print the result as JSON on stdout instead of text."""
    parser.add_argument("--json", action="store_true", help=f"print {what} as JSON")


def add_k(parser: argparse.ArgumentParser, default: int | None = 5, what: str = "results",
          maximum: int = 10_000) -> None:
    """`-k N`: how many ranked results (or candidates) to return (1..maximum); a None default
    leaves the choice to the library (e.g. the map's re-localization profile)."""
    shown = "default: the map's profile" if default is None else str(default)
    parser.add_argument("-k", type=count(1, maximum), default=default, help=f"number of {what} ({shown})")


OUTPUT_ALIASES = ("--out",)
"""The other spelling of `-o/--output` a command may also take (`epg loops`, `epg trajectory`:
the names the SLAM tools use)."""


def add_output(parser: argparse.ArgumentParser, metavar: str, required: bool = True,
               help: str | None = None, folder: bool = False, also_out: bool = False) -> None:
    """`-o/--output PATH`: where the command writes its result (a file, or a folder);
    `also_out`: `--out` spells it too."""
    parser.add_argument("-o", "--output", *(OUTPUT_ALIASES if also_out else ()), dest="output",
                        required=required, metavar=metavar,
                        type=output_folder if folder else output_path, help=help)


def add_device(parser: argparse.ArgumentParser) -> None:
    """`--device`: the torch device for the encoders (cpu, cuda, cuda:1...; default: auto)."""
    parser.add_argument("--device", default=None, help=DEVICE_HELP)


def add_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *names: str) -> None:
    """Add the flags of the settings dataclass `cls` to `parser` (or an argument group): the
    fields `names` in that order, default every field that has a flag in declaration order;
    each flag's name, type, choices, metavar, help and default come from its `setting`."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in names or [n for n, f in fields.items() if option_name(f)]:
        field = fields[name]
        option, meta = option_name(field), declared(field)
        if option is None:
            raise ValueError(f"{cls.__name__}.{name} has no flag")
        if any(a.dest == name for a in parser._actions):
            raise ValueError(f"{cls.__name__}.{name}: another flag of this command lands on '{name}'")
        options = [a for a in meta.aliases if not a.startswith("--")] + [option] + [
            a for a in meta.aliases if a.startswith("--")]
        given = {"type": meta.parse and argparse_type(meta.parse), "choices": meta.choices,
                 "metavar": meta.metavar, "nargs": meta.nargs, "const": meta.const, "action": meta.action}
        parser.add_argument(*options, dest=name, default=field_default(field), help=flag_help(field),
                            **{k: v for k, v in given.items() if v is not None})


def field_default(field: dataclasses.Field[Any]) -> Any:
    """A dataclass field's default value (its factory's product where it has one)."""
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None if field.default is dataclasses.MISSING else field.default


def settings_from_args(cls: type[T], args: argparse.Namespace, **given: Any) -> T:
    """The settings dataclass `cls` from the parsed values of its fields' flags (`given` adds
    the fields no flag carries; a nested settings field is built from its own flags); fields
    without a flag keep their declared default, even where another settings class of the same
    command has a flag of that name (`epg ros2`: the participant's `wait_s` and replay's)."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        nested = declared(f).nested
        if option_name(f) is not None and hasattr(args, f.name):
            values[f.name] = getattr(args, f.name)
        elif nested is not None and all(hasattr(args, n.name) for n in dataclasses.fields(nested)
                                        if option_name(n)):
            values[f.name] = settings_from_args(nested, args)
    return cls(**(values | given))

"""Argument types shared by the commands (parsed once, with argparse's own error messages).

Numbers follow the rules of `epg.checks` (the same the config dataclasses apply): every
numeric flag is one of `finite`, `positive`, `non_negative`, `in_range` or `count`, so 0, -1,
nan, inf and huge values are refused by argparse (exit 2) or are valid.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from epg import checks
from epg.errors import ConfigError
from epg.io.text import printable

T = TypeVar("T")


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{printable(text)}'") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got '{printable(text)}'") from None


def _typed(name: str, parse: Callable[[str], Any], check: Callable[[Any], Any]) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return check(parse(text))
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("value ", "", 1)) from None

    convert.__name__ = name  # argparse names the type in its messages
    return convert


def finite_float() -> Callable[[str], float]:
    """argparse type: any finite number."""
    return _typed("finite number", _number, lambda v: checks.finite("value", v))


def positive_float(maximum: float | None = None) -> Callable[[str], float]:
    """argparse type: a finite number > 0 (and <= maximum)."""
    return _typed("positive number", _number, lambda v: checks.positive("value", v, maximum))


def non_negative_float(maximum: float | None = None) -> Callable[[str], float]:
    """argparse type: a finite number >= 0 (and <= maximum)."""
    return _typed("non-negative number", _number, lambda v: checks.non_negative("value", v, maximum))


def float_in(low: float, high: float, low_open: bool = False,
             high_open: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number in [low, high] (open ends where asked)."""
    return _typed("number in range", _number,
                  lambda v: checks.in_range("value", v, low, high, low_open, high_open))


def count(minimum: int = 1, maximum: int = checks.HUGE_COUNT) -> Callable[[str], int]:
    """argparse type: an integer in [minimum, maximum]."""
    return _typed("integer", _integer, lambda v: checks.count("value", v, minimum, maximum))


def port_number(text: str) -> int:
    """argparse type: a TCP port, 1..65535 (0: any free port)."""
    return _typed("port", _integer, lambda v: checks.count("port", v, 0, 65535))(text)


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


NUMERIC_TYPES = ("finite number", "positive number", "non-negative number", "number in range",
                 "integer", "port", "numbers")
"""`__name__` of the argparse types above: how tests find every numeric flag."""


def float_list(n: int | tuple[int, ...]) -> Callable[[str], tuple[float, ...]]:
    """argparse type: comma-separated floats, e.g. `0,0,1` (n values, or one of the counts)."""
    counts = (n,) if isinstance(n, int) else n

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, got '{printable(text)}'") from None
        if len(values) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise argparse.ArgumentTypeError(
                f"expected {want} comma-separated numbers, got '{printable(text)}'")
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected finite numbers, got '{printable(text)}'")
        return values

    parse.__name__ = "numbers"
    parse.counts = counts  # type: ignore[attr-defined]
    return parse


def frame_range(text: str) -> slice:
    """argparse type: `A:B` (B exclusive; either may be empty) selecting frame indices."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else None
        stop = int(parts[1]) if parts[1] else None
        if any(v is not None and abs(v) > checks.HUGE_COUNT for v in (start, stop)):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a frame range A:B, got '{printable(text)}'") from None
    if start is not None and stop is not None and stop <= start:
        raise argparse.ArgumentTypeError(f"empty frame range '{text}'")
    return slice(start, stop)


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


def existing_path(text: str) -> Path:
    """argparse type: a file or folder that must exist."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: no such file or folder")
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
    """The flags that tell a reader what to take from a dataset (ROS bags: topics and frames)."""
    from epg.data.options import DEFAULT_DEPTH_TOLERANCE_S

    g = parser.add_argument_group("ROS bags (chosen automatically when the bag leaves no doubt)")
    g.add_argument("--image-topic", metavar="TOPIC", help="colour Image or CompressedImage topic")
    g.add_argument("--depth-topic", metavar="TOPIC", help="depth Image topic (16UC1 mm, 32FC1 m), or 'none'")
    g.add_argument("--camera-info-topic", metavar="TOPIC", help="CameraInfo topic of the colour camera")
    g.add_argument("--pose-topic", metavar="TOPIC",
                   help="poses from this PoseStamped/PoseWithCovarianceStamped/Odometry topic, not tf")
    g.add_argument("--pose-frame", metavar="FRAME",
                   help="frame whose pose --pose-topic gives (default: Odometry's child, else the image's)")
    g.add_argument("--fixed-frame", metavar="FRAME",
                   help="world frame of the poses (default map, else odom, else the tf root)")
    g.add_argument("--camera-frame-is-body", action="store_true",
                   help="the image frame is a body frame (x forward, z up), not an *_optical_frame")
    g.add_argument("--depth-tolerance", type=non_negative_float(60.0), default=DEFAULT_DEPTH_TOLERANCE_S,
                   metavar="S",
                   help=f"largest colour/depth stamp difference, seconds ({DEFAULT_DEPTH_TOLERANCE_S})")
    parser.add_argument("--camera", choices=["fr1", "fr2", "fr3"], default=None,
                        help="TUM RGB-D: the published freiburg1/2/3 calibration (intrinsics and "
                             "distortion), whatever the folder is called")


def reader_options(args: argparse.Namespace) -> Any:
    """The `ReaderOptions` of the flags added by `add_reader_options`."""
    from epg.data.options import ReaderOptions

    return ReaderOptions(image_topic=args.image_topic, depth_topic=args.depth_topic,
                         camera_info_topic=args.camera_info_topic, pose_topic=args.pose_topic,
                         pose_frame=args.pose_frame, fixed_frame=args.fixed_frame,
                         camera_frame_is_body=args.camera_frame_is_body,
                         depth_tolerance_s=args.depth_tolerance, camera=args.camera)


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
    parser.add_argument("--device", default=None,
                        help="torch device for the encoders (default: $EPG_DEVICE, else cuda > mps > cpu)")


def settings_from_args(cls: type[T], args: argparse.Namespace, **given: Any) -> T:
    """The settings dataclass `cls` from the parsed flags named like its fields (`given` adds
    the fields no flag carries); fields without a flag keep their declared default."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)  # type: ignore[arg-type]
              if hasattr(args, f.name)}
    return cls(**(values | given))

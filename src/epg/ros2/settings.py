"""The settings of `epg ros2` and `epg ros2 replay`, declared once: the participant and the
replay read them and the command's flags are generated from their fields (`epg.flags.setting`).
Nothing here imports Cyclone DDS, so `epg ros2 --help` is fast and works without it."""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

from epg.data.options import ReaderOptions
from epg.errors import EpgError
from epg.flags import count, non_negative_float, positive_float, setting

DEFAULT_SLOP_S = 0.02
"""Largest colour/depth stamp difference of a pair (ApproximateTime's max interval)."""
DEFAULT_WAIT_S = 1.0
"""How long a colour frame waits (wall time) for its depth and for tf to cover its stamp."""
DEFAULT_BACKLOG = 10
"""Paired frames waiting for the map (a third of a second at 30 Hz); more drop the oldest: a
slower map sees fewer frames, never older ones (the wait bounds the node-visible latency)."""


def _topic(default: str, name: str) -> Any:
    return setting(default, flag=f"--{name}-topic", metavar="TOPIC", help="({default})")


@dataclass
class OutTopics:
    """The answer topics (flags rename them)."""

    query: str = _topic("/epg/query", "query")
    goal: str = _topic("/epg/goal", "goal")
    path: str = _topic("/epg/path", "path")
    status: str = _topic("/epg/status", "status")
    pose: str = _topic("/epg/pose", "pose")
    graph: str = _topic("/epg/graph", "graph")


@dataclass
class Ros2Config:
    """What `epg ros2` runs: the map, where it lives, the bus and the topics."""

    map: str = setting(MISSING, metavar="NAME", help="the live map's name")
    live_dir: Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=Path, metavar="DIR", help="open (or create) the live map in DIR here")
    url: str | None = setting(flag="--to", metavar="URL", help="a running `epg serve --live-dir`")
    token: str | None = setting(metavar="TOKEN", help="bearer token of the server (--to)")
    domain: int | None = setting(type=count(0, 232), help="DDS domain (default ROS_DOMAIN_ID, else 0)")
    options: ReaderOptions = field(default_factory=lambda: ReaderOptions(depth_tolerance_s=DEFAULT_SLOP_S))
    """Input topics (image/depth/camera_info), fixed frame, body-frame camera and the pairing
    tolerance (`depth_tolerance_s`, the `--slop` flag)."""
    frame: str | None = setting(metavar="FRAME", help="the camera's tf frame (default: the image header's)")
    """The camera frame (default: the image header's frame_id)."""
    tf: str = setting("/tf", flag="--tf-topic", metavar="TOPIC")
    tf_static: str = setting("/tf_static", flag="--tf-static-topic", metavar="TOPIC")
    out: OutTopics = setting(factory=OutTopics, flag=False, nested=OutTopics)  # noqa: RUF009 (a field)
    backlog: int = setting(DEFAULT_BACKLOG, type=count(1, 10000),
                           help="paired frames waiting for the map; more drop the oldest ({default})")
    wait_s: float = DEFAULT_WAIT_S
    topics_timeout_s: float = 30.0
    """How long to wait for the input topics to appear before giving up."""
    locate_every_s: float = setting(2.0, flag="--locate-every", type=positive_float(3600.0), metavar="S",
                                    help="re-localize the latest frames this often ({default:g} s)")
    bundle: int = 5
    graph_every_s: float = 1.0
    create: dict[str, Any] = field(default_factory=dict)
    """Encoders etc. of a new map (`create_live_map`'s arguments)."""

    def __post_init__(self) -> None:
        if (self.live_dir is None) == (self.url is None):
            raise EpgError("give exactly one of --to URL and --live-dir DIR")
        if self.backlog < 1:
            raise EpgError(f"the backlog must hold at least 1 frame, got {self.backlog}")


@dataclass
class ReplayOptions:
    """How `epg ros2 replay` publishes a dataset."""

    rate: float = setting(1.0, type=non_negative_float(1000.0),
                          help="1 = recorded speed, 0 = as fast as it can send ({default:g})")
    """1: recorded speed; 0: as fast as it can send."""
    compressed: bool = setting(False, action="store_true", help="JPEG CompressedImage instead of rgb8")
    depth: bool = setting(True, flag="--no-depth", action="store_false")
    bad: bool = setting(False, action="store_true", help="mix in messages a node must drop")
    bad_every: int = 10
    wait_s: float = setting(20.0, flag="--wait", type=non_negative_float(3600.0), metavar="S",
                            help="wait this long for subscribers before sending ({default:g})")
    """How long to wait for a subscriber before sending the first frame."""
    hz: float | None = setting(type=positive_float(1000.0), help="publish at this rate instead")
    """Publish at this rate instead of the recorded stamps' (stamps follow it)."""
    stamp_offset_s: float = setting(0.0, flag="--stamp-offset", type=non_negative_float(), metavar="S")
    loops: int = setting(1, type=count(1, 100000), help="send the frames this many times")
    """Send the frames this many times, each loop's stamps after the last's (a robot driving
    the same rooms again)."""
    preload: bool = setting(False, action="store_true", help="decode every frame before sending")
    """Decode every frame before sending the first, so that disk and JPEG decoding do not
    hold the publisher below its rate (memory: width x height x 5 bytes per frame)."""

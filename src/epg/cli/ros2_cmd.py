"""`epg ros2 --map NAME (--to URL | --live-dir DIR)`: join a ROS 2 bus (Cyclone DDS, no ROS
installation) as a node: the robot's colour (and depth) images, CameraInfo and tf grow the live
map NAME, and questions on /epg/query are answered on /epg/goal, /epg/path and /epg/status, the
re-localized pose on /epg/pose and the graph on /epg/graph. With no topic flags it picks the
only candidates on the bus and says what it picked. Ctrl-C or SIGTERM stops it; the map keeps
every node that was visible.

`epg ros2 topics [--seconds S]`: the ROS 2 topics published on the domain, with their types,
publishers and rates.

`epg ros2 replay DATASET|BAG`: publish a recorded dataset on the bus as a robot's driver would
(colour, registered depth, CameraInfo, /tf odom -> base_link, /tf_static mount), to try `epg
ros2` without a robot; --bad mixes in messages a node must drop.

The domain is ROS_DOMAIN_ID (or --domain); CYCLONEDDS_URI configures Cyclone DDS as for any ROS 2
node (--loopback: stay on 127.0.0.1, for a robot simulated on this machine)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from dataclasses import fields
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_flags,
    add_json,
    add_quiet,
    frame_range,
    http_url,
    non_negative_float,
    positive_float,
    settings_from_args,
)
from epg.flags import flag_help
from epg.ros2.settings import DEFAULT_SLOP_S, OutTopics, ReplayOptions, Ros2Config


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "ros2",
        help="join a ROS 2 bus: robot topics in, answers out (no ROS needed)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "action",
        nargs="?",
        choices=["topics", "replay"],
        help="'topics': list what the bus publishes; 'replay': publish a dataset",
    )
    p.add_argument(
        "dataset", nargs="?", type=Path, metavar="DATASET|BAG", help="epg ros2 replay: what to publish"
    )
    p.add_argument(
        "--seconds", type=positive_float(600.0), default=3.0, help="epg ros2 topics: listen this long (3)"
    )
    add_flags(p, Ros2Config, "map")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--to", dest="url", type=http_url, metavar="URL", help=flag_help(url_field()))
    add_flags(where, Ros2Config, "live_dir")
    add_flags(p, Ros2Config, "token", "domain")
    p.add_argument(
        "--loopback", action="store_true", help="Cyclone DDS on 127.0.0.1 only (unless CYCLONEDDS_URI is set)"
    )
    _add_inputs(p)
    _add_answers(p)
    _add_new_map(p)
    _add_replay(p)
    add_json(p, "the topics (epg ros2 topics) or the final counts")
    add_quiet(p)
    return p


def _add_inputs(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("inputs (chosen automatically when the bus leaves no doubt)")
    g.add_argument("--image-topic", metavar="TOPIC", help="colour Image or CompressedImage topic")
    g.add_argument("--depth-topic", metavar="TOPIC", help="depth Image topic (16UC1 mm, 32FC1 m), or 'none'")
    g.add_argument("--camera-info-topic", metavar="TOPIC", help="CameraInfo topic of the colour camera")
    add_flags(g, Ros2Config, "frame")
    g.add_argument(
        "--fixed-frame", metavar="FRAME", help="world frame (default map, else odom, else the tf root)"
    )
    g.add_argument(
        "--camera-frame-is-body",
        action="store_true",
        help="the camera frame is a body frame (x forward, z up), not an *_optical_frame",
    )
    g.add_argument(
        "--slop",
        "--tolerance",
        dest="slop",
        type=non_negative_float(10.0),
        default=DEFAULT_SLOP_S,
        metavar="S",
        help=f"largest colour/depth stamp difference of a pair, seconds ({DEFAULT_SLOP_S})",
    )
    add_flags(g, Ros2Config, "tf", "tf_static", "backlog")


def _add_answers(p: argparse.ArgumentParser) -> None:
    o = p.add_argument_group("answers (topic names)")
    add_flags(o, OutTopics)
    add_flags(o, Ros2Config, "locate_every_s")


def _add_new_map(p: argparse.ArgumentParser) -> None:
    n = p.add_argument_group("a new map")
    n.add_argument("--semantic", metavar="NAME", help="semantic encoder (default: epg build's)")
    n.add_argument("--localization", metavar="NAME", help="localization encoder")
    n.add_argument("--vocab", type=Path, metavar="FILE", help="fitted vocabulary and PCA (epg fit-vocab)")
    n.add_argument("--environment", metavar="NAME", help="environment preset (default indoor)")


def _add_replay(p: argparse.ArgumentParser) -> None:
    r = p.add_argument_group("epg ros2 replay")
    add_flags(r, ReplayOptions, "rate", "hz")
    r.add_argument("--frames", type=frame_range, metavar="A:B", help="a range of the posed frames")
    add_flags(r, ReplayOptions, "loops", "compressed", "depth", "bad", "preload", "wait_s", "stamp_offset_s")


def run(args: argparse.Namespace) -> int:
    from epg.errors import EpgError
    from epg.ros2.bus import loopback_config

    if args.loopback and not os.environ.get("CYCLONEDDS_URI"):
        os.environ["CYCLONEDDS_URI"] = loopback_config()
    if args.action == "topics":
        return _topics(args)
    if args.action == "replay":
        return _replay(args)
    if not args.map or (args.url is None and args.live_dir is None):
        raise EpgError("epg ros2 needs --map NAME and one of --to URL or --live-dir DIR")
    return _participate(args)


def _replay(args: argparse.Namespace) -> int:
    from epg.errors import EpgError
    from epg.ros2.replay import replay

    if args.dataset is None:
        raise EpgError("epg ros2 replay needs a DATASET or BAG")
    options = settings_from_args(ReplayOptions, args)
    sent = replay(
        args.dataset,
        args.domain,
        options,
        args.frames,
        log=None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True)),
    )
    print(sent, flush=True)
    return 0


def _topics(args: argparse.Namespace) -> int:
    from epg.ros2.bus import list_topics

    seen = list_topics(args.domain, args.seconds)
    if args.json:
        print(json.dumps([s.to_json() for s in seen], indent=2))
        return 0
    if not seen:
        print(f"no ROS 2 topics published within {args.seconds:g} s", file=sys.stderr)
    for s in seen:
        rate = f"{s.rate_hz:g} Hz" if s.rate_hz is not None else "-"
        print(f"{s.topic}  {s.type}  publishers {s.publishers}  {rate}")
    return 0


def url_field() -> Any:
    """`Ros2Config.url`: its flag (`--to`) is in a group with `--live-dir` and takes http_url."""
    return next(f for f in fields(Ros2Config) if f.name == "url")


def config_of(args: argparse.Namespace) -> Ros2Config:
    """The `Ros2Config` of the flags."""
    from epg.data.options import ReaderOptions

    options = ReaderOptions(image_topic=args.image_topic, depth_topic=args.depth_topic,
                            camera_info_topic=args.camera_info_topic, fixed_frame=args.fixed_frame,
                            camera_frame_is_body=args.camera_frame_is_body, depth_tolerance_s=args.slop)
    new_map = {"semantic": args.semantic, "localization": args.localization, "vocab": args.vocab,
               "environment": args.environment}
    return settings_from_args(Ros2Config, args, options=options,
                              create={k: v for k, v in new_map.items() if v is not None})


def _participate(args: argparse.Namespace) -> int:
    from epg.cli.main import finish_on_terminate
    from epg.ros2.participant import Participant

    def log(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    participant = Participant(config_of(args), log)
    stop = threading.Event()
    with finish_on_terminate("closing the live map"):
        try:
            bus = participant.start(stop)
            while bus.is_alive():  # Ctrl-C and SIGTERM land here, never inside a DDS call
                bus.join(0.2)
            if participant.failure is not None:
                raise participant.failure
        finally:
            stop.set()
            participant.join()
            summary = participant.summary()
            counts = participant.counters.to_json() | {"dropped": participant.drops.to_json()}
            participant.close()
            print(json.dumps(counts) if args.json else summary, file=sys.stdout if args.json else sys.stderr,
                  flush=True)
    return 0

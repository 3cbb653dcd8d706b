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
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_json,
    add_quiet,
    count,
    frame_range,
    http_url,
    non_negative_float,
    positive_float,
)

DEFAULT_SLOP_S = 0.02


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
    p.add_argument("--map", metavar="NAME", help="the live map's name")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--to", type=http_url, metavar="URL", help="a running `epg serve --live-dir`")
    where.add_argument(
        "--live-dir", type=Path, metavar="DIR", help="open (or create) the live map in DIR here"
    )
    p.add_argument("--token", metavar="TOKEN", help="bearer token of the server (--to)")
    p.add_argument(
        "--domain", type=count(0, 232), default=None, help="DDS domain (default ROS_DOMAIN_ID, else 0)"
    )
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
    g.add_argument("--frame", metavar="FRAME", help="the camera's tf frame (default: the image header's)")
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
    g.add_argument("--tf-topic", default="/tf", metavar="TOPIC")
    g.add_argument("--tf-static-topic", default="/tf_static", metavar="TOPIC")
    g.add_argument(
        "--backlog",
        type=count(1, 10000),
        default=10,
        help="paired frames waiting for the map; more drop the oldest (10)",
    )


def _add_answers(p: argparse.ArgumentParser) -> None:
    o = p.add_argument_group("answers (topic names)")
    for name, default in (
        ("query", "/epg/query"),
        ("goal", "/epg/goal"),
        ("path", "/epg/path"),
        ("status", "/epg/status"),
        ("pose", "/epg/pose"),
        ("graph", "/epg/graph"),
    ):
        o.add_argument(f"--{name}-topic", default=default, metavar="TOPIC", help=f"({default})")
    o.add_argument(
        "--locate-every",
        type=positive_float(3600.0),
        default=2.0,
        metavar="S",
        help="re-localize the latest frames this often (2 s)",
    )


def _add_new_map(p: argparse.ArgumentParser) -> None:
    n = p.add_argument_group("a new map")
    n.add_argument("--semantic", metavar="NAME", help="semantic encoder (default: epg build's)")
    n.add_argument("--localization", metavar="NAME", help="localization encoder")
    n.add_argument("--vocab", type=Path, metavar="FILE", help="fitted vocabulary and PCA (epg fit-vocab)")
    n.add_argument("--environment", metavar="NAME", help="environment preset (default indoor)")


def _add_replay(p: argparse.ArgumentParser) -> None:
    r = p.add_argument_group("epg ros2 replay")
    r.add_argument(
        "--rate",
        type=non_negative_float(1000.0),
        default=1.0,
        help="1 = recorded speed, 0 = as fast as it can send (1)",
    )
    r.add_argument("--hz", type=positive_float(1000.0), default=None, help="publish at this rate instead")
    r.add_argument("--frames", type=frame_range, metavar="A:B", help="a range of the posed frames")
    r.add_argument("--loops", type=count(1, 100000), default=1, help="send the frames this many times")
    r.add_argument("--compressed", action="store_true", help="JPEG CompressedImage instead of rgb8")
    r.add_argument("--no-depth", action="store_true")
    r.add_argument("--bad", action="store_true", help="mix in messages a node must drop")
    r.add_argument("--preload", action="store_true", help="decode every frame before sending")
    r.add_argument(
        "--wait",
        type=non_negative_float(3600.0),
        default=20.0,
        metavar="S",
        help="wait this long for subscribers before sending (20)",
    )
    r.add_argument("--stamp-offset", type=non_negative_float(), default=0.0, metavar="S")


def run(args: argparse.Namespace) -> int:
    from epg.errors import EpgError
    from epg.ros2.bus import loopback_config

    if args.loopback and not os.environ.get("CYCLONEDDS_URI"):
        os.environ["CYCLONEDDS_URI"] = loopback_config()
    if args.action == "topics":
        return _topics(args)
    if args.action == "replay":
        return _replay(args)
    if not args.map or (args.to is None and args.live_dir is None):
        raise EpgError("epg ros2 needs --map NAME and one of --to URL or --live-dir DIR")
    return _participate(args)


def _replay(args: argparse.Namespace) -> int:
    from epg.errors import EpgError
    from epg.ros2.replay import ReplayOptions, replay

    if args.dataset is None:
        raise EpgError("epg ros2 replay needs a DATASET or BAG")
    options = ReplayOptions(
        args.rate,
        args.compressed,
        not args.no_depth,
        args.bad,
        wait_s=args.wait,
        hz=args.hz,
        stamp_offset_s=args.stamp_offset,
        loops=args.loops,
        preload=args.preload,
    )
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


def config_of(args: argparse.Namespace) -> Any:
    """The `Ros2Config` of the flags."""
    from epg.data.options import ReaderOptions
    from epg.ros2.participant import OutTopics, Ros2Config

    options = ReaderOptions(
        image_topic=args.image_topic,
        depth_topic=args.depth_topic,
        camera_info_topic=args.camera_info_topic,
        fixed_frame=args.fixed_frame,
        camera_frame_is_body=args.camera_frame_is_body,
        depth_tolerance_s=args.slop,
    )
    out = OutTopics(
        args.query_topic,
        args.goal_topic,
        args.path_topic,
        args.status_topic,
        args.pose_topic,
        args.graph_topic,
    )
    create = {
        k: v
        for k, v in {
            "semantic": args.semantic,
            "localization": args.localization,
            "vocab": args.vocab,
            "environment": args.environment,
        }.items()
        if v is not None
    }
    return Ros2Config(
        args.map,
        args.live_dir,
        args.to,
        args.token,
        args.domain,
        options,
        args.frame,
        args.tf_topic,
        args.tf_static_topic,
        out,
        args.backlog,
        locate_every_s=args.locate_every,
        create=create,
    )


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

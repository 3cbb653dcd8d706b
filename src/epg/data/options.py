"""What a user may tell a reader about a dataset beyond its path (CLI flags, protocol files);
the flags are declared on the fields (`epg.flags.setting`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from epg.errors import DatasetError
from epg.flags import non_negative_float, setting

DEFAULT_DEPTH_TOLERANCE_S = 0.02
TUM_OPTIONS = frozenset({"camera"})
"""The settings the TUM reader takes; the others are a ROS bag's."""


@dataclass(frozen=True)
class ReaderOptions:
    """Reader settings; today they pick what a ROS bag reader takes from the bag.

    Unset topics are chosen by the reader when the bag leaves no doubt; `depth_topic="none"`
    builds without depth. Readers that take no options refuse non-default ones, so a flag is
    never ignored silently.
    """

    image_topic: str | None = setting(metavar="TOPIC", help="colour Image or CompressedImage topic")
    depth_topic: str | None = setting(metavar="TOPIC",
                                      help="depth Image topic (16UC1 mm, 32FC1 m), or 'none'")
    camera_info_topic: str | None = setting(metavar="TOPIC", help="CameraInfo topic of the colour camera")
    pose_topic: str | None = setting(
        metavar="TOPIC", help="poses from this PoseStamped/PoseWithCovarianceStamped/Odometry topic, not tf")
    """Poses from this PoseStamped / PoseWithCovarianceStamped / Odometry topic instead of tf."""
    pose_frame: str | None = setting(
        metavar="FRAME",
        help="frame whose pose --pose-topic gives (default: Odometry's child, else the image's)")
    """The frame whose pose `pose_topic` gives (default: Odometry's child frame, else the image
    frame); tf supplies the extrinsic from it to the image frame."""
    fixed_frame: str | None = setting(
        metavar="FRAME", help="world frame of the poses (default map, else odom, else the tf root)")
    """World frame of the poses (default `map`, else `odom`, else the root of the image's tree)."""
    camera_frame_is_body: bool = setting(
        False, action="store_true",
        help="the image frame is a body frame (x forward, z up), not an *_optical_frame")
    """The image frame is a REP-103 body frame (x forward, z up): rotate it to optical axes."""
    depth_tolerance_s: float = setting(
        DEFAULT_DEPTH_TOLERANCE_S, flag="--depth-tolerance", type=non_negative_float(60.0), metavar="S",
        help="largest colour/depth stamp difference, seconds ({default})")
    """Largest header-stamp difference between a colour frame and its depth image."""
    camera: str | None = setting(choices=["fr1", "fr2", "fr3"],
                                 help="TUM RGB-D: the published freiburg1/2/3 calibration (intrinsics and "
                                      "distortion), whatever the folder is called")
    """TUM RGB-D: the published calibration to use (`fr1`, `fr2`, `fr3`), whatever the folder
    is called."""

    def __post_init__(self) -> None:
        if not (isinstance(self.depth_tolerance_s, (int, float)) and 0 <= self.depth_tolerance_s < math.inf):
            raise DatasetError(f"depth tolerance must be a finite number >= 0 s, "
                               f"got {self.depth_tolerance_s}")

    def changed_for(self, names: frozenset[str]) -> list[str]:
        """The changed settings a reader that takes `names` cannot use."""
        return [n for n in self.changed() if n not in names]

    def changed(self) -> list[str]:
        """Names of the settings that differ from the defaults."""
        default = ReaderOptions()
        return [f.name for f in fields(self) if getattr(self, f.name) != getattr(default, f.name)]

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, where: str | None = None) -> ReaderOptions:
        """Options from a JSON object (a protocol file's `options`); unknown keys are refused."""
        if not d:
            return cls()
        if not isinstance(d, dict):
            raise DatasetError(f"reader options must be a JSON object, got {d!r}", where)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise DatasetError(f"unknown reader option(s) {', '.join(unknown)}; known: "
                               + ", ".join(sorted(known)), where)
        return replace(cls(), **d)

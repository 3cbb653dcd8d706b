"""The QoS a ROS 2 node offers and asks for (rclcpp's profiles), as Cyclone DDS policies.

- sensor streams (images, camera_info, /tf): best effort, keep last, volatile: a best-effort
  reader matches both best-effort and reliable publishers, and never stalls a camera driver;
- /tf_static: reliable + transient local, so a late joiner gets the static links a
  publisher sent once at start-up (tf2's static listener profile);
- commands and answers (/epg/query, /epg/goal, /epg/path, /epg/status, /epg/pose): reliable,
  keep last 10, volatile (rclcpp's default);
- /epg/graph: reliable + transient local, keep last 1: RViz or Foxglove started later still
  draws the latest graph (a volatile reader matches a transient-local writer).
"""

from __future__ import annotations

from cyclonedds.qos import Policy, Qos
from cyclonedds.util import duration

SENSOR_DEPTH = 5
"""Samples a sensor reader keeps between takes (rclcpp's sensor-data profile)."""


def sensor_qos(depth: int = SENSOR_DEPTH) -> Qos:
    return Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(depth))


def static_qos(depth: int = 100) -> Qos:
    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.Durability.TransientLocal,
        Policy.History.KeepLast(depth),
    )


def default_qos(depth: int = 10) -> Qos:
    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.Durability.Volatile,
        Policy.History.KeepLast(depth),
    )


def latched_qos() -> Qos:
    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.Durability.TransientLocal,
        Policy.History.KeepLast(1),
    )

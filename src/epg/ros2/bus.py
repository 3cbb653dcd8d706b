"""One DDS participant on a ROS 2 domain: topics by their ROS names, readers, writers, and
what the bus holds (builtin-topic discovery, `epg ros2 topics`).

ROS 2 conventions: topic `/x/y` is DDS topic `rt/x/y`; the domain is `ROS_DOMAIN_ID` (0 when
unset) unless given. `loopback_config()` is a Cyclone configuration that stays on 127.0.0.1
(interface lo, no multicast, localhost as the unicast peer): what tests and benchmarks pin
through CYCLONEDDS_URI, together with a domain of their own.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

from epg.errors import EpgError
from epg.ros2.messages import ros_type_name

MAX_DOMAIN = 232
"""The largest domain id ROS 2 allows (RTPS port arithmetic)."""


def loopback_config() -> str:
    """A Cyclone DDS configuration (CYCLONEDDS_URI text) confined to the loopback interface."""
    return (
        '<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface name="lo"/>'
        "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery>"
        "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>"
        '<Peers><Peer Address="localhost"/></Peers></Discovery></Domain></CycloneDDS>'
    )


def domain_id(domain: int | None = None) -> int:
    """`domain`, else ROS_DOMAIN_ID, else 0; refused outside 0..232."""
    if domain is None:
        text = os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"
        try:
            domain = int(text)
        except ValueError:
            raise EpgError(f"ROS_DOMAIN_ID '{text}' is not a number") from None
    if not 0 <= domain <= MAX_DOMAIN:
        raise EpgError(f"domain id {domain} is outside 0..{MAX_DOMAIN}")
    return domain


def dds_topic(name: str) -> str:
    """`/camera/image_raw` -> `rt/camera/image_raw` (the ROS 2 topic-name mangling)."""
    clean = name.strip()
    if not clean or any(c.isspace() for c in clean):
        raise EpgError(f"'{name}' is not a ROS topic name")
    return "rt/" + clean.lstrip("/")


def ros_topic(dds_name: str) -> str | None:
    """`rt/x` -> `/x`; None for DDS topics that are not ROS topics (services, discovery)."""
    return "/" + dds_name[3:] if dds_name.startswith("rt/") else None


class Bus:
    """A DomainParticipant with typed readers and writers named by ROS topic."""

    def __init__(self, domain: int | None = None) -> None:
        from cyclonedds.domain import DomainParticipant

        self.domain = domain_id(domain)
        try:
            self.participant: Any = DomainParticipant(self.domain)
        except Exception as exc:  # the C library refuses a bad CYCLONEDDS_URI or domain
            raise EpgError(f"cannot join DDS domain {self.domain}: {exc}") from None
        self._topics: dict[str, Any] = {}
        self._readers: dict[tuple[str, type], Any] = {}

    def topic(self, name: str, kind: type) -> Any:
        from cyclonedds.topic import Topic

        key = dds_topic(name)
        if key not in self._topics:
            self._topics[key] = Topic(self.participant, key, kind)
        return self._topics[key]

    def reader(self, name: str, kind: type, qos: Any) -> Any:
        """A reader of `name` (one per topic and type: asking again gives the same reader, so
        a reader made while choosing topics keeps its match and its samples)."""
        from cyclonedds.sub import DataReader

        key = (dds_topic(name), kind)
        if key not in self._readers:
            self._readers[key] = DataReader(self.participant, self.topic(name, kind), qos=qos)
        return self._readers[key]

    def writer(self, name: str, kind: type, qos: Any) -> Any:
        from cyclonedds.pub import DataWriter

        return DataWriter(self.participant, self.topic(name, kind), qos=qos)

    def close(self) -> None:
        """Leave the domain (every reader and writer of this participant goes with it)."""
        participant, self.participant = self.participant, None
        self._topics.clear()
        self._readers.clear()
        if participant is not None:
            del participant


@dataclass
class TopicSeen:
    """A ROS topic on the bus: its type, its publishers and (when sampled) its rate."""

    topic: str
    type: str
    publishers: int
    rate_hz: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "topic": self.topic,
            "type": self.type,
            "publishers": self.publishers,
            "rate_hz": self.rate_hz,
        }


def publications(bus: Bus, seconds: float) -> dict[str, TopicSeen]:
    """ROS topics with at least one publisher, from the DCPSPublication builtin topic read for
    `seconds` (discovery takes a moment on a fresh participant)."""
    from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

    reader = BuiltinDataReader(bus.participant, BuiltinTopicDcpsPublication)
    writers: dict[str, set[Any]] = defaultdict(set)
    types: dict[str, str] = {}
    deadline = time.monotonic() + max(seconds, 0.0)
    while True:
        for sample in reader.take(N=256):
            topic = ros_topic(str(getattr(sample, "topic_name", "")))
            if topic is None:
                continue
            writers[topic].add(sample.key)
            types[topic] = ros_type_name(str(sample.type_name))
        if time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    return {t: TopicSeen(t, types[t], len(writers[t])) for t in sorted(writers)}


def topic_rates(bus: Bus, seen: dict[str, TopicSeen], seconds: float) -> None:
    """Fill `rate_hz` of every topic whose type epg declares, from the source timestamps of the
    samples one best-effort reader per topic receives over `seconds` (nothing is deserialized)."""
    from cyclonedds._clayer import ddspy_take
    from cyclonedds.core import InstanceState, SampleState, ViewState

    from epg.ros2.messages import ROS_TYPES
    from epg.ros2.qos import sensor_qos

    known = {t: ROS_TYPES[s.type] for t, s in seen.items() if s.type in ROS_TYPES}
    readers = {t: bus.reader(t, kind, sensor_qos(64)) for t, kind in known.items()}
    stamps: dict[str, list[int]] = defaultdict(list)
    mask = SampleState.Any | ViewState.Any | InstanceState.Any
    deadline = time.monotonic() + max(seconds, 0.0)
    while time.monotonic() < deadline:
        for topic, reader in readers.items():
            got = ddspy_take(reader._ref, mask, 64)
            if not isinstance(got, int):
                stamps[topic] += [int(info.source_timestamp) for _, info in got if info.valid_data]
        time.sleep(0.01)
    for topic, times in stamps.items():
        span = (max(times) - min(times)) * 1e-9 if times else 0.0
        if len(times) > 1 and span > 0:
            seen[topic].rate_hz = round((len(times) - 1) / span, 2)


def list_topics(domain: int | None = None, seconds: float = 2.0) -> list[TopicSeen]:
    """What `epg ros2 topics` prints: every ROS topic published on the domain, its type, its
    publishers and its rate (half of `seconds` discovers, the other half counts)."""
    bus = Bus(domain)
    try:
        seen = publications(bus, seconds / 2)
        topic_rates(bus, seen, seconds / 2)
        return list(seen.values())
    finally:
        bus.close()


def take(reader: Any, kind: Any, n: int = 32) -> tuple[list[Any], list[str]]:
    """Up to `n` samples of `reader`, each deserialized on its own: (messages, why each sample
    that does not deserialize was refused). Instance-state notices (a writer that left) are
    skipped. One bad sample never costs the others."""
    from cyclonedds._clayer import ddspy_take
    from cyclonedds.core import InstanceState, SampleState, ViewState

    got = ddspy_take(reader._ref, SampleState.Any | ViewState.Any | InstanceState.Any, n)
    if isinstance(got, int):
        return [], [f"take failed (DDS return code {got})"]
    out, bad = [], []
    for data, info in got:
        if not info.valid_data:
            continue
        try:
            out.append(kind.deserialize(data))
        except Exception as exc:
            bad.append(f"does not deserialize as {kind.__name__} ({type(exc).__name__})")
    return out, bad

"""The answer of every task, declared once (docs/design.md section 13).

`epg query/ask/navigate/locate/info --json` print these dictionaries and `epg serve` sends the
same ones: its routes name these types as their response models (FastAPI reads TypedDicts through
pydantic, so /openapi.json and docs/api.md are generated from here, field docstrings included).
There is no second copy to keep in step. A key that may be left out is `NotRequired`; a key
that is always there but may be null is `X | None`. Key order is the order the task writes.
"""

from __future__ import annotations

from typing import Any

from typing_extensions import NotRequired, TypedDict

STRICT = {"use_attribute_docstrings": True, "extra": "forbid"}
"""Pydantic's view of an answer: its documented keys and nothing else (a key a task writes but
this module does not declare fails the server's response check and tests/test_serve.py)."""


class Hit(TypedDict):
    """A ranked node: a pose that was really visited, its score and its image's frame path."""

    node: int
    score: float
    position: list[float]
    yaw_deg: float
    pitch_deg: float
    frame: str
    image: NotRequired[str | None]
    """Where the frame is on the server: dataset root / frame, or `BAG#TOPIC@STAMP` for a bag
    (`GET /api/maps/NAME/nodes/N/image` serves it, or the map's stored thumbnail)."""
    relevance: NotRequired[float]
    """Text queries: relevance in [0, 1]; found when >= the threshold."""


class VerdictFields(TypedDict, total=False):
    """The map's verdict on an estimate or an image: act on it only when `verdict` is known."""

    known: bool | None
    """A place the map has seen (null: undetermined)."""
    verdict: str
    """known, unknown or undetermined."""
    verdict_reason: str
    known_statistic: float
    known_threshold: float | None
    known_rule: str
    known_calibration: str
    """`stored` (the map's profile) or `recalibrated` (a request changed a profile setting)."""


class QueryResults(TypedDict):
    """A query, its kind and its ranked hits; for a text, whether the map holds it."""

    query: str
    kind: str
    modality: str
    results: list[Hit]
    found: NotRequired[bool | None]
    """Text queries: whether the map holds what the text names (best relevance >= threshold)."""
    best_relevance: NotRequired[float | None]
    threshold: NotRequired[float | None]
    reason: NotRequired[str]
    """Why the text was not searched (the semantic encoder reads English only)."""


class QueryAnswer(QueryResults, VerdictFields):
    """What `epg query --json` prints; the verdict keys for image queries on localization."""


class Group(TypedDict):
    """Results that see the same place; the representative is the best of them."""

    representative: Hit
    members: list[int]
    best_score: float


class AskAnswer(TypedDict):
    """What `epg ask --json` prints: ambiguous when several groups see different places."""

    query: str
    found: bool
    """False: the map does not hold it (no groups; "I did not find ...")."""
    best_relevance: NotRequired[float | None]
    threshold: NotRequired[float | None]
    ambiguous: bool
    overlap: str
    groups: list[Group]
    reason: NotRequired[str]
    """Why the text was not searched (the semantic encoder reads English only)."""
    sentence: str


class Waypoint(TypedDict):
    """A node of the route; the first waypoint is the start (node null)."""

    node: int | None
    position: list[float]
    yaw_deg: float | None


class NavigateAnswer(TypedDict):
    """What `epg navigate --json` prints; `alternative` only when the goal is unreachable."""

    query: str
    found: bool
    """Whether the map holds what the goal names; when false there is no route (unless anyway)."""
    best_relevance: NotRequired[float | None]
    threshold: NotRequired[float | None]
    anyway: NotRequired[bool]
    reason: NotRequired[str]
    """Why the goal text was not searched (e.g. not English)."""
    goal: Hit | None
    """The goal node, or (not found) the best match; null when nothing was searched."""
    reachable: bool
    start: NotRequired[dict[str, Any] | None]
    """position, yaw_deg, nearest_node and leg_m (the straight leg to the graph)."""
    start_node: int
    waypoints: list[Waypoint]
    length_m: float | None
    """The whole route: start leg plus graph path."""
    graph_length_m: NotRequired[float | None]
    warning: NotRequired[str | None]
    """Set when the goal was not found, or the start is farther than a cell from the graph."""
    alternative: NotRequired[Hit | None]


class LocatedPose(TypedDict):
    """An estimate: its method and confidence, the node it came from, and the pose (T_world_cam).
    A map without nodes yet has no estimate: node -1, no pose, verdict unknown with the reason."""

    method: str
    confidence: float
    """Share in [0, 1] of the rank-weighted candidate votes that agree (every method)."""
    confidence_scale: NotRequired[str]
    raw_score: NotRequired[float]
    raw_score_kind: NotRequired[str]
    appearance: NotRequired[float]
    """Top cosine of the image, or the median of the bundle frames' top cosines."""
    consistency: NotRequired[float | None]
    """Bundles: the frames' mean best cosine with the map's nodes where the estimate puts them
    (the verdict's second test); None for an image."""
    node: int
    refined: bool
    position: NotRequired[list[float]]
    pose: NotRequired[list[list[float]]]
    yaw_deg: NotRequired[float]
    pitch_deg: NotRequired[float]


class LocateAnswer(LocatedPose, VerdictFields):
    """What `epg locate --json` prints: the estimate, its verdict, the profile it was made under,
    and the method's facts (alternatives for one image; frame, modes for a bundle). On a map
    without nodes yet (a new live map): node -1, no pose, verdict unknown with the reason."""

    reloc_profile: NotRequired[dict[str, Any]]
    """The re-localization settings used: the map's profile (`epg info`), with any override."""
    alternatives: NotRequired[int]
    frame: NotRequired[str]
    modes: NotRequired[int]
    method_note: NotRequired[str]
    """Why the default method was chosen when depth was given but not used."""
    refined_candidates: NotRequired[int]
    views: NotRequired[dict[str, Any]]
    """A bundle whose frames' consistency fell short: how the map's node images judged its estimate
    (`epg.tasks.align_views.bundle_views`: pairs, agreeing and confirmed frames, accepted, reason);
    `pose_from` is `node images` when they made it known and set its pose."""
    error_m: NotRequired[float]
    error_deg: NotRequired[float]


class FrameAckAnswer(TypedDict):
    """What the cell sampler did with a frame (`epg.tasks.live.FrameAck`)."""

    seq: int
    action: str
    """new_cell, visit_extended, revisit (may replace the cell's node) or revisit_ignored."""
    visit_ended: bool
    kept: bool


class LiveStatus(TypedDict):
    """A live map's ingest: queue depth and lag (`LiveMap.status()`)."""

    session: int
    frames: int
    """Frames accepted in this session."""
    nodes: int
    """Nodes searchable now."""
    queue_depth: int
    """Nodes waiting for their encoders; at `queue_limit` frames are refused with 429."""
    queue_limit: int
    lag_s: float
    """Seconds the oldest waiting node has waited since its visit ended."""
    encoded: int
    durable_seq: int
    """Frames up to this seq survive a crash (their records, and the pixels of any that may
    become a node, are fsynced); a kept frame's pixels wait up to 1 s for a better one."""
    journal_bytes: int
    durable_bytes: int
    """Journal bytes on disk (fsynced); equal to journal_bytes under the batch policy."""
    fsync: str
    visible_p50_s: float | None
    visible_p95_s: float | None
    """Node-visible latency (visit end to searchable) over the last 2000 nodes."""
    error: str | None


class FramesAnswer(TypedDict):
    """POST /api/maps/NAME/frames: one answer per frame, in order, and the map's status. A batch
    is all or nothing: an answer acknowledges every frame sent, and an error (4xx, 429) means
    none of the batch was taken."""

    map: str
    acks: list[FrameAckAnswer]
    """Exactly one per frame of the batch, in the order sent."""
    live: LiveStatus


class Correction(TypedDict):
    """What a corrected trajectory did to a map (`epg.mapping.correct.CorrectionReport`, stored
    in the map's `build.corrected`)."""

    approximate: bool
    """True when the nodes moved with their frames (the map's frames were not at hand to
    re-run the grid on: always for a live map, which keeps only its nodes' pixels)."""
    trajectory: str
    nodes_before: int
    nodes_after: int
    reencoded_frames: int
    """Frames encoded now (re-run grid: frames that became nodes only)."""
    reused_frames: int
    held_out_encoded: int
    not_covered: int
    """Frames or nodes whose stamps the trajectory does not cover (kept where they were, or
    left out when the grid is re-run)."""
    merged_nodes: int
    """Nodes dropped because another took their new cell."""
    dropped_extras: list[str]


class TrajectoryAnswer(TypedDict):
    """PUT /api/maps/NAME/trajectory: what the correction did, and the live map's status."""

    map: str
    corrected: Correction
    live: LiveStatus


class MapInfo(TypedDict):
    """What `epg info --json` prints (more keys may follow: the summary grows with the format)."""

    nodes: int
    frames_seen: int
    frames_encoded: int
    encoded_fraction: float
    node_table_bytes: int
    edge_bytes: int
    model_state_bytes: int
    extras_bytes: int
    edges: dict[str, int]
    grid: dict[str, Any]
    encoders: dict[str, dict[str, Any]]
    sequences: list[dict[str, Any]]
    build: dict[str, Any]
    extras: dict[str, list[int]]
    codecs: dict[str, dict[str, Any]]
    """Modality -> codec record of product-quantised embeddings (empty for fp16 maps)."""
    software: str
    file: str
    file_bytes: int
    reloc_profile: dict[str, Any]
    """The map's re-localization profile and where it came from (`source`)."""
    verdict: dict[str, Any] | None
    """The stored known/unknown thresholds (null: calibrated when first asked)."""
    node_list: NotRequired[list[NodeListEntry]]
    """`epg info --nodes --json`: every node."""
    live: NotRequired[LiveStatus]
    """A live map's ingest status (absent for a map served from a file)."""


class NodeListEntry(TypedDict):
    """A node as `epg info --nodes` lists it."""

    node: int
    position: list[float]
    yaw_deg: float
    pitch_deg: float
    timestamp: float
    sequence: str | int
    frame: str
    """The frame's path in its dataset (`TOPIC@SEC.NANOSEC` for a bag)."""


class NodeEntry(NodeListEntry):
    """A node with its top-down coordinates, for drawing the map."""

    plan: list[float]
    """Top-down coordinates (metres) on the map's horizontal plane."""
    plan_direction: list[float]
    """The viewing direction projected on that plane."""


class EdgeEntry(TypedDict):
    a: int
    b: int
    kind: str
    length_m: float


class NodesAnswer(TypedDict):
    nodes: list[NodeEntry]
    edges: list[EdgeEntry]
    """The edges between the listed nodes (none when `sampled`)."""
    up: list[float]
    total: int
    """Nodes in the map, or in the box asked for."""
    stride: int
    """1: every one of them is listed; k: every k-th in node order (more than the answer's limit)."""
    sampled: bool
    """`stride` > 1: an even sample of the nodes, without edges (ask for a box for the detail)."""


class FloorPlanAnswer(TypedDict):
    """The map's scene cloud seen from above: light cells are seen floor, darker ones obstacles
    (darker is taller, up to 2 m above the floor), transparent ones unseen."""

    available: bool
    """False for a map without a scene cloud (the other fields are then empty)."""
    x0: float
    """Plan x of the raster's left edge, metres (the nodes' `plan` coordinates)."""
    y0: float
    """Plan y of its bottom edge, metres."""
    cell: float
    """Metres per raster cell."""
    width: int
    height: int
    points: int
    """Scene cloud points drawn."""
    image: str
    """A PNG data URI; row 0 is the largest plan y."""


class ChangeEntry(TypedDict):
    """A node a later session changed (`change`: changed, its view replaced) or added (new)."""

    node: int
    change: str
    stamp: float
    position: list[float]
    first_seen: float
    last_seen: float
    confirmations: int
    frame: str


class ChangesAnswer(TypedDict):
    """What `epg changes MAP --since STAMP --json` prints."""

    since: float
    count: int
    changes: list[ChangeEntry]


ANSWERS: tuple[type, ...] = (Hit, VerdictFields, QueryResults, QueryAnswer, Group, AskAnswer, Waypoint,
                             NavigateAnswer, LocatedPose, LocateAnswer, MapInfo, NodeListEntry, NodeEntry,
                             EdgeEntry, NodesAnswer, FloorPlanAnswer, ChangeEntry, ChangesAnswer,
                             FrameAckAnswer, LiveStatus, FramesAnswer, Correction, TrajectoryAnswer)
for _answer in ANSWERS:
    _answer.__pydantic_config__ = dict(STRICT, extra="allow") if _answer is MapInfo else STRICT  # type: ignore[attr-defined]


class LoopEntry(TypedDict):
    """One candidate loop closure and its evidence (`epg loops --report`)."""

    earlier: int
    later: int
    travelled_m: float
    appearance: float
    appearance_margin: float | None
    across: bool
    """Between two sequences of a merged map."""
    accepted: bool
    reason: str | None
    """Why it was rejected (None when accepted)."""
    fitness: float | None
    rmse_m: float | None
    relative: list[list[float]] | None
    """Measured T_earlier^-1 T_later."""
    correction_m: float | None
    correction_deg: float | None
    moved_m: float | None
    turned_deg: float | None
    residual_m: float | None
    residual_deg: float | None


class LoopsAnswer(TypedDict):
    """The loops a map's own embeddings and depth close (GET /api/maps/NAME/loops: found, not applied)."""

    candidates: int
    accepted: int
    message: str
    max_moved_m: float
    mean_moved_m: float
    loops: list[LoopEntry]


for _answer in (LoopEntry, LoopsAnswer):
    _answer.__pydantic_config__ = STRICT  # type: ignore[union-attr]

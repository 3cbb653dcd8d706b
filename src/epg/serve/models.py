"""Typed requests and answers of the HTTP API (they are what /openapi.json and /docs show).

The answers are the dictionaries of `epg.tasks.answers` (what the CLI's `--json` prints);
these models describe and check them, field for field and in the same order, and routes
serialise them with `response_model_exclude_unset` so that keys a CLI answer leaves out
(e.g. `alternative` on a reachable route) stay out here too.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictInt

MAX_K = 100
MAX_TEXT = 500
MAX_COORDINATE_M = 1e6
"""Largest |coordinate| (metres) a request may give: beyond it a position is a mistake, and
squares of 1e308 overflow."""


def has_words(text: str) -> str:
    """`text` if it has a visible character (not only spaces, NULs or control characters)."""
    if not any(ch.isprintable() and not ch.isspace() for ch in text):
        raise ValueError("the text has no words (only spaces or control characters)")
    return text


Words = Annotated[str, Field(min_length=1, max_length=MAX_TEXT), AfterValidator(has_words)]
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]


class ErrorAnswer(BaseModel):
    """Every 4xx: one line saying what was wrong."""

    error: str


class Hit(BaseModel):
    """A ranked node: a pose that was really visited, its score and its image's frame path."""

    node: int
    score: float
    position: list[float]
    yaw_deg: float
    pitch_deg: float
    frame: str
    image: str | None = None
    """The image's path on the server (dataset root / frame)."""
    relevance: float | None = None
    """Text queries: relevance in [0, 1]; found when >= the threshold."""


class MapEntry(BaseModel):
    name: str
    nodes: int
    file: str
    encoders: dict[str, str]
    """Modality -> encoder name."""
    scene_cloud: bool
    file_bytes: int
    """The size of the file as it was loaded."""
    loaded_at: str
    """When the map was loaded (ISO 8601, UTC)."""
    stale: bool
    """The file changed since it was loaded; answers still come from the loaded map (POST
    /api/maps/NAME/reload or SIGHUP loads the new file)."""
    changed: list[str]
    """What changed: inode (replaced, e.g. by mv), size, mtime, ctime, or missing."""


class MapInfo(BaseModel):
    """What `epg info --json` prints."""

    model_config = ConfigDict(extra="allow")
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


class NodeEntry(BaseModel):
    """A node as `epg info --nodes` lists it, with its top-down coordinates."""

    node: int
    position: list[float]
    yaw_deg: float
    pitch_deg: float
    timestamp: float
    sequence: str | int
    frame: str
    plan: list[float]
    """Top-down coordinates (metres) on the map's horizontal plane."""
    plan_direction: list[float]
    """The viewing direction projected on that plane."""


class EdgeEntry(BaseModel):
    a: int
    b: int
    kind: str
    length_m: float


class NodesAnswer(BaseModel):
    nodes: list[NodeEntry]
    edges: list[EdgeEntry]
    up: list[float]


class QueryRequest(BaseModel):
    """A text query (an image query is a multipart form with fields map, image, k)."""

    model_config = ConfigDict(extra="forbid")
    map: str | None = Field(None, description="map name (default: the first served map)")
    text: Words
    k: int = Field(5, ge=1, le=MAX_K)


class QueryAnswer(BaseModel):
    """What `epg query --json` prints."""

    query: str
    kind: str
    modality: str
    results: list[Hit]
    found: bool | None = None
    """Text queries: whether the map holds what the text names (best relevance >= threshold)."""
    best_relevance: float | None = None
    threshold: float | None = None
    reason: str | None = None
    """Why the text was not searched (the semantic encoder reads English only)."""
    known: bool | None = None
    """Image queries (localization): the map's verdict on the best match, as `epg locate`'s."""
    verdict: str | None = None
    verdict_reason: str | None = None
    known_statistic: float | None = None
    known_threshold: float | None = None
    known_rule: str | None = None
    known_calibration: str | None = None


class AskRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    map: str | None = None
    question: Words = Field(examples=["Where is the cat?"])
    k: int = Field(10, ge=1, le=MAX_K)


class Group(BaseModel):
    """Results that see the same place; the representative is the best of them."""

    representative: Hit
    members: list[int]
    best_score: float


class AskAnswer(BaseModel):
    """What `epg ask --json` prints: ambiguous when several groups see different places."""

    query: str
    found: bool = True
    """False: the map does not hold it (no groups; "I did not find ...")."""
    best_relevance: float | None = None
    threshold: float | None = None
    ambiguous: bool
    overlap: str
    groups: list[Group]
    reason: str | None = None
    """Why the text was not searched (the semantic encoder reads English only)."""
    sentence: str


class StartPose(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: Coordinate
    y: Coordinate
    z: Coordinate
    yaw_deg: float | None = Field(None, allow_inf_nan=False, ge=-360.0, le=360.0)


class NavigateRequest(BaseModel):
    """`goal`: a text (its best match is the goal) or a node id (e.g. the group picked after
    "which one?"); `from`: where the robot is."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    map: str | None = None
    goal: StrictInt | Words = Field(examples=["the sofa", 12])
    start: StartPose = Field(alias="from")
    k: int = Field(10, ge=1, le=MAX_K)
    anyway: bool = False
    """Route to the best match even when the map does not hold the goal text (with a warning)."""


class Waypoint(BaseModel):
    """A node of the route; the first waypoint is the start (node null)."""

    node: int | None
    position: list[float]
    yaw_deg: float | None


class NavigateAnswer(BaseModel):
    """What `epg navigate --json` prints; `alternative` only when the goal is unreachable."""

    query: str
    found: bool
    """Whether the map holds what the goal names; when false there is no route (unless anyway)."""
    best_relevance: float | None = None
    threshold: float | None = None
    anyway: bool = False
    reason: str | None = None
    """Why the goal text was not searched (e.g. not English)."""
    goal: Hit | None
    """The goal node, or (not found) the best match; null when nothing was searched."""
    reachable: bool
    start: dict[str, Any] | None = None
    """position, yaw_deg, nearest_node and leg_m (the straight leg to the graph)."""
    start_node: int
    waypoints: list[Waypoint]
    length_m: float | None
    """The whole route: start leg plus graph path."""
    graph_length_m: float | None = None
    warning: str | None = None
    """Set when the goal was not found, or the start is farther than a cell from the graph."""
    alternative: Hit | None = None


class LocateAnswer(BaseModel):
    """What `epg locate --json` prints: the estimate (T_world_cam), its confidence and method,
    its verdict, the profile it was made under, and the method's facts (alternatives for one
    image; frame, modes for a bundle). Fields in the CLI answer's order."""

    method: str
    confidence: float
    """Share in [0, 1] of the rank-weighted candidate votes that agree (every method)."""
    confidence_scale: str | None = None
    raw_score: float | None = None
    raw_score_kind: str | None = None
    appearance: float | None = None
    """Top cosine of the image, or the median of the bundle frames' top cosines."""
    node: int
    refined: bool
    position: list[float]
    pose: list[list[float]]
    yaw_deg: float
    pitch_deg: float
    known: bool | None = None
    """The map's verdict: a place it has seen (None: undetermined)."""
    verdict: str | None = None
    """known, unknown or undetermined: act on the pose only when known."""
    verdict_reason: str | None = None
    known_statistic: float | None = None
    known_threshold: float | None = None
    known_rule: str | None = None
    known_calibration: str | None = None
    """`stored` (the map's profile) or `recalibrated` (a request changed a profile setting)."""
    reloc_profile: dict[str, Any] | None = None
    """The re-localization settings used: the map's profile (`epg info`), with any override."""
    alternatives: int | None = None
    frame: str | None = None
    modes: int | None = None
    method_note: str | None = None
    """Why the default method was chosen when depth was given but not used."""
    refined_candidates: int | None = None
    error_m: float | None = None
    error_deg: float | None = None

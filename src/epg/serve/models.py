"""Typed requests of the HTTP API, and the answers only the server gives (its map list and
errors). The task answers are declared once in `epg.tasks.schema`, for the CLI and the server.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictInt

from epg.geometry.points import VOXEL_RANGE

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


class QueryRequest(BaseModel):
    """A text query (an image query is a multipart form with fields map, image, k)."""

    model_config = ConfigDict(extra="forbid")
    map: str | None = Field(None, description="map name (default: the first served map)")
    text: Words
    k: int = Field(5, ge=1, le=MAX_K)


class AskRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    map: str | None = None
    question: Words = Field(examples=["Where is the cat?"])
    k: int = Field(10, ge=1, le=MAX_K)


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


class CreateMapRequest(BaseModel):
    """POST /api/maps: a new empty live map (JSON; or multipart with these fields and a
    `vocab` file from `epg fit-vocab`, which a VLAD localization encoder needs)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=64)
    semantic: str | None = None
    """Encoder name, `none`, or the default of `epg build`."""
    localization: str | None = None
    environment: str | None = None
    """An `epg.presets` environment (indoor, outdoor, ...): the cell size and thresholds."""
    up: list[Coordinate] | None = Field(None, min_length=3, max_length=3)
    """The world's up vector (default +z)."""
    scene_cloud: float | None = Field(None, ge=VOXEL_RANGE[0], le=VOXEL_RANGE[1])
    """A voxel (metres): each compaction fuses the nodes' depth images into the map's scene
    cloud (ICP re-localization, cloud-verified alignment); null for none."""
    close_loops: bool = False
    """Each compaction closes the loops the new nodes make (iSAM2) and re-poses the map
    (docs/design.md section 29); GET /api/maps/NAME/loops reports them."""


class FrameMeta(BaseModel):
    """One frame of POST /api/maps/NAME/frames (the `frames` form field is a JSON list of
    these; the pixels are the form's file parts they name)."""

    model_config = ConfigDict(extra="forbid")
    stamp: float = Field(allow_inf_nan=False)
    """Seconds, non-decreasing."""
    pose: list[list[float]] | None = None
    """T_world_cam 4x4 (OpenCV camera axes: x right, y down, z forward; metres)."""
    position: list[Coordinate] | None = Field(None, min_length=3, max_length=3)
    quaternion: list[float] | None = Field(None, min_length=4, max_length=4)
    """x, y, z, w (ROS order), with `position` instead of `pose`."""
    image: str
    """Name of the file part with the colour image (JPEG/PNG, or raw RGB with `raw`)."""
    raw: list[StrictInt] | None = Field(None, min_length=2, max_length=2)
    """[width, height] when `image` is raw RGB8 bytes."""
    depth: str | None = None
    """Name of the file part with its depth (16-bit PNG, or raw float32 metres with `depth_raw`)."""
    depth_raw: bool = False
    depth_scale: float = Field(0.001, gt=0, le=1)
    intrinsics: dict[str, float] | None = None
    """fx, fy, cx, cy, width, height: needed on a session's first frame."""
    frame_id: str | None = Field(None, max_length=256)

"""The HTTP JSON API and the web app: `create_app(service)` -> a FastAPI application.

Every answer is built by `epg.tasks.answers` (the CLI's `--json` prints the same), every
mistake is a 4xx with one line of JSON (`{"error": "..."}`), uploads are capped, and with a
token every /api call needs `Authorization: Bearer TOKEN`.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from epg import __version__
from epg.data.frame import Frame
from epg.data.fusion import depth_size_problem
from epg.data.trajectory import parse_trajectory
from epg.errors import EpgError, MapFileError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import orthonormalize, pose_problems
from epg.serve.models import (
    MAX_COORDINATE_M,
    MAX_K,
    AskRequest,
    CreateMapRequest,
    ErrorAnswer,
    FrameMeta,
    MapEntry,
    NavigateRequest,
    QueryRequest,
)
from epg.serve.service import (
    BusyError,
    MapService,
    NotFoundError,
    ServedMap,
    decode_depth,
    decode_image,
)
from epg.serve.settings import ServeSettings
from epg.tasks.answers import (
    NODES_ANSWER_MAX,
    ask_answer,
    changes_answer,
    image_query_answer,
    map_answer,
    navigate_answer,
    nodes_answer,
    text_query_answer,
)
from epg.tasks.disambiguate import disambiguate
from epg.tasks.extract import extract_query
from epg.tasks.live import LiveBusyError, LiveFrame, pose_from_position_quaternion
from epg.tasks.locate import locate_bundle, locate_image
from epg.tasks.loops import loops_answer
from epg.tasks.navigate import navigate, navigate_to_node
from epg.tasks.profile import default_method, map_profile
from epg.tasks.schema import (
    AskAnswer,
    ChangesAnswer,
    FloorPlanAnswer,
    FramesAnswer,
    LocateAnswer,
    LoopsAnswer,
    MapInfo,
    NavigateAnswer,
    NodesAnswer,
    QueryAnswer,
    TrajectoryAnswer,
)

STATIC = Path(__file__).parent / "static"
DEFAULT_MAX_UPLOAD_MB = ServeSettings.max_upload_mb
DEFAULT_BODY_TIMEOUT_S = ServeSettings.body_timeout_s
"""A request body must arrive whole within this time (20 MB at 2.7 Mbit/s)..."""
BODY_IDLE_TIMEOUT_S = 10.0
"""... and never pause longer than this between two pieces."""
MAX_BUNDLE_FRAMES = 64
MAX_LIVE_BATCH = 64
"""Frames one POST /api/maps/NAME/frames may carry."""
PAGE_SECURITY = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; "
                               "script-src 'self'; connect-src 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}
ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorAnswer, "description": text} for code, text in (
        (400, "bad input (e.g. an image that does not decode)"), (401, "missing or wrong bearer token"),
        (404, "unknown map or node"), (408, "the request body did not arrive in time"),
        (413, "upload too large"), (422, "malformed request body"),
        (429, "a live map's encoding queue is full: retry after Retry-After seconds"),
        (503, "the map has too many requests waiting, or this client too many connections"))}


def one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": one_line(message)}, status_code=status, headers=headers)


def validation_message(errors: list[Any]) -> str:
    """Pydantic's errors as one line: `body.k: Input should be ...; ...`."""
    parts = []
    for e in errors[:3]:
        loc = ".".join(str(p) for p in e.get("loc", ()))
        parts.append(f"{loc}: {e.get('msg', 'invalid')}" if loc else str(e.get("msg", "invalid")))
    return "; ".join(parts) + (f" (and {len(errors) - 3} more)" if len(errors) > 3 else "")


class UploadLimit:
    """ASGI middleware: a request body over `max_bytes` (by Content-Length, or counted as it
    streams in) gets a 413 with a one-line JSON error."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await error(413, self.message())(scope, receive, send)
            return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise HTTPException(413, self.message())
            return message

        await self.app(scope, limited, send)

    def message(self) -> str:
        return f"the request body is larger than the upload limit ({self.max_bytes / 1e6:g} MB)"


class BodyDeadline:
    """ASGI middleware: a request body that has not arrived whole `timeout_s` after the app
    first asks for it, or pauses longer than BODY_IDLE_TIMEOUT_S, gets a 408 (and the
    connection is closed): a client that stops mid-body cannot hold a connection and a request."""

    def __init__(self, app: ASGIApp, timeout_s: float) -> None:
        if not timeout_s > 0:
            raise EpgError(f"the body timeout must be positive, got {timeout_s}")
        self.app = app
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        deadline: float | None = None
        complete = False

        async def timed() -> Message:
            nonlocal deadline, complete
            if complete:
                return await receive()
            now = time.monotonic()
            deadline = deadline or now + self.timeout_s
            wait_s = min(max(deadline - now, 0.0), BODY_IDLE_TIMEOUT_S)
            try:
                message = await asyncio.wait_for(receive(), wait_s)
            except asyncio.TimeoutError:
                raise HTTPException(408, f"the request body did not arrive (whole within "
                                    f"{self.timeout_s:g} s, no pause over {BODY_IDLE_TIMEOUT_S:g} s)",
                                    headers={"Connection": "close"}) from None
            complete = message["type"] != "http.request" or not message.get("more_body", False)
            return message

        await self.app(scope, timed, send)


class BearerToken:
    """ASGI middleware: every /api request must carry `Authorization: Bearer TOKEN` (401
    otherwise, before its body is read); the page and its static files stay public."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app = app
        self.token = token.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] == "http" and (path == "/api" or path.startswith("/api/")):
            scheme, _, value = dict(scope["headers"]).get(b"authorization", b"").partition(b" ")
            if scheme.lower() != b"bearer" or not secrets.compare_digest(value.strip(), self.token):
                await error(401, "missing or wrong bearer token (send Authorization: Bearer TOKEN)",
                            {"WWW-Authenticate": "Bearer"})(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _field(form: FormData, name: str, default: str | None = None) -> str | None:
    value = form.get(name)
    if value is None:
        return default
    if isinstance(value, UploadFile):
        raise EpgError(f"form field '{name}' must be text, not a file")
    return str(value)


def _number(form: FormData, name: str, default: float | None, kind: type = int, low: float = 1,
            high: float = MAX_K) -> Any:
    text = _field(form, name)
    if text is None or text == "":
        return default
    try:
        value = kind(text)
    except ValueError:
        raise EpgError(f"form field '{name}' must be a number, got '{one_line(text, 40)}'") from None
    if not low <= value <= high:
        raise EpgError(f"form field '{name}' must be between {low:g} and {high:g}, got {value:g}")
    return value


def _files(form: FormData, name: str) -> list[UploadFile]:
    values = form.getlist(name)
    if any(not isinstance(v, UploadFile) for v in values):
        raise EpgError(f"form field '{name}' must be a file upload")
    return [v for v in values if isinstance(v, UploadFile)]


async def _form(request: Request, max_files: int = 2 * MAX_BUNDLE_FRAMES + 2) -> FormData:
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise EpgError("send a multipart/form-data body")
    try:
        return await request.form(max_files=max_files, max_fields=16)
    except HTTPException:
        raise
    except Exception as exc:  # the multipart parser's own errors name no class we can rely on
        reason = one_line(str(exc), 120) or type(exc).__name__
        raise EpgError(f"malformed multipart body ({reason})") from None


def _odometry(text: str | None, count: int) -> Any:
    """The `poses` form field: a JSON list of `count` 4x4 T_odom_cam matrices, each a rigid
    transform (orthonormal rotation, last row 0 0 0 1, position within MAX_COORDINATE_M)."""
    if text is None:
        raise EpgError("a bundle needs the form field 'poses': a JSON list of 4x4 odometry poses, one "
                       "per image")
    try:
        poses = np.asarray(json.loads(text), dtype=np.float64)
    except (ValueError, TypeError, RecursionError):
        raise EpgError("'poses' must be a JSON list of 4x4 matrices of numbers") from None
    if poses.shape != (count, 4, 4) or not np.isfinite(poses).all():
        raise EpgError(f"'poses' must be {count} finite 4x4 matrices (one per image), got shape "
                       f"{list(poses.shape)}")
    far = np.flatnonzero(np.abs(poses[:, :3, 3]).max(axis=1) > MAX_COORDINATE_M)
    if far.size:
        raise EpgError(f"'poses' [{far[0]}]: position is beyond {MAX_COORDINATE_M:g} m")
    with np.errstate(over="ignore", invalid="ignore"):
        problems = pose_problems(poses)
    bad = next((i for i, problem in enumerate(problems) if problem), None)
    if bad is not None:
        raise EpgError(f"'poses' [{bad}] is not a rigid transform: {problems[bad]}")
    return orthonormalize(poses)


def _json_field(form: Any, key: str) -> dict[str, Any]:
    """{key: the form field parsed as JSON}, {} when absent; a 400 when it is not JSON."""
    text = _field(form, key)
    if not text:
        return {}
    try:
        return {key: json.loads(text)}
    except (ValueError, RecursionError):
        raise EpgError(f"the form field '{key}' must be JSON") from None


def _frame_metas(text: str | None) -> list[FrameMeta]:
    """The `frames` form field: a JSON list of FrameMeta (or one object)."""
    if text is None:
        raise EpgError("send the form field 'frames': a JSON list of frame records")
    try:
        items = json.loads(text)
    except (ValueError, RecursionError):
        raise EpgError("'frames' must be JSON") from None
    items = items if isinstance(items, list) else [items]
    if not 1 <= len(items) <= MAX_LIVE_BATCH:
        raise EpgError(f"'frames' must hold 1 to {MAX_LIVE_BATCH} frames, got {len(items)}")
    return [FrameMeta.model_validate(item) for item in items]


def _live_frame(meta: FrameMeta, parts: dict[str, bytes]) -> LiveFrame:
    """A LiveFrame of one frame record and the file parts it names."""
    def part(key: str) -> bytes:
        if key not in parts:
            raise EpgError(f"frame {meta.frame_id or meta.stamp}: no file part named '{key}'")
        return parts[key]

    pose: Any
    if meta.pose is not None:
        pose = meta.pose  # checked (4x4, rigid) with the rest of the frame by `check_live_frame`
    elif meta.position is not None and meta.quaternion is not None:
        pose = pose_from_position_quaternion(meta.position, meta.quaternion)
    else:
        raise EpgError("a frame needs 'pose' (4x4) or 'position' and 'quaternion'")
    intrinsics = Intrinsics.from_dict(meta.intrinsics) if meta.intrinsics else None
    colour: bytes | np.ndarray = part(meta.image)
    if meta.raw is not None:
        width, height = meta.raw
        if width < 1 or height < 1 or width * height * 3 != len(colour):
            raise EpgError(f"raw image '{meta.image}' is not {width}x{height} RGB8 bytes")
        colour = np.frombuffer(colour, np.uint8).reshape(height, width, 3)
    depth: bytes | np.ndarray | None = part(meta.depth) if meta.depth else None
    if depth is not None and meta.depth_raw:
        if intrinsics is None or len(depth) != 4 * intrinsics.width * intrinsics.height:
            raise EpgError("raw float32 depth needs the frame's intrinsics and width x height x 4 bytes")
        depth = np.frombuffer(depth, np.float32).reshape(intrinsics.height, intrinsics.width)
    return LiveFrame(colour, pose, meta.stamp, depth, meta.depth_scale, intrinsics, meta.frame_id)


def _check_depth_sizes(images: list[Any], depths: list[Any], names: list[str]) -> None:
    for image, depth, name in zip(images, depths, names):
        problem = depth_size_problem(depth.shape, image.shape)
        if problem:
            raise EpgError(f"depth of {name}: {problem}")


def create_app(service: MapService, token: str | None = None,
               max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
               body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S) -> FastAPI:
    """The API on `service`'s maps (`token`: required as a bearer token on every /api call;
    a request body must arrive within `body_timeout_s`)."""
    app = FastAPI(title="epg serve", version=__version__,
                  description="Ask an Embedding Pose Graph in words or with a picture, disambiguate, "
                              "navigate and re-localize. Answers share their schema with `epg ... --json`.")
    app.add_middleware(UploadLimit, max_bytes=int(max_upload_mb * 1e6))
    app.add_middleware(BodyDeadline, timeout_s=body_timeout_s)
    if token:
        app.add_middleware(BearerToken, token=token)
    _add_error_handlers(app)
    api = APIRouter(prefix="/api", responses=ERRORS)
    _map_routes(api, service)
    _drawing_routes(api, service)
    _live_routes(api, service)
    _trajectory_routes(api, service)
    _query_routes(api, service)
    _ask_routes(api, service)
    _locate_routes(api, service)
    app.include_router(api)
    if STATIC.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers=PAGE_SECURITY)

    return app


def _map_routes(api: APIRouter, service: MapService) -> None:
    """The maps served: list, info, reload, changes and loops."""
    @api.get("/maps", response_model=list[MapEntry])
    def list_maps() -> list[dict[str, Any]]:
        """The maps served, by name (NAME=PATH on the command line, else the file stem)."""
        return [m.entry() for m in service.maps.values()]

    @api.get("/maps/{name}", response_model=MapInfo, response_model_exclude_unset=True)
    def map_info(name: str) -> MapInfo:
        """What `epg info --json` says about the map as loaded (`file_bytes`: the file it was
        read from, even if the file changed since: see /api/maps); a live map's as of now,
        with its ingest status (`live`: queue depth, lag)."""
        served = service.get(name)
        answer = map_answer(served.graph, served.path, file_bytes=served.stamp.size)
        if served.live is not None:
            answer["live"] = served.live.status()
        return answer

    @api.post("/maps/{name}/reload", response_model=MapEntry)
    async def reload_map(name: str) -> dict[str, Any]:
        """Read the map's file again and serve it (whole, once warm); a file that does not load
        is a 400 and the loaded map stays served. SIGHUP reloads every changed map."""
        service.get(name)
        try:
            served = await run_in_threadpool(service.reload, name)
        except MapFileError as exc:
            raise EpgError(f"kept the loaded map '{name}': {exc}") from None
        return served.entry()

    @api.get("/maps/{name}/changes", response_model=ChangesAnswer)
    def changes(name: str, since: float = Query(0.0, description="seconds, as given to epg update --stamp",
                                                allow_inf_nan=False)) -> ChangesAnswer:
        """The nodes whose view a later session replaced, or that it added, at or after `since`."""
        return changes_answer(service.get(name).graph, since)

    @api.get("/maps/{name}/loops", response_model=LoopsAnswer)
    def loops(name: str) -> LoopsAnswer:
        """The loop closures the map's embeddings and depth find, each with its evidence and
        the pose change it would cause (`epg loops` applies them; this only reports)."""
        return loops_answer(service.get(name).graph)

def _drawing_routes(api: APIRouter, service: MapService) -> None:
    """What the web app draws a map with: its nodes (all, a box, or an even sample), its floor
    plan and the nodes' thumbnails."""
    @api.get("/maps/{name}/nodes", response_model=NodesAnswer)
    def nodes(name: str,
              x0: float | None = Query(None, description="with y0, x1, y1: only the nodes whose top-down "
                                       "coordinates lie in this box (metres)", allow_inf_nan=False),
              y0: float | None = Query(None, allow_inf_nan=False),
              x1: float | None = Query(None, allow_inf_nan=False),
              y1: float | None = Query(None, allow_inf_nan=False),
              limit: int = Query(NODES_ANSWER_MAX, ge=1, le=NODES_ANSWER_MAX,
                                 description="most nodes listed; beyond it an even sample")) -> NodesAnswer:
        """The nodes' poses and top-down coordinates and the edges between them (for drawing the
        map): every node, or those in a box; an even sample without edges where more than
        `limit` qualify (a city-scale map's shape in one answer, its detail box by box)."""
        box = None
        if x0 is not None and y0 is not None and x1 is not None and y1 is not None:
            box = (x0, y0, x1, y1)
        elif any(c is not None for c in (x0, y0, x1, y1)):
            raise EpgError("a box needs all four of x0, y0, x1 and y1")
        return nodes_answer(service.get(name).search, box, limit)

    @api.get("/maps/{name}/floorplan", response_model=FloorPlanAnswer)
    def floorplan(name: str) -> FloorPlanAnswer:
        """The map's scene cloud seen from above, for the top-down map (computed once per map)."""
        return service.get(name).floor_plan()

    @api.get("/maps/{name}/nodes/{node}/image", response_class=Response,
             responses={200: {"content": {"image/jpeg": {}}, "description": "JPEG thumbnail"}})
    def node_image(name: str, node: int,
                   size: int = Query(320, description="longest side, pixels")) -> Response:
        """A JPEG thumbnail of the node's frame (found by node id only)."""
        data = service.thumbnail(name, node, size)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


def _live_routes(api: APIRouter, service: MapService) -> None:
    """Live maps (`--live-dir`): create one, send it frames, fold its journal."""
    @api.post("/maps", response_model=MapEntry, openapi_extra=CREATE_BODY)
    async def create_map(request: Request) -> dict[str, Any]:
        """Create an empty live map in the server's --live-dir (JSON, or multipart with a
        `vocab` file). Its encoders must be fitted up front: a VLAD encoder without a
        vocabulary is a 400 that says to run `epg fit-vocab`."""
        vocab: bytes | None = None
        if request.headers.get("content-type", "").startswith("multipart/form-data"):
            form = await _form(request)
            files = _files(form, "vocab")
            vocab = await files[0].read() if files else None
            fields = {k: _field(form, k) for k in ("name", "semantic", "localization", "environment",
                                                    "scene_cloud", "close_loops")}
            body = CreateMapRequest.model_validate({**{k: v for k, v in fields.items() if v is not None},
                                                    **_json_field(form, "up")})
        else:
            body = CreateMapRequest.model_validate_json(await request.body())
        served = await run_in_threadpool(service.create_live, body.name, semantic=body.semantic,
                                         localization=body.localization, environment=body.environment,
                                         up=body.up, vocab_bytes=vocab, scene_cloud=body.scene_cloud,
                                         close_loops=body.close_loops)
        return served.entry()

    @api.post("/maps/{name}/frames", response_model=FramesAnswer, openapi_extra=FRAMES_BODY)
    async def add_frames(name: str, request: Request) -> Any:
        """One frame or a batch (multipart: `frames`, a JSON list of frame records, and the
        file parts they name). Answers at once what the sampler did with each; nodes are
        encoded in the background. A batch is all or nothing: every frame is checked (pose,
        stamp, camera, pixels and depth decoded) before any is taken, so a 4xx naming a bad
        frame means no frame of the batch was taken (fix it and send the whole batch again);
        429 with Retry-After when the encoding queue is full (nothing taken: send it again)."""
        live = service.live(name)
        form = await _form(request, max_files=2 * MAX_LIVE_BATCH)
        metas = _frame_metas(_field(form, "frames"))
        parts = {key: await value.read() for key, value in form.multi_items()
                 if isinstance(value, UploadFile)}
        frames = [_live_frame(meta, parts) for meta in metas]
        acks = await run_in_threadpool(live.add_many, frames)
        return {"map": name, "acks": [a.to_json() for a in acks], "live": live.status()}

    @api.post("/maps/{name}/compact", response_model=MapEntry)
    async def compact_map(name: str) -> dict[str, Any]:
        """Fold a live map's journal into its file now (as `epg compact` and a clean shutdown
        do); later frames form a new session. Frames wait (429) while it runs, and so does a
        second compaction or correction."""
        live = service.live(name)
        await run_in_threadpool(live.compact)
        return service.get(name).entry()


def _trajectory_routes(api: APIRouter, service: MapService) -> None:
    """SLAM's corrections for a live map."""
    @api.put("/maps/{name}/trajectory", response_model=TrajectoryAnswer, openapi_extra=TRAJECTORY_BODY)
    async def put_trajectory(name: str, request: Request) -> Any:
        """Apply SLAM's corrected trajectory to a live map (the body: TUM text, `stamp tx ty tz
        qx qy qz qw` per line, camera poses in the map's world frame, the stamps the frames were
        sent with): the journal is folded in, nodes move with their frames (interpolated by
        stamp), nodes that now share a cell are resolved by the sampler's rule, the verdict is
        recalibrated, and later frames form a new session in the corrected frame. 429 while the
        map is being compacted."""
        live = service.live(name)
        text = (await request.body()).decode("utf-8", errors="replace")
        trajectory = parse_trajectory(text, f"the trajectory for map '{name}'")
        report = await run_in_threadpool(live.correct, trajectory)
        return {"map": name, "corrected": report.to_dict(), "live": live.status()}


def _query_routes(api: APIRouter, service: MapService) -> None:
    """A query in words or with a picture."""
    @api.post("/query", response_model=QueryAnswer, response_model_exclude_none=True,
              openapi_extra=QUERY_BODY)
    async def query(request: Request) -> QueryAnswer:
        """A text query (JSON `{map, text, k}`) or an image query (multipart `map`, `image`, `k`):
        the same answer as `epg query --json`."""
        if request.headers.get("content-type", "").startswith("multipart/form-data"):
            form = await _form(request)
            images = _files(form, "image")
            if len(images) != 1:
                raise EpgError("an image query needs exactly one file in the form field 'image'")
            name, k = _field(form, "map"), _number(form, "k", 5)
            upload = images[0]
            data = await upload.read()

            def image_query() -> QueryAnswer:
                image = decode_image(data, upload.filename or "image")
                with service.use(name) as served:
                    hits = served.search.image(image, k)
                    return image_query_answer(served.graph, upload.filename or "image", "localization", hits)

            return await service.call(name, image_query)
        body = QueryRequest.model_validate_json(await request.body())

        def text_query() -> QueryAnswer:
            with service.use(body.map) as served:
                answer = served.search.answer(body.text, body.k)
            return text_query_answer(answer)

        return await service.call(body.map, text_query)


def _ask_routes(api: APIRouter, service: MapService) -> None:
    """"Which one?" and the route to the one picked."""
    @api.post("/ask", response_model=AskAnswer, response_model_exclude_unset=True)
    async def ask(body: AskRequest) -> AskAnswer:
        """The phrase a question asks for and the places it is seen, grouped: `ambiguous` when the
        groups see different things (then ask the user "which one?"), as `epg ask --json`."""
        phrase = extract_query(body.question)

        def run() -> AskAnswer:
            with service.use(body.map) as served:
                result = disambiguate(served.search, phrase, k=body.k)
            return ask_answer(result, body.question)

        return await service.call(body.map, run)

    @api.post("/navigate", response_model=NavigateAnswer, response_model_exclude_unset=True)
    async def navigate_route(body: NavigateRequest) -> NavigateAnswer:
        """The route from `from` to a goal (a text's best match, or a node id) over the map's
        graph: goal, waypoints and length, as `epg navigate --json`."""
        return await service.call(body.map, lambda: navigate_work(body))

    def navigate_work(body: NavigateRequest) -> NavigateAnswer:
        start = [body.start.x, body.start.y, body.start.z]
        with service.use(body.map) as served:
            if isinstance(body.goal, int):
                nav = navigate_to_node(served.search, served.check_node(body.goal), start, body.start.yaw_deg)
            else:
                if not body.goal.strip():
                    raise EpgError("the goal text is empty")
                nav = navigate(served.search, extract_query(body.goal), start, body.start.yaw_deg, k=body.k,
                               anyway=body.anyway)
        return navigate_answer(nav)


def _locate_routes(api: APIRouter, service: MapService) -> None:
    """Re-localization: where was this image or bundle taken?"""
    @api.post("/locate", response_model=LocateAnswer, response_model_exclude_unset=True,
              openapi_extra=LOCATE_BODY)
    async def locate(request: Request) -> LocateAnswer:
        """Where was this taken? One `image` (with `depth`: ICP against the scene cloud), or a
        bundle of `images` with their odometry `poses` (and optional `depths`), as
        `epg locate --json`."""
        form = await _form(request)
        name, k = _field(form, "map"), _number(form, "k", None)
        method = _field(form, "method")
        depth_scale = _number(form, "depth_scale", 0.001, float, 1e-6, 1.0)
        single, bundle = _files(form, "image"), _files(form, "images")
        if bool(single) == bool(bundle) or len(single) > 1:
            raise EpgError("send one file in 'image', or several in 'images' with their 'poses'")
        if len(bundle) > MAX_BUNDLE_FRAMES:
            raise EpgError(f"a bundle has at most {MAX_BUNDLE_FRAMES} images, got {len(bundle)}")
        depths = _files(form, "depth" if single else "depths")
        if depths and len(depths) != len(single or bundle):
            raise EpgError("send one depth image per colour image")
        uploads = [(u.filename or f"image{i}", await u.read()) for i, u in enumerate(single or bundle)]
        depth_data = [await d.read() for d in depths]
        poses = _odometry(_field(form, "poses"), len(bundle)) if bundle else np.zeros((0, 4, 4))

        def run() -> LocateAnswer:
            images = [decode_image(data, filename) for filename, data in uploads]
            depth = [decode_depth(data, depth_scale, f"depth of {uploads[i][0]}")
                     for i, data in enumerate(depth_data)]
            _check_depth_sizes(images, depth, [filename for filename, _ in uploads])
            with service.use(name) as served:
                profile = map_profile(served.graph)
                cloud = served.scene_cloud
                chosen, _ = default_method(profile, not single, bool(depth), cloud)
                refiner = served.refiner() if (method or chosen).startswith("icp") and cloud else None
                if single:
                    location = locate_image(served.search, images[0], depth[0] if depth else None,
                                            method=method, k=k, image_id=uploads[0][0], refiner=refiner)
                else:
                    frames = _bundle_frames(served, uploads, images, depth, poses)
                    location = locate_bundle(served.search, frames, None, method, k, refiner=refiner)
                return location.to_json()

        return await service.call(name, run)


def _bundle_frames(served: ServedMap, uploads: list[tuple[str, bytes]], images: list[Any], depth: list[Any],
                   poses: Any) -> list[Frame]:
    """In-memory frames of an uploaded bundle (the map's camera; pixels from the uploads)."""
    intr = served.graph.intrinsics(0)

    def frame(i: int) -> Frame:
        image, d = images[i], depth[i] if depth else None
        return Frame(i, uploads[i][0], float(i), poses[i], intr, Path(uploads[i][0]),
                     image_loader=lambda: image, depth_loader=(lambda: d) if d is not None else None)

    return [frame(i) for i in range(len(images))]


def _add_error_handlers(app: FastAPI) -> None:
    def handler(status: int) -> Callable[[Request, Exception], Awaitable[JSONResponse]]:
        async def handle(request: Request, exc: Exception) -> JSONResponse:
            return error(status, str(exc))
        return handle

    async def http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        return error(exc.status_code, str(exc.detail), getattr(exc, "headers", None))

    async def invalid(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError | ValidationError)
        return error(422, validation_message(list(exc.errors())))

    async def busy(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, LiveBusyError)
        return error(429, str(exc), {"Retry-After": str(max(1, round(exc.retry_after_s)))})

    async def crash(request: Request, exc: Exception) -> JSONResponse:
        return error(500, f"internal error ({type(exc).__name__}); see the server's log")

    app.add_exception_handler(NotFoundError, handler(404))
    app.add_exception_handler(BusyError, handler(503))
    app.add_exception_handler(LiveBusyError, busy)
    app.add_exception_handler(EpgError, handler(400))
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(ClientDisconnect, handler(400))
    app.add_exception_handler(RequestValidationError, invalid)
    app.add_exception_handler(ValidationError, invalid)
    app.add_exception_handler(Exception, crash)


QUERY_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": QueryRequest.model_json_schema()},
    "multipart/form-data": {"schema": {"type": "object", "required": ["image"], "properties": {
        "map": {"type": "string"}, "k": {"type": "integer", "default": 5},
        "image": {"type": "string", "format": "binary"}}}}}}}
CREATE_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": CreateMapRequest.model_json_schema()},
    "multipart/form-data": {"schema": {"type": "object", "required": ["name"], "properties": {
        "name": {"type": "string"}, "semantic": {"type": "string"}, "localization": {"type": "string"},
        "environment": {"type": "string"}, "up": {"type": "string", "description": "JSON [x, y, z]"},
        "scene_cloud": {"type": "number", "description": "voxel, metres: fuse the nodes' depth"},
        "close_loops": {"type": "boolean", "description": "close loops as the map grows"},
        "vocab": {"type": "string", "format": "binary", "description": "a file from epg fit-vocab"}}}}}}}
FRAMES_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["frames"], "properties": {
        "frames": {"type": "string", "description": "JSON list of frame records (FrameMeta)"}},
        "additionalProperties": {"type": "string", "format": "binary",
                                 "description": "the image and depth parts the records name"}}}}}}
TRAJECTORY_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "text/plain": {"schema": {"type": "string", "description": "TUM trajectory: one `stamp tx ty tz qx "
                                                             "qy qz qw` line per pose, # comments"}}}}}
LOCATE_BODY: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "properties": {
        "map": {"type": "string"}, "k": {"type": "integer", "default": 5},
        "method": {"type": "string", "enum": ["simple", "icp", "bundle", "icp-bundle"]},
        "depth_scale": {"type": "number", "default": 0.001},
        "image": {"type": "string", "format": "binary", "description": "one query image"},
        "depth": {"type": "string", "format": "binary", "description": "its 16-bit depth PNG (ICP)"},
        "images": {"type": "array", "items": {"type": "string", "format": "binary"},
                   "description": "a bundle's images, in time order"},
        "depths": {"type": "array", "items": {"type": "string", "format": "binary"}},
        "poses": {"type": "string", "description": "JSON list of the images' 4x4 odometry poses "
                                                   "(T_odom_cam, OpenCV axes, metres)"}}}}}}}

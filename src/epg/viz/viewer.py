"""Show a `Scene3D` with viser: a live viewer (`serve`) or a self-contained HTML page (`export_html`).

Both go through `populate`, so the page and the live viewer draw the same scene. The page is
viser's own static export (`server.scene.as_html()`): the built viser client (one HTML file,
scripts inlined, no CDN) with the recorded scene embedded as base64, so it opens offline from
disk in any WebGL browser and keeps viser's orbit/pan/zoom controls. The live viewer adds GUI
controls: frustum size, layer toggles and, when the map's semantic encoder can embed text, a
query box that recolours the frustums by similarity.
"""

from __future__ import annotations

import contextlib
import html
import io
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from epg import checks
from epg.errors import EpgError
from epg.io.atomic import atomic_output
from epg.viz.scene3d import (
    EDGE_RGB,
    GOAL_RGB,
    PATH_RGB,
    START_RGB,
    TIME_COLORMAP,
    TIME_RANGE,
    VIEW_FOV_DEG,
    PartitionSphere,
    Scene3D,
    colormap_rgb,
    score_colors,
    text_scores,
)

if TYPE_CHECKING:
    import viser

    from epg.tasks.query import MapSearch

HTML_SUFFIXES = (".html", ".htm")
FRUSTUM_PX = 1.6
PATH_PX = 5.0
GOAL_SCALE = 1.6
"""The goal's frustum is drawn this much larger than the others."""


@dataclass
class SceneHandles:
    """The viser scene nodes `populate` made, for the live viewer's controls to change."""

    frustums: Any
    goal: Any | None = None
    layers: dict[str, list[Any]] = field(default_factory=dict)
    """Layer name (`cloud`, `edges`, `partition`, `floor`, `images`) -> its scene nodes, for
    visibility toggles."""
    images: dict[int, Any] = field(default_factory=dict)
    """Node -> its thumbnail frustum (clickable in the live viewer)."""


def _viser() -> Any:
    try:
        import viser
    except ImportError:
        raise EpgError("the 3-D viewer needs viser: pip install 'epg[viz]'") from None
    return viser


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """viser prints a banner on start and a line on stop, even when not verbose."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _goal_segments(scene: Scene3D, scale: float) -> np.ndarray:
    assert scene.goal is not None
    return scene.positions[scene.goal].astype(np.float32) + np.float32(scale * GOAL_SCALE) * (
        scene.frustum_unit[scene.goal])


def populate(server: viser.ViserServer, scene: Scene3D) -> SceneHandles:
    """Add every part of `scene` to `server.scene` and set the initial camera."""
    s = server.scene
    _set_camera(server, scene)
    layers: dict[str, list[Any]] = {"cloud": [], "edges": [], "partition": [], "floor": [], "images": []}
    if scene.floor is not None:
        f = scene.floor
        layers["floor"] += [
            s.add_grid("/floor", width=f.size, height=f.size, plane="xy", cell_size=f.cell,
                       section_size=f.cell * 5, cell_color=(215, 215, 215), section_color=(160, 160, 160),
                       wxyz=tuple(f.wxyz), position=tuple(f.centre), shadow_opacity=0.0),
            s.add_label("/labels/floor", f"floor grid: {f.cell:g} m cells",
                        position=tuple(f.centre + 0.5 * f.size * _floor_axis(scene, 0)
                                       + 0.5 * f.size * _floor_axis(scene, 1))),
        ]
    if len(scene.points):
        layers["cloud"].append(s.add_point_cloud(
            "/cloud", points=scene.points, colors=scene.point_colors, point_size=scene.point_size,
            precision="float32", point_shape="circle", point_shading="flat"))
    for kind, segments in scene.edges.items():
        if len(segments):
            layers["edges"].append(s.add_line_segments(
                f"/edges/{kind}", points=segments, colors=EDGE_RGB.get(kind, (180, 180, 180)),
                thickness=1.2 if kind == "traversal" else 0.8, thickness_units="screen"))
    handles = SceneHandles(frustums=s.add_line_segments(
        "/frustums", points=scene.frustums(), colors=scene.frustum_colors(), thickness=FRUSTUM_PX,
        thickness_units="screen"), layers=layers)
    handles.images = _add_thumbnails(s, scene, layers["images"])
    if len(scene.path_segments):
        s.add_line_segments("/path", points=scene.path_segments, colors=PATH_RGB, thickness=PATH_PX,
                            thickness_units="screen")
    if scene.goal is not None:
        handles.goal = s.add_line_segments("/goal", points=_goal_segments(scene, scene.frustum_scale),
                                           colors=GOAL_RGB, thickness=3.0, thickness_units="screen")
        s.add_label("/labels/goal", "goal", position=tuple(scene.positions[scene.goal]))
    if scene.start is not None:
        s.add_icosphere("/start", radius=0.6 * scene.frustum_scale, color=START_RGB,
                        position=tuple(scene.start))
        s.add_label("/labels/start", "start", position=tuple(scene.start))
    if scene.partition is not None:
        layers["partition"] += _add_partition(s, scene.partition, scene.up)
    return handles


def _set_camera(server: viser.ViserServer, scene: Scene3D) -> None:
    """The scene's up, and an initial camera that sees the whole scene."""
    s = server.scene
    ux, uy, uz = (float(v) for v in scene.up)
    s.set_up_direction((ux, uy, uz))
    eye, target = scene.camera_view(VIEW_FOV_DEG)
    lo, hi = scene.bounds(partition=True)
    size = max(float(np.linalg.norm(hi - lo)), 1.0)
    server.initial_camera.fov = float(np.radians(VIEW_FOV_DEG))
    server.initial_camera.position = tuple(eye)
    server.initial_camera.look_at = tuple(target)
    server.initial_camera.up = (ux, uy, uz)
    server.initial_camera.near = 0.001 * size
    server.initial_camera.far = 20.0 * size


def _add_partition(s: Any, p: PartitionSphere, up: NDArray[np.float64]) -> list[Any]:
    """The grid's angular partition: a sphere with its pitch rings, axes and cell centres."""
    handles = [
        s.add_icosphere("/partition/sphere", radius=0.995 * p.radius, color=(235, 235, 240),
                        opacity=0.35, subdivisions=4, position=tuple(p.centre), cast_shadow=False,
                        receive_shadow=False),
        s.add_line_segments("/partition/rings", points=p.ring_segments, colors=(40, 40, 40),
                            thickness=1.4, thickness_units="screen"),
        s.add_line_segments("/partition/axes", points=p.axis_segments,
                            colors=np.array([[[90, 90, 90]] * 2, [[214, 39, 40]] * 2], np.uint8),
                            thickness=2.0, thickness_units="screen"),
        s.add_point_cloud("/partition/centres", points=p.cell_centres, colors=p.cell_colors,
                          point_size=0.05 * p.radius, precision="float32", point_shape="circle",
                          point_shading="flat"),
        s.add_label("/labels/partition",
                    f"angular partition: dθ {p.dtheta_deg:g}°, dφ {p.dphi_deg:g}°, "
                    f"{p.num_cells} cells",
                    position=tuple(p.centre + 1.35 * p.radius * up)),
    ]
    if len(p.cell_segments):
        handles.append(s.add_line_segments(
            "/partition/cells", points=p.cell_segments, colors=(110, 110, 110), thickness=1.0,
            thickness_units="screen"))
    return handles


def _floor_axis(scene: Scene3D, i: int) -> np.ndarray:
    from epg.geometry.poses import horizontal_basis

    return horizontal_basis(scene.up)[i]


def _add_thumbnails(s: Any, scene: Scene3D, layer: list[Any]) -> dict[int, Any]:
    """Each thumbnail inside its node's frustum (viser camera frustums, OpenCV axes)."""
    from scipy.spatial.transform import Rotation

    out: dict[int, Any] = {}
    if scene.thumbnails is None or not scene.thumbnails.images:
        return out
    for node, image in scene.thumbnails.images.items():
        seg = scene.frustum_unit[node]
        corners = seg[4:8, 0]
        width = float(np.linalg.norm(corners[1] - corners[0]))
        height = float(np.linalg.norm(corners[2] - corners[1]))
        direction = corners.mean(axis=0)
        x = (corners[1] - corners[0]) / max(width, 1e-9)
        z = direction / max(float(np.linalg.norm(direction)), 1e-9)
        y = np.cross(z, x)
        T = np.stack([x, y, z], axis=1)
        qx, qy, qz, qw = Rotation.from_matrix(T).as_quat()
        fov = 2.0 * float(np.arctan2(height / 2, float(np.linalg.norm(direction))))
        color = tuple(int(c) for c in scene.node_colors[node])
        handle = s.add_camera_frustum(
            f"/images/{node}", fov=fov, aspect=width / max(height, 1e-9), scale=scene.frustum_scale * 0.9,
            color=color, image=image, format="jpeg", jpeg_quality=70, thickness=0.001,
            wxyz=(qw, qx, qy, qz), position=tuple(scene.positions[node]))
        layer.append(handle)
        out[int(node)] = handle
    return out


def _css_rgb(rgb: Any) -> str:
    return f"rgb({int(rgb[0])},{int(rgb[1])},{int(rgb[2])})"


LEGEND_WIDTH_PX = 240
"""The legend is a side panel this wide, and the 3-D view fills the rest of the page: an
overlay covered part of the map (docs/design.md section 24)."""


def legend_html(scene: Scene3D) -> str:
    """A side panel (plain HTML and CSS, no scripts) saying what the colours and marks mean;
    the viewer's root element is moved right of it, so it never covers the map."""
    rows = [f"<b>{html.escape(scene.title)}</b>"]
    if scene.caption:
        rows.append(html.escape(scene.caption))
    if scene.scores is not None:
        stops = ",".join(_css_rgb(c) for c in score_colors(np.linspace(0, 1, 9), 9))
        rows.append(f"frustums: {html.escape(scene.score_label)} {scene.scores.min():.3f} "
                    f'<span style="display:inline-block;width:90px;height:10px;vertical-align:middle;'
                    f'background:linear-gradient(to right,{stops})"></span> {scene.scores.max():.3f}')
    else:
        stops = ",".join(_css_rgb(c) for c in colormap_rgb(np.linspace(0, 1, 9), TIME_COLORMAP, TIME_RANGE))
        rows.append(f'frustums: time along the walk, start <span style="display:inline-block;width:90px;'
                    f'height:10px;vertical-align:middle;background:linear-gradient(to right,{stops})">'
                    "</span> end")
    if scene.floor is not None:
        rows.append(f"floor grid: {scene.floor.cell:g} m cells (bold lines every {5 * scene.floor.cell:g} m)")
    if scene.thumbnails is not None and scene.thumbnails.images:
        rows.append(f"node images: {len(scene.thumbnails.images)} of {scene.num_nodes} nodes, inside their "
                    "frustums (zoom in; click one in the live viewer to see it large)")
    if scene.partition is not None:
        rows.append("angular partition: a diagram of viewing directions beside the map, not a place")
    marks = [("path", PATH_RGB, bool(len(scene.path_segments))), ("goal", GOAL_RGB, scene.goal is not None),
             ("start", START_RGB, scene.start is not None),
             ("traversal edges", EDGE_RGB["traversal"], bool(len(scene.edges.get("traversal", [])))),
             ("spatial edges", EDGE_RGB["spatial"], bool(len(scene.edges.get("spatial", []))))]
    rows += [f'<span style="color:{_css_rgb(rgb)}">■</span> {name}' for name, rgb, shown in marks if shown]
    if len(scene.points):
        rows.append(f"scene cloud: {len(scene.points)} points, coloured by height")
    return (f"<style>#root{{position:fixed!important;top:0;right:0;bottom:0;left:{LEGEND_WIDTH_PX}px;"
            "width:auto!important;height:auto!important}</style>"
            f'<div id="epg-legend" style="position:fixed;left:0;top:0;bottom:0;width:{LEGEND_WIDTH_PX}px;'
            "box-sizing:border-box;overflow:auto;z-index:10000;font:12px/1.45 system-ui,sans-serif;"
            'color:#222;background:#f7f7f5;border-right:1px solid #ddd;padding:10px 12px">'
            + "<br>".join(rows) + "</div>")


def export_html(scene: Scene3D, path: str | Path, dark_mode: bool = False) -> Path:
    """Write `scene` as one self-contained HTML file (offline; written atomically)."""
    viser = _viser()
    with _quiet():
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        populate(server, scene)
        page = server.scene.as_html(dark_mode=dark_mode)
    finally:
        with _quiet():
            server.stop()
    page = page.replace("<title>Viser</title>", f"<title>{html.escape(scene.title)}</title>", 1)
    body_end = page.rindex("</body>")
    page = page[:body_end] + legend_html(scene) + page[body_end:]
    out = Path(path)
    with atomic_output(out, suffixes=HTML_SUFFIXES) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return out


def text_query_problem(search: MapSearch | None) -> str | None:
    """Why text queries cannot run on this map (None when they can)."""
    if search is None:
        return "no map search given"
    try:
        encoder = search.encoder("semantic")
    except EpgError as exc:
        return str(exc)
    return None if encoder.supports_text else f"the semantic encoder '{encoder.name}' cannot embed text"


class LiveViewer:
    """A running viser server showing one scene, with its GUI: frustum size, layer toggles and,
    when the map's semantic encoder embeds text, a query box that recolours the frustums."""

    def __init__(self, server: viser.ViserServer, scene: Scene3D, search: MapSearch | None = None,
                 k: int = 5) -> None:
        self.server = server
        self.scene = scene
        self.search = search
        self.k = k
        self.handles = populate(server, scene)
        self.query_problem = text_query_problem(search)
        self._lock = threading.Lock()
        self.shown_node: int | None = None
        self._add_controls()

    @property
    def url(self) -> str:
        """The http address a browser on this machine opens."""
        host = self.server.get_host()
        return f"http://{'localhost' if host in ('0.0.0.0', '::') else host}:{self.server.get_port()}"

    def set_frustum_size(self, metres: float) -> None:
        self.handles.frustums.points = self.scene.frustums(metres)
        if self.handles.goal is not None:
            self.handles.goal.points = _goal_segments(self.scene, metres)

    def query(self, text: str) -> list[tuple[int, float]]:
        """Recolour the frustums by similarity to `text` (back to the scene's colours when
        empty); returns the top k (node, score). Raises EpgError when text cannot be embedded."""
        text = text.strip()
        with self._lock:
            if not text:
                self.handles.frustums.colors = self.scene.frustum_colors()
                self._results.content = ""
                return []
            if self.query_problem is not None or self.search is None:
                raise EpgError(f"text queries unavailable: {self.query_problem}")
            scores = text_scores(self.search, text)
            self.handles.frustums.colors = self.scene.frustum_colors(score_colors(scores, len(scores)))
            top = [(int(n), float(scores[n])) for n in np.argsort(-scores)[:self.k]]
            self._results.content = "\n".join(
                [f'"{text}": relevance {scores.min():.3f} .. {scores.max():.3f} (found from 0.5)', ""]
                + [f"{i + 1}. node {n} relevance {v:.3f}" for i, (n, v) in enumerate(top)])
            return top

    def show_node(self, node: int) -> None:
        """Show node `node`'s image (full size when the dataset is at hand) in the side panel."""
        image = None
        if self.search is not None:
            image = self.search.views.image_or_none(node)
        if image is None and self.scene.thumbnails is not None:
            image = self.scene.thumbnails.images.get(node)
        x, y, z = self.scene.positions[node]
        self._node_text.content = f"**node {node}** at ({x:.2f}, {y:.2f}, {z:.2f})" + (
            "" if image is not None else ": image not found")
        if image is not None:
            self._node_image.image = image
            self._node_image.visible = True
        self.shown_node = node

    def _on_image_click(self, node: int) -> Any:
        def callback(_: Any) -> None:
            self.show_node(node)

        return callback

    def show_layer(self, name: str, visible: bool) -> None:
        """Show or hide a layer (`cloud`, `edges`, `partition`)."""
        for node in self.handles.layers[name]:
            node.visible = visible

    def wait(self) -> None:
        """Serve until Ctrl-C or SIGINT (or SIGTERM raised as KeyboardInterrupt), then stop.
        SIGINT is handled even when the viewer was started with it ignored (a script's
        background job, `epg view MAP &`), as `epg serve` (uvicorn) handles it."""
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.default_int_handler) if main else None
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
            self.stop()

    def stop(self) -> None:
        with _quiet():
            self.server.stop()

    def _layer_toggle(self, name: str, box: viser.GuiCheckboxHandle) -> Callable[[object], None]:
        """The callback of layer `name`'s checkbox: show the layer while `box` is ticked."""
        return lambda _: self.show_layer(name, box.value)

    def _add_controls(self) -> None:
        gui, scene = self.server.gui, self.scene
        gui.add_markdown(f"**{scene.title}**" + (f"  \n{scene.caption}" if scene.caption else ""))
        default = scene.frustum_scale
        size = gui.add_slider("frustum size (m)", min=round(default / 10, 4), max=round(default * 6, 4),
                              step=round(default / 20, 4), initial_value=default)
        size.on_update(lambda _: self.set_frustum_size(size.value))
        for name, nodes in self.handles.layers.items():
            if nodes:
                box = gui.add_checkbox(f"show {name}", initial_value=True)
                box.on_update(self._layer_toggle(name, box))
        self._node_text = gui.add_markdown("click a node's image (inside its frustum) to see it here"
                                           if self.handles.images else "")
        self._node_image = gui.add_image(np.full((2, 2, 3), 255, np.uint8), label="node image",
                                         visible=False)
        for node, handle in self.handles.images.items():
            handle.on_click(self._on_image_click(node))
        if self.query_problem is not None:
            gui.add_markdown(f"text queries unavailable: {self.query_problem}")
            self._results = gui.add_markdown("")
            return
        text = gui.add_text("query", initial_value="")
        self._results = gui.add_markdown("")

        def on_text(_: Any) -> None:
            try:
                self.query(text.value)
            except EpgError as exc:
                self._results.content = f"error: {exc}"

        text.on_update(on_text)


def check_bindable(host: str) -> None:
    """Refuse a host this machine cannot listen on before starting viser (whose server thread
    would fail and leave the caller waiting forever)."""
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError, OSError) as exc:
        raise EpgError(f"cannot serve on host '{host}' ({getattr(exc, 'strerror', None) or exc})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        try:
            probe.bind(address)
        except OSError as exc:
            raise EpgError(f"cannot serve on host '{host}' ({exc.strerror or exc})") from None


def serve(scene: Scene3D, port: int = 8080, host: str = "127.0.0.1", search: MapSearch | None = None,
          k: int = 5, block: bool = False) -> LiveViewer:
    """Start a live viewer on `port` (0: any free one; a taken port moves to the next free one).

    With `block`, serve until Ctrl-C; otherwise return at once (call `.stop()` when done).
    """
    port = checks.count("port", port, 0, 65535)
    check_bindable(host)
    viser = _viser()
    with _quiet():
        server = viser.ViserServer(host=host, port=port, label="epg", verbose=False)
    try:
        viewer = LiveViewer(server, scene, search, k)
    except BaseException:
        with _quiet():
            server.stop()
        raise
    if block:
        viewer.wait()
    return viewer

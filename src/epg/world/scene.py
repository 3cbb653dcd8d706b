"""Multi-room indoor scenes: geometry, procedural and photo materials, surface labels.

A world is a grid of rectangular rooms (world frame: x along a row, y across rows, z up,
floor at z = 0). Adjacent rooms share a wall with a door. Each room has its own floor and
wall materials, furniture made of boxes and framed photos from scikit-image's bundled
sample images. The cat photo hangs in two different rooms so that a text query for it has
two distinct answers. Every triangle carries a material, a label id (`LABELS`) and the index
of the object it belongs to (`Scene.objects`). `free_space` is the floor a walker of
`BODY_RADIUS` can reach: `build_scene` refuses layouts that cut a room off, and
`epg.world.trajectory` plans its walks on it.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

UP = np.array([0.0, 0.0, 1.0])

CATEGORY_LABELS = ("unlabeled", "wall", "floor", "ceiling", "doorway", "table", "chair", "sofa",
                   "shelf", "book", "cabinet", "bed", "plant", "rug", "picture frame")

PICTURE_SOURCES = {
    "cat": "chelsea", "astronaut": "astronaut", "coffee": "coffee", "rocket": "rocket",
    "galaxy": "hubble_deep_field", "cameraman": "camera", "moon": "moon", "coins": "coins",
    "cells": "immunohistochemistry", "horse": "horse", "retina": "retina",
    "colorwheel": "colorwheel",
}
"""Picture name -> `skimage.data` function; all ship inside scikit-image (no download)."""

DUPLICATED_PICTURE = "cat"
"""The photo that hangs in two rooms (the disambiguation case)."""

LABELS: tuple[str, ...] = CATEGORY_LABELS + tuple(f"picture:{p}" for p in PICTURE_SOURCES)
"""Label id -> name; the same for every world so ids can be compared across worlds."""

LABEL_IDS = {name: i for i, name in enumerate(LABELS)}

OBSTACLE_LABELS = frozenset({"table", "chair", "sofa", "shelf", "cabinet", "bed", "plant"})

WALL_THICKNESS = 0.12
DOOR_WIDTH = 1.1
DOOR_HEIGHT = 2.1
ROOM_HEIGHT = 2.7
TEXTURE_SIZE = 512


@dataclass(frozen=True)
class Material:
    """A texture and how it maps: tiled every `tile_m` metres, or stretched once (photos)."""

    name: str
    texture: NDArray[np.uint8]
    """RGB [H, W, 3]; row 0 is the top of the image."""
    tile_m: float | None
    """Metres per texture repeat (world-aligned UVs); None for a photo mapped once."""


@dataclass(frozen=True)
class Room:
    """An axis-aligned room: interior bounds (inside the walls), height and light position."""

    index: int
    name: str
    interior: tuple[float, float, float, float]
    """x0, y0, x1, y1 of the free floor inside the walls."""
    cell: tuple[float, float, float, float]
    """x0, y0, x1, y1 of the grid cell, wall centres included."""
    height: float
    light: tuple[float, float, float]
    floor_style: str
    wall_style: str

    def to_json(self) -> dict[str, Any]:
        x0, y0, x1, y1 = self.interior
        return {"index": self.index, "name": self.name, "min": [x0, y0, 0.0],
                "max": [x1, y1, self.height], "floor": self.floor_style, "walls": self.wall_style}


@dataclass(frozen=True)
class Door:
    """An opening in the wall between rooms `rooms[0]` and `rooms[1]`."""

    index: int
    rooms: tuple[int, int]
    centre: tuple[float, float]
    axis: int
    """0: the wall is a line x = const (walk through along x); 1: a line y = const."""
    width: float
    height: float

    def passage(self) -> tuple[float, float, float, float]:
        """x0, y0, x1, y1 of the opening through the wall's thickness."""
        cx, cy = self.centre
        half_t, half_w = WALL_THICKNESS / 2, self.width / 2
        if self.axis == 0:
            return cx - half_t, cy - half_w, cx + half_t, cy + half_w
        return cx - half_w, cy - half_t, cx + half_w, cy + half_t

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "rooms": list(self.rooms), "centre": list(self.centre),
                "axis": "xy"[self.axis], "width": self.width, "height": self.height}


@dataclass
class SceneObject:
    """A named thing in the world (a table, a picture, a room's walls) with its bounding box."""

    name: str
    label: str
    room: int | None
    bbox_min: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.inf))
    bbox_max: NDArray[np.float64] = field(default_factory=lambda: np.full(3, -np.inf))
    normal: tuple[float, float, float] | None = None
    """Facing direction of a picture (into the room)."""

    @property
    def centre(self) -> NDArray[np.float64]:
        return (self.bbox_min + self.bbox_max) / 2

    @property
    def obstacle(self) -> bool:
        return self.label in OBSTACLE_LABELS

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "label": self.label,
                             "label_id": LABEL_IDS[self.label], "room": self.room,
                             "bbox_min": _rounded(self.bbox_min), "bbox_max": _rounded(self.bbox_max),
                             "centre": _rounded(self.centre)}
        if self.normal is not None:
            d["normal"] = list(self.normal)
        return d


@dataclass
class Scene:
    """Triangle soup grouped by material; per-vertex attributes are what the renderer draws."""

    vertices: NDArray[np.float32]
    """[V, 3] positions (three vertices per triangle, not shared)."""
    normals: NDArray[np.float32]
    uvs: NDArray[np.float32]
    lights: NDArray[np.float32]
    """[V, 3] position of the light of the room the surface belongs to."""
    faces: NDArray[np.int32]
    """[F, 3] vertex indices."""
    face_materials: NDArray[np.int32]
    face_labels: NDArray[np.int32]
    face_objects: NDArray[np.int32]
    materials: list[Material]
    objects: list[SceneObject]
    rooms: list[Room]
    doors: list[Door]
    seed: int

    @property
    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Min and max corner of all geometry."""
        v = self.vertices.astype(np.float64)
        return v.min(axis=0), v.max(axis=0)

    def triangles(self) -> NDArray[np.float64]:
        """[F, 3, 3] triangle corners."""
        return self.vertices.astype(np.float64)[self.faces]

    def labels_json(self) -> dict[str, Any]:
        """What `labels.json` holds: label names by id and every object."""
        return {"labels": {str(i): name for i, name in enumerate(LABELS)},
                "label_image_dtype": "uint8" if len(LABELS) < 256 else "uint16",
                "unlabeled": 0,
                "duplicated_picture": f"picture:{DUPLICATED_PICTURE}",
                "objects": [o.to_json() for o in self.objects]}


def _rounded(v: NDArray[np.float64]) -> list[float]:
    return [round(float(x), 4) for x in v]


# --------------------------------------------------------------------------- textures

def _fractal_noise(rng: np.random.Generator, size: int, beta: float = 2.0,
                   stretch: tuple[float, float] = (1.0, 1.0)) -> NDArray[np.float32]:
    """Tileable noise, zero mean and unit std: white noise shaped by a 1/f^beta spectrum.

    `stretch` (rows, columns) scales the frequencies of each axis: a large column stretch
    makes streaks along the rows (wood grain).
    """
    fy = np.fft.fftfreq(size)[:, None] * stretch[0]
    fx = np.fft.rfftfreq(size)[None, :] * stretch[1]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    shape = (size, size // 2 + 1)
    spectrum = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / f ** (beta / 2)
    spectrum[0, 0] = 0.0
    n = np.fft.irfft2(spectrum, s=(size, size))
    return ((n - n.mean()) / n.std()).astype(np.float32)


def _to_uint8(rgb: NDArray[np.floating]) -> NDArray[np.uint8]:
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def _colour(rng: np.random.Generator, hue: tuple[float, float], sat: tuple[float, float],
            val: tuple[float, float]) -> NDArray[np.float32]:
    """A random RGB colour in [0, 1] from hue (degrees), saturation and value ranges."""
    hsv = np.array([[[rng.uniform(*hue) / 2 % 180, rng.uniform(*sat) * 255,
                      rng.uniform(*val) * 255]]], dtype=np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def _grid(size: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Row and column coordinates in [0, 1) of a size x size texture."""
    t = ((np.arange(size, dtype=np.float32) + 0.5) / size).astype(np.float32, copy=False)
    return t[:, None], t[None, :]


def wood_planks(rng: np.random.Generator, colour: NDArray[np.float32], size: int = TEXTURE_SIZE,
                rows: int = 4) -> NDArray[np.uint8]:
    """Floor boards: `rows` planks with grain, per-board tint and dark joints."""
    y, x = _grid(size)
    grain = _fractal_noise(rng, size, 1.6, (1.0, 16.0))
    rings = np.sin(2 * np.pi * (y * rows * 5 + 0.35 * _fractal_noise(rng, size, 2.5, (1.0, 6.0))))
    row = np.minimum((y * rows).astype(int), rows - 1)
    ends = rng.random(rows)
    board = row * 2 + (x > ends[row])
    tint = rng.uniform(0.82, 1.12, 2 * rows).astype(np.float32)[board]
    shade = tint * (0.9 + 0.07 * grain + 0.05 * rings)
    joint = (np.mod(y * rows, 1.0) < 0.012) | (np.abs(x - ends[row]) < 1.5 / size)
    shade = np.where(joint, 0.45, shade)
    return _to_uint8(shade[..., None] * colour)


def tiles(rng: np.random.Generator, c1: NDArray[np.float32], c2: NDArray[np.float32],
          size: int = TEXTURE_SIZE, n: int = 4) -> NDArray[np.uint8]:
    """Checkered floor tiles with grout lines."""
    y, x = _grid(size)
    checker = ((np.floor(x * n) + np.floor(y * n)) % 2)[..., None]
    rgb = c1 * (1 - checker) + c2 * checker
    rgb = rgb * (1 + 0.04 * _fractal_noise(rng, size, 2.2))[..., None]
    grout = (np.mod(x * n, 1.0) < 0.02) | (np.mod(y * n, 1.0) < 0.02)
    return _to_uint8(np.where(grout[..., None], 0.55, rgb))


def stripes(rng: np.random.Generator, c1: NDArray[np.float32], c2: NDArray[np.float32],
            size: int = TEXTURE_SIZE, n: int = 8) -> NDArray[np.uint8]:
    """Striped wallpaper (vertical stripes when the texture's columns run along the wall)."""
    _, x = _grid(size)
    band = 0.5 + 0.5 * np.tanh(8 * np.sin(2 * np.pi * n * x))
    rgb = c1 * (1 - band[..., None]) + c2 * band[..., None]
    rgb = np.broadcast_to(rgb, (size, size, 3)) * (1 + 0.03 * _fractal_noise(rng, size, 2.5))[..., None]
    return _to_uint8(rgb)


def plaster(rng: np.random.Generator, colour: NDArray[np.float32],
            size: int = TEXTURE_SIZE) -> NDArray[np.uint8]:
    """Painted plaster: a flat colour with soft blotches and fine grain."""
    shade = 1 + 0.05 * _fractal_noise(rng, size, 2.8) + 0.025 * _fractal_noise(rng, size, 1.0)
    return _to_uint8(shade[..., None] * colour)


def bricks(rng: np.random.Generator, colour: NDArray[np.float32], size: int = TEXTURE_SIZE,
           rows: int = 8, cols: int = 4) -> NDArray[np.uint8]:
    """Running-bond brick wall with per-brick tint and mortar."""
    y, x = _grid(size)
    row = np.minimum((y * rows).astype(int), rows - 1)
    xs = np.mod(x * cols + 0.5 * (row % 2), cols)
    brick = row * cols + xs.astype(int)
    tint = rng.uniform(0.8, 1.15, rows * cols).astype(np.float32)[brick]
    shade = tint * (1 + 0.08 * _fractal_noise(rng, size, 1.8))
    mortar = (np.mod(y * rows, 1.0) < 0.08) | (np.mod(xs, 1.0) < 0.04)
    rgb = np.where(mortar[..., None], np.float32(0.78), shade[..., None] * colour)
    return _to_uint8(rgb)


def fabric(rng: np.random.Generator, colour: NDArray[np.float32],
           size: int = TEXTURE_SIZE // 2) -> NDArray[np.uint8]:
    """Woven cloth: a fine weave pattern with some mottling (sofas, beds, carpets)."""
    y, x = _grid(size)
    weave = np.sin(2 * np.pi * 48 * x) * np.sin(2 * np.pi * 48 * y)
    shade = 1 + 0.06 * weave + 0.05 * _fractal_noise(rng, size, 1.5)
    return _to_uint8(shade[..., None] * colour)


def wood(rng: np.random.Generator, colour: NDArray[np.float32],
         size: int = TEXTURE_SIZE // 2) -> NDArray[np.uint8]:
    """Furniture wood: grain without boards."""
    y, _ = _grid(size)
    grain = _fractal_noise(rng, size, 1.6, (1.0, 12.0))
    rings = np.sin(2 * np.pi * (y * 7 + 0.4 * _fractal_noise(rng, size, 2.5, (1.0, 5.0))))
    return _to_uint8((0.92 + 0.07 * grain + 0.05 * rings)[..., None] * colour)


def book_spines(rng: np.random.Generator, size: int = TEXTURE_SIZE // 2) -> NDArray[np.uint8]:
    """A row of books seen from the front: bands of random colours and widths."""
    widths = rng.integers(size // 40, size // 14, size)
    edges = np.cumsum(widths)
    count = int(np.searchsorted(edges, size)) + 1
    colours = np.stack([_colour(rng, (0, 360), (0.3, 0.8), (0.25, 0.85)) for _ in range(count)])
    band = np.searchsorted(edges, np.arange(size), side="right")
    rgb = np.broadcast_to(colours[band][None], (size, size, 3)).copy()
    rgb[:, edges[edges < size]] *= 0.4
    return _to_uint8(rgb * (1 + 0.04 * _fractal_noise(rng, size, 2.0))[..., None])


def foliage(rng: np.random.Generator, size: int = TEXTURE_SIZE // 2) -> NDArray[np.uint8]:
    """Leaves: green blotches of several shades."""
    n = _fractal_noise(rng, size, 1.2)
    light = np.array([0.35, 0.6, 0.25], np.float32)
    dark = np.array([0.08, 0.25, 0.08], np.float32)
    t = (0.5 + 0.5 * np.tanh(1.5 * n))[..., None]
    return _to_uint8(dark * (1 - t) + light * t)


FLOOR_STYLES = ("wood", "tiles", "carpet")
WALL_STYLES = ("plaster", "stripes", "bricks")


def _floor_texture(rng: np.random.Generator, style: str) -> tuple[NDArray[np.uint8], float]:
    """A floor texture and its repeat length in metres."""
    if style == "wood":
        return wood_planks(rng, _colour(rng, (20, 40), (0.4, 0.7), (0.45, 0.8))), 2.0
    if style == "tiles":
        return tiles(rng, _colour(rng, (0, 360), (0.0, 0.15), (0.8, 0.95)),
                     _colour(rng, (0, 360), (0.2, 0.5), (0.3, 0.6))), 1.6
    return fabric(rng, _colour(rng, (0, 360), (0.2, 0.5), (0.3, 0.6))), 0.5


def _wall_texture(rng: np.random.Generator, style: str) -> tuple[NDArray[np.uint8], float]:
    """A wall texture and its repeat length in metres."""
    if style == "plaster":
        return plaster(rng, _colour(rng, (0, 360), (0.05, 0.3), (0.75, 0.95))), 2.0
    if style == "stripes":
        return stripes(rng, _colour(rng, (0, 360), (0.1, 0.3), (0.8, 0.95)),
                       _colour(rng, (0, 360), (0.2, 0.5), (0.55, 0.85))), 1.2
    return bricks(rng, _colour(rng, (5, 25), (0.45, 0.7), (0.45, 0.7))), 1.0


@functools.cache
def picture_image(name: str) -> NDArray[np.uint8]:
    """The photo `name` (see PICTURE_SOURCES) as RGB uint8, longest side at most 512."""
    import skimage.data

    image = np.asarray(getattr(skimage.data, PICTURE_SOURCES[name])())
    if image.dtype == bool:
        image = np.where(image, 40, 235).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 4:
        alpha = image[..., 3:4].astype(np.float32) / 255
        image = (image[..., :3] * alpha + 255 * (1 - alpha)).astype(np.uint8)
    scale = 512 / max(image.shape[:2])
    if scale < 1:
        size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    image.setflags(write=False)
    return image


# --------------------------------------------------------------------------- geometry

Rect = tuple[float, float, float, float]


def _overlaps(a: Rect, b: Rect, margin: float = 0.0) -> bool:
    return (a[0] < b[2] + margin and b[0] < a[2] + margin
            and a[1] < b[3] + margin and b[1] < a[3] + margin)


def _inside(a: Rect, outer: Rect, margin: float = 0.0) -> bool:
    return (a[0] >= outer[0] + margin and a[1] >= outer[1] + margin
            and a[2] <= outer[2] - margin and a[3] <= outer[3] - margin)


@dataclass(frozen=True)
class _Side:
    """A wall of a room seen from inside: points `base + s * along`, normal into the room."""

    base: NDArray[np.float64]
    along: NDArray[np.float64]
    normal: NDArray[np.float64]
    length: float

    def point(self, s: float, depth: float = 0.0, z: float = 0.0) -> NDArray[np.float64]:
        return self.base + s * self.along + depth * self.normal + z * UP

    def footprint(self, s0: float, s1: float, depth: float) -> Rect:
        """The floor rectangle of something against this wall from s0 to s1, `depth` deep."""
        a, b = self.point(s0), self.point(s1, depth)
        return min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])


def _room_sides(interior: Rect) -> list[_Side]:
    """West, east, south, north walls of a room (normals +x, -x, +y, -y)."""
    x0, y0, x1, y1 = interior
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    return [_Side(np.array([x0, y0, 0]), ey, ex, y1 - y0),
            _Side(np.array([x1, y1, 0]), -ey, -ex, y1 - y0),
            _Side(np.array([x1, y0, 0]), -ex, ey, x1 - x0),
            _Side(np.array([x0, y1, 0]), ex, -ey, x1 - x0)]


class _MeshBuilder:
    """Accumulates quads and boxes with their material, label and object."""

    def __init__(self) -> None:
        self.corners: list[NDArray[np.float64]] = []
        self.normals: list[NDArray[np.float64]] = []
        self.uvs: list[NDArray[np.float64]] = []
        self.lights: list[NDArray[np.float64]] = []
        self.face_info: list[tuple[int, int, int]] = []
        self.materials: list[Material] = []
        self.material_index: dict[str, int] = {}
        self.objects: list[SceneObject] = []
        self.light: NDArray[np.float64] = np.zeros(3)

    def material(self, material: Material) -> int:
        if material.name not in self.material_index:
            self.material_index[material.name] = len(self.materials)
            self.materials.append(material)
        return self.material_index[material.name]

    def new_object(self, name: str, label: str, room: int | None,
                   normal: tuple[float, float, float] | None = None) -> int:
        self.objects.append(SceneObject(name, label, room, normal=normal))
        return len(self.objects) - 1

    def quad(self, p0: NDArray[np.float64], du: NDArray[np.float64], dv: NDArray[np.float64],
             material: int, obj: int, label: str | None = None) -> None:
        """A parallelogram p0, p0+du, p0+du+dv, p0+dv; it faces du x dv."""
        corners = np.array([p0, p0 + du, p0 + du + dv, p0 + dv], dtype=np.float64)
        normal = np.cross(du, dv)
        normal /= np.linalg.norm(normal)
        mat = self.materials[material]
        if mat.tile_m is None:
            uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float64)
        else:
            u_axis = du / np.linalg.norm(du)
            v_axis = dv / np.linalg.norm(dv)
            uv = np.stack([corners @ u_axis, corners @ v_axis], axis=1) / mat.tile_m
        for tri in ((0, 1, 2), (0, 2, 3)):
            self.corners.append(corners[list(tri)])
            self.uvs.append(uv[list(tri)])
            self.normals.append(normal)
            self.lights.append(self.light)
            self.face_info.append((material, LABEL_IDS[label or self.objects[obj].label], obj))
        o = self.objects[obj]
        o.bbox_min = np.minimum(o.bbox_min, corners.min(axis=0))
        o.bbox_max = np.maximum(o.bbox_max, corners.max(axis=0))

    def box(self, lo: Any, hi: Any, material: int, obj: int, label: str | None = None,
            bottom: bool = False) -> None:
        """An axis-aligned box; the bottom face only when asked (it is hidden on the floor)."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        dx, dy, dz = np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), np.array([0, 0, z1 - z0])
        faces = [(np.array([x0, y0, z1]), dx, dy), (np.array([x1, y0, z0]), dy, dz),
                 (np.array([x0, y1, z0]), -dy, dz), (np.array([x1, y1, z0]), -dx, dz),
                 (np.array([x0, y0, z0]), dx, dz)]
        if bottom:
            faces.append((np.array([x0, y0, z0]), dy, dx))
        for p0, du, dv in faces:
            self.quad(p0, du, dv, material, obj, label)

    def build(self, rooms: list[Room], doors: list[Door], seed: int) -> Scene:
        corners = np.concatenate(self.corners).astype(np.float32)
        n_faces = len(self.face_info)
        info = np.array(self.face_info, dtype=np.int32).reshape(n_faces, 3)
        order = np.argsort(info[:, 0], kind="stable")
        vertex_order = (order[:, None] * 3 + np.arange(3)).ravel()
        return Scene(
            vertices=corners[vertex_order],
            normals=np.repeat(np.array(self.normals, np.float32), 3, axis=0)[vertex_order],
            uvs=np.concatenate(self.uvs).astype(np.float32)[vertex_order],
            lights=np.repeat(np.array(self.lights, np.float32), 3, axis=0)[vertex_order],
            faces=np.arange(3 * n_faces, dtype=np.int32).reshape(n_faces, 3),
            face_materials=info[order, 0], face_labels=info[order, 1], face_objects=info[order, 2],
            materials=self.materials, objects=self.objects, rooms=rooms, doors=doors, seed=seed)


def _grid_shape(rooms: int) -> tuple[int, int]:
    """Rows and columns: a single row up to three rooms, then a near-square grid."""
    cols = rooms if rooms <= 3 else math.ceil(math.sqrt(rooms))
    return math.ceil(rooms / cols), cols


class _RoomFurnisher:
    """Places furniture and pictures in one room, keeping door areas and walkways free."""

    def __init__(self, mb: _MeshBuilder, rng: np.random.Generator, room: Room,
                 door_spans: list[list[tuple[float, float]]], shared: dict[str, int]) -> None:
        self.mb, self.rng, self.room = mb, rng, room
        self.sides = _room_sides(room.interior)
        self.door_spans = door_spans
        self.shared = shared
        self.footprints: list[Rect] = []
        self.keep_out: list[Rect] = []
        self.tall_spans: list[list[tuple[float, float]]] = [[] for _ in self.sides]
        self.counts: dict[str, int] = {}
        for side, spans in zip(self.sides, door_spans, strict=True):
            for s0, s1 in spans:
                self.keep_out.append(side.footprint(max(0.0, s0 - 0.45),
                                                    min(side.length, s1 + 0.45), 1.4))

    def _name(self, kind: str) -> str:
        k = self.counts.get(kind, 0)
        self.counts[kind] = k + 1
        return f"{self.room.name}/{kind}{k}"

    def _free(self, rect: Rect, margin: float) -> bool:
        return (_inside(rect, self.room.interior, -1e-6)
                and not any(_overlaps(rect, r, margin) for r in self.footprints)
                and not any(_overlaps(rect, r) for r in self.keep_out))

    def _wall_slot(self, width: float, depth: float, tries: int = 40
                   ) -> tuple[int, float, Rect] | None:
        """A random place against a wall: side index, start along it, footprint."""
        for _ in range(tries):
            i = int(self.rng.integers(len(self.sides)))
            side = self.sides[i]
            if side.length < width + 0.1:
                continue
            s0 = float(self.rng.uniform(0.02, side.length - width - 0.02))
            rect = side.footprint(s0, s0 + width, depth)
            if self._free(rect, 0.25):
                return i, s0, rect
        return None

    def _box_on_side(self, side: _Side, s0: float, s1: float, d0: float, d1: float, z0: float,
                     z1: float, material: int, obj: int, label: str | None = None) -> None:
        a, b = side.point(s0, d0, z0), side.point(s1, d1, z1)
        self.mb.box(np.minimum(a, b), np.maximum(a, b), material, obj, label)

    def against_wall(self, kind: str) -> bool:
        """A sofa, shelf, cabinet or bed against a random wall; False when nothing fits."""
        rng, mb, sh = self.rng, self.mb, self.shared
        sizes = {"sofa": (rng.uniform(1.6, 2.2), 0.9), "shelf": (rng.uniform(0.8, 1.3), 0.38),
                 "cabinet": (rng.uniform(0.8, 1.5), 0.48), "bed": (rng.uniform(1.4, 1.8), 2.05)}
        width, depth = sizes[kind]
        slot = self._wall_slot(width, depth)
        if slot is None:
            return False
        i, s0, rect = slot
        side, s1 = self.sides[i], s0 + width
        self.footprints.append(rect)
        obj = mb.new_object(self._name(kind), kind, self.room.index)
        box = functools.partial(self._box_on_side, side)
        if kind == "sofa":
            cloth = sh[f"fabric{self.room.index}"]
            box(s0, s1, 0.0, 0.22, 0.0, 0.85, cloth, obj)
            box(s0, s0 + 0.2, 0.22, depth, 0.0, 0.62, cloth, obj)
            box(s1 - 0.2, s1, 0.22, depth, 0.0, 0.62, cloth, obj)
            box(s0 + 0.2, s1 - 0.2, 0.22, depth - 0.02, 0.0, 0.43, cloth, obj)
        elif kind == "shelf":
            height = float(rng.uniform(1.7, 2.0))
            wood_m = sh["dark_wood"] if rng.random() < 0.5 else sh["light_wood"]
            box(s0, s0 + 0.03, 0.0, depth, 0.0, height, wood_m, obj)
            box(s1 - 0.03, s1, 0.0, depth, 0.0, height, wood_m, obj)
            box(s0 + 0.03, s1 - 0.03, 0.0, 0.02, 0.0, height, wood_m, obj)
            levels = np.linspace(0.05, height - 0.03, 5)
            for z in levels:
                box(s0 + 0.03, s1 - 0.03, 0.02, depth, z - 0.02, z + 0.01, wood_m, obj)
            for z0, z1 in itertools.pairwise(levels):
                top = z0 + 0.01 + float(rng.uniform(0.6, 0.85)) * (z1 - z0 - 0.03)
                box(s0 + 0.05, s1 - 0.05, 0.03, depth - 0.06, z0 + 0.01, top, sh["books"], obj,
                    "book")
            self.tall_spans[i].append((s0, s1))
        elif kind == "cabinet":
            height = float(rng.uniform(0.75, 1.0))
            paint = sh[f"paint{self.room.index}"]
            box(s0, s1, 0.0, depth, 0.0, height, paint, obj)
            box(s0 - 0.01, s1 + 0.01, 0.0, depth + 0.02, height, height + 0.03,
                sh["dark_wood"], obj)
        else:
            cloth = sh[f"fabric{self.room.index}"]
            box(s0, s1, 0.0, 0.06, 0.0, 1.05, sh["dark_wood"], obj)
            box(s0, s1, 0.06, depth, 0.0, 0.3, sh["dark_wood"], obj)
            box(s0 + 0.02, s1 - 0.02, 0.06, depth - 0.02, 0.3, 0.5, cloth, obj)
            box(s0 + 0.15, s1 - 0.15, 0.1, 0.5, 0.5, 0.62, sh["pillow"], obj)
        return True

    def plant(self) -> bool:
        """A potted plant in a free corner."""
        x0, y0, x1, y1 = self.room.interior
        corners = [(x0 + 0.05, y0 + 0.05), (x1 - 0.55, y0 + 0.05), (x0 + 0.05, y1 - 0.55),
                   (x1 - 0.55, y1 - 0.55)]
        for k in self.rng.permutation(len(corners)):
            cx, cy = corners[int(k)]
            rect = (cx, cy, cx + 0.5, cy + 0.5)
            if self._free(rect, 0.15):
                self.footprints.append(rect)
                obj = self.mb.new_object(self._name("plant"), "plant", self.room.index)
                height = float(self.rng.uniform(1.1, 1.6))
                self.mb.box((cx + 0.1, cy + 0.1, 0), (cx + 0.4, cy + 0.4, 0.35),
                            self.shared["pot"], obj)
                self.mb.box((cx, cy, 0.35), (cx + 0.5, cy + 0.5, height), self.shared["leaves"],
                            obj, bottom=True)
                return True
        return False

    def table(self) -> bool:
        """A table with chairs in the open floor, leaving walkways around it."""
        rng, mb = self.rng, self.mb
        x0, y0, x1, y1 = self.room.interior
        for attempt in range(60):
            shrink = 1.0 - 0.25 * (attempt // 20)
            length, width = rng.uniform(1.1, 1.6) * shrink, rng.uniform(0.7, 0.9) * shrink
            along_x = bool(rng.random() < 0.5)
            lx, ly = (length, width) if along_x else (width, length)
            cx, cy = float(rng.uniform(x0 + 1.5, x1 - 1.5)), float(rng.uniform(y0 + 1.5, y1 - 1.5))
            signs = (1, -1) if attempt < 40 else (int(rng.choice([1, -1])),)
            reach = width / 2 + 0.5
            lo = [cx - lx / 2, cy - ly / 2]
            hi = [cx + lx / 2, cy + ly / 2]
            axis = 1 if along_x else 0
            for sign in signs:
                if sign > 0:
                    hi[axis] = (cy, cx)[axis] + reach
                else:
                    lo[axis] = (cy, cx)[axis] - reach
            group = (lo[0], lo[1], hi[0], hi[1])
            if not (_inside(group, self.room.interior, 0.9) and self._free(group, 0.9)):
                continue
            self.footprints.append(group)
            wood_m = self.shared["light_wood"] if rng.random() < 0.5 else self.shared["dark_wood"]
            obj = mb.new_object(self._name("table"), "table", self.room.index)
            tx0, ty0, tx1, ty1 = cx - lx / 2, cy - ly / 2, cx + lx / 2, cy + ly / 2
            mb.box((tx0, ty0, 0.72), (tx1, ty1, 0.76), wood_m, obj, bottom=True)
            for px, py in ((tx0 + 0.04, ty0 + 0.04), (tx1 - 0.1, ty0 + 0.04),
                           (tx0 + 0.04, ty1 - 0.1), (tx1 - 0.1, ty1 - 0.1)):
                mb.box((px, py, 0), (px + 0.06, py + 0.06, 0.72), wood_m, obj)
            for sign in signs:
                off = sign * (width / 2 + 0.28)
                if along_x:
                    self._chair(cx, cy + off, 0, sign, wood_m)
                else:
                    self._chair(cx + off, cy, sign, 0, wood_m)
            return True
        return False

    def _chair(self, cx: float, cy: float, dx: int, dy: int, material: int) -> None:
        """A chair centred at (cx, cy) whose back is on the side (dx, dy) away from the table."""
        mb = self.mb
        obj = mb.new_object(self._name("chair"), "chair", self.room.index)
        h = 0.22
        mb.box((cx - h, cy - h, 0.42), (cx + h, cy + h, 0.46), material, obj, bottom=True)
        for px, py in ((cx - h, cy - h), (cx + h - 0.04, cy - h), (cx - h, cy + h - 0.04),
                       (cx + h - 0.04, cy + h - 0.04)):
            mb.box((px, py, 0), (px + 0.04, py + 0.04, 0.42), material, obj)
        bx, by = cx + dx * (h - 0.02), cy + dy * (h - 0.02)
        half = np.array([0.02 if dx else h, 0.02 if dy else h])
        mb.box((bx - half[0], by - half[1], 0.46), (bx + half[0], by + half[1], 0.92), material,
               obj)

    def rug(self) -> None:
        """A rug on the floor (walkable, distinct per room)."""
        x0, y0, x1, y1 = self.room.interior
        w, d = (x1 - x0) * self.rng.uniform(0.35, 0.5), (y1 - y0) * self.rng.uniform(0.35, 0.5)
        cx = (x0 + x1) / 2 + self.rng.uniform(-0.3, 0.3)
        cy = (y0 + y1) / 2 + self.rng.uniform(-0.3, 0.3)
        obj = self.mb.new_object(self._name("rug"), "rug", self.room.index)
        self.mb.quad(np.array([cx - w / 2, cy - d / 2, 0.004]), np.array([w, 0, 0]),
                     np.array([0, d, 0]), self.shared[f"rug{self.room.index}"], obj)

    def picture(self, name: str) -> bool:
        """A framed photo on a wall, clear of doors, tall furniture and other pictures."""
        image = picture_image(name)
        aspect = image.shape[0] / image.shape[1]
        width = float(self.rng.uniform(0.85, 1.25))
        height = width * aspect
        if height > 0.95:
            width, height = 0.95 / aspect, 0.95
        margin = 0.25
        for attempt in range(80):
            if attempt == 40:
                width, height = width * 0.7, height * 0.7
            i = int(self.rng.integers(len(self.sides)))
            side = self.sides[i]
            if side.length < width + 2 * margin:
                continue
            s0 = float(self.rng.uniform(margin, side.length - width - margin))
            s1 = s0 + width
            blocked = self.door_spans[i] + self.tall_spans[i]
            if any(s0 < b1 + margin and b0 - margin < s1 for b0, b1 in blocked):
                continue
            self.tall_spans[i].append((s0 - 0.1, s1 + 0.1))
            zc = max(float(self.rng.uniform(1.45, 1.65)), 1.12 + height / 2)
            nx, ny, nz = (round(float(c), 6) for c in side.normal)
            obj = self.mb.new_object(f"{self.room.name}/picture:{name}", f"picture:{name}",
                                     self.room.index, normal=(nx, ny, nz))
            mat = self.mb.material(Material(f"picture:{name}", image, None))
            z0, z1 = zc - height / 2, zc + height / 2
            self.mb.quad(side.point(s0, 0.025, z0), width * side.along, (z1 - z0) * UP, mat, obj)
            frame_m, b = self.shared["frame"], 0.035
            for fs0, fs1, fz0, fz1 in ((s0 - b, s1 + b, z0 - b, z0), (s0 - b, s1 + b, z1, z1 + b),
                                       (s0 - b, s0, z0, z1), (s1, s1 + b, z0, z1)):
                self._box_on_side(side, fs0, fs1, 0.0, 0.04, fz0, fz1, frame_m, obj,
                                  "picture frame")
            return True
        return False


BODY_RADIUS = 0.35
"""Metres a walker keeps from walls and furniture (shoulders plus a margin)."""
GRID_RESOLUTION = 0.05


@dataclass
class FreeSpace:
    """Walkable floor on a grid: cell [i, j] is centred at `origin + (j, i) * resolution`."""

    origin: NDArray[np.float64]
    resolution: float
    free: NDArray[np.bool_]
    """Inside a room or a door opening and not under furniture."""
    clearance: NDArray[np.float64]
    """Metres from the cell centre to the nearest wall or furniture (0 outside `free`)."""
    room: NDArray[np.int32]
    """Room index of each cell, -1 outside the rooms (door openings are -1)."""
    walkable: NDArray[np.bool_]
    """Reachable from every room with `BODY_RADIUS` of clearance."""

    def cell(self, xy: NDArray[np.float64]) -> tuple[int, int]:
        """Grid index (row, column) of the cell containing the point `xy`."""
        j, i = np.round((np.asarray(xy) - self.origin) / self.resolution).astype(int)
        return int(i), int(j)

    def centre(self, cells: NDArray[np.int64]) -> NDArray[np.float64]:
        """World xy [N, 2] of grid cells [N, 2] (row, column)."""
        return self.origin + np.asarray(cells)[:, ::-1] * self.resolution

    def clearance_at(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clearance (metres, bilinear) at points [N, 2]; 0 off the grid."""
        rc = ((np.asarray(xy) - self.origin) / self.resolution)[:, ::-1].T
        return ndimage.map_coordinates(self.clearance, rc, order=1, mode="constant", cval=0.0)


def _fill(mask: NDArray[np.generic], rect: Rect, origin: NDArray[np.float64], res: float,
          value: bool | int) -> None:
    """Set the cells whose centres lie in `rect` (x0, y0, x1, y1) to `value`."""
    j0, i0 = np.ceil((np.array(rect[:2]) - origin) / res - 1e-9).astype(int)
    j1, i1 = np.floor((np.array(rect[2:]) - origin) / res + 1e-9).astype(int)
    mask[max(i0, 0): i1 + 1, max(j0, 0): j1 + 1] = value


def free_space(scene: Scene, resolution: float = GRID_RESOLUTION) -> FreeSpace:
    """The walkable grid of a scene; raises RuntimeError if furniture cuts a room off."""
    lo, hi = scene.bounds
    origin = lo[:2] - 0.5
    shape = tuple(np.ceil((hi[:2] + 0.5 - origin) / resolution).astype(int)[::-1] + 1)
    free = np.zeros(shape, dtype=bool)
    room = np.full(shape, -1, dtype=np.int32)
    for r in scene.rooms:
        _fill(free, r.interior, origin, resolution, True)
        _fill(room, r.interior, origin, resolution, r.index)
    for door in scene.doors:
        _fill(free, door.passage(), origin, resolution, True)
    for obj in scene.objects:
        if obj.obstacle:
            rect = (obj.bbox_min[0], obj.bbox_min[1], obj.bbox_max[0], obj.bbox_max[1])
            _fill(free, rect, origin, resolution, False)
    clearance = np.clip(ndimage.distance_transform_edt(free) - 0.5, 0, None) * resolution
    components, _ = ndimage.label(clearance >= BODY_RADIUS, structure=np.ones((3, 3)))
    counts = np.bincount(components.ravel())
    counts[0] = 0
    walkable = components == int(np.argmax(counts))
    for r in scene.rooms:
        if not (walkable & (room == r.index)).any():
            raise RuntimeError(f"furniture cuts {r.name} off the other rooms")
    return FreeSpace(origin, resolution, free, clearance, room, walkable)


def build_scene(seed: int = 0, rooms: int = 3, ceiling: bool = True) -> Scene:
    """A deterministic world of `rooms` furnished rooms for `seed`.

    A draw whose furniture blocks the way into a room (rare) is replaced by another draw.
    """
    if rooms < 1:
        raise ValueError(f"rooms must be at least 1, got {rooms}")
    for attempt in range(20):
        scene = _build_scene(np.random.default_rng([seed, 0, attempt] if attempt else [seed, 0]),
                             seed, rooms, ceiling)
        try:
            free_space(scene)
        except RuntimeError:
            continue
        return scene
    raise RuntimeError(f"no walkable furniture layout found for seed {seed}")


def _build_scene(rng: np.random.Generator, seed: int, rooms: int, ceiling: bool) -> Scene:
    """Rooms on a grid, doors between neighbours, materials, shells, then furniture: one random
    stream in this order, so a seed gives the same world."""
    mb = _MeshBuilder()
    room_list = _layout_rooms(rng, rooms)
    doors = _place_doors(rng, room_list, _grid_shape(rooms)[1])
    shared = _materials(mb, rng, room_list)
    for room in room_list:
        _build_shell(mb, room, doors, shared, ceiling)
    for door in doors:
        _build_doorway(mb, door, shared["doorway"])
    _furnish(mb, rng, room_list, doors, shared)
    return mb.build(room_list, doors, seed)


def _layout_rooms(rng: np.random.Generator, rooms: int) -> list[Room]:
    """The rooms' cells on a grid of random widths, with their light and floor and wall styles."""
    n_rows, n_cols = _grid_shape(rooms)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(4.6, 6.2, n_cols))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(4.2, 5.6, n_rows))])
    half_t = WALL_THICKNESS / 2
    floor_offset, wall_offset = int(rng.integers(3)), int(rng.integers(3))
    room_list: list[Room] = []
    for r in range(rooms):
        i, j = divmod(r, n_cols)
        cell = (float(xs[j]), float(ys[i]), float(xs[j + 1]), float(ys[i + 1]))
        interior = (cell[0] + half_t, cell[1] + half_t, cell[2] - half_t, cell[3] - half_t)
        light = ((interior[0] + interior[2]) / 2, (interior[1] + interior[3]) / 2,
                 ROOM_HEIGHT - 0.3)
        room_list.append(Room(r, f"room{r}", interior, cell, ROOM_HEIGHT, light,
                              FLOOR_STYLES[(floor_offset + r) % 3],
                              WALL_STYLES[(wall_offset + r + r // 3) % 3]))
    return room_list


def _place_doors(rng: np.random.Generator, room_list: list[Room], n_cols: int) -> list[Door]:
    """A door between each room and its right and lower neighbours, at a random place on the wall."""
    rooms = len(room_list)
    doors: list[Door] = []
    for r, room in enumerate(room_list):
        j = r % n_cols
        for nb, axis in ((r + 1, 0), (r + n_cols, 1)):
            if nb >= rooms or (axis == 0 and j + 1 >= n_cols):
                continue
            lo, hi = (room.interior[1], room.interior[3]) if axis == 0 else \
                (room.interior[0], room.interior[2])
            c = float(rng.uniform(lo + 0.6 + DOOR_WIDTH / 2, hi - 0.6 - DOOR_WIDTH / 2))
            centre = (room.cell[2], c) if axis == 0 else (c, room.cell[3])
            doors.append(Door(len(doors), (r, nb), centre, axis, DOOR_WIDTH, DOOR_HEIGHT))
    return doors


def _materials(mb: _MeshBuilder, rng: np.random.Generator, room_list: list[Room]) -> dict[str, int]:
    """The materials every room shares, then each room's floor, wall, fabric, paint and rug."""
    shared = {
        "ceiling": mb.material(Material("ceiling", plaster(rng, np.array([0.93, 0.93, 0.9],
                                                                          np.float32)), 2.0)),
        "doorway": mb.material(Material("doorway", wood(rng, np.array([0.85, 0.82, 0.75],
                                                                       np.float32)), 1.0)),
        "light_wood": mb.material(Material("light_wood", wood(rng, _colour(
            rng, (28, 40), (0.35, 0.5), (0.7, 0.85))), 1.0)),
        "dark_wood": mb.material(Material("dark_wood", wood(rng, _colour(
            rng, (15, 30), (0.5, 0.7), (0.3, 0.45))), 1.0)),
        "books": mb.material(Material("books", book_spines(rng), 0.9)),
        "leaves": mb.material(Material("leaves", foliage(rng), 0.6)),
        "pot": mb.material(Material("pot", plaster(rng, np.array([0.6, 0.33, 0.2], np.float32),
                                                   TEXTURE_SIZE // 4), 0.5)),
        "frame": mb.material(Material("frame", wood(rng, np.array([0.18, 0.13, 0.1],
                                                                   np.float32)), 0.5)),
        "pillow": mb.material(Material("pillow", fabric(rng, np.array([0.92, 0.92, 0.88],
                                                                       np.float32)), 0.5)),
    }
    for room in room_list:
        k = room.index
        floor_tex, floor_tile = _floor_texture(rng, room.floor_style)
        wall_tex, wall_tile = _wall_texture(rng, room.wall_style)
        shared[f"floor{k}"] = mb.material(Material(f"floor{k}", floor_tex, floor_tile))
        shared[f"wall{k}"] = mb.material(Material(f"wall{k}", wall_tex, wall_tile))
        shared[f"fabric{k}"] = mb.material(Material(f"fabric{k}", fabric(
            rng, _colour(rng, (0, 360), (0.3, 0.7), (0.3, 0.75))), 0.5))
        shared[f"paint{k}"] = mb.material(Material(f"paint{k}", plaster(
            rng, _colour(rng, (0, 360), (0.2, 0.6), (0.5, 0.9)), TEXTURE_SIZE // 4), 1.0))
        rug_tex = (tiles(rng, _colour(rng, (0, 360), (0.4, 0.8), (0.4, 0.8)),
                         _colour(rng, (0, 360), (0.3, 0.7), (0.5, 0.9)), TEXTURE_SIZE // 2, 6)
                   if k % 2 else stripes(rng, _colour(rng, (0, 360), (0.4, 0.8), (0.4, 0.8)),
                                         _colour(rng, (0, 360), (0.2, 0.6), (0.6, 0.9)),
                                         TEXTURE_SIZE // 2, 5))
        shared[f"rug{k}"] = mb.material(Material(f"rug{k}", rug_tex, 1.5))

    return shared


def _furnish(mb: _MeshBuilder, rng: np.random.Generator, room_list: list[Room], doors: list[Door],
             shared: dict[str, int]) -> None:
    """Furniture against the walls, a table, a plant, a rug and pictures in every room; the
    duplicated picture hangs in the first and last rooms (the "which one?" case)."""
    rooms = len(room_list)
    pool = [p for p in PICTURE_SOURCES if p != DUPLICATED_PICTURE]
    pool = [pool[int(k)] for k in rng.permutation(len(pool))]
    twin_rooms = {0, rooms - 1}
    dealt = 0
    for room in room_list:
        sides = _room_sides(room.interior)
        spans = [_door_spans(side, room, doors) for side in sides]
        mb.light = np.array(room.light)
        furnisher = _RoomFurnisher(mb, rng, room, spans, shared)
        kinds = ["shelf", "sofa", "cabinet", "bed"]
        chosen = [kinds[int(k)] for k in rng.permutation(4)[: int(rng.integers(2, 4))]]
        for kind in chosen:
            furnisher.against_wall(kind)
        furnisher.table()
        if rng.random() < 0.8:
            furnisher.plant()
        furnisher.rug()
        twins = (2 if rooms == 1 else 1) if room.index in twin_rooms else 0
        for _ in range(twins):
            if not furnisher.picture(DUPLICATED_PICTURE):
                raise RuntimeError(f"no wall space for the {DUPLICATED_PICTURE} in {room.name}")
        for n in range(2):
            furnisher.picture(pool[(dealt + n) % len(pool)])
        dealt += 2


def _door_spans(side: _Side, room: Room, doors: list[Door]) -> list[tuple[float, float]]:
    """Intervals along a room's wall (in its `s` coordinate) cut out for doors."""
    spans = []
    for door in doors:
        if room.index not in door.rooms:
            continue
        centre = np.array([*door.centre, 0.0])
        offset = centre - side.base
        if abs(offset @ side.normal) > WALL_THICKNESS:
            continue
        s = float(offset @ side.along)
        spans.append((s - door.width / 2, s + door.width / 2))
    return sorted(spans)


def _build_shell(mb: _MeshBuilder, room: Room, doors: list[Door], shared: dict[str, int],
                 ceiling: bool) -> None:
    """Floor, ceiling and the inner faces of the four walls, with door holes."""
    k = room.index
    mb.light = np.array(room.light)
    x0, y0, x1, y1 = room.cell
    floor = mb.new_object(f"{room.name}/floor", "floor", k)
    mb.quad(np.array([x0, y0, 0.0]), np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]),
            shared[f"floor{k}"], floor)
    if ceiling:
        top = mb.new_object(f"{room.name}/ceiling", "ceiling", k)
        mb.quad(np.array([x0, y0, room.height]), np.array([0, y1 - y0, 0]),
                np.array([x1 - x0, 0, 0]), shared["ceiling"], top)
    walls = mb.new_object(f"{room.name}/walls", "wall", k)
    material = shared[f"wall{k}"]
    h = room.height
    for side in _room_sides(room.interior):
        cuts = _door_spans(side, room, doors)
        edges = [0.0, *[s for span in cuts for s in span], side.length]
        for s0, s1 in zip(edges[::2], edges[1::2], strict=True):
            if s1 - s0 > 1e-6:
                mb.quad(side.point(s0), (s1 - s0) * side.along, h * UP, material, walls)
        for s0, s1 in cuts:
            mb.quad(side.point(s0, z=DOOR_HEIGHT), (s1 - s0) * side.along,
                    (h - DOOR_HEIGHT) * UP, material, walls)


def _build_doorway(mb: _MeshBuilder, door: Door, material: int) -> None:
    """The two jambs and the lintel underside of a door opening."""
    mb.light = np.array([*door.centre, DOOR_HEIGHT])
    obj = mb.new_object(f"door{door.index}", "doorway", None)
    x0, y0, x1, y1 = door.passage()
    h = door.height
    if door.axis == 0:
        mb.quad(np.array([x1, y0, 0]), np.array([x0 - x1, 0, 0]), h * UP, material, obj)
        mb.quad(np.array([x0, y1, 0]), np.array([x1 - x0, 0, 0]), h * UP, material, obj)
    else:
        mb.quad(np.array([x0, y0, 0]), np.array([0, y1 - y0, 0]), h * UP, material, obj)
        mb.quad(np.array([x1, y1, 0]), np.array([0, y0 - y1, 0]), h * UP, material, obj)
    mb.quad(np.array([x0, y0, h]), np.array([0, y1 - y0, 0]), np.array([x1 - x0, 0, 0]),
            material, obj)


# --------------------------------------------------------------------------- mesh file

_FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("label", "<i4"), ("object", "<i4")])


def write_mesh_ply(scene: Scene, path: str | Path) -> None:
    """Binary little-endian PLY: float vertices, faces with `label` and `object` ids."""
    vertices = scene.vertices.astype("<f4")
    faces = np.zeros(len(scene.faces), dtype=_FACE_DTYPE)
    faces["n"] = 3
    faces["v"] = scene.faces
    faces["label"] = scene.face_labels
    faces["object"] = scene.face_objects
    header = ("ply\nformat binary_little_endian 1.0\n"
              "comment epg synthetic world; label and object names are in labels.json\n"
              f"element vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\n"
              "property list uchar int vertex_indices\nproperty int label\nproperty int object\n"
              "end_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
        f.write(faces.tobytes())


def read_mesh_ply(path: str | Path) -> tuple[NDArray[np.float32], NDArray[np.int32],
                                             NDArray[np.int32], NDArray[np.int32]]:
    """Vertices [V, 3], faces [F, 3], face labels [F] and face objects [F] of `write_mesh_ply`."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not a binary little-endian PLY written by epg")
    counts = {line.split()[1]: int(line.split()[2]) for line in header
              if line.startswith("element")}
    n_v, n_f = counts["vertex"], counts["face"]
    vertices = np.frombuffer(data, "<f4", n_v * 3, end).reshape(n_v, 3)
    faces = np.frombuffer(data, _FACE_DTYPE, n_f, end + n_v * 12)
    return (vertices.copy(), faces["v"].astype(np.int32), faces["label"].astype(np.int32),
            faces["object"].astype(np.int32))


MOVABLE_LABELS = ("chair", "plant", "table", "sofa", "cabinet", "shelf")
"""Furniture `move_objects` may displace (in this order of preference)."""
MOVE_DISTANCE_M = (0.5, 0.9)


def move_objects(scene: Scene, count: int, seed: int) -> tuple[Scene, list[dict[str, Any]]]:
    """The scene with `count` pieces of furniture displaced horizontally by up to 0.5-0.9 m
    (the longest of 8 random directions once kept inside their rooms; collisions with other
    furniture are not avoided: this is a picture of a changed place, not a layout), and what
    moved (name, label, centre before and after)."""
    rng = np.random.default_rng([seed, 7])
    candidates = [i for label in MOVABLE_LABELS for i, o in enumerate(scene.objects)
                  if o.label == label and o.room is not None]
    chosen = sorted(rng.permutation(candidates)[:count].tolist()) if candidates else []
    vertices = scene.vertices.copy()
    objects = list(scene.objects)
    moved = []
    for index in chosen:
        obj = scene.objects[index]
        x0, y0, x1, y1 = scene.rooms[int(obj.room)].interior
        angles, distance = rng.uniform(0, 2 * np.pi, 8), rng.uniform(*MOVE_DISTANCE_M)
        shifts = np.stack([np.cos(angles), np.sin(angles), np.zeros(8)], axis=1) * distance
        shifts[:, 0] = np.clip(shifts[:, 0], x0 - obj.bbox_min[0], x1 - obj.bbox_max[0])
        shifts[:, 1] = np.clip(shifts[:, 1], y0 - obj.bbox_min[1], y1 - obj.bbox_max[1])
        shift = shifts[int(np.argmax(np.linalg.norm(shifts, axis=1)))]
        corners = np.unique(scene.faces[scene.face_objects == index].reshape(-1))
        vertices[corners] += shift.astype(np.float32)
        objects[index] = replace(obj, bbox_min=obj.bbox_min + shift, bbox_max=obj.bbox_max + shift)
        moved.append({"name": obj.name, "label": obj.label, "from": _rounded(obj.centre),
                      "to": _rounded(obj.centre + shift)})
    return replace(scene, vertices=vertices, objects=objects), moved

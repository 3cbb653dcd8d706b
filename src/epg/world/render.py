"""Offscreen rendering of a `Scene` with moderngl on EGL (Mesa's llvmpipe on a CPU).

One pass writes three targets: colour, metric z-depth and the label id. The projection is
built straight from the pinhole intrinsics in OpenCV camera axes (x right, y down, z
forward) with the y axis of normalised device coordinates pointing down the image, so the
first row OpenGL reads back is image row 0 and pixel (u, v) is the ray through
`K^-1 [u, v, 1]` (pixel centres at integer coordinates). Depth is the camera-frame z of the
surface, interpolated per pixel (exact for planar triangles), not the non-linear depth buffer.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.world.scene import Scene

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"

_VERTEX_SHADER = """
#version 330
uniform mat4 view;
uniform mat4 proj;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_light;
in float in_label;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_light;
out float v_z;
flat out float v_label;
void main() {
    vec4 cam = view * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    v_light = in_light;
    v_z = cam.z;
    v_label = in_label;
    gl_Position = proj * cam;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_light;
in float v_z;
flat in float v_label;
layout(location = 0) out vec4 out_color;
layout(location = 1) out vec2 out_depth_label;
void main() {
    vec3 n = normalize(v_normal);
    vec3 to_light = v_light - v_world;
    float d = length(to_light);
    float lambert = max(dot(n, to_light / d), 0.0);
    float ambient = 0.5 + 0.08 * n.z;
    float shade = ambient + 0.75 * lambert / (1.0 + 0.045 * d * d);
    float corner = 1.0 - 0.18 * exp(-v_world.z / 0.25) * (1.0 - abs(n.z));
    vec3 c = texture(tex, v_uv).rgb * min(shade, 1.15) * corner;
    out_color = vec4(c, 1.0);
    out_depth_label = vec2(v_z, v_label);
}
"""


@dataclass
class RenderedFrame:
    """What one render returns; arrays are [H, W] with row 0 at the top of the image."""

    rgb: NDArray[np.uint8]
    """[H, W, 3] colour."""
    depth: NDArray[np.float32]
    """[H, W] camera z in metres, 0 where nothing was hit."""
    labels: NDArray[np.uint16]
    """[H, W] label ids (`scene.LABELS`), 0 where nothing was hit."""


def projection_matrix(intrinsics: Intrinsics, near: float, far: float) -> NDArray[np.float64]:
    """OpenCV-camera -> clip space: NDC x = 2 (u + 1/2) / W - 1, NDC y = 2 (v + 1/2) / H - 1.

    Window coordinates then equal (u + 1/2, v + 1/2): the pixel centre convention of OpenCV
    shifted to OpenGL's, with image row v stored at framebuffer row v.
    """
    w, h = intrinsics.width, intrinsics.height
    P = np.zeros((4, 4))
    P[0, 0] = 2 * intrinsics.fx / w
    P[0, 2] = 2 * (intrinsics.cx + 0.5) / w - 1
    P[1, 1] = 2 * intrinsics.fy / h
    P[1, 2] = 2 * (intrinsics.cy + 0.5) / h - 1
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def create_egl_context() -> Any:
    """A headless OpenGL 3.3 context through EGL; EpgError naming the packages when missing."""
    try:
        import moderngl
    except ImportError as exc:
        raise EpgError(f"moderngl is not installed ({exc}): pip install 'epg[world]'") from None
    try:
        settings: dict[str, Any] = {"backend": "egl"}  # the stubs type **settings as dicts
        return moderngl.create_standalone_context(require=330, **settings)
    except Exception as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise EpgError(f"cannot create an OpenGL context with EGL ({reason}); on Debian/Ubuntu "
                       f"install: apt-get install {EGL_PACKAGES}") from None


class Renderer:
    """Renders colour, depth and labels of a scene for camera poses `T_world_cam`.

    Use as a context manager, or call `close()`; one GL context per renderer. Anisotropic
    texture filtering sharpens floors seen at grazing angles but costs about 4x on llvmpipe.
    """

    def __init__(self, scene: Scene, intrinsics: Intrinsics, near: float = 0.05,
                 far: float = 60.0, anisotropy: float = 1.0) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        self.near, self.far = near, far
        self.ctx = create_egl_context()
        try:
            self._setup(anisotropy)
        except Exception:
            self.ctx.release()
            raise

    def _setup(self, anisotropy: float) -> None:
        import moderngl

        ctx, scene = self.ctx, self.scene
        size = (self.intrinsics.width, self.intrinsics.height)
        self.prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.prog["proj"].write(projection_matrix(self.intrinsics, self.near, self.far)
                                .T.astype("f4").tobytes())
        labels = scene.face_labels.repeat(3).astype(np.float32)[:, None]
        data = np.hstack([scene.vertices, scene.normals, scene.uvs, scene.lights, labels])
        self.vbo = ctx.buffer(np.ascontiguousarray(data, dtype="f4").tobytes())
        self.textures = []
        for material in scene.materials:
            image = np.ascontiguousarray(material.texture)
            texture = ctx.texture((image.shape[1], image.shape[0]), 3, image.tobytes(),
                                  alignment=1)
            texture.build_mipmaps()
            texture.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
            texture.anisotropy = anisotropy
            if material.tile_m is None:
                texture.repeat_x = texture.repeat_y = False
            self.textures.append(texture)
        face_rooms = np.array([-1 if o.room is None else o.room for o in scene.objects],
                              dtype=np.int64)[scene.face_objects]
        order = np.lexsort((scene.face_materials, face_rooms))
        key = face_rooms[order] * len(scene.materials) + scene.face_materials[order]
        starts = np.flatnonzero(np.diff(key, prepend=-(10**9)))
        ends = [*starts[1:], len(order)]
        self.groups: dict[int, list[tuple[Any, Any]]] = {}
        for start, end in zip(starts, ends, strict=True):
            faces = order[start:end]
            ibo = ctx.buffer(scene.faces[faces].astype("i4").tobytes())
            vao = ctx.vertex_array(
                self.prog, [(self.vbo, "3f 3f 2f 3f 1f", "in_pos", "in_normal", "in_uv",
                             "in_light", "in_label")], index_buffer=ibo, index_element_size=4)
            room = int(face_rooms[faces[0]])
            material_id = int(scene.face_materials[faces[0]])
            self.groups.setdefault(room, []).append((vao, self.textures[material_id]))
        self.rooms = np.array([r.interior for r in scene.rooms], dtype=np.float64)
        self.color = ctx.renderbuffer(size, components=4)
        self.depth_label = ctx.renderbuffer(size, components=2, dtype="f4")
        self.zbuffer = ctx.depth_renderbuffer(size)
        self.fbo = ctx.framebuffer([self.color, self.depth_label], self.zbuffer)
        self.prog["tex"].value = 0

    def render(self, T_world_cam: NDArray[np.float64]) -> RenderedFrame:
        """Colour, metric z-depth (0 = nothing) and label ids seen from `T_world_cam`."""
        import moderngl

        ctx = self.ctx
        view = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
        self.prog["view"].write(view.T.astype("f4").tobytes())
        self.fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        for room in self._draw_order(T_world_cam[:2, 3]):
            for vao, texture in self.groups.get(room, ()):
                texture.use(0)
                vao.render(moderngl.TRIANGLES)
        w, h = self.intrinsics.width, self.intrinsics.height
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0, alignment=1), np.uint8)
        zl = np.frombuffer(self.fbo.read(components=2, attachment=1, dtype="f4"), np.float32)
        zl = zl.reshape(h, w, 2)
        return RenderedFrame(rgb.reshape(h, w, 3), zl[..., 0].copy(), zl[..., 1].astype(np.uint16))

    def _draw_order(self, xy: NDArray[np.float64]) -> list[int]:
        """Rooms nearest the camera first, door openings second: early depth tests then
        skip most hidden fragments, which matters on a software rasteriser."""
        gap = np.maximum(np.maximum(self.rooms[:, :2] - xy, xy - self.rooms[:, 2:]), 0)
        near = [int(r) for r in np.argsort(np.hypot(gap[:, 0], gap[:, 1]), kind="stable")]
        return [near[0], -1, *near[1:]]

    def close(self) -> None:
        """Free the GL objects and the context."""
        self.ctx.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

"""Everything the renderer puts on the GPU, and the passes that draw a frame.

Per frame, the Python side uploads one texture and issues a fixed number of draw calls: with
FK on the GPU (the default) the pose texture, from which one transform-feedback pass writes the
joint palette (:meth:`Scene.pose_on_gpu`); with FK on the CPU the palette itself
(:mod:`livemocap.render.posing`). Skinning, bone and joint overlays, contact shadows and
name-tag placement all read the palette in their vertex shaders.

Passes, in order: GPU FK (no rasterization); sky gradient (a plain clear on software
rasterizers, where a full-screen pass costs milliseconds); ground with grid (depth written);
contact shadow blobs (MAX into the alpha channel); shadow resolve over the same quads (darken by
alpha, clear it); bodies (LBS, DQS or static); markers; skeleton bones and joints (over the
bodies); text (name tags, labels, HUD).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from livemocap.errors import RenderError
from livemocap.render.camera import OrbitCamera
from livemocap.render.font import glyph_atlas
from livemocap.render.posing import PALETTE_WIDTH
from livemocap.render.text import INSTANCE_FLOATS

__all__ = [
    "MARKER_WIDTH",
    "SKINNING_MODES",
    "SLOT_COLORS",
    "BodyDraw",
    "GpuMesh",
    "Scene",
    "SceneOptions",
    "TextLayer",
    "load_shader",
]

F32 = NDArray[np.float32]

#: Skinning modes of the body shader: linear blend, dual quaternion, or none (bind pose).
SKINNING_MODES = ("lbs", "dqs", "static")
_SKINNING_DEFINE = {"static": 0, "lbs": 1, "dqs": 2}
#: Markers per marker-texture row.
MARKER_WIDTH = 4096

_UNIT_PALETTE = 0
_UNIT_MARKERS = 1
_UNIT_FONT = 2
_UNIT_POSES = 3


def _linear(rgb: tuple[float, float, float]) -> tuple[float, float, float]:
    # Shaders work in sRGB squared and write sqrt(): a gamma of 2 instead of 2.2, because pow()
    # per pixel is expensive on a software rasterizer and the difference is hard to see.
    r, g, b = (c * c for c in rgb)
    return (r, g, b)


#: Colour per subject slot (linear RGB), from sRGB picks that stay apart on grey ground.
SLOT_COLORS: tuple[tuple[float, float, float], ...] = tuple(
    _linear(c)
    for c in (
        (0.86, 0.58, 0.40),
        (0.40, 0.62, 0.86),
        (0.50, 0.78, 0.48),
        (0.90, 0.76, 0.34),
        (0.74, 0.50, 0.82),
        (0.36, 0.78, 0.76),
        (0.92, 0.50, 0.54),
        (0.70, 0.68, 0.62),
    )
)
_SLOT_BYTES = np.array(SLOT_COLORS, dtype=np.float32).tobytes()

_SKY_TOP = _linear((0.42, 0.47, 0.55))
_SKY_HORIZON = _linear((0.70, 0.72, 0.74))
_SKY_CLEAR = (0.70, 0.72, 0.74)  # the horizon colour as written (sRGB)
_GROUND = _linear((0.46, 0.47, 0.48))
_GRID_LINE = _linear((0.66, 0.67, 0.69))


def load_shader(name: str) -> str:
    """Source text of ``livemocap/render/shaders/<name>``."""
    try:
        return resources.files("livemocap.render").joinpath("shaders", name).read_text("utf-8")
    except (FileNotFoundError, OSError) as exc:
        raise RenderError(f"shader {name} is missing from the installed package: {exc}") from None


class _Uniforms:
    """A program's uniforms by name, remembering what was last written, so that a frame only
    pays for uniforms that changed (moderngl's name lookup and writes cost microseconds each).
    Uniforms a shader variant optimized away are silently skipped."""

    def __init__(self, prog: Any) -> None:
        import moderngl

        self._members = {n: prog[n] for n in prog if isinstance(prog[n], moderngl.Uniform)}
        self._last: dict[str, Any] = {}

    def set(self, name: str, value: Any) -> None:
        """Set a uniform's value (a number, bool or tuple) if it changed."""
        u = self._members.get(name)
        if u is not None and self._last.get(name) != value:
            u.value = value
            self._last[name] = value

    def put(self, name: str, data: bytes) -> None:
        """Write a uniform's raw bytes if they changed."""
        u = self._members.get(name)
        if u is not None and self._last.get(name) != data:
            u.write(data)
            self._last[name] = data


def _with_defines(source: str, defines: dict[str, object]) -> str:
    if not defines:
        return source
    head, _, rest = source.partition("\n")
    lines = "".join(f"#define {k} {v}\n" for k, v in defines.items())
    return f"{head}\n{lines}{rest}"


@dataclass
class SceneOptions:
    """What a frame shows.

    Attributes:
        skinning: "lbs", "dqs" or "static".
        show_body, show_skeleton, show_joints, show_markers, marker_labels, name_tags,
        show_grid, shadows, background: layers on or off.
        flat: bodies in plain white on black and nothing else (silhouette checks).
        grid_spacing: metres between major grid lines.
        bone_width: pixels at a bone's parent end.
        joint_radius, marker_radius: pixels.
    """

    skinning: str = "lbs"
    show_body: bool = True
    show_skeleton: bool = True
    show_joints: bool = True
    show_markers: bool = True
    marker_labels: bool = False
    name_tags: bool = True
    show_grid: bool = True
    shadows: bool = True
    background: bool = True
    flat: bool = False
    grid_spacing: float = 1.0
    bone_width: float = 7.0
    joint_radius: float = 3.5
    marker_radius: float = 3.0


class GpuMesh:
    """One body's vertex and index buffers, with a vertex array per body program.

    Args:
        scene: the owning scene.
        vertices: (V, 3) bind-pose positions in the render world (metres, Y up).
        normals: (V, 3) unit normals, render world.
        joints: (V, 4) subject-local joint indices (< 65536).
        weights: (V, 4) weights, rows summing to 1 (0 for unused slots).
        faces: (T, 3) vertex indices.
    """

    _DTYPE = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("j", "<u2", 4), ("w", "<f4", 4)])

    def __init__(
        self,
        scene: Scene,
        vertices: ArrayLike,
        normals: ArrayLike,
        joints: ArrayLike,
        weights: ArrayLike,
        faces: ArrayLike,
    ) -> None:
        v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        f = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
        j = np.asarray(joints).reshape(len(v), 4)
        if j.size and (j.min() < 0 or j.max() > 0xFFFF):
            raise RenderError("body joint indices must be in [0, 65535]")
        if f.size and int(f.max()) >= len(v):
            raise RenderError(f"body face index {int(f.max())} >= vertex count {len(v)}")
        data = np.zeros(len(v), dtype=self._DTYPE)
        data["p"] = v
        data["n"] = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        data["j"] = j
        data["w"] = np.asarray(weights, dtype=np.float32).reshape(-1, 4)
        self.scene = scene
        self.n_vertices = len(v)
        self.n_indices = f.size
        self.vbo = scene.track(scene.ctx.buffer(data.tobytes()))
        self.ibo = scene.track(scene.ctx.buffer(f.tobytes()))
        self.vaos: dict[str, Any] = {}
        for mode in SKINNING_MODES:
            prog = scene.programs[f"body_{mode}"]
            fmt = "3f 3f 4u2 4f" if mode != "static" else "3f 3f 8x 16x"
            names = ["in_position", "in_normal", "in_joints", "in_weights"]
            if mode == "static":
                names = names[:2]
            self.vaos[mode] = scene.track(
                scene.ctx.vertex_array(prog, [(self.vbo, fmt, *names)], self.ibo, 4)
            )
        capture = scene.programs["capture"]
        self.capture_vao = scene.track(
            scene.ctx.vertex_array(capture, [(self.vbo, "3f 3f 4u2 4f", *_ATTRS)])
        )

    def release(self) -> None:
        """Free the GPU buffers."""
        for vao in (*self.vaos.values(), self.capture_vao):
            self.scene.untrack(vao)
        self.vaos = {}
        self.scene.untrack(self.ibo)
        self.scene.untrack(self.vbo)


_ATTRS = ("in_position", "in_normal", "in_joints", "in_weights")


@dataclass
class BodyDraw:
    """One body to draw: its mesh, its subject's first global joint, colour slot, staleness,
    and whether its back faces may be culled (closed, consistently wound meshes)."""

    mesh: GpuMesh
    base: int
    slot: int = 0
    stale: bool = False
    cull: bool = False


class TextLayer:
    """A buffer of glyph instances (see :mod:`livemocap.render.text`), drawn in one call."""

    def __init__(self, scene: Scene, capacity: int = 256) -> None:
        self.scene = scene
        self.count = 0
        self.capacity = 0
        self.vbo: Any = None
        self.vao: Any = None
        self._allocate(capacity)

    def _allocate(self, capacity: int) -> None:
        if self.vao is not None:
            self.scene.untrack(self.vao)
            self.scene.untrack(self.vbo)
        self.capacity = capacity
        ctx = self.scene.ctx
        self.vbo = self.scene.track(ctx.buffer(reserve=capacity * INSTANCE_FLOATS * 4))
        self.vao = self.scene.track(
            ctx.vertex_array(
                self.scene.programs["text"],
                [(self.vbo, "4f 4f 2f 4f/i", "i_anchor", "i_rect", "i_glyph", "i_color")],
            )
        )

    def set(self, instances: F32) -> None:
        """Replace the layer's instances ((K, 14) float32)."""
        k = len(instances)
        if k > self.capacity:
            self._allocate(max(k, 2 * self.capacity))
        if k:
            self.vbo.write(np.ascontiguousarray(instances, dtype=np.float32))
        self.count = k

    def release(self) -> None:
        """Free the GPU buffers."""
        if self.vao is not None:
            self.scene.untrack(self.vao)
            self.scene.untrack(self.vbo)
            self.vao = self.vbo = None
        self.count = 0


class Scene:
    """GPU programs, textures and draw passes of the renderer.

    Args:
        ctx: a moderngl context (OpenGL 3.3 core or later).
        gradient: draw the sky as a gradient (default: unless the context is a software
            rasterizer, which gets a plain clear of the horizon colour).
    """

    def __init__(self, ctx: Any, *, gradient: bool | None = None) -> None:
        import moderngl

        from livemocap.render.context import is_software

        self.ctx = ctx
        self.gradient = not is_software(ctx) if gradient is None else gradient
        self._mgl = moderngl
        self._objects: set[Any] = set()
        ctx.includes["palette.glsl"] = load_shader("palette.glsl")
        self.programs: dict[str, Any] = {}
        for mode, value in _SKINNING_DEFINE.items():
            self.programs[f"body_{mode}"] = self._program(
                "body.vert", "body.frag", {"SKINNING": value}
            )
        self.programs["capture"] = self._program(
            "capture.vert", None, varyings=["out_position", "out_normal"]
        )
        self.programs["sky"] = self._program("fullscreen.vert", "sky.frag")
        self.programs["resolve"] = self._program("shadow.vert", "resolve.frag")
        self.programs["ground"] = self._program("ground.vert", "ground.frag")
        self.programs["shadow"] = self._program("shadow.vert", "shadow.frag")
        self.programs["bone"] = self._program("bone.vert", "bone.frag")
        self.programs["joint"] = self._program("disc.vert", "disc.frag")
        self.programs["marker"] = self._program("disc.vert", "disc.frag", {"MARKERS": 1})
        self.programs["text"] = self._program("text.vert", "text.frag")
        self.programs["fk"] = self._program(
            "fk.vert",
            None,
            varyings=["o_skin_real", "o_skin_dual", "o_skin_translation", "o_bind", "o_style"],
        )
        self.u = {name: _Uniforms(prog) for name, prog in self.programs.items()}
        self._empty: dict[str, Any] = {
            name: self.track(ctx.vertex_array(self.programs[name], []))
            for name in ("sky", "resolve", "ground", "shadow", "joint", "marker", "fk")
        }
        for name in ("bone", "joint", "marker", "shadow", "resolve", "text"):
            self._uniform(name, "u_palette", _UNIT_PALETTE)
        for name in ("marker", "text"):
            self._uniform(name, "u_markers", _UNIT_MARKERS)
        self._uniform("text", "u_font", _UNIT_FONT)
        self._uniform("fk", "u_poses", _UNIT_POSES)
        self._uniform("fk", "u_palette", _UNIT_PALETTE)
        for name in ("body_lbs", "body_dqs", "capture"):
            self._uniform(name, "u_palette", _UNIT_PALETTE)
        for name in ("bone", "joint", "marker"):
            self._write(name, "u_colors", _SLOT_BYTES)
        atlas = glyph_atlas()
        self.font = self.track(
            ctx.texture((atlas.shape[1], atlas.shape[0]), 1, np.ascontiguousarray(atlas))
        )
        self.font.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.palette: Any = None
        self.poses: Any = None
        self._fk_out: Any = None
        self.palette_rows = 0
        self.n_joints = 0
        self._bones: Any = None
        self._bone_vao: Any = None
        self.n_bones = 0
        self.markers: Any = None
        self.marker_rows = 0
        self.n_markers = 0
        self.marker_groups: list[tuple[int, int]] = []
        self._allocate_palette(1)
        self._allocate_markers(1)

    # ----------------------------------------------------------------- resources

    def track(self, obj: Any) -> Any:
        """Register a GPU object so that :attr:`live_objects` counts it; returns it."""
        self._objects.add(obj)
        return obj

    def untrack(self, obj: Any) -> None:
        """Release a GPU object made with :meth:`track`."""
        if obj in self._objects:
            self._objects.discard(obj)
            obj.release()

    @property
    def live_objects(self) -> int:
        """GPU objects (buffers, textures, vertex arrays, programs) this scene holds now."""
        return len(self._objects)

    def _program(
        self,
        vert: str,
        frag: str | None,
        defines: dict[str, object] | None = None,
        varyings: list[str] | None = None,
    ) -> Any:
        d = defines or {}
        try:
            prog = self.ctx.program(
                vertex_shader=_with_defines(load_shader(vert), d),
                fragment_shader=None if frag is None else _with_defines(load_shader(frag), d),
                varyings=varyings or (),
            )
        except Exception as exc:  # moderngl raises plain Exception with the compiler log
            raise RenderError(f"shader {vert}/{frag} does not compile: {exc}") from None
        return self.track(prog)

    def _uniform(self, prog: str, name: str, value: Any) -> None:
        self.u[prog].set(name, value)

    def _write(self, prog: str, name: str, data: bytes) -> None:
        self.u[prog].put(name, data)

    def _allocate_palette(self, rows: int) -> None:
        for obj in (self._fk_out, self.poses, self.palette):
            if obj is not None:
                self.untrack(obj)
        self.palette = self.track(self.ctx.texture((PALETTE_WIDTH, rows), 4, dtype="f4"))
        self.palette.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
        self.poses = self.track(self.ctx.texture((PALETTE_WIDTH, rows), 4, dtype="f4"))
        self.poses.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
        # GPU FK's transform feedback target, copied into the palette texture on the GPU; it
        # holds the whole palette image (upload_static writes it), so a pass that fails leaves
        # the static texels and what lies past the last joint as they were uploaded.
        self._fk_out = self.track(self.ctx.buffer(bytes(PALETTE_WIDTH * rows * 16)))
        self.palette_rows = rows

    def _allocate_markers(self, rows: int) -> None:
        if self.markers is not None:
            self.untrack(self.markers)
        self.markers = self.track(self.ctx.texture((MARKER_WIDTH, rows), 4, dtype="f4"))
        self.markers.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
        self.marker_rows = rows

    def set_layout(self, n_joints: int, rows: int, bone_joints: ArrayLike) -> None:
        """Prepare for a palette of ``n_joints`` joints in ``rows`` texture rows, with bones
        drawn to each global joint index in ``bone_joints`` (K,) from its parent."""
        if rows != self.palette_rows:
            self._allocate_palette(rows)
        self.n_joints = n_joints
        if self._bone_vao is not None:
            self.untrack(self._bone_vao)
            self.untrack(self._bones)
            self._bone_vao = self._bones = None
        bones = np.ascontiguousarray(bone_joints, dtype=np.int32).reshape(-1)
        self.n_bones = len(bones)
        if self.n_bones:
            self._bones = self.track(self.ctx.buffer(bones.tobytes()))
            self._bone_vao = self.track(
                self.ctx.vertex_array(self.programs["bone"], [(self._bones, "1i/i", "i_joint")])
            )

    def upload_palette(self, image: F32) -> None:
        """Write the (rows, PALETTE_WIDTH, 4) float32 palette image (see posing.SkinPalette)."""
        rows = image.shape[0]
        if rows != self.palette_rows:
            self._allocate_palette(rows)
        self.palette.write(image)

    def upload_static(self, image: F32) -> None:
        """For GPU FK: write the (rows, PALETTE_WIDTH, 4) float32 palette image (its static
        texels are what matters; see posing.SkinPalette.static_version) into the palette
        texture and into the pass's output buffer, which :meth:`pose_on_gpu` then overwrites
        joint by joint."""
        self.upload_palette(image)
        self._fk_out.write(np.ascontiguousarray(image, dtype=np.float32))

    def pose_on_gpu(self, pose_image: F32, n_joints: int) -> None:
        """Forward kinematics on the GPU: write the (rows, PALETTE_WIDTH, 4) float32 pose
        texture (``posing.SkinPalette.pack``), pose ``n_joints`` joints from it in one vertex
        pass captured with transform feedback (``shaders/fk.vert``: a vertex per joint, which
        on a software rasterizer runs without rasterizing anything), and copy the result into
        the palette texture on the GPU. The palette's static texels (3 and 4) must be uploaded
        already (:meth:`upload_static`): the pass carries them through, and what lies past the
        last joint is copied back as uploaded."""
        if pose_image.shape[0] != self.palette_rows:
            raise RenderError(
                f"pose texture of {pose_image.shape[0]} rows for a palette of {self.palette_rows}"
            )
        if n_joints <= 0:
            return
        self.poses.write(pose_image)
        self.poses.use(location=_UNIT_POSES)
        self.palette.use(location=_UNIT_PALETTE)
        self._empty["fk"].transform(self._fk_out, mode=self._mgl.POINTS, vertices=int(n_joints))
        self.palette.write(self._fk_out)

    def upload_markers(self, texels: F32, groups: list[tuple[int, int]]) -> None:
        """Write (M, 4) float32 marker texels (render-world x, y, z, colour slot; NaN hides one);
        ``groups`` lists (first, count) per marker subject."""
        m = len(texels)
        rows = max(1, -(-m // MARKER_WIDTH))
        if rows != self.marker_rows:
            self._allocate_markers(rows)
        if m:
            padded = np.full((rows * MARKER_WIDTH, 4), np.nan, dtype=np.float32)
            padded[:m] = texels
            self.markers.write(padded)
        self.n_markers = m
        self.marker_groups = list(groups)

    def release(self) -> None:
        """Free every GPU object of the scene."""
        for obj in list(self._objects):
            self.untrack(obj)
        self.palette = self.poses = self._fk_out = self.markers = self.font = None

    # ----------------------------------------------------------------- drawing

    def _bind_textures(self) -> None:
        self.palette.use(location=_UNIT_PALETTE)
        self.markers.use(location=_UNIT_MARKERS)
        self.font.use(location=_UNIT_FONT)

    def draw(
        self,
        camera: OrbitCamera,
        viewport: tuple[int, int],
        bodies: list[BodyDraw],
        options: SceneOptions,
        text_layers: list[TextLayer] | None = None,
    ) -> None:
        """Draw one frame into the framebuffer currently bound (already cleared or not).

        Args:
            camera: the view; its aspect should match the viewport.
            viewport: (width, height) in pixels.
            bodies: bodies to draw.
            options: layers and modes.
            text_layers: glyph layers, drawn last in order.
        """
        ctx = self._mgl
        c = self.ctx
        w, h = viewport
        vp = camera.view_proj_bytes()
        eye = tuple(float(x) for x in camera.eye)
        vp_size = (float(w), float(h))
        self._bind_textures()
        c.disable(ctx.CULL_FACE)
        if options.flat or not options.background or self.gradient:
            c.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        else:
            c.clear(*_SKY_CLEAR, 0.0, depth=1.0)
        if options.flat:
            c.enable(ctx.DEPTH_TEST)
            c.disable(ctx.BLEND)
            self._draw_bodies(bodies, options, vp, eye)
            return
        c.disable(ctx.DEPTH_TEST)
        c.disable(ctx.BLEND)
        if options.background:
            if self.gradient:
                sky = self.u["sky"]
                sky.set("u_top", _SKY_TOP)
                sky.set("u_horizon", _SKY_HORIZON)
                self._empty["sky"].render(ctx.TRIANGLES, vertices=3)
            c.enable(ctx.DEPTH_TEST)
            g = self.u["ground"]
            g.put("u_view_proj", vp)
            target = camera.target
            g.set("u_center", (float(target[0]), 0.0, float(target[2])))
            g.set("u_extent", float(camera.far * 0.5))
            g.set("u_eye", eye)
            g.set("u_spacing", float(options.grid_spacing))
            g.set("u_fog", float(max(20.0, 12.0 * camera.distance)))
            g.set("u_ground", _GROUND)
            g.set("u_line", _GRID_LINE)
            g.set("u_horizon", _SKY_HORIZON)
            g.set("u_show_grid", bool(options.show_grid))
            self._empty["ground"].render(ctx.TRIANGLES, vertices=6)
            if options.shadows and self.n_joints:
                c.disable(ctx.DEPTH_TEST)
                c.enable(ctx.BLEND)
                c.blend_func = (ctx.ZERO, ctx.ONE, ctx.ONE, ctx.ONE)
                c.blend_equation = (ctx.FUNC_ADD, ctx.MAX)
                s = self.u["shadow"]
                s.put("u_view_proj", vp)
                s.set("u_radius", 0.09)
                s.set("u_height", 1.1)
                s.set("u_opacity", 0.55)
                self._empty["shadow"].render(ctx.TRIANGLES, vertices=6, instances=self.n_joints)
                c.blend_equation = (ctx.FUNC_ADD, ctx.FUNC_ADD)
                c.blend_func = (ctx.ZERO, ctx.ONE_MINUS_DST_ALPHA, ctx.ZERO, ctx.ZERO)
                r = self.u["resolve"]
                r.put("u_view_proj", vp)
                r.set("u_radius", 0.09)
                r.set("u_height", 1.1)
                self._empty["resolve"].render(ctx.TRIANGLES, vertices=6, instances=self.n_joints)
                c.disable(ctx.BLEND)
            c.enable(ctx.DEPTH_TEST)
        c.enable(ctx.DEPTH_TEST)
        if options.show_body:
            self._draw_bodies(bodies, options, vp, eye)
        c.disable(ctx.DEPTH_TEST)
        c.enable(ctx.BLEND)
        c.blend_func = (ctx.SRC_ALPHA, ctx.ONE_MINUS_SRC_ALPHA, ctx.ONE, ctx.ONE_MINUS_SRC_ALPHA)
        if options.show_markers and self.n_markers:
            m = self.u["marker"]
            m.put("u_view_proj", vp)
            m.set("u_viewport", vp_size)
            m.set("u_radius", float(options.marker_radius))
            for first, count in self.marker_groups:
                m.set("u_first", int(first))
                self._empty["marker"].render(ctx.TRIANGLES, vertices=6, instances=int(count))
        if options.show_skeleton and self.n_bones and self._bone_vao is not None:
            b = self.u["bone"]
            b.put("u_view_proj", vp)
            b.set("u_viewport", vp_size)
            b.set("u_width", float(options.bone_width))
            self._bone_vao.render(ctx.TRIANGLES, vertices=6, instances=self.n_bones)
        if options.show_joints and options.show_skeleton and self.n_joints:
            j = self.u["joint"]
            j.put("u_view_proj", vp)
            j.set("u_viewport", vp_size)
            j.set("u_radius", float(options.joint_radius))
            self._empty["joint"].render(ctx.TRIANGLES, vertices=6, instances=self.n_joints)
        if text_layers:
            t = self.u["text"]
            t.put("u_view_proj", vp)
            t.set("u_viewport", vp_size)
            for layer in text_layers:
                if layer.count:
                    layer.vao.render(ctx.TRIANGLES, vertices=6, instances=layer.count)
        c.disable(ctx.BLEND)

    def _draw_bodies(
        self, bodies: list[BodyDraw], options: SceneOptions, vp: bytes, eye: tuple[float, ...]
    ) -> None:
        mode = options.skinning if options.skinning in SKINNING_MODES else "lbs"
        prog = self.u[f"body_{mode}"]
        prog.put("u_view_proj", vp)
        prog.set("u_eye", eye)
        prog.set("u_flat", bool(options.flat))
        cull = False
        for body in bodies:
            if body.cull != cull:
                cull = body.cull
                (self.ctx.enable if cull else self.ctx.disable)(self._mgl.CULL_FACE)
            prog.set("u_base", int(body.base))
            prog.set("u_color", SLOT_COLORS[body.slot % len(SLOT_COLORS)])
            prog.set("u_grey", 1.0 if body.stale else 0.0)
            body.mesh.vaos[mode].render(self._mgl.TRIANGLES, vertices=body.mesh.n_indices)
        if cull:
            self.ctx.disable(self._mgl.CULL_FACE)

    def capture(self, mesh: GpuMesh, base: int, mode: str) -> tuple[F32, F32]:
        """Skin ``mesh`` with the current palette and read the result back (transform feedback).

        Returns:
            (V, 3) float32 skinned render-world positions and (V, 3) normals.
        """
        prog = self.u["capture"]
        prog.set("u_base", int(base))
        prog.set("u_mode", 2 if mode == "dqs" else 1)
        self._bind_textures()
        out = self.ctx.buffer(reserve=mesh.n_vertices * 24)
        try:
            mesh.capture_vao.transform(out, mode=self._mgl.POINTS, vertices=mesh.n_vertices)
            data = np.frombuffer(out.read(), dtype=np.float32).reshape(-1, 6)
        finally:
            out.release()
        return data[:, :3].copy(), data[:, 3:].copy()


def vertex_normals(vertices: ArrayLike, faces: ArrayLike) -> NDArray[np.float64]:
    """(V, 3) unit area-weighted vertex normals of a triangle mesh ((V, 3) vertices, (T, 3)
    counter-clockwise faces); vertices on no face get +Y."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for k in range(3):
            np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1)
    bad = length <= 1e-300
    n[bad] = (0.0, 1.0, 0.0)
    length[bad] = 1.0
    out: NDArray[np.float64] = n / length[:, None]
    return out


def fit_influences(
    joints: ArrayLike, weights: ArrayLike, k: int = 4
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Bring (V, K) joints and weights to exactly ``k`` influences: pad with weight 0, or keep the
    ``k`` largest and renormalize (the GPU path takes 4)."""
    j = np.asarray(joints, dtype=np.int64)
    w = np.asarray(weights, dtype=np.float64)
    n, kk = j.shape
    if kk == k:
        return j, w
    if kk < k:
        return (
            np.concatenate([j, np.zeros((n, k - kk), np.int64)], axis=1),
            np.concatenate([w, np.zeros((n, k - kk))], axis=1),
        )
    top = np.argsort(-w, axis=1, kind="stable")[:, :k]
    jj = np.take_along_axis(j, top, axis=1)
    ww = np.take_along_axis(w, top, axis=1)
    s = ww.sum(axis=1, keepdims=True)
    return jj, ww / np.where(s > 0, s, 1.0)


def grid_spacing_for(distance: float) -> float:
    """Metres between major grid lines for a camera ``distance`` metres from its target: 1 m at
    human scale, 10 cm close up, 10 m and 100 m far away."""
    for limit, spacing in ((0.8, 0.1), (60.0, 1.0), (600.0, 10.0)):
        if distance < limit:
            return spacing
    return 100.0

"""Where subjects' bodies come from, and turning one into GPU vertex data.

A body is a mesh in its skeleton's units and axes with a skin binding
(:class:`livemocap.model.SkinBinding`). :class:`BodyLibrary` asks its providers in order (for
example a user's OBJ for a subject, then the generated mannequin for any skeleton); the renderer
builds bodies on a worker thread, so a new skeleton on the bus never stalls the draw loop, and
draws the skeleton overlay until the body is ready.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from livemocap.errors import ConfigError, LivemocapError
from livemocap.model import Mesh, Skeleton, SkinBinding
from livemocap.render.posing import SubjectFrame
from livemocap.render.scene import fit_influences, vertex_normals

__all__ = [
    "MANNEQUIN_DETAIL",
    "Body",
    "BodyLibrary",
    "BodyMemo",
    "BodyProvider",
    "GpuBodyData",
    "load_body_table",
    "mannequin_provider",
    "obj_provider",
]

log = logging.getLogger(__name__)

F32 = NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class Body:
    """A mesh bound to a skeleton.

    Attributes:
        mesh: the triangle mesh, skeleton units and axes, in the binding's bind pose.
        binding: joints, weights and bind pose (J = the skeleton's node count).
        source: where it came from, for the HUD and logs ("mannequin", a file name).
        closed: the mesh is closed and wound counter-clockwise seen from outside, so back faces
            can be culled (about a quarter less work on a software rasterizer).
    """

    mesh: Mesh
    binding: SkinBinding
    source: str
    closed: bool = False


#: A provider returns a body for (subject name, skeleton), or None to let the next one try.
BodyProvider = Callable[[str, Skeleton], Body | None]


#: Mannequin ring density per detail level: (vertices per ring, ring spacing as a fraction of the
#: body height). "low" has about half the triangles of "high" (4k instead of 8k for CMU's 31
#: joints), for software rasterizers.
MANNEQUIN_DETAIL = {"high": (16, 0.03), "low": (10, 0.05)}


class BodyMemo:
    """The last few bodies a provider built, by what they were built from.

    Bodies are immutable, so subjects with the same skeleton (eight replays of one file, a
    restarted renderer meeting them all at once) share one build: the mannequin takes tens of
    milliseconds per skeleton, bone-heat weights for an OBJ seconds. Thread-safe (bodies are
    built on the renderer's worker thread); least recently used entries go first.

    Args:
        size: most bodies kept.
    """

    def __init__(self, size: int = 16) -> None:
        self.size = size
        self.hits = 0
        self.builds = 0
        self._lock = threading.Lock()
        self._bodies: OrderedDict[Hashable, Body] = OrderedDict()

    def get(self, key: Hashable, build: Callable[[], Body]) -> Body:
        """The body stored under ``key``, built with ``build()`` (and stored) if there is none.

        ``build`` runs under the lock, so two requests for one key never build twice.
        """
        with self._lock:
            body = self._bodies.get(key)
            if body is not None:
                self._bodies.move_to_end(key)
                self.hits += 1
                return body
            body = build()
            self.builds += 1
            self._bodies[key] = body
            while len(self._bodies) > self.size:
                self._bodies.popitem(last=False)
            return body


def mannequin_provider(detail: str = "high") -> BodyProvider:
    """A provider of the stitched mannequin generated for any skeleton
    (:func:`livemocap.skinning.mannequin.build_mannequin`) at a detail level of
    :data:`MANNEQUIN_DETAIL`."""
    rings, spacing = MANNEQUIN_DETAIL[detail]
    memo = BodyMemo()

    def build(skeleton: Skeleton) -> Body:
        from livemocap.skinning.mannequin import build_mannequin

        m = build_mannequin(skeleton, ring_segments=rings, ring_spacing=spacing)
        return Body(m.mesh, m.binding, "mannequin", closed=True)

    def mannequin(subject: str, skeleton: Skeleton) -> Body | None:
        # The mannequin depends on the skeleton alone, whatever the subject is called.
        return memo.get(skeleton.content_id(), lambda: build(skeleton))

    mannequin.memo = memo  # type: ignore[attr-defined]
    return mannequin


def obj_provider(files: Mapping[str, str | Path]) -> BodyProvider:
    """A provider of users' OBJ bodies with automatic weights.

    Args:
        files: body file per name; a name is a subject name or a skeleton id (the skeleton's
            content hash, as on the bus), subject names first. The mesh must be in the
            skeleton's rest pose, units and axes.

    A mesh with face groups named after joints (the seed paper's cut body) gets the paper's
    weights (:func:`livemocap.skinning.weights.weights_from_groups`: parts follow their joints,
    stitched across the cuts); any other mesh gets bone-heat weights
    (:func:`~livemocap.skinning.weights.bone_heat_weights`). A file that cannot be read, or a
    mesh that does not fit the skeleton, is logged and the next provider (the mannequin) is
    asked instead.
    """
    table = {name: Path(path) for name, path in files.items()}
    memo = BodyMemo()

    def build(path: Path, skeleton: Skeleton) -> Body:
        from livemocap.formats.obj import read_obj
        from livemocap.skinning.weights import bone_heat_weights, weights_from_groups

        mesh = read_obj(path)
        names = {n.lower() for n in skeleton.names}
        if any(g.lower() in names for g in mesh.groups):
            mesh, binding = weights_from_groups(mesh, skeleton)
        else:
            binding = bone_heat_weights(mesh, skeleton)
        return Body(mesh, binding, path.name)

    def user_obj(subject: str, skeleton: Skeleton) -> Body | None:
        path = table.get(subject) or table.get(skeleton.content_id())
        if path is None:
            return None
        try:
            st = path.stat()
        except OSError:
            return build(path, skeleton)  # read_obj says what is wrong with the path
        # An edited file (new size or time) is read again; the same file and skeleton are not.
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size, skeleton.content_id())
        return memo.get(key, lambda: build(path, skeleton))

    user_obj.memo = memo  # type: ignore[attr-defined]
    return user_obj


def load_body_table(specs: Sequence[str] = (), config: str | Path | None = None) -> dict[str, Path]:
    """Body files by name from ``NAME=FILE.obj`` options and a TOML file's ``[bodies]`` table.

    Raises:
        ConfigError: a malformed option, an unreadable or invalid TOML file, a missing file.
    """
    import tomllib

    table: dict[str, Path] = {}
    if config is not None:
        cfg = Path(config)
        try:
            data = tomllib.loads(cfg.read_text("utf-8"))
        except OSError as exc:
            raise ConfigError(f"{cfg}: cannot read: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{cfg}: not valid TOML: {exc}") from None
        bodies = data.get("bodies", {})
        if not isinstance(bodies, dict) or not all(isinstance(v, str) for v in bodies.values()):
            raise ConfigError(f'{cfg}: [bodies] must map names to file paths (name = "a.obj")')
        for name, value in bodies.items():
            p = Path(value)
            table[str(name)] = p if p.is_absolute() else cfg.parent / p
    for spec in specs:
        name, sep, value = spec.partition("=")
        if not sep or not name or not value:
            raise ConfigError(f"--body must be NAME=FILE.obj, got {spec!r}")
        table[name] = Path(value)
    for name, p in table.items():
        if not p.is_file():
            raise ConfigError(f"body file for {name!r} not found: {p}")
    return table


class BodyLibrary:
    """Asks body providers in order.

    Args:
        providers: tried in order; the first body returned wins. An empty list gives every
            subject the skeleton overlay only.
    """

    def __init__(self, providers: Sequence[BodyProvider] | None = None) -> None:
        self.providers = [mannequin_provider()] if providers is None else list(providers)

    def body_for(self, subject: str, skeleton: Skeleton) -> Body | None:
        """The body for ``subject`` with ``skeleton``, or None when no provider has one.

        A provider that fails with a :class:`LivemocapError` is logged and skipped.
        """
        for provider in self.providers:
            try:
                body = provider(subject, skeleton)
            except LivemocapError as exc:
                log.warning("no body for %r from %s: %s", subject, _name(provider), exc)
                continue
            if body is not None:
                n = np.asarray(body.binding.bind_rotations).shape[0]
                if n != skeleton.n_joints:
                    log.warning(
                        "body for %r from %s binds %d joints, the skeleton has %d; skipped",
                        subject,
                        _name(provider),
                        n,
                        skeleton.n_joints,
                    )
                    continue
                return body
        return None


def _name(provider: BodyProvider) -> str:
    return getattr(provider, "__name__", type(provider).__name__)


@dataclass(frozen=True, eq=False)
class GpuBodyData:
    """A body converted for the GPU: render-world bind pose, 4 influences.

    Attributes:
        vertices: (V, 3) float32 bind-pose positions, metres, Y up.
        normals: (V, 3) float32 unit normals, render world.
        joints: (V, 4) uint16 subject-local joint indices.
        weights: (V, 4) float32 weights.
        faces: (T, 3) uint32 indices.
        bind_rotations, bind_positions: the binding's bind pose (skeleton space), for the palette.
        source, closed: as in :class:`Body`.
    """

    vertices: F32
    normals: F32
    joints: NDArray[np.uint16]
    weights: F32
    faces: NDArray[np.uint32]
    bind_rotations: NDArray[np.float64]
    bind_positions: NDArray[np.float64]
    source: str
    closed: bool = False

    @staticmethod
    def prepare(body: Body, frame: SubjectFrame) -> GpuBodyData:
        """Convert ``body`` to the render world of ``frame`` (scale and up axis)."""
        mesh = body.mesh
        normals = (
            mesh.normals if mesh.normals is not None else vertex_normals(mesh.vertices, mesh.faces)
        )
        joints, weights = fit_influences(body.binding.joints, body.binding.weights, 4)
        if body.binding.joints.shape[1] > 4:
            log.info("body %s: kept the 4 largest of %d influences per vertex",
                     body.source, body.binding.joints.shape[1])  # fmt: skip
        return GpuBodyData(
            vertices=frame.to_render(mesh.vertices).astype(np.float32),
            normals=frame.to_render_directions(normals).astype(np.float32),
            joints=joints.astype(np.uint16),
            weights=weights.astype(np.float32),
            faces=np.asarray(mesh.faces, dtype=np.uint32),
            bind_rotations=np.asarray(body.binding.bind_rotations, dtype=np.float64),
            bind_positions=np.asarray(body.binding.bind_positions, dtype=np.float64),
            source=body.source,
            closed=body.closed,
        )

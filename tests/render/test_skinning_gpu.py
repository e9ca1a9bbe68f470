"""GPU skinning read back with transform feedback equals the CPU reference (LBS and DQS).

Poses are real: frames of ../shared/data/bvh/01_01.bvh (CMU, 38 nodes, "cmu" units, 1 unit =
5.6 cm). Bodies are the generated mannequin and a bone-tube mesh with 3 influences per vertex.
The GPU works in the render world (metres, Y up); its output is taken back to skeleton space
before comparing, within 1e-4 of the skeleton's unit. Every case runs with the palette posed on
the CPU (float64) and on the GPU (``shaders/fk.vert``, float32): the comparison then covers the
GPU's forward kinematics as well.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from livemocap.formats.bvh import read_bvh
from livemocap.kinematics import forward_kinematics
from livemocap.model import Clip, Mesh, Skeleton, SkinBinding
from livemocap.render.bodies import Body, GpuBodyData
from livemocap.render.posing import SkinPalette, SubjectFrame
from livemocap.render.scene import GpuMesh, Scene
from livemocap.skinning.dqs import skin_dqs
from livemocap.skinning.lbs import skin_lbs
from livemocap.synthetic import walk_clip
from livemocap.transforms import quat
from tests.conftest import SHARED_DATA, need_file
from tests.render.meshes import bone_tubes
from tests.render.test_posing import chain

pytestmark = [pytest.mark.gl, pytest.mark.data]

TOL = 1e-4


@pytest.fixture(scope="module")
def cmu() -> Clip:
    return read_bvh(need_file(SHARED_DATA / "bvh" / "01_01.bvh"))


def _mannequin(skeleton: Skeleton) -> tuple[Mesh, SkinBinding]:
    from livemocap.skinning.mannequin import build_mannequin

    m = build_mannequin(skeleton, ring_segments=10, ring_spacing=0.05)
    return m.mesh, m.binding


def _check(
    ctx: Any,
    skeletons: list[Skeleton],
    index: int,
    mesh: Mesh,
    binding: SkinBinding,
    poses: list[tuple[np.ndarray, np.ndarray]],
    *,
    scale: float,
    up: str,
    fk: str,
) -> float:
    fbo = ctx.simple_framebuffer((4, 4))
    fbo.use()
    scene = Scene(ctx)
    frames = [SubjectFrame(sk, slot=i) for i, sk in enumerate(skeletons)]
    frames[index] = SubjectFrame(
        skeletons[index], scale=scale, up_axis=up, slot=index,
        bind_rotations=binding.bind_rotations, bind_positions=binding.bind_positions,
    )  # fmt: skip
    pal = SkinPalette(frames)
    data = GpuBodyData.prepare(Body(mesh, binding, "test"), frames[index])
    gpu = GpuMesh(scene, data.vertices, data.normals, data.joints, data.weights, data.faces)
    inv_up = quat.conjugate(frames[index].up)
    worst = 0.0
    try:
        if fk == "gpu":
            # Static texels only: texels 0-2 must come from the GPU, not from this upload.
            static = pal.image.copy()
            static.reshape(-1, 5, 4)[:, :3] = np.nan
            scene.upload_static(static)
        for rot, trans in poses:
            pal.set_pose(index, rot, translations=trans)
            if fk == "gpu":
                pal.pack()
                scene.pose_on_gpu(pal.pose_image, pal.n_joints)
            else:
                pal.update()
                scene.upload_palette(pal.image)
            wr, wp = forward_kinematics(skeletons[index], rot[None], trans[None])
            for mode, skin in (("lbs", skin_lbs), ("dqs", skin_dqs)):
                pos, nrm = scene.capture(gpu, pal.bases[index], mode)
                got_p = quat.rotate(inv_up, pos.astype(np.float64)) / scale
                got_n = quat.rotate(inv_up, nrm.astype(np.float64))
                ref_p, ref_n = skin(mesh.vertices, binding, wr[0], wp[0], mesh.normals)
                err_p = float(np.abs(got_p - ref_p).max())
                err_n = float(np.abs(got_n - ref_n).max())
                assert err_p < TOL, f"{mode}: position error {err_p:.3g} units"
                assert err_n < TOL, f"{mode}: normal error {err_n:.3g}"
                worst = max(worst, err_p)
    finally:
        gpu.release()
        scene.release()
        fbo.release()
    return worst


@pytest.mark.parametrize("fk", ["cpu", "gpu"])
@pytest.mark.parametrize("body", ["mannequin", "tubes"])
def test_gpu_skinning_equals_cpu_on_a_real_clip(gl_ctx: Any, cmu: Clip, body: str, fk: str) -> None:
    sk = cmu.skeleton
    mesh, binding = _mannequin(sk) if body == "mannequin" else bone_tubes(sk)
    if mesh.normals is None:
        from livemocap.render.scene import vertex_normals

        mesh.normals = vertex_normals(mesh.vertices, mesh.faces)
    walk = walk_clip(duration=1.0).skeleton
    poses = [(cmu.rotations[f], cmu.translations[f]) for f in (0, 900, 1800, 2751)]
    worst = _check(gl_ctx, [walk, sk], 1, mesh, binding, poses, scale=0.0254 / 0.45, up="y", fk=fk)
    assert worst > 0.0  # the comparison saw real float32 differences, not copies


@pytest.mark.parametrize("fk", ["cpu", "gpu"])
def test_gpu_skinning_z_up_and_a_far_palette_row(
    gl_ctx: Any, rng: np.random.Generator, fk: str
) -> None:
    """8 subjects of 256 joints (2 palette rows); the last one, Z up, with big random rotations
    (DQS hemisphere flips) skins like the CPU."""
    sk = chain(256)
    mesh, binding = bone_tubes(sk, rings=2, segments=6)
    skeletons = [chain(256)] * 7 + [sk]
    poses = []
    for _ in range(2):
        rot = quat.from_euler(rng.uniform(-40, 40, size=(256, 3)), "ZXY")
        rot[::7] = quat.from_euler(rng.uniform(-170, 170, size=(len(rot[::7]), 3)), "ZXY")
        trans = sk.offsets.copy()
        trans[0] = rng.uniform(-1, 1, 3)
        poses.append((rot, trans))
    _check(gl_ctx, skeletons, 7, mesh, binding, poses, scale=1.0, up="z", fk=fk)

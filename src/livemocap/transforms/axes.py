"""Changes of axes and units for skeletons, clips and single poses.

A change of basis ``C`` (a rotation, e.g. Z-up to Y-up) and a scale ``s`` (e.g. cm to m) map every
point ``p`` to ``s * C p``. For a joint tree that means: rest offsets and local translations
become ``s * C t``, and local rotations become ``C q C^-1`` (conjugation), so the rest pose itself
is expressed in the new axes (a mesh built on it stands upright) and world positions of every
frame are exactly ``s * C`` of the old ones.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from livemocap.errors import LivemocapError
from livemocap.model import Clip, Skeleton
from livemocap.transforms import quat

__all__ = [
    "METRES_PER_UNIT",
    "basis_rotation",
    "change_basis",
    "convert_clip",
    "convert_skeleton",
    "guess_units",
    "rest_positions",
    "unit_scale",
]

FloatArray = NDArray[np.float64]

#: Metres per length unit, for the unit names livemocap uses ("cmu" is CMU's 1/0.45 inch).
METRES_PER_UNIT: dict[str, float] = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}

_S = np.sqrt(0.5)
# Rotations taking the first up axis onto the second (right-handed, forward kept sensible):
# Z-up -> Y-up is -90 deg about X: (x, y, z) -> (x, z, -y).
_BASIS = {
    ("z", "y"): np.array([_S, -_S, 0.0, 0.0]),
    ("y", "z"): np.array([_S, _S, 0.0, 0.0]),
    ("y", "y"): np.array([1.0, 0.0, 0.0, 0.0]),
    ("z", "z"): np.array([1.0, 0.0, 0.0, 0.0]),
}


def basis_rotation(up_from: str, up_to: str) -> FloatArray:
    """(4,) w,x,y,z rotation taking ``up_from`` axis coordinates to ``up_to`` ("y" or "z")."""
    key = (up_from.lower(), up_to.lower())
    if key not in _BASIS:
        raise LivemocapError(f"up axis must be 'y' or 'z', got {up_from!r} -> {up_to!r}")
    return _BASIS[key].copy()


def unit_scale(unit_from: str, unit_to: str = "m") -> float:
    """Factor taking lengths in ``unit_from`` to ``unit_to`` (names of :data:`METRES_PER_UNIT`)."""
    try:
        return METRES_PER_UNIT[unit_from] / METRES_PER_UNIT[unit_to]
    except KeyError as exc:
        raise LivemocapError(
            f"unknown length unit {exc.args[0]!r}; expected one of {', '.join(METRES_PER_UNIT)}"
        ) from None


def change_basis(
    rotations: ArrayLike, translations: ArrayLike, basis: ArrayLike, scale: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """Express local poses in new axes and units.

    Args:
        rotations: (..., 4) local rotations, w, x, y, z.
        translations: (..., 3) local translations, old units.
        basis: (4,) rotation C from old to new axes.
        scale: new units per old unit.

    Returns:
        (C q C^-1 as (..., 4), s * C t as (..., 3)).
    """
    c = np.asarray(basis, dtype=np.float64)
    rot = quat.multiply(quat.multiply(c, rotations), quat.conjugate(c))
    trans = scale * quat.rotate(c, translations)
    return rot, trans


def convert_skeleton(
    skeleton: Skeleton, basis: ArrayLike, scale: float = 1.0, units: str | None = None
) -> Skeleton:
    """The skeleton with rest offsets and rest rotations in new axes and units."""
    rest, offsets = change_basis(skeleton.rest_rotations, skeleton.offsets, basis, scale)
    return Skeleton(
        names=skeleton.names,
        parents=skeleton.parents,
        offsets=offsets,
        end_site=skeleton.end_site,
        channels=skeleton.channels,
        units=skeleton.units if units is None else units,
        rest_rotations=rest,
    )


def convert_clip(
    clip: Clip,
    *,
    up_from: str = "y",
    up_to: str = "y",
    unit_from: str | None = None,
    unit_to: str | None = None,
) -> Clip:
    """The clip in other axes and units; world positions become ``s * C`` of the old ones.

    Args:
        clip: the motion.
        up_from, up_to: up axis of the clip and of the result ("y" or "z").
        unit_from: unit of the clip (default: the skeleton's ``units``).
        unit_to: unit of the result (default: unchanged).
    """
    c = basis_rotation(up_from, up_to)
    src = unit_from or clip.skeleton.units
    scale = 1.0
    if unit_to is not None and unit_to != src:
        if src not in METRES_PER_UNIT:
            raise LivemocapError(
                f"cannot convert to {unit_to}: the clip's unit is {src!r}; say which unit it is"
            )
        scale = unit_scale(src, unit_to)
    sk = convert_skeleton(clip.skeleton, c, scale, unit_to or clip.skeleton.units)
    rot, trans = change_basis(clip.rotations, clip.translations, c, scale)
    return Clip(sk, clip.frame_time, rot, trans, list(clip.warnings))


# Height in file units of a standing adult, per unit, used to guess the unit of a file.
_UNIT_RANGES: tuple[tuple[str, float, float], ...] = (
    ("m", 0.8, 2.5),
    ("dm", 8.0, 25.0),
    ("cmu", 25.0, 45.0),
    ("inch", 45.0, 100.0),
    ("cm", 100.0, 250.0),
    ("mm", 800.0, 2500.0),
)


def rest_positions(skeleton: Skeleton) -> FloatArray:
    """(J, 3) world positions of the rest pose (all channels zero), in skeleton units."""
    pos = np.zeros((skeleton.n_joints, 3))
    for j, p in enumerate(skeleton.parents.tolist()):
        pos[j] = skeleton.offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos


def guess_units(skeleton: Skeleton) -> tuple[str, float, int]:
    """Guess the length unit from the rest-pose height of a (human) skeleton.

    Returns:
        (unit, height, up_axis): unit is "m", "dm", "cmu" (CMU's 1/0.45 inch), "inch", "cm",
        "mm" or "unknown"; height is the rest-pose extent along the up axis in file units; the
        up axis (0, 1 or 2) is the axis along which the root rises most to the first joint named
        like a head, or without one the axis of largest rest-pose extent.
    """
    pos = rest_positions(skeleton)
    if len(pos) < 2:
        return "unknown", 0.0, 1
    extent = pos.max(axis=0) - pos.min(axis=0)
    # In a T-pose the arm span rivals the height, so prefer the root-to-head direction when a
    # joint is named like a head; else the axis of largest extent.
    heads = [j for j, n in enumerate(skeleton.names) if "head" in n.lower()]
    roots = np.flatnonzero(skeleton.parents < 0)
    if heads:
        rise = np.abs(pos[heads[0]] - pos[int(roots[0])])
        up = int(np.argmax(rise))
    else:
        up = int(np.argmax(extent))
    height = float(extent[up])
    for name, lo, hi in _UNIT_RANGES:
        if lo <= height <= hi:
            return name, height, up
    return "unknown", height, up

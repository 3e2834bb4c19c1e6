"""The 16-ellipsoid hand template {E_bar_i} of paper Eq. 2, with adult-hand dimensions.

Template frame (right hand, palm-centred, metres): origin at the palm centre, +x distal (wrist
towards the middle finger), +y radial (towards the thumb), +z dorsal (out of the back of the
hand); the palmar side is -z. Left hands are mirrored into this frame by the converters.

Every link ``k`` is an ellipsoid with template radii ``radii[k]`` along its local axes. A finger
segment's local +x runs along its bone from its joint to its far end; flexion is a positive
rotation about its local +y (curling towards the palm), spread a rotation about its local +z
(positive towards the thumb side), twist about its local +x. Link k hangs from its parent at a
joint whose position is given twice, in unit-sphere coordinates (points ``u`` with ``|u| = 1``
lie on the surface, ``x = c + R diag(r) u``):
- ``attach[k]``: the joint on the parent's surface, in the parent's unit coordinates;
- ``anchor[k]``: the joint on link k's own surface, in its own unit coordinates (the proximal
  pole ``(-1, 0, 0)`` for every finger segment).
Because both are expressed in unit coordinates, a personalised hand (scaled radii) stays
connected: the joint moves with the parent's surface and the child's centre follows it.
``rest_rotations[k]`` is link k's rest orientation relative to its parent (the flat hand).

The object template E_bar_0 is expressed relative to the palm E_1 (paper Sec. 3.1): its radii are
the palm's, its axes the palm's, and its centre ``object_offset`` in the palm frame puts it
against the palmar face.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .topology import LINK_NAMES, N_LINKS, PARENTS

__all__ = ["HandTemplate", "default_template"]


@dataclasses.dataclass(frozen=True)
class HandTemplate:
    """Template geometry; arrays are float64 numpy, indexed by link in MANO order.

    radii: (16, 3) [m]; rest_rotations: (16, 3, 3) relative to the parent (link 0: to the hand
    frame); attach: (16, 3) joint in the parent's unit coordinates (link 0: the wrist on the palm);
    anchor: (16, 3) joint in the link's own unit coordinates (link 0: unused, zeros);
    object_offset: (3,) [m] template object centre in the palm frame.
    """

    radii: np.ndarray
    rest_rotations: np.ndarray
    attach: np.ndarray
    anchor: np.ndarray
    object_offset: np.ndarray
    parents: tuple[int, ...] = PARENTS
    names: tuple[str, ...] = LINK_NAMES

    def __post_init__(self) -> None:
        shapes = {
            "radii": (N_LINKS, 3),
            "rest_rotations": (N_LINKS, 3, 3),
            "attach": (N_LINKS, 3),
            "anchor": (N_LINKS, 3),
            "object_offset": (3,),
        }
        for key, shape in shapes.items():
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"HandTemplate.{key}: expected shape {shape}, got {value.shape}")
            if not np.isfinite(value).all():
                raise ValueError(f"HandTemplate.{key}: contains NaN or inf")
            value.setflags(write=False)
            object.__setattr__(self, key, value)
        if (self.radii <= 0).any():
            raise ValueError("HandTemplate.radii: every radius must be > 0 metres")
        rot = self.rest_rotations
        if not np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-9) or not np.allclose(
            np.linalg.det(rot), 1.0, atol=1e-9
        ):
            raise ValueError("HandTemplate.rest_rotations: expected proper rotation matrices")
        on_surface = np.linalg.norm(self.attach, axis=-1)
        if not np.allclose(on_surface, 1.0, atol=1e-9):
            raise ValueError("HandTemplate.attach: joints must lie on the parent surface (|u| = 1)")
        if not np.allclose(np.linalg.norm(self.anchor[1:], axis=-1), 1.0, atol=1e-9):
            raise ValueError("HandTemplate.anchor: joints must lie on the link surface (|u| = 1)")


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame(x_axis, z_hint) -> np.ndarray:
    """Proper rotation with columns (x, y, z): x along ``x_axis``, z as close to ``z_hint``."""
    x = np.asarray(x_axis, float)
    x = x / np.linalg.norm(x)
    z = np.asarray(z_hint, float)
    z = z - x * (x @ z)
    z = z / np.linalg.norm(z)
    return np.stack((x, np.cross(z, x), z), -1)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# Adult hand (about the 50th percentile, hand length 19 cm): per finger the bone lengths
# (proximal, middle, distal) [m], then half-widths (radial) and half-thicknesses (dorsal) [m].
_FINGER_DIMS = {
    "index": ((0.040, 0.024, 0.020), (0.0095, 0.0085, 0.0078), (0.0085, 0.0076, 0.0068)),
    "middle": ((0.044, 0.028, 0.022), (0.0097, 0.0088, 0.0080), (0.0088, 0.0078, 0.0070)),
    "pinky": ((0.032, 0.020, 0.018), (0.0082, 0.0074, 0.0068), (0.0074, 0.0066, 0.0060)),
    "ring": ((0.041, 0.027, 0.021), (0.0092, 0.0083, 0.0075), (0.0083, 0.0073, 0.0066)),
    "thumb": ((0.042, 0.032, 0.027), (0.0120, 0.0105, 0.0095), (0.0105, 0.0095, 0.0085)),
}
_PALM_RADII = (0.048, 0.042, 0.015)  # half length (wrist to MCP row), half width, half thickness
# MCP joints on the palm's distal rim: radial position [m] and the finger's rest fan angle [rad].
_MCP = {"index": (0.025, 0.10), "middle": (0.006, 0.0), "ring": (-0.013, -0.10),
        "pinky": (-0.030, -0.20)}  # fmt: skip
# Thumb: CMC joint direction on the palm (unit coordinates), bone direction and nail direction.
_THUMB_CMC = (-0.45, 0.75, -0.40)
_THUMB_AXIS = (0.80, 0.55, -0.25)
_THUMB_NAIL = (0.0, 0.60, 0.80)


@functools.lru_cache(maxsize=1)
def default_template() -> HandTemplate:
    """The default adult right-hand template (flat hand, fingers straight and slightly fanned)."""
    radii = np.zeros((N_LINKS, 3))
    rest = np.tile(np.eye(3), (N_LINKS, 1, 1))
    attach = np.zeros((N_LINKS, 3))
    anchor = np.zeros((N_LINKS, 3))
    radii[0] = _PALM_RADII
    attach[0] = (-1.0, 0.0, 0.0)  # the wrist: the palm's proximal pole
    starts = {"index": 1, "middle": 4, "pinky": 7, "ring": 10, "thumb": 13}
    for finger, first in starts.items():
        lengths, widths, thicknesses = _FINGER_DIMS[finger]
        for seg in range(3):
            k = first + seg
            radii[k] = (lengths[seg] / 2.0, widths[seg], thicknesses[seg])
            anchor[k] = (-1.0, 0.0, 0.0)
            attach[k] = (1.0, 0.0, 0.0)  # the parent segment's distal pole
        if finger == "thumb":
            attach[first] = _unit(_THUMB_CMC)
            rest[first] = _frame(_THUMB_AXIS, _THUMB_NAIL)
        else:
            y, fan = _MCP[finger]
            uy = y / _PALM_RADII[1]
            attach[first] = (np.sqrt(1.0 - uy * uy), uy, 0.0)
            rest[first] = _rot_z(fan)
    object_offset = np.array([0.0, 0.0, -2.0 * _PALM_RADII[2]])
    return HandTemplate(radii, rest, attach, anchor, object_offset)

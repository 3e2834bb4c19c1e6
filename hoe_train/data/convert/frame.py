"""What a dataset parser hands the conversion pipeline: one :class:`Frame` per annotated image.

Every parser (FreiHAND, DexYCB, HO3D v3, ContactPose, GRAB, ObMan) reads its dataset's own
layout and conventions and returns frames in ONE convention, so that the pipeline (MANO posing,
ellipsoid fitting, cropping, the canonical format) never branches on the dataset:

- Camera frame, OpenCV axes (x right, y down, z forward, points in front have z > 0), metres.
  Datasets in OpenGL axes (HO3D) or with a camera flip (ObMan) are converted by the parser.
- MANO parameters as MANO's own layer takes them (:class:`hoe_train.mano.ManoLayer`): the
  global rotation acts about the rest wrist joint, then ``transl`` is added. The parser states
  whether the hand pose is PCA and whether it is relative to ``hands_mean``; it does not need the
  MANO model to do so. A dataset without a translation (FreiHAND) gets ``transl=None`` and
  ``align_joint`` naming the keypoint whose annotated 3D position fixes it.
- Object pose as ``x_cam = rotation @ x_obj + translation`` with ``x_obj`` in the object mesh's
  frame. GRAB's row-vector convention (``v @ R + t``) is transposed by its parser.

Errors: a frame whose files or keys are missing or malformed raises :class:`FrameError` naming
the frame, the file and the key (the pipeline skips and reports it, or stops, by option); a root
that is not the dataset raises :class:`DatasetRootError` at once, saying what was expected.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["DatasetRootError", "Frame", "FrameError", "ManoParams", "ObjectPose"]


class DatasetRootError(ValueError):
    """The dataset root does not look like the dataset: the message says what was expected."""


class FrameError(ValueError):
    """One frame cannot be read. ``frame_id``, ``path`` and ``key`` locate the problem."""

    def __init__(self, frame_id: str, message: str, *, path: str | Path | None = None,
                 key: str | None = None):
        self.frame_id, self.path, self.key = frame_id, None if path is None else str(path), key
        where = [f"frame {frame_id!r}"]
        if path is not None:
            where.append(str(path))
        if key is not None:
            where.append(f"key {key!r}")
        super().__init__(f"{': '.join(where)}: {message}")


def _array(frame_id: str, name: str, value, shape: tuple[int | None, ...], *,
           dtype=np.float64) -> np.ndarray:
    """``value`` as a finite ``dtype`` array of ``shape`` (None: any length), else FrameError."""
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise FrameError(frame_id, f"{name} is not numeric ({e})", key=name) from None
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape,
                                                                         strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise FrameError(frame_id, f"{name} must have shape {want}, got {a.shape}", key=name)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise FrameError(frame_id, f"{name} holds NaN or infinite values", key=name)
    return a


def _check_rotation(frame_id: str, name: str, R: np.ndarray) -> None:
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-3 or np.linalg.det(R) < 0:
        raise FrameError(frame_id, f"{name} is not a proper rotation (|R^T R - I| = {err:.2g}, "
                         f"det {np.linalg.det(R):.3f})", key=name)


@dataclasses.dataclass
class ManoParams:
    """A MANO hand as the dataset annotates it, in the camera frame (module docstring).

    side: "right" or "left" (picks the MANO model).
    global_orient: (3,) axis-angle [rad], camera frame, about the rest wrist joint.
    hand_pose: (45,) axis-angle of joints 1..15 [rad], or (n,) PCA coefficients with ``use_pca``.
    betas: (k,) shape coefficients, k <= 10.
    transl: (3,) [m] camera frame, or None when the dataset gives none (then ``align_joint``).
    use_pca: ``hand_pose`` holds PCA coefficients (``hands_components[:n]``).
    flat_hand_mean: the pose is relative to the flat hand (True) or to ``hands_mean`` (False,
        MANO's default and DexYCB's, ContactPose's, FreiHAND's).
    v_template: (778, 3) [m] a per-subject template that replaces MANO's (GRAB), or None.
    align_joint: with ``transl=None``, the OpenPose keypoint index whose annotated position
        (``Frame.joints_3d``) the posed hand is translated onto (FreiHAND: 9, the middle MCP).
    hand_to_camera: (4, 4) rigid transform [R | t] applied to the posed MANO output (vertices
        and joints, ``p_cam = R p + t``) when the parameters live in another frame: HO3D's
        OpenGL axes (diag(1, -1, -1, 1)), GRAB's world frame seen by a virtual camera. None:
        the parameters are already in the camera frame. Applied after ``transl``, before
        ``align_joint``.
    """

    side: str
    global_orient: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray | None
    use_pca: bool = False
    flat_hand_mean: bool = False
    v_template: np.ndarray | None = None
    align_joint: int | None = None
    hand_to_camera: np.ndarray | None = None

    def validated(self, frame_id: str) -> ManoParams:
        """A copy with float64 arrays, or :class:`FrameError` naming the bad field."""
        if self.side not in ("right", "left"):
            raise FrameError(frame_id, f"hand side must be 'right' or 'left', got {self.side!r}",
                             key="side")
        n = None if self.use_pca else 45
        hp = _array(frame_id, "hand_pose", self.hand_pose, (n,))
        if self.use_pca and not 1 <= hp.shape[0] <= 45:
            raise FrameError(frame_id, f"PCA hand_pose needs 1..45 coefficients, got {hp.shape[0]}",
                             key="hand_pose")
        betas = _array(frame_id, "betas", self.betas, (None,))
        if betas.shape[0] > 10:
            raise FrameError(frame_id, f"betas has {betas.shape[0]} values, MANO has 10",
                             key="betas")
        transl = None if self.transl is None else _array(frame_id, "transl", self.transl, (3,))
        if transl is None and self.align_joint is None:
            raise FrameError(frame_id, "a hand without transl needs align_joint", key="transl")
        if self.align_joint is not None and not 0 <= self.align_joint < 21:
            raise FrameError(frame_id, f"align_joint must be in 0..20, got {self.align_joint}",
                             key="align_joint")
        vt = None if self.v_template is None else _array(frame_id, "v_template", self.v_template,
                                                         (778, 3))
        h2c = None
        if self.hand_to_camera is not None:
            h2c = _array(frame_id, "hand_to_camera", self.hand_to_camera, (4, 4))
            _check_rotation(frame_id, "hand_to_camera", h2c[:3, :3])
            if not np.allclose(h2c[3], (0, 0, 0, 1)):
                raise FrameError(frame_id, f"hand_to_camera's last row must be (0, 0, 0, 1), "
                                 f"got {h2c[3].tolist()}", key="hand_to_camera")
        return dataclasses.replace(
            self, global_orient=_array(frame_id, "global_orient", self.global_orient, (3,)),
            hand_pose=hp, betas=betas, transl=transl, v_template=vt, hand_to_camera=h2c)


@dataclasses.dataclass
class ObjectPose:
    """The grasped rigid object.

    object_id: the dataset's name for it ("003_cracker_box", ShapeNet "class/sample").
    mesh_path: the mesh file in the object frame ("" when the dataset gives only corners).
    rotation: (3, 3) object frame -> camera frame (proper rotation).
    translation: (3,) [m] the object frame's origin in the camera frame.
    rest_points: (N, 3) [m] points of the object in its own frame whose axis-aligned bounding
        box is the object's rest-pose box (mesh vertices, or HO3D's 8 corners); N >= 4.
    mass: [kg] when measured, else NaN (the pipeline then uses 500 kg/m3 on the mesh).
    friction: Coulomb coefficient when measured, else NaN.
    """

    object_id: str
    mesh_path: str
    rotation: np.ndarray
    translation: np.ndarray
    rest_points: np.ndarray
    mass: float = float("nan")
    friction: float = float("nan")

    def validated(self, frame_id: str) -> ObjectPose:
        """A copy with float64 arrays and a checked rotation, or :class:`FrameError`."""
        R = _array(frame_id, "object rotation", self.rotation, (3, 3))
        _check_rotation(frame_id, "object rotation", R)
        pts = _array(frame_id, "object rest_points", self.rest_points, (None, 3))
        if len(pts) < 4:
            raise FrameError(frame_id, f"object rest_points needs >= 4 points, got {len(pts)}",
                             key="object rest_points")
        return dataclasses.replace(
            self, rotation=R, rest_points=pts,
            translation=_array(frame_id, "object translation", self.translation, (3,)))


@dataclasses.dataclass
class Frame:
    """One annotated image, camera frame, OpenCV axes, metres (module docstring).

    frame_id: unique within the dataset and stable across runs ("SEQ/000123").
    image: (H, W, 3) uint8 RGB of the full camera image, or None for datasets without images
        (GRAB: the pipeline renders one).
    K: (3, 3) [px] intrinsics of ``image``, OpenCV pixel centres.
    hand: the MANO annotation, or None for an object-only frame (DexYCB's no-hand frames).
    hand_vertices: (778, 3) [m] the posed hand when the dataset gives it directly (ObMan), in
        which case it is used instead of posing ``hand``.
    joints_3d: (21, 3) [m] the dataset's own keypoints, OpenPose order, or None (then the
        pipeline takes MANO's).
    object: the object, or None for a hand-only frame.
    hand_mask, object_mask: (H, W) bool visible masks where the dataset has them, else None.
    fingertips: which fingertip vertex ids match this dataset's keypoints
        (a key of :data:`hoe_train.mano.FINGERTIP_VERTEX_IDS`).
    """

    frame_id: str
    image: np.ndarray | None
    K: np.ndarray
    hand: ManoParams | None = None
    hand_vertices: np.ndarray | None = None
    joints_3d: np.ndarray | None = None
    object: ObjectPose | None = None
    hand_mask: np.ndarray | None = None
    object_mask: np.ndarray | None = None
    fingertips: str = "manopth"

    def validated(self) -> Frame:
        """A checked copy (shapes, dtypes, finiteness), or :class:`FrameError` naming the field."""
        fid = self.frame_id
        K = _array(fid, "K", self.K, (3, 3))
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0, 0, 1))):
            raise FrameError(fid, f"K must be a pinhole matrix with fx, fy > 0 and last row "
                             f"(0, 0, 1), got {K.tolist()}", key="K")
        image = self.image
        if image is not None:
            image = np.asarray(image)
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise FrameError(fid, f"image must be (H, W, 3) uint8 RGB, got {image.shape} "
                                 f"{image.dtype}", key="image")
        size = None if image is None else image.shape[:2]
        masks = {}
        for name in ("hand_mask", "object_mask"):
            m = getattr(self, name)
            if m is not None:
                m = np.asarray(m)
                if m.dtype != bool or (size is not None and m.shape != size):
                    raise FrameError(fid, f"{name} must be a bool array of the image size "
                                     f"{size}, got {m.shape} {m.dtype}", key=name)
            masks[name] = m
        if self.hand is None and self.hand_vertices is None and self.object is None:
            raise FrameError(fid, "frame has neither a hand nor an object annotation")
        verts = None if self.hand_vertices is None else _array(fid, "hand_vertices",
                                                               self.hand_vertices, (778, 3))
        joints = None if self.joints_3d is None else _array(fid, "joints_3d", self.joints_3d,
                                                            (21, 3))
        hand = None if self.hand is None else self.hand.validated(fid)
        if hand is not None and hand.transl is None and joints is None:
            raise FrameError(fid, "a hand without transl needs joints_3d to place it",
                             key="joints_3d")
        obj = None if self.object is None else self.object.validated(fid)
        return dataclasses.replace(self, K=K, image=image, hand=hand, hand_vertices=verts,
                                   joints_3d=joints, object=obj, **masks)

"""ContactPose parser (Brahmbhatt et al., ECCV 2020): one frame per camera image and hand.

Layout (ROOT is ContactPose's ``data/contactpose_data``; formats.md, "ContactPose")::

    full{P}_{intent}/{object}/annotations.json    poses, cameras, 3D joints (below)
    full{P}_{intent}/{object}/mano_fits_15.json   [left, right] MANO fits
    full{P}_{intent}/{object}/{object}.ply        contact map: the object mesh, object frame, m
    full{P}_{intent}/{object}/images_full/{camera}/color/frame%03d.png

``annotations.json``: ``frames[i]`` = {``oTw``: pose, ``hTo``: [pose left, pose right], ...};
``cameras[name]`` = {``valid``, ``K``: {fx, fy, cx, cy}, ``wTc``: pose};
``hands[h]`` = {``valid``, ``moving``, ``joints``: 21 x 3 [m], OpenPose order, in the hand
frame h}. ``mano_fits_15.json``: ``[left, right]``, each {``valid``, ``pose``: 3 global
axis-angle + 15 PCA coefficients (flat_hand_mean False), ``betas`` (10), ``mTc``: pose}. A pose
is {``rotation``: unit quaternion **w, x, y, z**, ``translation``: (3,) [m]} read as the 4x4
``aTb`` with ``x_a = aTb x_b`` (ContactPose's transform tree; ``utilities/misc.pose_matrix``).

Transform chain (ContactPose's tree world -wTc-> camera, world -wTo-> object -oTh-> hand
-hTm-> MANO; the files store the inverses ``oTw`` and ``mTc``)::

    cTo = inv(wTc) @ inv(oTw)                          object -> raw camera
    oTh = inv(hTo[h]) if hands[h].moving else I        a static hand's frame is the object's
    hTm = inv(mTc)                                     posed MANO output -> hand frame
    p_cam = S @ cTo @ oTh @ hTm @ p_mano               S: raw camera -> stored image (below)

``p_mano`` is MANO's output for (pose, betas) with zero translation (ContactPose poses its
MANO model that way), so the hand goes out with ``transl = 0`` and ``hand_to_camera =
S cTo oTh hTm`` (the rest wrist joint, which the parser cannot compute, never enters); the
keypoints are ``S cTo oTh joints`` and the object pose ``S cTo``.

Stored images are the Kinect images turned on their side or upside down (ContactPose's
``misc.get_A`` and ``DepthRenderer.flip_fn``): with the raw size W x H (960 x 540),
kinect2_middle is rotated by 180 degrees (stored W x H), kinect2_left is transposed then
mirrored left-right and kinect2_right transposed then mirrored top-bottom (both stored H x W).
ContactPose's ``K`` holds only fx, fy, cx, cy (its ``ContactPose`` class hard-codes the size:
``im_size``, ``get_A(camera, 960, 540)``); the parser takes the size from each image file,
which must be landscape for kinect2_middle and portrait for the others, and checks it against
``K``'s ``width`` / ``height`` where a ``K`` carries them.
Each is a rotation of the image about the optical axis, so it becomes the camera rotation
``S`` (about z) and a pinhole ``K_img = A K S^T`` with positive focal lengths. ``A`` maps pixel
centres exactly (``u -> W - 1 - u``); ContactPose's ``get_A`` uses ``W - u``, one pixel off.

Images: recent ContactPose releases ship ``images_full/{camera}/color.mp4`` instead of the
PNG folders. Extract them first (no video decoder is needed here), numbering from 0::

    ffmpeg -i images_full/kinect2_left/color.mp4 -start_number 0 \\
        images_full/kinect2_left/color/frame%03d.png

Cameras without an extracted folder are left out of :meth:`ContactPose.frame_ids` and listed
in ``skipped``. Hands: every hand valid in both files is its own frame (frame id suffix
``_left`` / ``_right``; a grasp with both hands gives two frames per image, each naming one
hand; option ``hands``). ContactPose ships no masks: its frames go out without hand_mask /
object_mask (the conversion summary counts them). Fingertips: ContactPose regresses its tips
from MANO vertices 745 (thumb), 333, 444, 555, 672; the closest set in
:data:`hoe_train.mano.FINGERTIP_VERTEX_IDS` is "ho3d" (744, 333, 444, 555, 672: only the thumb
differs, by one vertex).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

from ._io import FileProblem as _Bad
from ._io import numeric_array as _arr
from .frame import DatasetRootError, Frame, FrameError, ManoParams, ObjectPose
from .registry import DatasetParser, dataset_path, register

__all__ = ["ContactPose", "image_transform", "pose_matrix", "raw_size"]

_log = logging.getLogger(__name__)
_HANDS = ("left", "right")  # index in the [left, right] lists of both files
_NO_OBJECT = ("palm_print", "hands")  # ContactPose grasps without an object
_CAMERAS = ("kinect2_left", "kinect2_middle", "kinect2_right")
_GRASP = re.compile(r"full(\d+)_([a-z]+)")
_FRAME = re.compile(r"frame(\d+)_(left|right)")


def pose_matrix(pose, where: str = "pose") -> np.ndarray:
    """ContactPose pose {rotation: quaternion (w, x, y, z), translation: (3,) m} -> (4, 4).

    The quaternion is normalised (as transforms3d's quat2mat does); ``where`` names the pose in
    error messages (ValueError).
    """
    if not isinstance(pose, dict) or "rotation" not in pose or "translation" not in pose:
        raise ValueError(f"{where} must be {{rotation: [w, x, y, z], translation: [x, y, z]}}")
    q = np.asarray(pose["rotation"], dtype=np.float64)
    t = np.asarray(pose["translation"], dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,):
        raise ValueError(f"{where} needs a (4,) quaternion and a (3,) translation, got "
                         f"{q.shape} and {t.shape}")
    if not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise ValueError(f"{where} holds NaN or infinite values")
    n = np.linalg.norm(q)
    if n < 1e-8:
        raise ValueError(f"{where}.rotation is a zero quaternion")
    w, x, y, z = q / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def image_transform(camera: str, width: int, height: int):
    """Raw Kinect image -> stored image for ``camera`` (module docstring).

    Returns (A, S, size): A (3, 3) the pixel-centre map of raw pixels (u, v, 1) to stored ones,
    S (3, 3) the matching camera rotation about the optical axis (raw camera -> image camera),
    size (width, height) of the stored image [px]. ``K_img = A K S^T``. ValueError for a
    camera ContactPose does not have.
    """
    _check_camera(camera)
    W, H = width, height
    if camera == "kinect2_middle":  # rotated by 180 degrees
        A, size = np.array([[-1.0, 0, W - 1], [0, -1, H - 1], [0, 0, 1]]), (W, H)
    elif camera == "kinect2_left":  # transposed, then mirrored left-right: (u, v) -> (H-1-v, u)
        A, size = np.array([[0.0, -1, H - 1], [1, 0, 0], [0, 0, 1]]), (H, W)
    else:  # kinect2_right: transposed, then mirrored top-bottom: (u, v) -> (v, W-1-u)
        A, size = np.array([[0.0, 1, 0], [-1, 0, W - 1], [0, 0, 1]]), (H, W)
    S = np.eye(3)
    S[:2, :2] = A[:2, :2]
    return A, S, size


def _check_camera(camera: str) -> None:
    if camera not in _CAMERAS:
        raise ValueError(f"unknown ContactPose camera {camera!r}; expected one of "
                         f"{', '.join(_CAMERAS)}")


def raw_size(camera: str, width: int, height: int) -> tuple[int, int]:
    """The raw Kinect image size (W, H) [px] of a stored image of ``width`` x ``height`` from
    ``camera`` (kinect2_left and _right are stored transposed); ValueError for another
    camera, or for a stored image of the wrong orientation (ContactPose's ``im_size``: 960 x 540
    for kinect2_middle, 540 x 960 for the others)."""
    _check_camera(camera)
    W, H = (width, height) if camera == "kinect2_middle" else (height, width)
    if W <= H:
        want = "landscape" if camera == "kinect2_middle" else "portrait"
        raise ValueError(f"a {camera} image is stored {want} (ContactPose: "
                         f"{'960 x 540' if want == 'landscape' else '540 x 960'} px), got "
                         f"{width} x {height} px")
    return W, H


def _stat(path: Path) -> tuple[str, int, int]:  # the cache key: a file edited is read again
    st = os.stat(path)
    return str(path), st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=8)
def _json_cached(path: str, mtime_ns: int, size: int):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _json(path: Path):
    if not path.is_file():
        raise _Bad(path, None, "file is missing")
    try:
        return _json_cached(*_stat(path))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _Bad(path, None, f"cannot read the JSON ({e})") from None


@functools.lru_cache(maxsize=8)
def _mesh_cached(path: str, mtime_ns: int, size: int) -> np.ndarray:
    import trimesh  # lazily: only needed once a frame is loaded

    v = np.asarray(trimesh.load(path, process=False, force="mesh").vertices, dtype=np.float64)
    v.setflags(write=False)
    return v


def _mesh_vertices(path: Path, scale: float) -> np.ndarray:
    if not path.is_file():
        raise _Bad(path, None, "object mesh is missing (ContactPose's contact-map download "
                               "puts it in the grasp folder; or pass object_models=)")
    try:
        v = _mesh_cached(*_stat(path))
    except Exception as e:  # trimesh raises many types on a corrupt file
        raise _Bad(path, "vertices", f"cannot read the mesh ({type(e).__name__}: {e})") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.isfinite(v).all():
        raise _Bad(path, "vertices", f"expected >= 4 finite 3D vertices, got {v.shape}")
    return v * scale


def _get(obj, path: Path, prefix: str, *keys):
    """``obj[k0][k1]...``; a missing entry is named ``prefix.k0[k1]...`` in the error."""
    cur, name = obj, prefix
    for k in keys:
        name = f"{name}[{k}]" if isinstance(k, int) else (f"{name}.{k}" if name else k)
        try:
            cur = cur[k]
        except (KeyError, IndexError, TypeError):
            raise _Bad(path, name, "entry is missing") from None
    return cur


def _pose(value, path: Path, key: str) -> np.ndarray:
    try:
        return pose_matrix(value, key)
    except ValueError as e:
        raise _Bad(path, key, str(e)) from None


@register
class ContactPose(DatasetParser):
    """ContactPose (module docstring for the layout, the transform chain and the images).

    Split: ContactPose has no official one; "train" lists every grasp (restrict it with
    ``participants``). Options: ``hands`` ("left", "right": which hands become frames),
    ``cameras`` (None: every valid one), ``participants`` (None: all), ``frame_step`` (every
    n-th time frame), ``mano_pcs`` (15: reads mano_fits_15.json), ``object_models`` (a folder of
    ``{object}.ply`` in millimetres, ContactPose's ``data/object_models``, used when a grasp
    folder lacks its contact map). Frame ids: ``full{P}_{intent}/{object}/{camera}/frame%03d_
    {left|right}``. ``skipped`` maps what :meth:`frame_ids` left out to the reason.
    """

    name = "contactpose"
    layout = ("ROOT/full{P}_{intent}/{object}/annotations.json with mano_fits_15.json, "
              "{object}.ply and images_full/{camera}/color/frame%03d.png beside it "
              "(ContactPose's data/contactpose_data folder)")
    splits = ("train",)

    def __init__(self, root: str | Path, *, split: str = "train",
                 hands: tuple[str, ...] = _HANDS, cameras: tuple[str, ...] | None = None,
                 participants: tuple[int, ...] | None = None, frame_step: int = 1,
                 mano_pcs: int = 15, object_models: str | Path | None = None):
        bad = [h for h in hands if h not in _HANDS]
        if bad or not hands:
            raise ValueError(f"contactpose: hands must be a subset of {_HANDS}, got {hands!r}")
        if frame_step < 1 or not 1 <= mano_pcs <= 45:
            raise ValueError(f"contactpose: frame_step must be >= 1 and mano_pcs in 1..45, got "
                             f"{frame_step} and {mano_pcs}")
        self.hands, self.frame_step, self.mano_pcs = tuple(hands), int(frame_step), int(mano_pcs)
        self.cameras = None if cameras is None else tuple(cameras)
        self.participants = None if participants is None else {int(p) for p in participants}
        self.object_models = dataset_path(object_models)
        self.skipped: dict[str, str] = {}
        super().__init__(root, split=split)

    def check_root(self) -> None:
        if not any(self._grasps()):
            who = "" if self.participants is None else \
                f" of participants {sorted(self.participants)}"
            raise self.root_error(f"no full{{P}}_{{intent}}/{{object}}/annotations.json{who} "
                                  f"in {self.root}")
        if self.object_models is not None and not self.object_models.is_dir():
            raise DatasetRootError(f"contactpose: object_models folder {self.object_models} "
                                   "does not exist")

    def _grasps(self):
        """(participant, intent, object, folder) per grasp, sorted by participant number."""
        found = []
        for sess in self.root.iterdir():
            m = _GRASP.fullmatch(sess.name)
            if not (m and sess.is_dir()):
                continue
            if self.participants is not None and int(m.group(1)) not in self.participants:
                continue
            for obj in sess.iterdir():
                if obj.name not in _NO_OBJECT and (obj / "annotations.json").is_file():
                    found.append((int(m.group(1)), m.group(2), obj.name, f"{sess.name}/{obj.name}"))
        return sorted(found)

    def _mano_path(self, grasp: Path) -> Path:
        return grasp / f"mano_fits_{self.mano_pcs}.json"

    def frame_ids(self) -> list[str]:
        """Every (valid camera with extracted images, time frame, valid hand), in that nesting."""
        ids, self.skipped = [], {}
        for *_, rel in self._grasps():
            grasp = self.root / rel
            ann_path, fit_path = grasp / "annotations.json", self._mano_path(grasp)
            try:
                ann, fits = _json(ann_path), _json(fit_path)
                n = len(_get(ann, ann_path, "", "frames"))
                cams = _get(ann, ann_path, "", "cameras")
                sides = [s for s in self.hands
                         if _get(ann, ann_path, "", "hands", _HANDS.index(s), "valid") is True
                         and _get(fits, fit_path, "", _HANDS.index(s), "valid") is True]
            except _Bad as e:
                self.skipped[rel] = f"{e.path}: {e.key or ''} {e}"
                continue
            except TypeError as e:
                self.skipped[rel] = f"{ann_path}: unexpected structure ({e})"
                continue
            if not sides:
                self.skipped[rel] = f"no hand of {self.hands} is valid in annotations.json " \
                                    f"and {self._mano_path(grasp).name}"
                continue
            for cam in sorted(cams):
                if self.cameras is not None and cam not in self.cameras:
                    continue
                if not (isinstance(cams[cam], dict) and cams[cam].get("valid") is True):
                    continue
                if not (grasp / "images_full" / cam / "color").is_dir():
                    self.skipped[f"{rel}/{cam}"] = (
                        f"no extracted frames in images_full/{cam}/color/ (extract color.mp4: "
                        "ffmpeg -i color.mp4 -start_number 0 color/frame%03d.png)")
                    continue
                ids.extend(f"{rel}/{cam}/frame{i:03d}_{s}"
                           for i in range(0, n, self.frame_step) for s in sides)
        for what, why in self.skipped.items():
            _log.info("contactpose: skipped %s: %s", what, why)
        return ids

    def load(self, frame_id: str) -> Frame:
        """The frame: stored image, K, MANO (PCA, hand_to_camera), keypoints and object."""
        parts = frame_id.split("/")
        m = _FRAME.fullmatch(parts[-1]) if len(parts) == 4 else None
        if m is None or not _GRASP.fullmatch(parts[0]) or ".." in parts:
            raise FrameError(frame_id, "expected a frame id full{P}_{intent}/{object}/{camera}/"
                             "frame%03d_{left|right}")
        try:
            return self._load(frame_id, self.root / parts[0] / parts[1], parts[1], parts[2],
                              int(m.group(1)), m.group(2))
        except _Bad as e:
            raise FrameError(frame_id, str(e), path=e.path, key=e.key) from None

    def _load(self, frame_id: str, grasp: Path, obj: str, cam: str, i: int, side: str) -> Frame:
        ann_path, fit_path = grasp / "annotations.json", self._mano_path(grasp)
        ann, fits = _json(ann_path), _json(fit_path)
        h = _HANDS.index(side)
        frame = _get(ann, ann_path, "", "frames", i)
        camera = _get(ann, ann_path, "", "cameras", cam)
        Kd = _get(camera, ann_path, f"cameras.{cam}", "K")
        try:
            fx, fy, cx, cy = (float(Kd[k]) for k in ("fx", "fy", "cx", "cy"))
        except (KeyError, TypeError, ValueError):
            raise _Bad(ann_path, f"cameras.{cam}.K", f"expected {{fx, fy, cx, cy}}, got {Kd!r}"
                       ) from None
        K = _arr([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], ann_path, f"cameras.{cam}.K", (3, 3))
        try:
            _check_camera(cam)
        except ValueError as e:
            raise _Bad(ann_path, f"cameras.{cam}", str(e)) from None
        image_path = grasp / "images_full" / cam / "color" / f"frame{i:03d}.png"
        image = self._image(image_path)
        A, S, _ = image_transform(cam, *self._raw_size(image, image_path, cam, Kd, ann_path))
        wTc = _pose(_get(camera, ann_path, f"cameras.{cam}", "wTc"), ann_path,
                    f"cameras.{cam}.wTc")
        oTw = _pose(_get(frame, ann_path, f"frames[{i}]", "oTw"), ann_path, f"frames[{i}].oTw")
        S4 = np.eye(4)
        S4[:3, :3] = S
        img_T_obj = S4 @ _inv(wTc) @ _inv(oTw)

        hand = _get(ann, ann_path, "", "hands", h)
        if _get(hand, ann_path, f"hands[{h}]", "valid") is not True:
            raise _Bad(ann_path, f"hands[{h}].valid", f"the {side} hand is not annotated")
        moving = _get(hand, ann_path, f"hands[{h}]", "moving")
        oTh = np.eye(4)
        if moving:
            key = f"frames[{i}].hTo[{h}]"
            oTh = _inv(_pose(_get(frame, ann_path, f"frames[{i}]", "hTo", h), ann_path, key))
        joints_h = _arr(_get(hand, ann_path, f"hands[{h}]", "joints"), ann_path,
                        f"hands[{h}].joints", (21, 3))
        fit = _get(fits, fit_path, "", h)
        if _get(fit, fit_path, f"[{h}]", "valid") is not True:
            raise _Bad(fit_path, f"[{h}].valid", f"the {side} hand has no MANO fit")
        pose = _arr(_get(fit, fit_path, f"[{h}]", "pose"), fit_path, f"[{h}].pose",
                    (3 + self.mano_pcs,))
        betas = _arr(_get(fit, fit_path, f"[{h}]", "betas"), fit_path, f"[{h}].betas", (10,))
        hTm = _inv(_pose(_get(fit, fit_path, f"[{h}]", "mTc"), fit_path, f"[{h}].mTc"))

        img_T_hand = img_T_obj @ oTh
        return Frame(
            frame_id=frame_id, image=image, K=A @ K @ S.T,
            hand=ManoParams(side=side, global_orient=pose[:3], hand_pose=pose[3:], betas=betas,
                            transl=np.zeros(3), use_pca=True, flat_hand_mean=False,
                            hand_to_camera=img_T_hand @ hTm),
            joints_3d=joints_h @ img_T_hand[:3, :3].T + img_T_hand[:3, 3],
            object=self._object(grasp, obj, img_T_obj), fingertips="ho3d",
        ).validated()

    def _object(self, grasp: Path, obj: str, img_T_obj: np.ndarray) -> ObjectPose:
        path, scale = grasp / f"{obj}.ply", 1.0
        if not path.is_file() and self.object_models is not None:
            path, scale = self.object_models / f"{obj}.ply", 1e-3  # ContactPose models: mm
        return ObjectPose(object_id=obj, mesh_path=str(path), rotation=img_T_obj[:3, :3],
                          translation=img_T_obj[:3, 3], rest_points=_mesh_vertices(path, scale))

    @staticmethod
    def _image(path: Path) -> np.ndarray:
        if not path.is_file():
            raise _Bad(path, None, "image is missing (extract color.mp4 first, module docstring)")
        try:
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except (OSError, ValueError, SyntaxError) as e:
            raise _Bad(path, None, f"cannot decode the image ({e})") from None

    @staticmethod
    def _raw_size(image: np.ndarray, path: Path, cam: str, Kd: dict, ann_path: Path
                  ) -> tuple[int, int]:
        """The raw size (W, H) of the stored ``image``, checked against ``K``'s width / height
        where ``K`` has them (module docstring)."""
        h, w = image.shape[:2]
        try:
            W, H = raw_size(cam, w, h)
        except ValueError as e:
            raise _Bad(path, None, str(e)) from None
        if "width" in Kd or "height" in Kd:
            given = (Kd.get("width"), Kd.get("height"))
            if given != (W, H):
                raise _Bad(path, f"cameras.{cam}.K", f"image is {w} x {h} px (raw {W} x {H}), "
                           f"but {ann_path} gives cameras.{cam}.K width x height = "
                           f"{given[0]} x {given[1]}")
        return W, H

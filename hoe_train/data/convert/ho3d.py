"""HO3D v3 parser: right hand + YCB object, converted from OpenGL to OpenCV camera axes, metres.

Layout (formats.md, "HO3D v3"; ROOT is where ``train/`` and ``evaluation/`` branch off):

    train.txt, evaluation.txt         the official frame lists, one "SEQ/%04d" per line
    train|evaluation/SEQ/rgb/%04d.jpg 640 x 480 RGB (v2: .png)
    train|evaluation/SEQ/depth/%04d.png   (not read)
    train|evaluation/SEQ/segr/%04d.png    rendered colour-coded masks (optional; what the
                                          toolkit's ``read_seg`` reads), else
    train|evaluation/SEQ/seg/%04d.png     colour-coded masks (optional; .jpg accepted)
    train|evaluation/SEQ/meta/%04d.pkl    a pickled dict of numpy arrays:
        handPose (48,) full axis-angle, relative to the flat hand (flat_hand_mean=True);
        handBeta (10,); handTrans (3,) [m]; handJoints3D (21, 3) [m] in MANO+tips order
        (train) or (3,) the root only (evaluation); objRot (3, 1) Rodrigues; objTrans (3,) [m];
        objName; objCorners3DRest (8, 3) [m] object frame; camMat (3, 3) an OpenCV K.
        The evaluation split withholds the MANO keys: its frames are object-only here.

Every 3D quantity is in OpenGL axes (z < 0 in front). With C = diag(1, -1, -1): points
``p_cv = C p``, object ``R_cv = C R`` and ``t_cv = C t``. For the hand, C is a rotation of the
whole posed MANO output about the camera origin, so the parser passes the OpenGL MANO
parameters unchanged with ``ManoParams.hand_to_camera = diag(1, -1, -1, 1)`` and the pipeline
applies it to the posed vertices and joints (equivalent to the global rotation C R and the
translation C (t + J0) - J0, which would need the MANO model's rest wrist J0).

Segmentation: ``segr/`` is read when present (shreyashampali/ho3d ``utils/vis_utils.py``
``read_seg``), else ``seg/``; a frame with neither has no masks (the conversion summary counts
such frames). Both are colour-coded with the hand in the blue channel and the object in the
green one (an assumption, the dataset's README is not at hand: HO3D tools read the hand mask as
OpenCV's channel 0, i.e. blue); a channel >= 128 marks the pixel. A mask image of another size
than the RGB one (v2 stores seg at half resolution; segr may differ too) is resized to it as
the toolkit does (``vis_H2O3D.py``: ``cv2.resize(..., INTER_NEAREST)``, :func:`resize_nearest`).

Pickles run code when loaded, so meta files go through :func:`._io.load_pickle` (the MANO
loader's numpy whitelist plus plain containers); anything else is refused as a corrupt frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hoe_train.hand.topology import OPENPOSE_FROM_MANO21

from ._io import checked_array as _checked
from ._io import load_pickle
from ._io import read_image as _read_image
from .frame import DatasetRootError, Frame, FrameError, ManoParams, ObjectPose
from .registry import DatasetParser, dataset_path, register

__all__ = ["GL_TO_CV", "HO3D", "resize_nearest"]

GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV camera axes (a rotation)
_HAND_TO_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
_MASK_FOLDERS = (("segr", (".png",)), ("seg", (".png", ".jpg")))  # in the order tried


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` (h, w, ...) resized to ``size`` = (H, W) as OpenCV's ``cv2.resize(image,
    (W, H), interpolation=INTER_NEAREST)`` does: output pixel x takes input pixel
    ``min(floor(x * (1 / (W / w))), w - 1)``, likewise for rows."""
    H, W = size

    def index(n_out: int, n_in: int) -> np.ndarray:
        return np.minimum(np.floor(np.arange(n_out) * (1.0 / (n_out / n_in))).astype(np.intp),
                          n_in - 1)

    return image[index(H, image.shape[0])[:, None], index(W, image.shape[1])[None, :]]


def _load_meta(frame_id: str, path: Path) -> dict:
    if not path.is_file():
        raise FrameError(frame_id, "annotation file is missing", path=path)
    try:
        data = load_pickle(path.read_bytes(), f"HO3D meta {path.name}")
    except Exception as e:  # truncated / corrupt bytes raise many types
        raise FrameError(frame_id, f"cannot unpickle the annotation ({type(e).__name__}: {e})",
                         path=path) from None
    if not isinstance(data, dict):
        raise FrameError(frame_id, f"expected a pickled dict, got {type(data).__name__}",
                         path=path)
    return data


def _rodrigues(r: np.ndarray) -> np.ndarray:
    """(3,) axis-angle [rad] -> (3, 3) rotation matrix."""
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)


def _first(folder: Path, stem: str, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        if (folder / f"{stem}{ext}").is_file():
            return folder / f"{stem}{ext}"
    return None


@register
class HO3D(DatasetParser):
    """HO3D v3 (module docstring for the layout and the OpenGL conversion).

    Splits: "train" and "evaluation". Options: ``models``, the YCB-Video models folder (the one
    holding ``models/``, or ``models/`` itself): then ``mesh_path`` is
    ``models/<objName>/textured_simple.obj``; without it ``mesh_path`` is "" and the object is
    known by its 8 rest corners. Frame ids: ``"SEQ/%04d"`` as in train.txt / evaluation.txt.
    """

    name = "ho3d"
    layout = ("ROOT/{split}/SEQ/meta/%04d.pkl with ROOT/{split}/SEQ/rgb/%04d.jpg, and "
              "ROOT/{split}.txt listing SEQ/%04d (the HO3D v3 folder holding train/ and "
              "evaluation/)")
    splits = ("train", "evaluation")

    def __init__(self, root: str | Path, *, split: str = "train",
                 models: str | Path | None = None):
        self.models = dataset_path(models)
        super().__init__(root, split=split)

    def check_root(self) -> None:
        base = self.root / self.split
        if not base.is_dir():
            raise self.root_error(f"no folder {self.split}/ in {self.root}")
        if not (self.root / f"{self.split}.txt").is_file() and \
                next(base.glob("*/meta/*.pkl"), None) is None:
            raise self.root_error(f"no HO3D v3 layout under {self.root}: neither "
                                  f"{self.split}.txt nor any {self.split}/SEQ/meta/*.pkl")
        if self.models is not None:
            if (self.models / "models").is_dir():
                self.models = self.models / "models"
            if not self.models.is_dir():
                raise DatasetRootError(f"ho3d: YCB models folder {self.models} does not exist")

    def frame_ids(self) -> list[str]:
        """The official list ROOT/<split>.txt when present, else every SEQ/meta/*.pkl."""
        listing = self.root / f"{self.split}.txt"
        if listing.is_file():
            return [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        base = self.root / self.split
        return [f"{seq.name}/{p.stem}" for seq in sorted(base.iterdir()) if seq.is_dir()
                for p in sorted((seq / "meta").glob("*.pkl"))]

    def load(self, frame_id: str) -> Frame:
        """The frame ``SEQ/ID``: image, K, MANO (OpenGL + hand_to_camera), object, masks."""
        parts = frame_id.split("/")
        if len(parts) != 2 or not all(parts) or ".." in parts:
            raise FrameError(frame_id, "expected a frame id SEQ/ID (as in train.txt)")
        seq_dir = self.root / self.split / parts[0]
        path = seq_dir / "meta" / f"{parts[1]}.pkl"
        meta = _load_meta(frame_id, path)

        def get(key: str, shape: tuple[int, ...]) -> np.ndarray:
            if key not in meta:
                raise FrameError(frame_id, "key is missing", path=path, key=key)
            if meta[key] is None:
                raise FrameError(frame_id, "frame is not annotated (value is None)", path=path,
                                 key=key)
            return _checked(frame_id, path, key, meta[key], shape)

        K = get("camMat", (3, 3))
        # (3, 1) as cv2.Rodrigues writes it; a flat (3,) is accepted too
        rot = get("objRot", (3, 1) if np.shape(meta.get("objRot")) == (3, 1) else (3,))
        name = meta.get("objName")
        if not isinstance(name, str) or not name:
            raise FrameError(frame_id, f"expected the YCB object name, got {name!r}", path=path,
                             key="objName")
        mesh_path = ""
        if self.models is not None:
            mesh = self.models / name / "textured_simple.obj"
            if not mesh.is_file():
                raise FrameError(frame_id, "object mesh is missing", path=mesh, key="objName")
            mesh_path = str(mesh)
        obj = ObjectPose(object_id=name, mesh_path=mesh_path,
                         rotation=GL_TO_CV @ _rodrigues(rot.reshape(3)),
                         translation=GL_TO_CV @ get("objTrans", (3,)),
                         rest_points=get("objCorners3DRest", (8, 3)))

        hand, joints = None, None
        if meta.get("handPose") is not None:  # absent / None in the evaluation split
            pose = get("handPose", (48,))
            hand = ManoParams(side="right", global_orient=pose[:3], hand_pose=pose[3:],
                              betas=get("handBeta", (10,)), transl=get("handTrans", (3,)),
                              use_pca=False, flat_hand_mean=True,
                              hand_to_camera=_HAND_TO_CAMERA)
            if np.shape(meta.get("handJoints3D")) != (3,):  # (3,): evaluation's root only
                j = get("handJoints3D", (21, 3))
                joints = j[list(OPENPOSE_FROM_MANO21)] @ GL_TO_CV.T

        rgb = _first(seq_dir / "rgb", parts[1], (".jpg", ".png"))
        if rgb is None:
            raise FrameError(frame_id, "image file is missing",
                             path=seq_dir / "rgb" / f"{parts[1]}.jpg")
        image = _read_image(frame_id, rgb)
        hand_mask = object_mask = None
        seg_path = next((p for folder, exts in _MASK_FOLDERS
                         if (p := _first(seq_dir / folder, parts[1], exts)) is not None), None)
        if seg_path is not None:
            seg = _read_image(frame_id, seg_path)
            if seg.shape[:2] != image.shape[:2]:
                seg = resize_nearest(seg, image.shape[:2])
            hand_mask, object_mask = seg[..., 2] >= 128, seg[..., 1] >= 128
        return Frame(frame_id=frame_id, image=image, K=K, hand=hand, joints_3d=joints,
                     object=obj, hand_mask=hand_mask, object_mask=object_mask,
                     fingertips="ho3d").validated()

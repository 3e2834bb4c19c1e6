"""A small HO3D v3 tree in the real layout, built from a known OpenCV camera-frame truth.

``build(root, n_frames=T)`` writes ROOT/train.txt and ROOT/evaluation.txt ("SEQ/%04d" lines),
ROOT/train/MC1/{rgb/%04d.jpg, depth/%04d.png, seg/%04d.png, meta/%04d.pkl} and the same for
ROOT/evaluation/SM1 (without seg). ``seg="segr"`` writes the masks as ROOT/train/MC1/segr/%04d.png
at half resolution instead, the file the official toolkit's ``read_seg`` reads
(shreyashampali/ho3d utils/vis_utils.py; its vis_H2O3D.py resizes it to the RGB size with
cv2.resize INTER_NEAREST, so the truth is each half-resolution pixel repeated 2 x 2);
``seg=None`` writes no masks. The meta files are Python-3 pickles (protocol 4) of dicts of
numpy arrays with HO3D's keys, everything in OpenGL axes (z < 0): the truth is drawn in OpenCV
axes, then, with C = diag(1, -1, -1), the object becomes R = C R_cv, t = C t_cv, and the MANO hand
(flat_hand_mean=True, full 48 axis-angle) gets the global rotation C R_cv and the translation
C (t_cv + J0) - J0 with J0 the shaped rest wrist joint (formats.md). handJoints3D is C times the
camera-frame joints in MANO+tips order (HO3D's tip vertices); the evaluation split keeps only
the root joint and no MANO keys. seg/*.png marks the hand in blue and the object in green.
``models=DIR`` also writes DIR/models/<objName>/textured_simple.obj (the object's box).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from fixture_freihand import background, mano_model, mano_raws, pose, project, splat
from PIL import Image
from scipy.spatial.transform import Rotation

from hoe_train.mano import FINGERTIP_VERTEX_IDS, TIP_ORDER, ManoLayer

C = np.diag([1.0, -1.0, -1.0])
H, W = 480, 640
OBJ_NAME, OBJ_LABEL = "006_mustard_bottle", 5
TRAIN_SEQ, EVAL_SEQ = "MC1", "SM1"
PROTOCOL = 4


def _corners(half: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half + offset


def write_meta(path: Path, meta: dict, protocol: int = PROTOCOL) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(meta, f, protocol=protocol)


def build(root: Path, *, n_frames: int = 3, seed: int = 0, mano_raw: dict | None = None,
          n_eval: int = 2, models: Path | None = None, seg: str | None = "seg") -> dict:
    """Write the tree; returns {"train": {frame_id: truth}, "evaluation": {...}, "mano_raw":
    {"right": raw}, "models": models folder or None}. A truth entry, OpenCV camera frame [m]:
    K, vertices (778, 3) / joints (21, 3) OpenPose order (None in evaluation), rotation (3, 3),
    translation (3,), rest_points (8, 3), hand_mask / object_mask (480, 640) bool (None in
    evaluation), meta (the dict pickled)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    raws = mano_raws(mano_raw, seed)
    model = mano_model(raws["right"], "right")
    layer = ManoLayer(model, flat_hand_mean=True, fingertips="ho3d")
    tips = [FINGERTIP_VERTEX_IDS["ho3d"][k] for k in TIP_ORDER]
    rest = _corners(np.array([0.03, 0.09, 0.025]), rng.uniform(-0.01, 0.01, 3))
    if models is not None:
        _write_box_obj(Path(models) / "models" / OBJ_NAME / "textured_simple.obj", rest)
    out = {"mano_raw": raws, "models": models}
    for split, seq, n in (("train", TRAIN_SEQ, n_frames), ("evaluation", EVAL_SEQ, n_eval)):
        seq_dir = root / split / seq
        truth, lines = {}, []
        for i in range(n):
            fid = f"{seq}/{i:04d}"
            lines.append(fid)
            f = rng.uniform(600, 630)
            K = np.array([[f, 0, 320 + rng.uniform(-3, 3)], [0, f, 240 + rng.uniform(-3, 3)],
                          [0, 0, 1.0]])
            # --- the truth, OpenCV camera frame
            go_cv = Rotation.random(random_state=rng.integers(1 << 31)).as_rotvec()
            hand_pose, betas = rng.normal(scale=0.3, size=45), rng.normal(scale=0.8, size=10)
            centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05),
                               rng.uniform(0.45, 0.7)])
            v0, _, _ = pose(layer, np.concatenate([go_cv, hand_pose]), betas)
            t_cv = centre - v0.mean(0)
            verts, joints, j16 = pose(layer, np.concatenate([go_cv, hand_pose]), betas, t_cv)
            R_cv = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
            to_cv = centre + rng.uniform(-0.02, 0.02, 3)
            # --- the same in HO3D's OpenGL convention
            J0 = model.J_regressor[0] @ (model.v_template + model.shapedirs @ betas)
            go_gl = Rotation.from_matrix(C @ Rotation.from_rotvec(go_cv).as_matrix()).as_rotvec()
            t_gl = C @ (t_cv + J0) - J0
            mano21 = np.concatenate([j16, verts[tips]])  # MANO+tips order
            meta = {"camMat": K, "objRot": Rotation.from_matrix(C @ R_cv).as_rotvec()[:, None],
                    "objTrans": C @ to_cv, "objName": OBJ_NAME, "objLabel": OBJ_LABEL,
                    "objCorners3DRest": rest, "objCorners3D": (rest @ R_cv.T + to_cv) @ C.T}
            uv = project(K, verts)
            if split == "train":
                meta.update(handPose=np.concatenate([go_gl, hand_pose]), handBeta=betas,
                            handTrans=t_gl, handJoints3D=mano21 @ C.T)
            else:
                lo, hi = uv.min(0), uv.max(0)
                meta.update(handJoints3D=C @ joints[0], handBoundingBox=np.r_[lo, hi])
            write_meta(seq_dir / "meta" / f"{i:04d}.pkl", meta)
            obj_mask = splat(project(K, rest @ R_cv.T + to_cv), (H, W), 14)
            hand_mask = splat(uv, (H, W), 3)
            obj_mask &= ~hand_mask
            img = background(rng, (H, W))
            img[obj_mask], img[hand_mask] = (220, 200, 40), (205, 160, 130)
            (seq_dir / "rgb").mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(seq_dir / "rgb" / f"{i:04d}.jpg", quality=90)
            (seq_dir / "depth").mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(seq_dir / "depth" / f"{i:04d}.png")
            entry = {"K": K, "rotation": R_cv, "translation": to_cv, "rest_points": rest,
                     "meta": meta, "vertices": None, "joints": None, "hand_mask": None,
                     "object_mask": None}
            if split == "train":
                entry.update(vertices=verts, joints=joints)
            if split == "train" and seg is not None:
                folder, step = {"seg": ("seg", 1), "segr": ("segr", 2)}[seg]
                hm, om = hand_mask[::step, ::step], obj_mask[::step, ::step]
                coded = np.zeros((*hm.shape, 3), np.uint8)
                coded[om, 1], coded[hm, 2] = 255, 255
                (seq_dir / folder).mkdir(parents=True, exist_ok=True)
                Image.fromarray(coded).save(seq_dir / folder / f"{i:04d}.png")
                entry.update(hand_mask=np.repeat(np.repeat(hm, step, 0), step, 1),
                             object_mask=np.repeat(np.repeat(om, step, 0), step, 1))
            truth[fid] = entry
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
        out[split] = truth
    return out


def _write_box_obj(path: Path, corners: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in corners]
    for a, b, c, d in quads:
        lines += [f"f {a + 1} {b + 1} {c + 1}", f"f {a + 1} {c + 1} {d + 1}"]
    path.write_text("\n".join(lines) + "\n")

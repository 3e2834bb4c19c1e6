"""A tiny ContactPose tree in ContactPose's real layout (hoe_train/data/convert/contactpose.py).

    full28_use/bowl/      both hands (left static: its frame is the object's; right moving),
                          cameras kinect2_left / _middle / _right, every image extracted
    full3_handoff/mouse/  right hand only; only kinect2_middle's frames are extracted
    full28_use/hands/     a grasp without object (ContactPose's "hands"): never listed

Conventions written as ContactPose does: poses {rotation: quaternion w, x, y, z (random sign),
translation}, ``oTw`` per frame, ``wTc`` per camera with ``K`` = {fx, fy, cx, cy} only (what
ContactPose's ``utilities/dataset.py`` ``ContactPose.__init__`` reads; it hard-codes the image
size, ``im_size``; ``k_size=True`` adds width / height, raw W x H), ``hTo`` per moving hand,
MANO fits with 3 + 15 PCA (flat_hand_mean False) and ``mTc`` = inv(hTm); the raw Kinect image
is turned as ContactPose stores it (numpy versions of its ``DepthRenderer.flip_fn``). The ground
truth is in the stored image's camera (OpenCV axes), the turn's pixel map fitted from the flips
themselves.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from fixture_grab import blob_mesh, posed, random_rotation, raw_for, write_ply
from PIL import Image
from scipy.spatial.transform import Rotation

RAW_W, RAW_H = 64, 48  # a small stand-in for the Kinect's 960 x 540
FLIPS = {  # ContactPose's DepthRenderer.flip_fn, in numpy, for (H, W, ...) arrays
    "kinect2_middle": lambda x: x[::-1, ::-1],  # cv2.flip(cv2.flip(x, 0), 1)
    "kinect2_left": lambda x: np.swapaxes(x, 0, 1)[:, ::-1],  # cv2.flip(cv2.transpose(x), 1)
    "kinect2_right": lambda x: np.swapaxes(x, 0, 1)[::-1],  # cv2.flip(cv2.transpose(x), 0)
}
RED, GREEN = (255, 0, 0), (0, 255, 0)


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _apply(T, p) -> np.ndarray:
    return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


def _pose(T, rng) -> dict:
    """ContactPose's {rotation: w, x, y, z; translation} of a 4x4 (random quaternion sign)."""
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    s = rng.choice((-1.0, 1.0))
    return {"rotation": [s * w, s * x, s * y, s * z], "translation": T[:3, 3].tolist()}


def pixel_map(camera: str) -> np.ndarray:
    """(3, 3) raw pixel (u, v, 1) -> stored pixel, fitted to where the flips move pixels."""
    U, V = np.meshgrid(np.arange(RAW_W), np.arange(RAW_H))
    SU, SV = FLIPS[camera](U), FLIPS[camera](V)  # stored (row, col) holds raw (u, v)
    rows, cols = np.indices(SU.shape)
    X = np.stack([SU.ravel(), SV.ravel(), np.ones(SU.size)], 1)
    A = np.linalg.lstsq(X, np.stack([cols.ravel(), rows.ravel()], 1), rcond=None)[0].T
    return np.vstack([A, (0, 0, 1)]).round(9)


def _look_at(rng, target) -> np.ndarray:
    """wTc of a camera 0.5 m from ``target`` looking at it (raw Kinect camera, OpenCV axes)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    pos = target + 0.5 * d
    z = (target - pos) / 0.5
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    return _T(np.stack([x, np.cross(z, x), z], 1), pos)


def _grasp(root: Path, rng, rel: str, *, n_frames: int, cameras: tuple[str, ...],
           extracted: tuple[str, ...], hands: dict, mano_raw, k_size: bool = False) -> dict:
    """Write one grasp; ``hands`` maps side -> "moving" / "static"; returns frame_id -> gt."""
    d = root / rel
    d.mkdir(parents=True)
    obj_v = write_ply(d / f"{rel.split('/')[1]}.ply", *blob_mesh(rng))
    wTo = [_T(random_rotation(rng), rng.normal(scale=0.05, size=3)) for _ in range(n_frames)]
    K = {"fx": 58.0, "fy": 61.0, "cx": 30.7, "cy": 24.2}
    Kraw = np.array([[K["fx"], 0, K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1]])
    wTc = {c: _look_at(rng, rng.normal(scale=0.03, size=3)) for c in cameras}
    ann_K = {**K, "width": RAW_W, "height": RAW_H} if k_size else K

    sides = ("left", "right")
    fits, ann_hands, hTo_all, hand_gt = [], [], [[None, None] for _ in range(n_frames)], {}
    for h, side in enumerate(sides):
        if side not in hands:
            fits.append({"valid": False, "pose": [], "betas": [], "mTc": None})
            ann_hands.append({"valid": False, "moving": False, "joints": []})
            for f in range(n_frames):
                hTo_all[f][h] = _pose(np.eye(4), rng)
            continue
        pose = np.concatenate([rng.normal(scale=0.7, size=3), rng.normal(scale=0.8, size=15)])
        betas = rng.normal(scale=0.5, size=10)
        hTm = _T(random_rotation(rng), rng.normal(scale=0.02, size=3))
        raw = raw_for(mano_raw, side)
        v_m, j_m = posed(raw, side, pose, betas, use_pca=True, fingertips="ho3d")
        fits.append({"valid": True, "pose": pose.tolist(), "betas": betas.tolist(),
                     "mTc": _pose(np.linalg.inv(hTm), rng)})
        ann_hands.append({"valid": True, "moving": hands[side] == "moving",
                          "joints": _apply(hTm, j_m[0]).tolist()})
        oTh = []
        for f in range(n_frames):
            # a static hand's frame IS the object's; its hTo entry is noise the parser ignores
            T = _T(random_rotation(rng), rng.normal(scale=0.03, size=3))
            oTh.append(T if hands[side] == "moving" else np.eye(4))
            hTo_all[f][h] = _pose(np.linalg.inv(T), rng)
        hand_gt[side] = (v_m[0], _apply(hTm, j_m[0]), oTh, hTm)

    frames = [{"hTo": hTo_all[f], "oTw": _pose(np.linalg.inv(wTo[f]), rng),
               "object_pose_optimized": True} for f in range(n_frames)]
    ann = {"frames": frames, "hands": ann_hands,
           "cameras": {c: {"valid": True, "K": ann_K, "wTc": _pose(wTc[c], rng)} for c in cameras}}
    (d / "annotations.json").write_text(json.dumps(ann))
    (d / "mano_fits_15.json").write_text(json.dumps(fits))

    gt = {}
    for c in cameras:
        A = pixel_map(c)
        S = np.eye(4)
        S[:2, :2] = A[:2, :2]  # the stored image's camera: the raw one turned about its axis
        K_img = A @ Kraw @ S[:3, :3].T
        if c in extracted:
            (d / "images_full" / c / "color").mkdir(parents=True)
        for f in range(n_frames):
            cTo = np.linalg.inv(wTc[c]) @ wTo[f]  # raw camera <- object (ContactPose's tree)
            img = np.zeros((RAW_H, RAW_W, 3), np.uint8)
            marks = {}
            first = next(iter(hand_gt))  # the wrist of the first hand, in the object frame
            wrist = _apply(hand_gt[first][2][f], hand_gt[first][1][0])
            for name, colour, p in (("object", RED, np.zeros(3)), ("wrist", GREEN, wrist)):
                q = _apply(cTo, p)
                uv = Kraw @ q / q[2]
                u, v = int(round(uv[0])), int(round(uv[1]))
                assert 0 <= u < RAW_W and 0 <= v < RAW_H, "fixture camera misses the grasp"
                img[v, u] = colour
                su, sv, _ = A @ (u, v, 1)
                marks[name] = (int(round(su)), int(round(sv)), S[:3, :3] @ q)
            if c in extracted:
                Image.fromarray(np.ascontiguousarray(FLIPS[c](img))).save(
                    d / "images_full" / c / "color" / f"frame{f:03d}.png")
            for side, (v_m, j_h, oTh, hTm) in hand_gt.items():
                T = S @ cTo @ oTh[f]
                gt[f"{rel}/{c}/frame{f:03d}_{side}"] = {
                    "hand_vertices": _apply(T @ hTm, v_m), "joints_3d": _apply(T, j_h),
                    "object_rotation": (S @ cTo)[:3, :3], "object_translation": (S @ cTo)[:3, 3],
                    "object_points": obj_v, "K": K_img, "markers": marks,
                    "image_size": FLIPS[c](img).shape[1::-1], "extracted": c in extracted}
    return gt


def build(root: Path, *, n_frames: int = 2, seed: int = 0, mano_raw=None,
          k_size: bool = False) -> dict:
    """Write the tree (``k_size``: K also carries width / height); returns {"frames":
    {frame_id: gt}, "ids": listed ids in order, "skipped": what frame_ids leaves out}. Each gt
    (stored image's camera, OpenCV, metres): hand_vertices (778, 3), joints_3d (21, 3),
    object_rotation (3, 3), object_translation (3,), object_points (N, 3) object frame, K (3, 3),
    markers {"object": (u, v, p_cam) of the red pixel at the object origin, "wrist": the green
    one at the first hand's wrist}, image_size (W, H), extracted."""
    rng = np.random.default_rng(seed)
    cams = tuple(sorted(FLIPS))
    both = _grasp(root, rng, "full28_use/bowl", n_frames=n_frames, cameras=cams,
                  extracted=cams, hands={"left": "static", "right": "moving"},
                  mano_raw=mano_raw, k_size=k_size)
    one = _grasp(root, rng, "full3_handoff/mouse", n_frames=n_frames, cameras=cams,
                 extracted=("kinect2_middle",), hands={"right": "moving"}, mano_raw=mano_raw,
                 k_size=k_size)
    (root / "full28_use" / "hands").mkdir()
    (root / "full28_use" / "hands" / "annotations.json").write_text("{}")
    frames = {**one, **both}
    ids = [k for k in frames if frames[k]["extracted"]]  # grasp, camera, frame, side order
    return {"frames": frames, "ids": ids,
            "skipped": {"full3_handoff/mouse/kinect2_left", "full3_handoff/mouse/kinect2_right"}}

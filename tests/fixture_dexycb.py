"""A small DexYCB tree in the real layout, built from a known camera-frame hand and object.

``build(root, n_frames=T)`` writes one subject with two sequences of T time steps seen by two
cameras: a right-hand one (whose time step 1 has no hand: pose_m all 0, joints all -1) and a
left-hand one. Per frame: color_%06d.jpg (640 x 480), aligned_depth_to_color_%06d.png (uint16),
labels_%06d.npz (seg uint8, pose_y float32 (n_obj, 3, 4), pose_m float32 (1, 51) = 3 global +
45 PCA coefficients (flat_hand_mean=False) + 3 translation, joint_3d (1, 21, 3), joint_2d
(1, 21, 2)); per sequence meta.yml; calibration/intrinsics/<serial>_640x480.yml,
calibration/mano_<subject>/mano.yml (betas), calibration/extrinsics_<name>/extrinsics.yml and
models/<ycb>/textured_simple.obj (+ .mtl and texture) for every object used. Hands are posed
with the fake MANO through ManoLayer(use_pca, 45 components, flat_hand_mean=False, manopth
tips), exactly as DexYCB's toolkit does with manopth. Ground truth is in each camera's frame
(OpenCV axes, metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from fixture_freihand import as_f32, background, mano_model, mano_raws, pose, project, splat
from PIL import Image
from scipy.spatial.transform import Rotation

from hoe_train.mano import ManoLayer

SUBJECT = "20200709-subject-01"
SERIALS = ("836212060125", "839512060362")
EXTRINSICS = "20200702_151821"
# (sequence, hand side, ycb_ids, ycb_grasp_ind)
SEQUENCES = (("20200709_141754", "right", [1, 14, 10], 1),
             ("20200709_142123", "left", [2, 19], 0))
NAMES = {1: "002_master_chef_can", 2: "003_cracker_box", 10: "011_banana", 14: "025_mug",
         19: "051_large_clamp"}
H, W = 480, 640
NO_HAND_STEP = 1  # time step of the right-hand sequence without a hand


def _write_obj(folder: Path, half: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """A textured box mesh as YCB's textured_simple.obj; returns its (8, 3) vertices [m]."""
    folder.mkdir(parents=True, exist_ok=True)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    verts = corners * half + offset
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["# fixture box", "mtllib textured_simple.obj.mtl"]
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in verts]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "usemtl material_0"]
    for a, b, c, d in quads:
        lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3", f"f {a + 1}/1 {c + 1}/3 {d + 1}/4"]
    (folder / "textured_simple.obj").write_text("\n".join(lines) + "\n")
    (folder / "textured_simple.obj.mtl").write_text(
        "newmtl material_0\nKa 0.2 0.2 0.2\nKd 0.8 0.8 0.8\nmap_Kd texture_map.png\n")
    Image.fromarray(np.full((4, 4, 3), 128, np.uint8)).save(folder / "texture_map.png")
    return verts


def _yml(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, default_flow_style=False))


def build(root: Path, *, n_frames: int = 3, seed: int = 0, mano_raw: dict | None = None) -> dict:
    """Write the tree; returns {"frames": {frame_id: truth}, "no_hand": [ids], "left": [ids],
    "mano_raw": {"right": raw, "left": raw}, "betas": (10,)}. A truth entry: K, side, has_hand,
    vertices (778, 3) and joints (21, 3) [m] camera frame (None without a hand), object_id,
    rotation (3, 3), translation (3,), rest_points (8, 3), hand_mask / object_mask (480, 640)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    raws = mano_raws(mano_raw, seed, ("right", "left"))
    layers = {s: ManoLayer(mano_model(raws[s], s), use_pca=True, n_pca=45, flat_hand_mean=False,
                           fingertips="dexycb") for s in raws}
    betas = as_f32(rng.normal(scale=0.8, size=10))
    _yml(root / "calibration" / f"mano_{SUBJECT}" / "mano.yml", {"betas": betas.tolist()})
    Ks = {}
    for s in SERIALS:
        fx, fy = rng.uniform(600, 640, size=2)
        c = {"fx": float(fx), "fy": float(fy), "ppx": float(320 + rng.uniform(-5, 5)),
             "ppy": float(240 + rng.uniform(-5, 5))}
        _yml(root / "calibration" / "intrinsics" / f"{s}_640x480.yml", {"color": c, "depth": c})
        Ks[s] = np.array([[c["fx"], 0, c["ppx"]], [0, c["fy"], c["ppy"]], [0, 0, 1.0]])
    _yml(root / "calibration" / f"extrinsics_{EXTRINSICS}" / "extrinsics.yml",
         {"extrinsics": {s: np.eye(3, 4).ravel().tolist() for s in SERIALS},
          "master": SERIALS[0]})
    rest = {}
    for _, _, ids, _ in SEQUENCES:
        for i in ids:
            if i not in rest:
                rest[i] = _write_obj(root / "models" / NAMES[i], rng.uniform(0.02, 0.06, 3),
                                     rng.uniform(-0.01, 0.01, 3))
    frames, no_hand, left = {}, [], []
    for seq, side, ids, grasp in SEQUENCES:
        seq_dir = root / SUBJECT / seq
        _yml(seq_dir / "meta.yml", {
            "serials": list(SERIALS), "num_frames": n_frames, "ycb_ids": ids,
            "ycb_grasp_ind": grasp, "mano_sides": [side], "mano_calib": [SUBJECT],
            "extrinsics": EXTRINSICS})
        for s in SERIALS:
            cam = seq_dir / s
            cam.mkdir(parents=True, exist_ok=True)
            for t in range(n_frames):
                fid = f"{SUBJECT}/{seq}/{s}/{t:06d}"
                has_hand = not (side == "right" and t == NO_HAND_STEP)
                frames[fid] = _frame(cam, t, Ks[s], side, ids, grasp, rest, betas, has_hand,
                                     layers[side], rng)
                if not has_hand:
                    no_hand.append(fid)
                elif side == "left":
                    left.append(fid)
    return {"frames": frames, "no_hand": no_hand, "left": left, "mano_raw": raws,
            "betas": betas}


def _frame(cam: Path, t: int, K, side, ids, grasp, rest, betas, has_hand, layer, rng) -> dict:
    pose_m = np.zeros(51)
    joints = np.full((21, 3), -1.0)
    verts = None
    centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.5, 0.8)])
    if has_hand:
        g = Rotation.random(random_state=rng.integers(1 << 31)).as_rotvec()
        pose_m = as_f32(np.concatenate([g, rng.normal(scale=0.5, size=45), np.zeros(3)]))
        v0, _, _ = pose(layer, pose_m[:48], betas)
        pose_m[48:] = as_f32(centre - v0.mean(0))  # the hand centred on `centre`
        verts, joints, _ = pose(layer, pose_m[:48], betas, pose_m[48:])
    pose_y = np.zeros((len(ids), 3, 4))
    seg = np.zeros((H, W), np.uint8)
    for k, i in enumerate(ids):
        R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        tr = centre + (0 if k == grasp else rng.uniform(-0.25, 0.25, 3) * (1, 1, 0))
        pose_y[k] = as_f32(np.concatenate([R, tr[:, None]], 1))
        if k != grasp:
            seg[splat(project(K, rest[i] @ pose_y[k, :, :3].T + pose_y[k, :, 3]), (H, W), 12)] = i
    g_id = ids[grasp]
    Rg, tg = pose_y[grasp, :, :3], pose_y[grasp, :, 3]
    seg[splat(project(K, rest[g_id] @ Rg.T + tg), (H, W), 14)] = g_id  # grasped: drawn last
    if has_hand:
        seg[splat(project(K, verts), (H, W), 3)] = 255
    uv = project(K, joints) if has_hand else np.full((21, 2), -1.0)
    np.savez_compressed(cam / f"labels_{t:06d}.npz", seg=seg, pose_y=pose_y.astype(np.float32),
                        pose_m=pose_m[None].astype(np.float32),
                        joint_3d=joints[None].astype(np.float32),
                        joint_2d=uv[None].astype(np.float32))
    img = background(rng, (H, W))
    img[seg == 255] = (205, 160, 130)
    img[seg == g_id] = (60, 90, 200)
    Image.fromarray(img).save(cam / f"color_{t:06d}.jpg", quality=90)
    Image.fromarray(np.zeros((H, W), np.uint16)).save(cam / f"aligned_depth_to_color_{t:06d}.png")
    return {"K": K, "side": side, "has_hand": has_hand, "vertices": verts,
            "joints": joints if has_hand else None, "pose_m": pose_m,
            "object_id": NAMES[g_id], "rotation": Rg, "translation": tg, "rest_points": rest[g_id],
            "hand_mask": seg == 255, "object_mask": seg == g_id}

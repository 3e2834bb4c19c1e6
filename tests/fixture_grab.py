"""A tiny GRAB tree in GRAB's real layout, plus MANO helpers the other fixtures share.

Layout written under ``root`` (hoe_train/data/convert/grab.py has the format):

    grab/s1/airplane_lift_1.npz      right hand touches the airplane in two runs of frames
    grab/s2/mug_pass_1.npz           only the LEFT hand touches the mug (skipped under rh50)
    tools/object_meshes/contact_meshes/{airplane,mug}.ply
    tools/subject_meshes/{male,female}/s{1,2}_{rhand,lhand}.ply

Each npz entry is a 0-d array (dicts as object arrays, pickled by numpy as GRAB's are); hand
parameters are float32 in GRAB's world frame (z up) with flat_hand_mean=True, subject template
meshes and no betas; the object's ``global_orient`` is stored for GRAB's row-vector convention
``v @ R + t``, i.e. R = R_world_from_object^T. GRAB has no camera, so the ground truth is in the
world frame; a parsed frame's ``hand_to_camera`` takes it into the virtual camera.
"""

from __future__ import annotations

import functools
import struct
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from hoe_train.mano import ManoLayer, ManoModel

RIGHT_IDS = (41, 44, 55, 22)  # R_Index1, R_Middle1, R_Thumb3, R_Hand
LEFT_IDS = (26, 38, 21)  # L_Index1, L_Thumb1, L_Hand
N_OBJ_VERTS = 60


# ---------------------------------------------------------------------------------------------
# Shared MANO / mesh helpers
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def default_mano_raw(side: str = "right") -> dict:
    """The fake MANO dict (hoe_train.mano.fake if present, else tests/test_mano.py's)."""
    try:
        from hoe_train.mano.fake import fake_mano_raw
    except ImportError:  # pragma: no cover - the crude fallback
        from test_mano import fake_raw as fake_mano_raw
    return fake_mano_raw(0, side)


def raw_for(mano_raw, side: str) -> dict:
    """``mano_raw`` may be one raw dict (used for both sides) or {"right": ..., "left": ...}."""
    if mano_raw is None:
        return default_mano_raw(side)
    if "right" in mano_raw or "left" in mano_raw:
        return mano_raw[side]
    return mano_raw


def mano_model(raw: dict, side: str, v_template: np.ndarray | None = None) -> ManoModel:
    """A ManoModel straight from a raw MANO dict, optionally with another template (GRAB)."""
    jreg = raw["J_regressor"]
    jreg = jreg.toarray() if sp.issparse(jreg) else np.asarray(jreg)
    kt = np.asarray(raw["kintree_table"]).astype(np.int64)
    kt[0, 0] = -1
    vt = raw["v_template"] if v_template is None else v_template
    return ManoModel(
        v_template=np.asarray(vt, dtype=np.float64),
        shapedirs=np.asarray(raw["shapedirs"], dtype=np.float64),
        posedirs=np.asarray(raw["posedirs"], dtype=np.float64),
        J_regressor=np.asarray(jreg, dtype=np.float64),
        weights=np.asarray(raw["weights"], dtype=np.float64), kintree_table=kt,
        parents=kt[0].copy(), faces=np.asarray(raw["f"], dtype=np.int64),
        hands_components=np.asarray(raw["hands_components"], dtype=np.float64),
        hands_mean=np.asarray(raw["hands_mean"], dtype=np.float64), side=side)


def posed(raw: dict, side: str, pose, betas, transl=None, *, use_pca: bool = False,
          flat_hand_mean: bool = False, v_template=None, fingertips="manopth"):
    """MANO's output (B, 778, 3) vertices and (B, 21, 3) joints [m], float64 numpy.

    pose (B, 48) or (B, 3 + n) with use_pca; betas (B, k); transl (B, 3) or None.
    """
    pose = np.atleast_2d(np.asarray(pose, dtype=np.float64))
    betas = np.atleast_2d(np.asarray(betas, dtype=np.float64))
    if betas.shape[1] == 0:  # ManoLayer cannot take (B, 0) betas; zero betas are the same hand
        betas = np.zeros((pose.shape[0], 10))
    layer = ManoLayer(mano_model(raw, side, v_template), use_pca=use_pca,
                      n_pca=max(pose.shape[1] - 3, 1), flat_hand_mean=flat_hand_mean,
                      fingertips=fingertips)
    t = None if transl is None else torch.as_tensor(np.atleast_2d(transl), dtype=torch.float64)
    with torch.no_grad():
        out = layer(torch.as_tensor(pose), torch.as_tensor(betas), t)
    return out.vertices.numpy(), out.joints.numpy()


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A binary little-endian PLY (float32 vertices); returns the vertices as stored."""
    path.parent.mkdir(parents=True, exist_ok=True)
    v = np.asarray(verts, dtype="<f4")
    f = np.asarray(faces, dtype="<i4")
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    rows = b"".join(struct.pack("<B3i", 3, *tri) for tri in f.tolist())
    path.write_bytes(head.encode("ascii") + v.tobytes() + rows)
    return v.astype(np.float64)


def blob_mesh(rng: np.random.Generator, radii=(0.05, 0.03, 0.08), n: int = N_OBJ_VERTS):
    """A convex blob (vertices (n, 3) [m], faces) about an off-centre origin, like a real mesh."""
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5 ** 0.5) * i
    u = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    v = u * np.asarray(radii) * rng.uniform(0.9, 1.1, size=(n, 1)) + (0.01, -0.02, 0.015)
    return v, ConvexHull(v).simplices


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.from_rotvec(rng.normal(size=3) * 1.2).as_matrix()


# ---------------------------------------------------------------------------------------------
# GRAB
# ---------------------------------------------------------------------------------------------


def _obj(value) -> np.ndarray:
    a = np.empty((), dtype=object)
    a[()] = value
    return a


def _hand_entry(rng, T, raw, vtemp_rel, n_comps=24, offset=(0.0, 0.0, 0.0)):
    comps = np.asarray(raw["hands_components"])[:n_comps]
    pca = rng.normal(scale=0.4, size=(T, n_comps))
    return {"params": {"global_orient": rng.normal(scale=0.8, size=(T, 3)).astype(np.float32),
                       "hand_pose": pca.astype(np.float32),
                       "transl": (np.asarray(offset) + rng.normal(scale=0.02, size=(T, 3))
                                  ).astype(np.float32),
                       "fullpose": (pca @ comps).astype(np.float32)},
            "vtemp": vtemp_rel}


def _sequence(root: Path, rng, *, subject: str, gender: str, obj: str, intent: str, T: int,
              mano_raw, contact_side: str) -> dict:
    """Write one sequence; returns its world-frame ground truth."""
    templates = {}
    for hand, side in (("rhand", "right"), ("lhand", "left")):
        raw = raw_for(mano_raw, side)
        rel = f"tools/subject_meshes/{gender}/{subject}_{hand}.ply"
        vt = np.asarray(raw["v_template"]) * 1.03 + rng.normal(scale=1e-3, size=(778, 3))
        templates[hand] = (rel, write_ply(root / rel, vt, raw["f"]))
    mesh_rel = f"tools/object_meshes/contact_meshes/{obj}.ply"
    obj_v = write_ply(root / mesh_rel, *blob_mesh(rng))

    R_wo = np.stack([random_rotation(rng) for _ in range(T)])  # object -> world
    t_wo = np.array([0.1, -0.2, 0.85]) + rng.normal(scale=0.03, size=(T, 3))
    # GRAB stores R with v_world = v @ R + t, i.e. R = R_wo^T
    obj_orient = Rotation.from_matrix(R_wo.transpose(0, 2, 1)).as_rotvec().astype(np.float32)
    centre = t_wo.mean(0) - np.asarray(raw_for(mano_raw, "right")["v_template"]).mean(0)
    rhand = _hand_entry(rng, T, raw_for(mano_raw, "right"), templates["rhand"][0],
                        offset=centre + (0.05, 0, 0))
    lhand = _hand_entry(rng, T, raw_for(mano_raw, "left"), templates["lhand"][0],
                        offset=centre - (0.15, 0, 0))

    contact = np.zeros((T, N_OBJ_VERTS), dtype=np.int32)
    runs = [(10, 70), (90, T)]  # contact runs of the hand named by contact_side
    ids = RIGHT_IDS if contact_side == "right" else LEFT_IDS
    for a, b in runs:
        contact[a:b, rng.integers(0, N_OBJ_VERTS, size=4)] = rng.choice(ids, size=4)
    contact[70:90, 3] = LEFT_IDS[0]  # the other hand alone between the runs
    contact[0, 5] = 3  # a body part that is no hand (R_Thigh)

    npz = root / "grab" / subject / f"{obj}_{intent}_1.npz"
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        npz, gender=np.array(gender), sbj_id=np.array(subject), obj_name=np.array(obj),
        motion_intent=np.array(intent), framerate=np.array(120.0), n_frames=np.array(T),
        body=_obj({"params": {"transl": np.zeros((T, 3), np.float32)},
                   "vtemp": f"tools/subject_meshes/{gender}/{subject}.ply"}),
        rhand=_obj(rhand), lhand=_obj(lhand),
        object=_obj({"params": {"transl": t_wo.astype(np.float32), "global_orient": obj_orient},
                     "object_mesh": mesh_rel}),
        table=_obj({"params": {"transl": np.zeros((T, 3), np.float32)},
                    "table_mesh": "tools/object_meshes/contact_meshes/table.ply"}),
        contact=_obj({"body": np.zeros((T, 10475), np.int32), "object": contact}))

    # ground truth from the stored (float32) values, as the parser sees them
    vt = templates["rhand"][1]
    p = rhand["params"]
    pose = np.concatenate([p["global_orient"], p["fullpose"]], 1).astype(np.float64)
    verts, joints = posed(raw_for(mano_raw, "right"), "right", pose, np.zeros((T, 0)),
                          p["transl"].astype(np.float64), flat_hand_mean=True, v_template=vt,
                          fingertips="smplx")
    return {"path": npz, "T": T, "runs": runs, "v_template": vt, "object_points": obj_v,
            "hand_vertices_world": verts, "hand_joints_world": joints,
            "object_rotation_world": Rotation.from_rotvec(obj_orient).as_matrix()
            .transpose(0, 2, 1), "object_translation_world": t_wo.astype(np.float32)
            .astype(np.float64), "mesh": root / mesh_rel}


def expected_frames(T: int, runs, step: int) -> list[int]:
    """Sampling of each contact run from its first frame, written as plainly as possible."""
    out = []
    for a, b in runs:
        f = a
        while f < min(b, T):
            out.append(f)
            f += step
    return out


def build(root: Path, *, n_frames: int = 130, seed: int = 0, mano_raw=None) -> dict:
    """Write the tree; returns the world-frame ground truth (GRAB has no camera).

    Returns {"up": (3,) world up, "sequences": {"s1/airplane_lift_1": gt, "s2/mug_pass_1":
    gt}, "ids": the GRAB_rh50 frame ids, "skipped": {"s2/mug_pass_1"}} where gt holds
    hand_vertices_world (T, 778, 3), hand_joints_world (T, 21, 3), object_rotation_world
    (T, 3, 3) object -> world, object_translation_world (T, 3), v_template, object_points.
    """
    if n_frames < 100:
        raise ValueError("the GRAB fixture's contact runs need n_frames >= 100")
    rng = np.random.default_rng(seed)
    seqs = {
        "s1/airplane_lift_1": _sequence(root, rng, subject="s1", gender="male", obj="airplane",
                                        intent="lift", T=n_frames, mano_raw=mano_raw,
                                        contact_side="right"),
        "s2/mug_pass_1": _sequence(root, rng, subject="s2", gender="female", obj="mug",
                                   intent="pass", T=n_frames, mano_raw=mano_raw,
                                   contact_side="left"),
    }
    gt = seqs["s1/airplane_lift_1"]
    ids = [f"s1/airplane_lift_1/{f:05d}" for f in expected_frames(n_frames, gt["runs"], 50)]
    return {"up": np.array([0.0, 0.0, 1.0]), "sequences": seqs, "ids": ids,
            "skipped": {"s2/mug_pass_1"}}

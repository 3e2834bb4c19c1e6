"""MANO loader (chumpy-free, whitelist unpickler) and the torch LBS layer, on a FAKE MANO model.

MANO itself is licensed and never shipped: every test builds a random but valid model in the
official layout (formats.md) and writes it as a clean numpy pickle, a "chumpy" pickle (objects of
classes named chumpy.ch.Ch / chumpy.reordering.Select, dumped while a fake chumpy sits in
sys.modules; fixture_mano) and an .npz.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import sys
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from fixture_mano import dump_chumpy

from hoe_train.hand.topology import OPENPOSE_FROM_MANO21, PARENTS
from hoe_train.mano import (
    FINGERTIP_VERTEX_IDS,
    ManoLayer,
    UnsafePickleError,
    axis_angle_to_matrix,
    detect_side,
    load_mano,
)

KEYS_FLOAT = ("v_template", "shapedirs", "posedirs", "weights", "hands_components", "hands_mean")


# ---------------------------------------------------------------------------------------------
# A fake MANO model
# ---------------------------------------------------------------------------------------------


def _rest_joints() -> np.ndarray:
    """Right-hand-like rest joints (metres): wrist at x ~ +0.09, fingers along -x, thumb at +z."""
    j = np.zeros((16, 3))
    j[0] = (0.09, 0.005, 0.005)
    finger_z = {1: 0.025, 4: 0.0, 10: -0.02, 7: -0.038}  # index, middle, ring, pinky
    for base, z in finger_z.items():
        for s in range(3):
            j[base + s] = (0.0 - 0.03 * s, 0.0, z)
    for s in range(3):  # thumb 13-15
        j[13 + s] = (0.06 - 0.025 * s, -0.01, 0.035 + 0.015 * s)
    return j


def fake_raw(seed: int = 0, side: str = "right") -> dict:
    """The dict a MANO pickle holds, with numpy arrays and a csc J_regressor."""
    rng = np.random.default_rng(seed)
    joints = _rest_joints()
    part = np.arange(778) % 16  # vertex -> part
    # smooth template: each vertex on a small ellipsoid around its part's joint (plus bone offset)
    u = rng.normal(size=(778, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    child_offset = np.zeros((16, 3))
    for k, p in enumerate(PARENTS):
        if p >= 0:
            child_offset[p] = 0.5 * (joints[k] - joints[p])
    v = joints[part] + child_offset[part] + u * np.array([0.012, 0.008, 0.009])
    if side == "left":
        v = v * np.array([-1.0, 1.0, 1.0])
    weights = rng.uniform(0.0, 0.2, size=(778, 16))
    weights[np.arange(778), part] += 2.0
    weights /= weights.sum(1, keepdims=True)
    jreg = np.zeros((16, 778))
    for k in range(16):
        idx = np.flatnonzero(part == k)[:12]
        w = rng.uniform(0.5, 1.0, size=idx.size)
        jreg[k, idx] = w / w.sum()
    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0].T
    faces = np.stack([rng.choice(778, 3, replace=False) for _ in range(1538)])
    kintree = np.array([[4294967295, *PARENTS[1:]], list(range(16))], dtype=np.int64)
    return {
        "v_template": v,
        "shapedirs": rng.normal(scale=2e-3, size=(778, 3, 10)),
        "posedirs": rng.normal(scale=1e-3, size=(778, 3, 135)),
        "J_regressor": sp.csc_matrix(jreg),
        "J": jreg @ v,
        "weights": weights,
        "kintree_table": kintree,
        "f": faces.astype(np.uint32),
        "hands_components": comps,
        "hands_mean": rng.normal(scale=0.15, size=45),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def dump_npz(raw: dict, path) -> None:
    arrays = {k: v for k, v in raw.items() if not isinstance(v, str)}
    arrays["J_regressor"] = raw["J_regressor"].toarray()
    np.savez(path, **arrays)


def dump_pickle(raw: dict, path, protocol: int = pickle.DEFAULT_PROTOCOL) -> None:
    with open(path, "wb") as f:
        pickle.dump(raw, f, protocol=protocol)


def load_quiet(path, **kw):
    """load_mano without the (expected) unknown-md5 warning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*md5.*")
        return load_mano(path, **kw)


@pytest.fixture(scope="module")
def raw_right():
    return fake_raw(0, "right")


@pytest.fixture(scope="module")
def right(raw_right, tmp_path_factory):
    p = tmp_path_factory.mktemp("mano") / "MANO_RIGHT.pkl"
    dump_pickle(raw_right, p)
    return load_quiet(p)


@pytest.fixture(scope="module")
def left(tmp_path_factory):
    p = tmp_path_factory.mktemp("mano") / "MANO_LEFT.pkl"
    dump_pickle(fake_raw(0, "left"), p)
    return load_quiet(p)


def _same_model(a, b):
    for k in (*KEYS_FLOAT, "J_regressor", "faces", "parents", "kintree_table"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    assert a.side == b.side


# ---------------------------------------------------------------------------------------------
# Loader
# ---------------------------------------------------------------------------------------------


def test_three_forms_load_identically(raw_right, tmp_path):
    rng = np.random.default_rng(5)
    paths = [
        tmp_path / "MANO_RIGHT.pkl",
        tmp_path / "chumpy_MANO_RIGHT.pkl",
        tmp_path / "right.npz",
    ]
    dump_pickle(raw_right, paths[0])
    dump_chumpy(raw_right, paths[1], rng)
    chumpy_bytes = paths[1].read_bytes()
    assert b"chumpy.ch\nCh" in chumpy_bytes and b"chumpy.reordering\nSelect" in chumpy_bytes
    dump_npz(raw_right, paths[2])
    assert "chumpy" not in sys.modules
    models = [load_quiet(p) for p in paths]
    m = models[0]
    assert m.side == "right"
    np.testing.assert_array_equal(m.v_template, raw_right["v_template"])
    np.testing.assert_array_equal(m.shapedirs, raw_right["shapedirs"])
    np.testing.assert_array_equal(m.J_regressor, raw_right["J_regressor"].toarray())
    assert m.parents.tolist() == list(PARENTS) and m.kintree_table[0, 0] == -1
    assert m.faces.dtype == np.int64 and m.faces.shape == (1538, 3)
    for k in (*KEYS_FLOAT, "J_regressor"):
        assert getattr(m, k).dtype == np.float64
    for other in models[1:]:
        _same_model(m, other)
    assert "chumpy" not in sys.modules  # loading never imported (or needed) chumpy


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_pickle_protocols(raw_right, right, tmp_path, protocol):
    p = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(raw_right, p, protocol)
    _same_model(load_quiet(p), right)
    if protocol == 2:  # module names as Python 2 / numpy 1 / old scipy wrote them
        data = p.read_bytes().replace(b"numpy._core", b"numpy.core")
        p.write_bytes(data.replace(b"scipy.sparse._csc", b"scipy.sparse.csc"))
        assert b"numpy.core.multiarray" in p.read_bytes()
        _same_model(load_quiet(p), right)


class _SystemPayload:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


class _EvalPayload:
    def __init__(self, code):
        self.code = code

    def __reduce__(self):
        import builtins

        return (builtins.eval, (self.code,))


class _NumpyPayload:  # a numpy function outside the whitelist
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (np.save, (self.path, np.zeros(1)))


@pytest.mark.parametrize("kind", ["system", "eval", "numpy"])
def test_malicious_pickle_is_refused(raw_right, tmp_path, kind):
    marker = tmp_path / "pwned"
    payload = {
        "system": lambda: _SystemPayload(f"touch {marker}"),
        "eval": lambda: _EvalPayload(f"open({str(marker)!r}, 'w').close()"),
        "numpy": lambda: _NumpyPayload(str(marker)),
    }[kind]()
    bad = dict(raw_right)
    bad["hands_mean"] = payload
    p = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(bad, p, protocol=2)
    expected = {"system": ("posix", "nt"), "eval": ("builtin",), "numpy": ("numpy",)}[kind]
    with pytest.raises(UnsafePickleError) as err:
        load_quiet(p)
    msg = str(err.value)
    assert str(p) in msg and any(e in msg for e in expected), msg
    assert not marker.exists() and not (tmp_path / "pwned.npy").exists()


def test_npz_with_object_array_is_refused(raw_right, tmp_path):
    p = tmp_path / "MANO_RIGHT.npz"
    arrays = {k: v for k, v in raw_right.items() if not isinstance(v, str)}
    arrays["J_regressor"] = raw_right["J_regressor"].toarray()
    arrays["hands_mean"] = np.array([_SystemPayload("true")], dtype=object)
    np.savez(p, **arrays)
    with pytest.raises(ValueError):  # np.load(allow_pickle=False) refuses object arrays
        load_quiet(p)


@pytest.mark.parametrize(
    "key, value, what",
    [
        ("v_template", lambda r: r["v_template"][:-1], "shape"),
        ("posedirs", lambda r: np.where(np.arange(135) == 7, np.nan, r["posedirs"]), "non-finite"),
        ("hands_components", lambda r: r["hands_components"][:, :30], "shape"),
        ("weights", lambda r: r["weights"].astype(str), "dtype"),
        ("f", lambda r: r["f"][:, :2], "shape"),
        ("kintree_table", lambda r: r["kintree_table"][:, ::-1], "tree"),
        ("hands_mean", None, "missing"),
        ("J_regressor", None, "missing"),
    ],
)
def test_bad_keys_name_file_and_key(raw_right, tmp_path, key, value, what):
    bad = dict(raw_right)
    if value is None:
        del bad[key]
    else:
        bad[key] = value(raw_right)
    p = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(bad, p)
    shown = "faces" if key == "f" else key
    with pytest.raises(ValueError, match=rf"{shown}") as err:
        load_quiet(p)
    assert str(p) in str(err.value)


def test_md5_warning(raw_right, tmp_path):
    p = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(raw_right, p)
    import hashlib

    md5 = hashlib.md5(p.read_bytes()).hexdigest()
    with pytest.warns(UserWarning, match=md5):
        m = load_mano(p)
    assert m.md5 == md5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_mano(p, known_md5={md5: "right"})  # known: no warning


def test_side_detection(raw_right, tmp_path):
    raw_left = fake_raw(0, "left")
    pl = tmp_path / "MANO_LEFT.pkl"
    dump_pickle(raw_left, pl)
    assert load_quiet(pl).side == "left"
    assert load_quiet(pl, side="left").side == "left"
    with pytest.raises(ValueError, match="side"):
        load_quiet(pl, side="right")
    # no side in the name: from the geometry, with a warning
    pn = tmp_path / "hand_model.pkl"
    dump_pickle(raw_left, pn)
    with pytest.warns(UserWarning, match="guessed 'left'"):
        assert load_quiet(pn).side == "left"
    # name and geometry disagree: the name wins, with a warning
    pw = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(raw_left, pw)
    with pytest.warns(UserWarning, match="looks like a left"):
        assert load_quiet(pw).side == "right"
    # the md5 table can name the side
    m = load_mano(pn, known_md5={__import__("hashlib").md5(pn.read_bytes()).hexdigest(): "left"})
    assert m.side == "left"
    v, jr = raw_right["v_template"], raw_right["J_regressor"].toarray()
    assert detect_side(v, jr) == "right" and detect_side(v * [-1, 1, 1], jr) == "left"


def test_fix_left_shapedirs(tmp_path):
    raw = fake_raw(0, "left")
    p = tmp_path / "MANO_LEFT.npz"
    dump_npz(raw, p)
    fixed = load_quiet(p, fix_left_shapedirs=True)
    np.testing.assert_array_equal(fixed.shapedirs[:, 0], -raw["shapedirs"][:, 0])
    np.testing.assert_array_equal(fixed.shapedirs[:, 1:], raw["shapedirs"][:, 1:])


# ---------------------------------------------------------------------------------------------
# Layer
# ---------------------------------------------------------------------------------------------


def _rand_pose(n, width, seed, scale=0.4):
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, width, generator=g, dtype=torch.float64)


def test_rodrigues_matches_matrix_exp_and_gradcheck():
    r = torch.cat([_rand_pose(8, 3, 1, 1.5), 1e-5 * _rand_pose(4, 3, 2), torch.zeros(1, 3)])
    x, y, z = r.unbind(-1)
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(-1, 3, 3)
    torch.testing.assert_close(
        axis_angle_to_matrix(r), torch.linalg.matrix_exp(K), atol=1e-13, rtol=0
    )
    torch.autograd.gradcheck(axis_angle_to_matrix, (r.clone().requires_grad_(),))


def test_zero_pose_gives_template(right):
    flat = ManoLayer(right, flat_hand_mean=True).double()
    mean = ManoLayer(right, flat_hand_mean=False)
    B = 2
    zero, betas = torch.zeros(B, 48, dtype=torch.float64), torch.zeros(B, 10, dtype=torch.float64)
    out = flat(zero, betas)
    v_t = torch.as_tensor(right.v_template)
    torch.testing.assert_close(out.vertices, v_t.expand(B, -1, -1), atol=1e-12, rtol=0)
    torch.testing.assert_close(
        out.joints16[0], torch.as_tensor(right.rest_joints), atol=1e-12, rtol=0
    )
    # flat_hand_mean=False: a zero pose is the hands_mean pose of the flat layer
    hm = torch.cat([torch.zeros(3, dtype=torch.float64), torch.as_tensor(right.hands_mean)])
    out_m = mean(zero, betas)
    torch.testing.assert_close(out_m.vertices, flat(hm.expand(B, -1), betas).vertices)
    assert not torch.allclose(out_m.vertices, out.vertices)
    # 21 joints: OpenPose order of (16 joints + tips)
    tips = FINGERTIP_VERTEX_IDS["manopth"]
    j21 = torch.cat(
        [
            out.joints16,
            out.vertices[:, [tips[k] for k in ("thumb", "index", "middle", "ring", "pinky")]],
        ],
        1,
    )
    torch.testing.assert_close(out.joints, j21[:, list(OPENPOSE_FROM_MANO21)])
    torch.testing.assert_close(out.joints[:, 4], out.vertices[:, 745])  # thumb tip
    torch.testing.assert_close(out.joints[:, 9], out.joints16[:, 4])  # middle MCP


def test_betas_and_transl(right):
    layer = ManoLayer(right, flat_hand_mean=True)
    g = torch.Generator().manual_seed(3)
    betas = torch.randn(3, 10, generator=g, dtype=torch.float64)
    transl = torch.randn(3, 3, generator=g, dtype=torch.float64)
    out = layer(torch.zeros(3, 48, dtype=torch.float64), betas, transl)
    expected = right.v_template + np.einsum("bk,vck->bvc", betas.numpy(), right.shapedirs)
    torch.testing.assert_close(out.vertices, torch.as_tensor(expected) + transl[:, None])
    out5 = layer(torch.zeros(3, 48, dtype=torch.float64), betas[:, :5])
    b10 = torch.cat([betas[:, :5], torch.zeros(3, 5, dtype=torch.float64)], 1)
    torch.testing.assert_close(
        out5.vertices, layer(torch.zeros(3, 48, dtype=torch.float64), b10).vertices
    )


def test_global_orient_is_rigid_about_joint0(right):
    layer = ManoLayer(right)
    B = 4
    pose = _rand_pose(B, 48, 7)
    pose[:, :3] = 0
    betas, transl = _rand_pose(B, 10, 8, 1.0), _rand_pose(B, 3, 9, 0.1)
    g = _rand_pose(B, 3, 10, 1.5)
    out0 = layer(pose, betas, transl)
    out1 = layer(torch.cat([g, pose[:, 3:]], 1), betas, transl)
    R = axis_angle_to_matrix(g)
    c = out0.joints16[:, :1]  # rest wrist (+ transl): unmoved by the global rotation
    torch.testing.assert_close(out1.joints16[:, :1], c)
    for a, b in ((out0.vertices, out1.vertices), (out0.joints, out1.joints)):
        torch.testing.assert_close(b, c + (a - c) @ R.transpose(1, 2), atol=1e-12, rtol=0)


@pytest.mark.parametrize("n_pca", [45, 12])
def test_pca_matches_axis_angle(right, n_pca):
    pca = ManoLayer(right, use_pca=True, n_pca=n_pca)
    aa = ManoLayer(right)
    B = 3
    coeffs, glob = _rand_pose(B, n_pca, 11, 1.0), _rand_pose(B, 3, 12)
    betas = _rand_pose(B, 10, 13, 1.0)
    hand = coeffs @ torch.as_tensor(right.hands_components[:n_pca])
    a = pca(torch.cat([glob, coeffs], 1), betas)
    b = aa(torch.cat([glob, hand], 1), betas)
    torch.testing.assert_close(a.vertices, b.vertices)
    torch.testing.assert_close(a.joints, b.joints)
    assert pca.pose_dim == 3 + n_pca
    with pytest.raises(ValueError, match="pose"):
        pca(torch.zeros(B, 48 if n_pca != 45 else 47, dtype=torch.float64), betas)


@pytest.mark.parametrize("zero", [False, True])
def test_gradients_finite(right, zero):
    layer = ManoLayer(right, use_pca=True, n_pca=6)
    pose = torch.zeros(2, 9) if zero else _rand_pose(2, 9, 14).float()
    pose.requires_grad_()
    betas = torch.zeros(2, 10, requires_grad=True)
    transl = torch.zeros(2, 3, requires_grad=True)
    out = layer(pose, betas, transl)
    assert out.vertices.dtype == torch.float32 and out.joints.shape == (2, 21, 3)
    (out.vertices.square().sum() + out.joints.sum()).backward()
    for t in (pose, betas, transl):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_float32_matches_float64(right):
    layer = ManoLayer(right)
    pose, betas = _rand_pose(2, 48, 15), _rand_pose(2, 10, 16, 1.0)
    a = layer(pose, betas).vertices
    b = layer(pose.float(), betas.float()).vertices
    assert b.dtype == torch.float32 and layer.v_template.dtype == torch.float64
    torch.testing.assert_close(b.double(), a, atol=1e-6, rtol=0)


def test_left_is_mirrored_right(right, left):
    """With mirrored blend shapes, the left model on a mirrored pose is the mirrored right hand."""
    M = np.diag([-1.0, 1.0, 1.0])
    no_pd = np.zeros_like(right.posedirs)
    r = dataclasses.replace(right, posedirs=no_pd)
    sd = right.shapedirs.copy()
    sd[:, 0] *= -1
    lm = dataclasses.replace(left, posedirs=no_pd, shapedirs=sd)
    np.testing.assert_allclose(left.v_template, right.v_template @ M)
    lr, ll = ManoLayer(r, flat_hand_mean=True), ManoLayer(lm, flat_hand_mean=True)
    assert ll.side == "left" and lr.side == "right"
    pose, betas = _rand_pose(3, 48, 17), _rand_pose(3, 10, 18, 1.0)
    # an x-reflection maps axis-angle (x, y, z) to (x, -y, -z)
    mpose = (pose.reshape(3, 16, 3) * torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)).reshape(
        3, 48
    )
    Mt = torch.as_tensor(M)
    a, b = lr(pose, betas), ll(mpose, betas)
    torch.testing.assert_close(b.vertices, a.vertices @ Mt, atol=1e-12, rtol=0)
    torch.testing.assert_close(b.joints, a.joints @ Mt, atol=1e-12, rtol=0)
    # the unmodified left layer runs too
    out = ManoLayer(left)(pose, betas)
    assert torch.isfinite(out.vertices).all()


def test_fingertip_sets(right):
    v = ManoLayer(right, fingertips="ho3d")(torch.zeros(1, 48), torch.zeros(1, 10))
    assert torch.equal(v.joints[0, 8], v.vertices[0, 333])  # HO3D index tip
    custom = ManoLayer(right, fingertips=[1, 2, 3, 4, 5])(torch.zeros(1, 48), torch.zeros(1, 10))
    assert torch.equal(custom.joints[0, 20], custom.vertices[0, 5])
    with pytest.raises(ValueError):
        ManoLayer(right, fingertips="nope")


@pytest.mark.cuda
def test_cuda_matches_cpu(right):
    layer = ManoLayer(right)
    pose, betas = _rand_pose(2, 48, 19), _rand_pose(2, 10, 20, 1.0)
    a = layer(pose, betas).vertices
    b = layer.to("cuda")(pose.cuda(), betas.cuda()).vertices
    torch.testing.assert_close(b.cpu(), a)


def test_zero_betas_width_is_the_template(right):
    """GRAB-style subject templates come without betas: a (B, 0) betas tensor poses the template."""
    layer = ManoLayer(right)
    pose = _rand_pose(2, 48, seed=3)
    empty = layer(pose, torch.zeros(2, 0, dtype=torch.float64))
    zeros = layer(pose, torch.zeros(2, 10, dtype=torch.float64))
    torch.testing.assert_close(empty.vertices, zeros.vertices)

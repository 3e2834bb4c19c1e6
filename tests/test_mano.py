"""MANO loader (chumpy-free, whitelist unpickler) and the torch LBS layer, on a FAKE MANO model.

MANO itself is licensed and never shipped: every test builds a random but valid model in the
official layout (formats.md) and writes it as a clean numpy pickle, a "chumpy" pickle (objects of
classes named chumpy.ch.Ch / chumpy.reordering.Select, dumped while a fake chumpy sits in
sys.modules; fixture_mano) and an .npz. The corrupt-file tests damage the hand-like fake
(hoe_train.mano.fake) written in that official layout: truncated, bytes flipped, sparse state
or array shapes that declare other sizes, a left model named right, lengths in millimetres.
"""

from __future__ import annotations

import dataclasses
import io
import os
import pickle
import pickletools
import re
import sys
import warnings
import zipfile

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from fixture_mano import dump_chumpy, write_official

from hoe_train.hand.topology import OPENPOSE_FROM_MANO21, PARENTS
from hoe_train.mano import (
    FINGERTIP_VERTEX_IDS,
    ManoFileError,
    ManoLayer,
    UnsafePickleError,
    axis_angle_to_matrix,
    detect_side,
    load_mano,
)
from hoe_train.mano.fake import fake_mano_raw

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


class _CodecPayload:  # a whitelisted function (Python-2 byte strings) with a refused codec
    def __reduce__(self):
        import codecs

        return (codecs.encode, ("abc", "rot13"))


@pytest.mark.parametrize("kind", ["system", "eval", "numpy", "codec"])
def test_malicious_pickle_is_refused(raw_right, tmp_path, kind):
    marker = tmp_path / "pwned"
    payload = {
        "system": lambda: _SystemPayload(f"touch {marker}"),
        "eval": lambda: _EvalPayload(f"open({str(marker)!r}, 'w').close()"),
        "numpy": lambda: _NumpyPayload(str(marker)),
        "codec": lambda: _CodecPayload(),
    }[kind]()
    bad = dict(raw_right)
    bad["hands_mean"] = payload
    p = tmp_path / "MANO_RIGHT.pkl"
    dump_pickle(bad, p, protocol=2)
    expected = {"system": ("posix", "nt"), "eval": ("builtin",), "numpy": ("numpy",),
                "codec": ("rot13",)}[kind]
    with pytest.raises(UnsafePickleError) as err:
        load_quiet(p)
    msg = str(err.value)
    assert str(p) in msg and any(e in msg for e in expected), msg
    assert not marker.exists() and not (tmp_path / "pwned.npy").exists()


def test_npz_with_object_array_is_refused(raw_right, tmp_path):
    p = tmp_path / "MANO_RIGHT.npz"
    arrays = {k: v for k, v in raw_right.items() if not isinstance(v, str)}
    arrays["J_regressor"] = raw_right["J_regressor"].toarray()
    arrays["hands_mean"] = np.array([_SystemPayload("true")] * 45, dtype=object)
    np.savez(p, **arrays)
    with pytest.raises(ManoFileError, match="'hands_mean'.*Python objects") as err:
        load_quiet(p)  # refused from the .npy header, before any of it is unpickled
    assert err.value.path == str(p)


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
    # name and geometry disagree: an error (test_left_model_named_right_is_an_error)
    # the md5 table can name the side, but not against the geometry either
    md5 = __import__("hashlib").md5(pn.read_bytes()).hexdigest()
    assert load_mano(pn, known_md5={md5: "left"}).side == "left"
    with pytest.raises(ManoFileError, match="listed as the right model but the template is a "
                       "left hand"):
        load_mano(pn, known_md5={md5: "right"})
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
# Corrupt, mislabelled and mis-scaled files: one clear error naming the file
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """The hand-like fake model (hoe_train.mano.fake) and its bytes in the official layout."""
    raw = fake_mano_raw(0, "right")
    p = write_official(raw, tmp_path_factory.mktemp("official") / "MANO_RIGHT.pkl")
    return raw, p.read_bytes()


def _file_error(path, **kw) -> str:
    """The message of the ManoFileError that loading ``path`` raises: one line, from the file."""
    with pytest.raises(ManoFileError) as err:
        load_quiet(path, **kw)
    msg = str(err.value)
    assert err.value.path == str(path) and msg.startswith(f"{path}: ") and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("keep", ["none", "1", "2", "40", "half", "all but one"])
def test_truncated_or_empty_pickle_is_a_file_error(official, tmp_path, keep):
    data = official[1]
    n = {"none": 0, "half": len(data) // 2, "all but one": len(data) - 1}.get(keep)
    n = int(keep) if n is None else n
    p = tmp_path / "MANO_RIGHT.pkl"
    p.write_bytes(data[:n])
    msg = _file_error(p)
    assert "not a MANO pickle: " + ("the file is empty" if n == 0 else f"truncated at byte {n}")\
        in msg, msg
    assert "expected MANO_RIGHT.pkl / MANO_LEFT.pkl" in msg and "v_template" in msg


def _opcodes(data: bytes) -> list[tuple[str, int, int]]:
    """(name, start, end) of each opcode of a pickle (pickletools; nothing is built)."""
    f, out = io.BytesIO(data), []
    for op, _, pos in pickletools.genops(f):
        out.append((op.name, pos, f.tell()))
    return out


def test_flipped_bytes_give_a_model_or_the_file_error(official, tmp_path, capfd):
    """Bytes flipped across the file's structure and payloads: every load gives a model, or a
    ManoFileError / UnsafePickleError naming the file; no other exception, nothing on stderr."""
    data = official[1]
    ops = _opcodes(data)
    # Every 32nd opcode flipped whole, the byte after another (a length, memo index, text or
    # number) with its top bit flipped, and six bytes spread over the largest payload.
    name, start, end = max(ops, key=lambda o: o[2] - o[1])
    flips = [(pos, 0xFF) for _, pos, _ in ops[::32]]
    flips += [(pos + 1, 0x80) for _, pos, _ in ops[16::32] if pos + 1 < len(data)]
    flips += [(start + 5 + k * (end - start - 10) // 5, 0x40) for k in range(6)]
    # A key's name changed ('v_templatf'), and two known traps of the unpickler: non-UTF-8
    # text in a key name (a UnicodeDecodeError), and a dtype's state forging numpy's "holds
    # objects" flags (a SystemError, and numpy's own traceback printed as the array was freed).
    key_text = data.index(b"v_template")
    flips.append((key_text + 9, 0x03))
    # a dtype's state (3, '<', None, None, None, -1, -1, flags): BININT -1, BININT -1, BININT1 0
    flags_byte = data.index(b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00t") + 11
    flips += [(key_text + 1, 0xFF), (flags_byte, 0xFF)]
    p = tmp_path / "MANO_RIGHT.pkl"
    seen, raw_errors, messages = set(), [], {}
    for pos, bits in flips:
        b = bytearray(data)
        b[pos] ^= bits
        p.write_bytes(b)
        try:
            load_quiet(p)
            seen.add("model")
        except (ManoFileError, UnsafePickleError) as e:
            msg = str(e)
            assert msg.startswith(f"{p}: ") and "\n" not in msg, (pos, msg)
            seen.add("key" if "MANO key '" in msg else type(e).__name__)
            messages[pos] = msg
        except Exception as e:  # noqa: BLE001 - collected to list them all
            raw_errors.append((pos, bits, f"{type(e).__name__}: {e}"))
    assert not raw_errors, raw_errors
    assert capfd.readouterr().err == ""
    assert {"model", "key", "ManoFileError"} <= seen, seen
    assert "MANO key 'v_template' is missing" in messages[key_text + 9]
    assert "corrupt at byte" in messages[key_text + 1] and "utf-8" in messages[key_text + 1]
    assert "corrupt numpy dtype state" in messages[flags_byte], messages[flags_byte]


class _Reduce:
    """Pickles as ``func(*args)``."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


@pytest.mark.parametrize("build", ["reconstruct", "ndarray"])
def test_array_at_a_declared_shape_is_refused(official, tmp_path, build):
    """numpy pickles rebuild arrays from an empty one; a pickle that asks numpy for an array of
    its own shape (1 TiB here) is refused before anything is allocated."""
    from numpy._core.multiarray import _reconstruct

    huge = (1 << 40,)
    bad = dict(official[0])
    bad["hands_mean"] = {"reconstruct": _Reduce(_reconstruct, np.ndarray, huge, b"b"),
                         "ndarray": _Reduce(np.ndarray, huge, "i1")}[build]
    p = write_official(bad, tmp_path / "MANO_RIGHT.pkl")
    assert "numpy array built at a declared shape" in _file_error(p)


def _sparse(dense: np.ndarray, fmt: str, change: str | None):
    m = {"csc": sp.csc_matrix, "csr": sp.csr_matrix, "coo": sp.coo_matrix}[fmt](dense)
    if change == "huge":  # 7.28 TiB dense, and consistent: indptr as long as the shape says
        m._shape = (10**6, 10**6)
        m.indptr = np.concatenate([m.indptr, np.full(10**6 + 1 - len(m.indptr), m.indptr[-1],
                                                     dtype=m.indptr.dtype)])
    elif change == "index":  # an index past the matrix (scipy would write outside the array)
        if fmt == "coo":
            m.coords[0][3] = 5000
        else:
            m.indices[3] = 5000
    elif change == "indptr":
        m.indptr = m.indptr[:-1]
    elif change == "short data":
        m.data, m.indices = m.data[:-3], m.indices[:-3]
    return m


@pytest.mark.parametrize("key, fmt, change, match", [
    ("J_regressor", "csc", "huge", "declares shape (1000000, 1000000), expected (16, 778)"),
    ("J_regressor", "csc", "index", "indices outside [0, 16)"),
    ("J_regressor", "csc", "indptr", "indptr is not 779 nondecreasing offsets"),
    ("J_regressor", "csc", "short data", "indptr ends at"),
    ("weights", "csr", "huge", "declares shape (1000000, 1000000), expected (778, 16)"),
    ("weights", "csr", "index", "indices outside [0, 16)"),
    ("weights", "coo", "index", "row indices outside [0, 778)"),
    ("posedirs", "csc", None, "a sparse csc matrix where only a dense array may be"),
])
def test_sparse_keys_are_checked_before_densifying(official, tmp_path, key, fmt, change, match):
    raw = official[0]
    dense = raw[key].toarray() if sp.issparse(raw[key]) else raw[key]
    bad = dict(raw)
    bad[key] = _sparse(dense.reshape(len(dense), -1), fmt, change)
    p = write_official(bad, tmp_path / "MANO_RIGHT.pkl")
    msg = _file_error(p)
    assert f"MANO key {key!r}" in msg and match in msg, msg


def test_sparse_keys_in_other_formats_load(official, right, tmp_path):
    raw = official[0]
    model = load_quiet(write_official(raw, tmp_path / "MANO_RIGHT.pkl"))
    for fmt in ("csr", "coo"):
        other = dict(raw, J_regressor=_sparse(raw["J_regressor"].toarray(), fmt, None),
                     weights=_sparse(raw["weights"], fmt, None))
        _same_model(load_quiet(write_official(other, tmp_path / f"{fmt}_MANO_RIGHT.pkl")), model)


def test_left_model_named_right_is_an_error(tmp_path):
    p = write_official(fake_mano_raw(0, "left"), tmp_path / "MANO_RIGHT.pkl")
    msg = _file_error(p)
    for part in ("the file name says 'right' but the template is a left hand",
                 "would mirror every hand", "rename it (e.g. MANO_LEFT.pkl)", "side='left'"):
        assert part in msg, msg
    assert load_quiet(p, side="left").side == "left"  # an explicit side the geometry confirms
    assert "side='right' was given" in _file_error(p, side="right")
    q = write_official(fake_mano_raw(0, "right"), tmp_path / "mano_left_v1.pkl")
    assert "says 'left' but the template is a right hand" in _file_error(q)


_LENGTHS = ("v_template", "shapedirs", "posedirs", "J")


@pytest.mark.parametrize("scale, keys, match", [
    (1e3, _LENGTHS, "'v_template' is {span} long .* probably in millimetres, not metres"),
    (1e2, _LENGTHS, "'v_template' is {span} long .* probably in centimetres, not metres"),
    (1e-3, _LENGTHS, "'v_template' is {span} long .* its unit is not metres"),
    (1e3, ("v_template", "J"), "'v_template' is {span} long .* millimetres"),
    (1e3, ("shapedirs",), "'shapedirs' moves a vertex by up to {peak} per unit coefficient, "
                          r"more than the whole template \({span} m\)"),
    (1e3, ("posedirs",), "'posedirs' moves a vertex by up to {peak} per unit coefficient"),
])
def test_lengths_not_in_metres_are_an_error(official, tmp_path, scale, keys, match):
    bad = dict(official[0])
    for k in keys:
        bad[k] = bad[k] * scale
    p = write_official(bad, tmp_path / "MANO_RIGHT.pkl")
    span = np.ptp(bad["v_template"], axis=0).max()
    peak = np.abs(bad[keys[0]]).max()
    msg = _file_error(p)
    assert re.search(match.format(span=re.escape(f"{span:.4g}"), peak=re.escape(f"{peak:.4g}")),
                     msg), msg


def test_fake_model_span_is_a_hand_in_metres(official):
    """The plausible-size window is centred on a real hand: the fake's (and MANO's) rest hand is
    about 0.19 m from the wrist to the middle fingertip."""
    span = np.ptp(official[0]["v_template"], axis=0).max()
    assert 0.17 < span < 0.21


def _npz_member(data: bytes, name: str, shape, arr: np.ndarray) -> bytes:
    """An .npz (``data``) with member ``name`` replaced by a header declaring ``shape`` over the
    bytes of ``arr``."""
    src, out = zipfile.ZipFile(io.BytesIO(data)), io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if info.filename == name:
                member = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    member, {"descr": "<f8", "fortran_order": False, "shape": shape})
                dst.writestr(name, member.getvalue() + arr.tobytes())
            else:
                dst.writestr(info, src.read(info.filename))
    return out.getvalue()


@pytest.mark.parametrize("damage, match", [
    ("empty", "not a MANO .npz: BadZipFile"),
    ("truncated", "not a MANO .npz: BadZipFile"),
    ("pickle", "it is a pickle: the official file's name must end in .pkl"),
    ("crc", "MANO key 'v_template' (v_template.npy): BadZipFile: Bad CRC-32"),
    ("header", "MANO key 'v_template' (v_template.npy): ValueError: the .npy header declares "
               "shape (778000, 3), expected (778, 3)"),
    ("other", "MANO key 'v_template' is missing (the file has betas, pose)"),
])
def test_corrupt_npz_is_a_file_error(official, tmp_path, damage, match):
    raw = official[0]
    good = tmp_path / "good.npz"
    dump_npz(raw, good)
    data = good.read_bytes()
    v = raw["v_template"].tobytes()
    at = data.index(v[:64]) + 1000
    bad = {"empty": b"", "truncated": data[: len(data) // 2], "pickle": official[1],
           "crc": data[:at] + bytes([data[at] ^ 1]) + data[at + 1:],
           "header": _npz_member(data, "v_template.npy", (778000, 3), raw["v_template"]),
           "other": None}[damage]
    if bad is None:  # some other model's arrays
        np.savez(good, pose=np.zeros(48), betas=np.zeros(10))
        bad = good.read_bytes()
    p = tmp_path / "MANO_RIGHT.npz"
    p.write_bytes(bad)
    msg = _file_error(p)
    assert match in msg, msg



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

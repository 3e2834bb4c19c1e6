"""bench/gpu_pack.py: members cut into parts, unpacked as soon as complete, checksums enforced."""

import importlib.util
import lzma
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("gpu_pack", ROOT / "bench" / "gpu_pack.py")
gpu_pack = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gpu_pack)


def _members(tmp: Path):
    rng = np.random.default_rng(0)
    src = tmp / "src" / "pkg"
    src.mkdir(parents=True)
    (src / "data.bin").write_bytes(rng.bytes(300_000))
    (src / "mod.py").write_text("X = 1\n")
    with tarfile.open(tmp / "site.tar.xz", "w:xz") as t:
        t.add(src, arcname="pkg")
    lib = rng.bytes(200_000)
    with lzma.open(tmp / "lib.so.xz", "wb") as f:
        f.write(lib)
    return lib


def test_parts_unpack_as_they_arrive(tmp_path):
    lib = _members(tmp_path)
    out = tmp_path / "pack"
    gpu_pack.pack(out, [str(tmp_path / "site.tar.xz"), f"{tmp_path / 'lib.so.xz'}=pkg/bin/lib.so"],
                  part_mb=0.2, first_mb=0.35)
    parts = sorted(p.name for p in out.iterdir())
    assert parts == ["p0", "p1"] and not (tmp_path / "pack.partial").exists()
    stash, site = tmp_path / "stash", tmp_path / "site"
    stash.mkdir()
    for f in (out / "p0").iterdir():
        (stash / f.name).write_bytes(f.read_bytes())
    # The archive lies wholly in p0: usable before p1 arrives.
    assert gpu_pack.unpack(stash, site) == 3
    assert (site / "pkg" / "mod.py").read_text() == "X = 1\n"
    assert not (site / "pkg" / "bin" / "lib.so").exists()
    for f in (out / "p1").iterdir():
        (stash / f.name).write_bytes(f.read_bytes())
    assert gpu_pack.unpack(stash, site) == 0
    assert (site / "pkg" / "bin" / "lib.so").read_bytes() == lib
    assert gpu_pack.unpack(stash, site) == 0  # idempotent: nothing unpacked twice


def test_corrupt_part_is_refused(tmp_path):
    _members(tmp_path)
    out = tmp_path / "pack"
    gpu_pack.pack(out, [str(tmp_path / "site.tar.xz")], part_mb=1.0, first_mb=1.0)
    blob = out / "p0" / "p0.blob"
    data = bytearray(blob.read_bytes())
    data[100] ^= 0xFF
    blob.write_bytes(bytes(data))
    with pytest.raises(SystemExit, match="site.tar.xz: checksum mismatch"):
        gpu_pack.unpack(out / "p0", tmp_path / "site")
    assert not list((tmp_path / "site").glob("pkg"))


def test_bad_members_are_named(tmp_path):
    (tmp_path / "a.zip").write_bytes(b"x")
    with pytest.raises(SystemExit, match="'a.zip' must end in .tar.xz or .xz"):
        gpu_pack.pack(tmp_path / "o", [str(tmp_path / "a.zip")], 1.0, 1.0)
    with pytest.raises(SystemExit, match="does not exist"):
        gpu_pack.pack(tmp_path / "o", [str(tmp_path / "missing.tar.xz")], 1.0, 1.0)
    (tmp_path / "c.tar.xz").write_bytes(b"x")
    with pytest.raises(SystemExit, match="part sizes must be positive"):
        gpu_pack.pack(tmp_path / "o", [str(tmp_path / "c.tar.xz")], 0.0, 1.0)
    (tmp_path / "b.so.xz").write_bytes(b"x")
    with pytest.raises(SystemExit, match="give FILE=DEST"):
        gpu_pack.pack(tmp_path / "o", [str(tmp_path / "b.so.xz")], 1.0, 1.0)


def _wheel(path: Path, name: str, files: dict[str, bytes]) -> Path:
    dist = f"{name}-1.0.dist-info"
    files = {**files, f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n"
             .encode(), f"{dist}/WHEEL": b"Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: "
             b"py3-none-any\n", f"{dist}/RECORD": b""}
    with zipfile.ZipFile(path, "w") as z:
        for k, v in files.items():
            z.writestr(k, v)
    return path


def test_build_splits_warp_and_puts_the_site_first(tmp_path):
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    _wheel(wheels / "smallpkg-1.0-py3-none-any.whl", "smallpkg", {"smallpkg/__init__.py": b"Y=2\n"})
    warp = _wheel(tmp_path / "warp_lang-1.0-py3-none-any.whl", "warp_lang", {
        "warp/__init__.py": b"", "warp/bin/warp.so": b"cuda" * 1000,
        "warp/bin/warp-clang.so": b"clang" * 1000, "warp/examples/big.usd": b"e" * 1000})
    out = tmp_path / "pack"
    gpu_pack.build(out, warp, [wheels], part_mb=1.0)
    site = tmp_path / "site"
    assert gpu_pack.unpack(out / "p0", site) == 0
    assert (site / "smallpkg" / "__init__.py").read_text() == "Y=2\n"
    assert (site / "warp" / "bin" / "warp.so").read_bytes() == b"cuda" * 1000
    assert (site / "warp" / "bin" / "warp-clang.so").read_bytes() == b"clang" * 1000
    assert not (site / "warp" / "examples").exists()
    import json

    names = [m["name"] for m in json.loads((out / "p0" / "manifest.json").read_text())["members"]]
    assert names == ["site.tar.xz", "warp_py.tar.xz", "warp.so.xz", "warp-clang.so.xz"]

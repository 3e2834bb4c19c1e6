"""Carry Python packages to the GPU machine in as few device calls as possible.

    python bench/gpu_pack.py build --out .devpack --warp-wheel WHEEL WHEEL_DIR...
    python bench/gpu_pack.py pack --out .devpack [--part-mb 60] [--first-mb 60] MEMBER...
    python3 bench/gpu_pack.py unpack --stash /tmp/stash --site /tmp/site

The GPU machine reaches no package registry and one device call carries at most 64 MiB, while
warp-lang alone is a 149 MB wheel (see ../shared/gpu/README.md). xz at level 9 packs the same
files into about two thirds of that, so this script moves xz members rather than wheels:

* ``pack`` (here) concatenates the MEMBERs, each given as ``FILE`` or ``FILE=DEST``, into one
  stream cut into parts ``OUT/p0, OUT/p1, ...`` (``--first-mb`` for p0, ``--part-mb`` after), each
  with a copy of ``manifest.json`` (member names, byte ranges, SHA-256, destinations). A member
  named ``*.tar.xz`` is an archive to extract into the site folder; any other ``*.xz`` is one
  file, decompressed to ``DEST`` under the site folder.
* ``unpack`` (there, standard library only) takes the parts found in ``--stash``, and unpacks
  every member whose bytes are all present and whose checksum matches, once; it prints what is
  still missing. So each device call copies its part into the stash and runs ``unpack``: the
  members complete so far are usable at once (put the small packages first, and the first call
  can already run work that does not need the rest).

* ``build`` (here) makes the members from wheels and packs them: every wheel of the
  WHEEL_DIRs installed for CPython 3.12 on manylinux x86-64 into one folder (pip ``--target``
  with ``--platform``; mujoco's unused ``experimental`` studio and the caches dropped) as
  ``site.tar.xz``, then warp-lang's wheel split into its Python part (``warp_py.tar.xz``, without
  examples and tests), ``warp.so`` (the CUDA build) and ``warp-clang.so`` (the CPU compiler),
  in that order, so that the first part alone already holds every package but warp. Level 9,
  with ``xz -T0`` where the command exists (minutes for warp.so either way).

An interrupted unpack leaves no member marked done: the marker is written after extraction;
``build`` and ``pack`` write into a ``.partial`` folder renamed at the end.

The figures of 2026-12-13: warp-lang 1.19.0's 149 MB wheel became 1.4 + 77.4 + 18.2 MiB, the
20-odd other wheels (mujoco, mujoco-warp, hydra, trimesh, matplotlib, tensorboard, ...) 38 MiB:
three parts of 62, 62 and 11 MiB, with 1.5 MiB of working tree beside each. Parts are 60 MiB
since 2026-12-21: 62 MiB beside a 2 MiB tree was refused as over the 64 MiB a call carries.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import lzma
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

MANIFEST = "manifest.json"


def _member_kind(name: str) -> str:
    if name.endswith(".tar.xz"):
        return "archive"
    if name.endswith(".xz"):
        return "file"
    raise SystemExit(f"gpu_pack: member {name!r} must end in .tar.xz or .xz")


def pack(out: Path, members: list[str], part_mb: float, first_mb: float) -> None:
    entries, offset = [], 0
    for spec in members:
        src, _, dest = spec.partition("=")
        path = Path(src)
        if not path.is_file():
            raise SystemExit(f"gpu_pack: member file {path} does not exist")
        kind = _member_kind(path.name)
        if kind == "file" and not dest:
            raise SystemExit(f"gpu_pack: {path.name} is a single file: give FILE=DEST")
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        size = path.stat().st_size
        entries.append({"name": path.name, "kind": kind, "dest": dest, "offset": offset,
                        "size": size, "sha256": digest})
        offset += size
    first, rest = int(first_mb * 2**20), int(part_mb * 2**20)
    if first < 1 or rest < 1:
        raise SystemExit(f"gpu_pack: part sizes must be positive, got --first-mb {first_mb} "
                         f"and --part-mb {part_mb}")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    parts, written = [], 0
    sources = iter([spec.partition("=")[0] for spec in members])
    src = open(next(sources), "rb")
    while written < offset:
        k = len(parts)
        size = min(first if k == 0 else rest, offset - written)
        (tmp / f"p{k}").mkdir()
        with open(tmp / f"p{k}" / f"p{k}.blob", "wb") as f:
            left = size
            while left:
                chunk = src.read(min(left, 2**24))
                if not chunk:  # this member is exhausted: go on with the next one
                    src.close()
                    src = open(next(sources), "rb")
                    continue
                f.write(chunk)
                left -= len(chunk)
        parts.append({"name": f"p{k}", "offset": written, "size": size})
        written += size
    src.close()
    manifest = {"members": entries, "parts": parts, "total": offset}
    for p in parts:
        (tmp / p["name"] / MANIFEST).write_text(json.dumps(manifest, indent=1))
    if out.exists():  # the previous pack goes only once the new one is complete
        shutil.rmtree(out)
    tmp.rename(out)
    for p in parts:
        print(f"{out}/{p['name']}: {p['size'] / 2**20:.1f} MiB "
              f"(bytes {p['offset']}..{p['offset'] + p['size']})")
    for e in entries:
        print(f"  member {e['name']}: {e['size'] / 2**20:.1f} MiB at {e['offset']}")


def unpack(stash: Path, site: Path) -> int:
    manifest = json.loads((stash / MANIFEST).read_text())
    have = {p["name"]: p for p in manifest["parts"] if (stash / f"{p['name']}.blob").is_file()}
    done_dir = site / ".gpu_pack_done"
    done_dir.mkdir(parents=True, exist_ok=True)
    missing = []
    for e in manifest["members"]:
        if (done_dir / e["sha256"]).exists():
            continue
        lo, hi = e["offset"], e["offset"] + e["size"]
        pieces = [p for p in manifest["parts"] if p["offset"] < hi and p["offset"] + p["size"] > lo]
        if any(p["name"] not in have for p in pieces):
            missing.append(f"{e['name']} (needs {', '.join(p['name'] for p in pieces)})")
            continue
        tmp = stash / (e["name"] + ".tmp")
        h = hashlib.sha256()
        with open(tmp, "wb") as f:
            for p in pieces:
                a, b = max(lo, p["offset"]), min(hi, p["offset"] + p["size"])
                with open(stash / f"{p['name']}.blob", "rb") as g:
                    g.seek(a - p["offset"])
                    data = g.read(b - a)
                h.update(data)
                f.write(data)
        if h.hexdigest() != e["sha256"]:
            tmp.unlink()
            raise SystemExit(f"gpu_pack: {e['name']}: checksum mismatch (corrupt part?)")
        if e["kind"] == "archive":
            with tarfile.open(tmp, "r:xz") as t:
                t.extractall(site, filter="data")
        else:
            dest = site / e["dest"]
            dest.parent.mkdir(parents=True, exist_ok=True)
            with lzma.open(tmp) as src, open(str(dest) + ".tmp", "wb") as out:
                shutil.copyfileobj(src, out, 2**24)
            os.replace(str(dest) + ".tmp", dest)
        tmp.unlink()
        (done_dir / e["sha256"]).write_text(e["name"])
        print(f"gpu_pack: unpacked {e['name']}")
    if missing:
        print("gpu_pack: still missing: " + "; ".join(missing))
    else:
        print(f"gpu_pack: all {len(manifest['members'])} members unpacked into {site}")
    return 0 if not missing else 3


PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_26_x86_64",
             "manylinux_2_24_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "any")


def _xz(src: Path, dest: Path) -> None:
    """``src`` compressed to ``dest`` at level 9 (xz -T0 when present: the same format)."""
    if shutil.which("xz"):
        with open(dest, "wb") as out:
            subprocess.run(["xz", "-9", "-T0", "-c", str(src)], stdout=out, check=True)
    else:
        with open(src, "rb") as f, lzma.open(dest, "wb", preset=9) as out:
            shutil.copyfileobj(f, out, 2**24)


def _tar_xz(root: Path, names: list[str], dest: Path) -> None:
    tar = dest.with_suffix("")  # x.tar
    with tarfile.open(tar, "w") as t:
        for name in names:
            t.add(root / name, arcname=name)
    _xz(tar, dest)
    tar.unlink()


def build(out: Path, warp_wheel: Path, wheel_dirs: list[Path], part_mb: float) -> None:
    import tempfile
    import zipfile

    wheels = sorted(w for d in wheel_dirs for w in Path(d).glob("*.whl"))
    if not warp_wheel.is_file():
        raise SystemExit(f"gpu_pack: warp wheel {warp_wheel} does not exist")
    if not wheels:
        raise SystemExit(f"gpu_pack: no *.whl in {', '.join(map(str, wheel_dirs))}")
    names = [w.name.split("-")[0].lower() for w in wheels]
    if len(set(names)) != len(names):
        raise SystemExit("gpu_pack: two versions of one package among the wheels: "
                         + ", ".join(sorted({n for n in names if names.count(n) > 1})))
    with tempfile.TemporaryDirectory(prefix="gpu_pack_") as tmp:
        tmp = Path(tmp)
        site = tmp / "site"
        cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps",
               "--no-compile", "--target", str(site), "--python-version", "3.12",
               "--implementation", "cp", "--only-binary=:all:"]
        for plat in PLATFORMS:
            cmd += ["--platform", plat]
        subprocess.run(cmd + [str(w) for w in wheels], check=True)
        shutil.rmtree(site / "mujoco" / "experimental", ignore_errors=True)
        for cache in list(site.rglob("__pycache__")):
            shutil.rmtree(cache, ignore_errors=True)
        _tar_xz(site, sorted(x.name for x in site.iterdir()), tmp / "site.tar.xz")
        wroot = tmp / "warp"
        with zipfile.ZipFile(warp_wheel) as z:
            z.extractall(wroot)
        libs = []
        for lib in ("warp.so", "warp-clang.so"):
            path = wroot / "warp" / "bin" / lib
            if not path.is_file():
                raise SystemExit(f"gpu_pack: {warp_wheel.name} has no warp/bin/{lib}")
            _xz(path, tmp / f"{lib}.xz")
            path.unlink()
            libs.append(f"{tmp / (lib + '.xz')}=warp/bin/{lib}")
        for extra in ("examples", "tests"):
            shutil.rmtree(wroot / "warp" / extra, ignore_errors=True)
        _tar_xz(wroot, sorted(x.name for x in wroot.iterdir()), tmp / "warp_py.tar.xz")
        pack(out, [str(tmp / "site.tar.xz"), str(tmp / "warp_py.tar.xz"), *libs],
             part_mb, part_mb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--warp-wheel", type=Path, required=True)
    b.add_argument("--part-mb", type=float, default=60.0)
    b.add_argument("wheel_dirs", nargs="+", type=Path)
    p = sub.add_parser("pack")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--part-mb", type=float, default=60.0)
    p.add_argument("--first-mb", type=float, default=60.0)
    p.add_argument("members", nargs="+")
    u = sub.add_parser("unpack")
    u.add_argument("--stash", type=Path, required=True)
    u.add_argument("--site", type=Path, required=True)
    a = ap.parse_args()
    if a.cmd == "build":
        build(a.out, a.warp_wheel, a.wheel_dirs, a.part_mb)
    elif a.cmd == "pack":
        pack(a.out, a.members, a.part_mb, a.first_mb)
    else:
        sys.exit(unpack(a.stash, a.site))


if __name__ == "__main__":
    main()

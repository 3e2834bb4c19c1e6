"""Reading scenes for ``hoe-refine`` (JSON or the canonical format) and writing its results.

JSON input: a list of scenes, or ``{"scenes": [...]}``; each scene is an object with

- ``name`` (string, optional), ``beta`` (16 x 3), ``theta`` (16 x 3) [rad], ``phi`` (9): one
  ellipsoid state (paper Eq. 2), the palm centre at the scene origin, camera axes;
- ``object`` (optional): ``mesh`` ("catalogue:ID" for the built-in objects, or a mesh file
  trimesh reads; absent: the ellipsoid phi describes), ``mass`` [kg], ``friction``, and
  ``rotation`` (3 x 3) and ``position`` (3,) [m] of the mesh's frame in the scene frame (absent:
  the object ellipsoid's pose from phi);
- ``link_points`` (optional, read with ``links="mesh"`` only): 16 point lists (V_i x 3) [m],
  MANO link order, the hand-surface segment of each link in the scene frame at the state's
  pose (e.g. a MANO mesh split by skinning weights); absent: the default segments of
  :mod:`~hoe_train.physics.link_meshes`.

Canonical-format input: a dataset folder (``index.json``); every sample with hand ellipsoids
and an object pose becomes a scene, its object the catalogue mesh at ``object_rotation`` and
``object_centre_3d`` (relative to ``palm_centre``); samples without them are skipped and
reported.

Bad scenes refuse the whole input (rather than a long run refining the others): every scene is
built and checked (shapes, finite values, and the physical bounds ``config.BOUNDS`` on every
radius, mass and friction and on the object's distance) before anything is simulated, and
:class:`InputError` lists each bad one as ``scene NAME (index I): reason``.

``links``: the hand's collision shapes, "ellipsoid" or "mesh" (paper Table 3 "w/o Ellipsoids":
each link collides with the convex hull of its surface segment; canonical-format scenes always
take the default segments, the smoothed ellipsoid-hand mesh split by nearest ellipsoid).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..physics.decompose import COLLISION, OBJECT_MODES
from ..physics.link_meshes import LINK_MODES
from ..physics.scene import Scene, object_from_mesh, scene_from_state

__all__ = ["load_scenes", "load_object_mesh", "write_results", "write_contact_records",
           "InputError"]


class InputError(ValueError):
    """Bad ``hoe-refine`` input; the message names the file, the scene and the key."""


_MAX_LISTED = 20  # bad scenes an InputError lists one by one


def _refuse(path: Path, problems: list[str], total: int) -> None:
    """Raise InputError for the bad scenes of ``path`` (one line each), if any."""
    if len(problems) == 1:
        raise InputError(f"{path}: {problems[0]}")
    if problems:
        more = len(problems) - _MAX_LISTED
        lines = problems[:_MAX_LISTED] + ([f"... and {more} more"] if more > 0 else [])
        raise InputError(f"{path}: {len(problems)} of {total} scenes are invalid; nothing was "
                         "simulated:\n  " + "\n  ".join(lines))


def _named(exc: Exception, name: str, where: str) -> str:
    """``exc``'s message under ``where`` (the scene's name and index), without the bare
    ``scene 'NAME'`` that scene.py starts its own messages with."""
    msg = str(exc)
    bare = f"scene {name!r}"
    if msg.startswith(bare):
        msg = msg[len(bare):].lstrip(": ")
    return f"{where}: {msg}"


def load_object_mesh(ref: str, where: str):
    """The trimesh an object reference names: ``catalogue:ID`` (the built-in objects) or a mesh
    file trimesh reads; raises InputError naming ``where`` and the reference."""
    import trimesh

    if ref.startswith("catalogue:"):
        from ..data.objects import object_mesh, spec_by_id

        try:
            return object_mesh(spec_by_id(ref.split(":", 1)[1]))
        except ValueError as exc:
            raise InputError(f"{where}: {exc}") from exc
    path = Path(ref)
    if not path.is_file():
        raise InputError(f"{where}: mesh file {ref!r} not found")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds
        raise InputError(f"{where}: could not read mesh {ref!r}: {exc}") from exc
    return mesh


def _array(entry: dict, key: str, shape, where: str) -> np.ndarray:
    if key not in entry:
        raise InputError(f"{where}: missing key {key!r} (expected an array of shape {shape})")
    try:
        arr = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {key!r} is not numeric: {exc}") from exc
    if arr.shape != tuple(shape):
        raise InputError(f"{where}: {key!r} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{where}: {key!r} contains NaN or inf")
    return arr


def _link_points(entry: dict, links: str, where: str):
    """The scene's ``link_points`` for ``links="mesh"`` (None: the default segments)."""
    if links != "mesh" or entry.get("link_points") is None:
        return None
    pts = entry["link_points"]
    if not isinstance(pts, list):
        raise InputError(f"{where}: 'link_points' must be a list of 16 point lists (V_i x 3), "
                         f"got {type(pts).__name__}")
    return pts  # checked, per link, by scene_from_state


def _scene_from_json(entry, index: int, dof: int, object_mode: str, links: str) -> Scene:
    if not isinstance(entry, dict):
        raise InputError(f"scene index {index}: a scene must be a JSON object, got "
                         f"{type(entry).__name__}")
    name = str(entry.get("name", index))
    where = f"scene {name!r} (index {index})"
    beta = _array(entry, "beta", (16, 3), where)
    theta = _array(entry, "theta", (16, 3), where)
    obj_entry = entry.get("object", {}) or {}
    if not isinstance(obj_entry, dict):
        raise InputError(f"{where}: 'object' must be a JSON object")
    mass = obj_entry.get("mass")
    friction = obj_entry.get("friction")
    has_pose = "rotation" in obj_entry or "position" in obj_entry
    phi = _array(entry, "phi", (9,), where) if ("phi" in entry or not has_pose) else None
    hand = dict(dof=dof, name=name, links=links, link_points=_link_points(entry, links, where))
    try:
        if "mesh" in obj_entry and object_mode != "ellipsoid":
            mesh = load_object_mesh(str(obj_entry["mesh"]), where)
            collision = COLLISION[object_mode]
            if has_pose:
                obj = object_from_mesh(mesh, _array(obj_entry, "rotation", (3, 3), where),
                                       _array(obj_entry, "position", (3,), where), mass=mass,
                                       friction=friction, collision=collision, name=name)
                return scene_from_state(beta, theta, phi, obj=obj, **hand)
            return scene_from_state(beta, theta, phi, mesh=mesh, mass=mass, friction=friction,
                                    collision=collision, **hand)
        return scene_from_state(beta, theta, phi, mass=mass, friction=friction, **hand)
    except InputError:
        raise
    except ValueError as exc:
        raise InputError(_named(exc, name, where)) from exc


def _load_json(path: Path, dof: int, object_mode: str, limit: int | None, links: str
               ) -> tuple[list[Scene], list[str]]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    entries = data.get("scenes") if isinstance(data, dict) else data
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: expected a non-empty list of scenes or {{\"scenes\": [...]}}")
    entries = entries[:limit] if limit is not None else entries
    scenes, problems = [], []
    for i, e in enumerate(entries):
        try:
            scenes.append(_scene_from_json(e, i, dof, object_mode, links))
        except InputError as exc:
            problems.append(str(exc))
    _refuse(path, problems, len(entries))
    return scenes, []


def _load_canonical(path: Path, dof: int, object_mode: str, limit: int | None, links: str
                    ) -> tuple[list[Scene], list[str]]:
    from ..data.schema import FLAGS
    from ..data.shards import CanonicalDataset

    ds = CanonicalDataset(path)
    scenes, skipped, problems = [], [], []
    need = [FLAGS.index("hand_ellipsoids"), FLAGS.index("object_pose")]
    for i in range(len(ds)):
        if limit is not None and len(scenes) + len(problems) >= limit:
            break
        s = ds[i]
        sid = s["sample_id"]
        if not s["has"][need].all():
            skipped.append(f"{sid}: no hand ellipsoids or no object pose")
            continue
        phys = bool(s["has"][FLAGS.index("object_physics")])
        mass = float(s["object_mass"]) if phys else None
        friction = float(s["object_friction"]) if phys else None
        where = f"scene {sid!r} (index {i})"
        try:
            if object_mode != "ellipsoid" and s["object_mesh"]:
                obj = object_from_mesh(load_object_mesh(s["object_mesh"], where),
                                       s["object_rotation"].astype(np.float64),
                                       (s["object_centre_3d"] - s["palm_centre"]).astype(
                                           np.float64), mass=mass, friction=friction,
                                       collision=COLLISION[object_mode],
                                       name=s["object_id"] or sid)
                scenes.append(scene_from_state(s["beta"], s["theta"], s["phi"], obj=obj,
                                               dof=dof, name=sid, links=links))
            else:
                scenes.append(scene_from_state(s["beta"], s["theta"], s["phi"], mass=mass,
                                               friction=friction, dof=dof, name=sid,
                                               links=links))
        except InputError as exc:
            problems.append(str(exc))
        except ValueError as exc:
            problems.append(_named(exc, sid, where))
    _refuse(path, problems, len(scenes) + len(problems))
    return scenes, skipped


def load_scenes(path, *, dof: int = 20, object_mode: str = "mesh", limit: int | None = None,
                links: str = "ellipsoid") -> tuple[list[Scene], list[str]]:
    """Scenes from a JSON file or a canonical-format folder (the first ``limit`` only); returns
    (scenes, skipped), the latter one line per sample skipped for want of annotations. Raises
    InputError listing every bad scene (see the module docstring). ``object_mode``: where a
    mesh is known, "mesh" collides with its hull if it is convex and with a convex
    decomposition if not, "hull" always with the hull, "decompose" always with a decomposition
    (:mod:`~hoe_train.physics.decompose`); "ellipsoid" collides with the object's ellipsoid
    even where a mesh is known. ``links`` "ellipsoid" or "mesh": the hand links' collision
    shapes (see the module docstring)."""
    if object_mode not in OBJECT_MODES:
        raise InputError(f"object_mode must be one of {', '.join(OBJECT_MODES)}, got "
                         f"{object_mode!r}")
    if links not in LINK_MODES:
        raise InputError(f"links must be one of {LINK_MODES}, got {links!r}")
    path = Path(path)
    if path.is_dir():
        if not (path / "index.json").is_file():
            raise InputError(f"{path}: a folder input must be a canonical-format dataset (no "
                             "index.json found)")
        return _load_canonical(path, dof, object_mode, limit, links)
    if not path.is_file():
        raise InputError(f"{path}: no such file or folder")
    return _load_json(path, dof, object_mode, limit, links)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_results(path, payload: dict) -> None:
    """Write ``payload`` as JSON atomically: a temporary file in the same folder, renamed into
    place, so an interrupted run leaves no partial file. Non-finite floats become null."""
    from ..atomic import atomic_open

    with atomic_open(path, "w") as f:
        json.dump(_jsonable(payload), f, indent=1)



def write_contact_records(path, names, records) -> None:
    """Write the per-step contact records of refined scenes as ``.npz``, atomically: for S
    scenes ``names`` (S,) and ``records`` (S,) :class:`~hoe_train.physics.rollout.ContactRecord`
    (world 0 each), the arrays ``scene_names`` (S,) str, ``link_names`` (16,) str (MANO order)
    and, one row per contact per step, ``scene`` (K,) int (into scene_names), ``step``,
    ``link``, ``part`` (K,) int, ``position`` (K, 3) [m], ``normal`` (K, 3) (hand into object),
    ``force`` (K, 3) [N] (the hand's on the object), ``distance`` (K,) [m] (negative:
    interpenetrating); scene frame."""
    from ..atomic import atomic_open
    from ..hand.topology import LINK_NAMES
    from ..physics.rollout import ContactRecord

    records = list(records)
    rec = ContactRecord.concat([r._replace(world=np.full(len(r.world), i, np.int64))
                                for i, r in enumerate(records)])
    arrays = dict(scene_names=np.array([str(n) for n in names]),
                  link_names=np.array(LINK_NAMES), scene=rec.world,
                  **{k: getattr(rec, k) for k in rec._fields[1:]})
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)

"""Disp. (Hasson): Hasson et al.'s simulation displacement under obman_train's own protocol.

The protocol of obman_train ``mano_train/simulation/simulate.py`` (``run_simulation`` and
``vhacd``; GraspTTA's ``metric/simulate.py`` is the same code), on PyBullet (``pip install -e
.[hasson]``): a DIRECT client, time step :data:`TIMESTEP`, :data:`SOLVER_ITERATIONS` solver
iterations, gravity :data:`GRAVITY` (+Y of the camera frame is down); the hand a static body
(mass 0) whose collision shape is the hand mesh as one concave triangle mesh
(``GEOM_FORCE_CONCAVE_TRIMESH``), friction :data:`HAND_FRICTION`, restitution
:data:`HAND_RESTITUTION`; the object a free body of :data:`OBJECT_MASS` whatever its size,
friction :data:`OBJECT_FRICTION`, restitution :data:`OBJECT_RESTITUTION`, whose collision shape
is the V-HACD decomposition (:data:`VHACD`) of its mesh and whose base and centre of mass are
the mean of its vertices; :data:`STEPS` steps; the score is the distance from that centre to
the object's final base position [m]. PyBullet's defaults that obman_train leaves alone stay
(the multibody's linear damping, 0.04: a free fall drops 0.1068 m in the 35 steps, not the
0.1072 m of an undamped one).

Where obman_train's code cannot be followed to the letter: it runs a testVHACD executable with
``--maxhulls 1024``, a parameter the V-HACD 2.2 of ``pybullet.vhacd`` does not have (its merge
and split stages stay at pybullet's defaults, ``gamma`` 0.0005 and ``depth`` 20); it writes the
OBJ files with ``%f`` (1 um), here with 9 significant digits; it raises when V-HACD fails, and
GraspTTA scores that 0.10 m: here a failed decomposition or a non-finite result is a failed
simulation, NaN and flagged (``failure_value_m=0.10`` is GraspTTA's convention).

Inputs are meshes in the camera frame [m] (+Y down, the direction of gravity); the score is in
metres (tables print mm).

How this differs from :func:`hoe_train.metrics.simulation.simulation_displacement` ("Disp.
(T=120)", the seed paper's "same simulation settings"): PyBullet instead of MuJoCo; 35 steps
instead of T = 120; 1 kg and friction 3 instead of the object's own mass and friction; one static
triangle mesh of the hand (here the convex-hull-smoothed ellipsoid hand of Max Pene. and Inter.)
instead of the 16-ellipsoid model with PD-held fingers; a V-HACD of fixed settings instead of
the object's own hull or decomposition.

V-HACD reads and writes files: each call works in its own temporary directory, removed on
return and on error; nothing is cached (``enableFileCaching=0``). V-HACD's console output is
sent to that directory (file descriptor 1 is redirected during the call, process-wide).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from pathlib import Path
from types import MappingProxyType
from typing import NamedTuple

import numpy as np

__all__ = ["HassonSimulation", "hasson_displacement", "hasson_simulation", "require_pybullet"]

TIMESTEP = 1.0 / 240.0  # [s]
SOLVER_ITERATIONS = 150
GRAVITY = (0.0, 9.8, 0.0)  # [m/s^2], camera frame: +Y is down
STEPS = 35  # 0.146 s
HAND_MASS = 0.0  # [kg]: static
HAND_FRICTION = 3.0
HAND_RESTITUTION = 0.0
OBJECT_MASS = 1.0  # [kg], whatever the object's size
OBJECT_FRICTION = 3.0
OBJECT_RESTITUTION = 0.5
# obman_train's ``vhacd()`` arguments, by pybullet.vhacd's names.
VHACD = MappingProxyType({
    "resolution": 1000, "concavity": 0.001, "planeDownsampling": 4, "convexhullDownsampling": 4,
    "alpha": 0.05, "beta": 0.0, "pca": 0, "mode": 0, "maxNumVerticesPerCH": 64,
    "minVolumePerCH": 0.0001,
})
PYBULLET_MISSING = "Disp. (Hasson) needs pybullet: pip install -e .[hasson]"


class HassonSimulation(NamedTuple):
    """One scene's result: displacement_m [m] (NaN where failed, unless a failure value was
    given); failed; reason (why it failed, else ""); centre (3,) [m] the object's vertex mean and
    final_centre (3,) [m] its base at the end (NaN where failed), camera frame; contacts: hand-
    object contact points after the last step."""

    displacement_m: float
    failed: bool
    reason: str
    centre: np.ndarray
    final_centre: np.ndarray
    contacts: int

    @property
    def displacement_mm(self) -> float:
        """The same in millimetres, the unit of the project's tables."""
        return self.displacement_m * 1e3


@contextlib.contextmanager
def _stdout_to(path):
    """File descriptor 1 (where PyBullet's C code prints) into ``path`` for the block."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(path, "ab") as sink:
            os.dup2(sink.fileno(), 1)
            try:
                yield
            finally:
                _flush_c_stdout()
                os.dup2(saved, 1)
    finally:
        os.close(saved)


def _flush_c_stdout() -> None:
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library handle (not POSIX)
        pass


def require_pybullet():
    """The pybullet module; ImportError naming the extra to install where it is missing."""
    try:
        import pybullet
    except ImportError as exc:
        raise ImportError(PYBULLET_MISSING) from exc
    return pybullet


def _mesh(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}_vertices: expected an (V, 3) array of numbers: {exc}") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise ValueError(f"{name}_vertices: expected shape (V, 3) with V >= 4, got "
                         f"{v.shape}")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}_vertices: {int(bad.sum())} non-finite vertices (first at row "
                         f"{int(np.argmax(bad))})")
    if not np.ptp(v, axis=0).any():  # V-HACD crashes the process on such an object
        raise ValueError(f"{name}_vertices: all {len(v)} vertices coincide (a point, not a "
                         "solid)")
    f = np.asarray(faces)
    if f.size == 0:
        raise ValueError(f"{name}_faces: no faces")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}_faces: expected an integer array of shape (F, 3), got "
                         f"{f.dtype} {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{name}_faces: vertex indices must lie in [0, {len(v)}), got "
                         f"[{int(f.min())}, {int(f.max())}]")
    return v, f.astype(np.int64)


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in faces + 1]  # OBJ indices are 1-based
    path.write_text("\n".join(lines) + "\n")


def _has_hull(path: Path) -> bool:
    if not path.is_file():
        return False
    with open(path) as f:
        return any(line.startswith("v ") for line in f)


def _build(pb, client: int, hand: tuple, obj: tuple, folder: Path):
    """The protocol's world on ``client``: (hand body, object body, centre (3,) [m]), object
    None where V-HACD made no hull. hand, obj: validated (vertices, faces)."""
    pb.resetSimulation(physicsClientId=client)
    pb.setPhysicsEngineParameter(enableFileCaching=0, numSolverIterations=SOLVER_ITERATIONS,
                                 fixedTimeStep=TIMESTEP, physicsClientId=client)
    pb.setGravity(*GRAVITY, physicsClientId=client)
    hand_path = folder / "hand.obj"
    _write_obj(hand_path, *hand)
    shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(hand_path),
                                    flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=client)
    if shape < 0:
        raise RuntimeError("PyBullet could not load the hand mesh as a triangle mesh")
    hand_id = pb.createMultiBody(baseMass=HAND_MASS, baseCollisionShapeIndex=shape,
                                 physicsClientId=client)
    pb.changeDynamics(hand_id, -1, lateralFriction=HAND_FRICTION, restitution=HAND_RESTITUTION,
                      physicsClientId=client)
    centre = obj[0].mean(axis=0)
    obj_in, obj_hulls = folder / "object.obj", folder / "object_vhacd.obj"
    _write_obj(obj_in, obj[0] - centre, obj[1])
    with _stdout_to(folder / "vhacd_stdout.txt"):
        pb.vhacd(str(obj_in), str(obj_hulls), str(folder / "vhacd_log.txt"), **VHACD,
                 physicsClientId=client)
    if not _has_hull(obj_hulls):
        return hand_id, None, centre
    shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(obj_hulls),
                                    physicsClientId=client)
    if shape < 0:
        raise RuntimeError("PyBullet could not load the object's V-HACD hulls")
    obj_id = pb.createMultiBody(baseMass=OBJECT_MASS, basePosition=centre.tolist(),
                                baseCollisionShapeIndex=shape, physicsClientId=client)
    pb.changeDynamics(obj_id, -1, lateralFriction=OBJECT_FRICTION,
                      restitution=OBJECT_RESTITUTION, physicsClientId=client)
    return hand_id, obj_id, centre


def hasson_simulation(hand_vertices, hand_faces, obj_vertices, obj_faces, *,
                      failure_value_m: float | None = None) -> HassonSimulation:
    """obman_train's simulation of one scene (see the module docstring): the full record.

    hand_vertices (V_h, 3), obj_vertices (V_o, 3) [m] in the camera frame (+Y down: the
    direction of gravity); hand_faces (F_h, 3), obj_faces (F_o, 3) integer vertex indices.
    failure_value_m [m]: the score of a failed simulation (None: NaN).
    """
    hand = _mesh(hand_vertices, hand_faces, "hand")
    obj = _mesh(obj_vertices, obj_faces, "obj")
    if failure_value_m is not None and not (math.isfinite(failure_value_m)
                                            and failure_value_m >= 0):
        raise ValueError(f"failure_value_m must be None or a finite length >= 0 [m], got "
                         f"{failure_value_m!r}")
    pb = require_pybullet()
    fill = math.nan if failure_value_m is None else float(failure_value_m)
    nowhere = np.full(3, np.nan)
    with tempfile.TemporaryDirectory(prefix="hoe_hasson_") as tmp:
        client = pb.connect(pb.DIRECT)
        if client < 0:
            raise RuntimeError("PyBullet could not start a DIRECT client")
        try:
            hand_id, obj_id, centre = _build(pb, client, hand, obj, Path(tmp))
            if obj_id is None:
                return HassonSimulation(fill, True, "V-HACD made no convex hull of the object",
                                        centre, nowhere, 0)
            for _ in range(STEPS):
                pb.stepSimulation(physicsClientId=client)
            final = np.array(pb.getBasePositionAndOrientation(obj_id,
                                                              physicsClientId=client)[0])
            contacts = len(pb.getContactPoints(obj_id, hand_id, physicsClientId=client))
        finally:
            pb.disconnect(physicsClientId=client)
    distance = float(np.linalg.norm(final - centre))
    if not math.isfinite(distance):
        return HassonSimulation(fill, True, "the simulation turned non-finite", centre,
                                nowhere, contacts)
    return HassonSimulation(distance, False, "", centre, final, contacts)


def hasson_displacement(hand_vertices, hand_faces, obj_vertices, obj_faces, *,
                        failure_value_m: float | None = None) -> float:
    """Disp. (Hasson) [m] of one scene: :func:`hasson_simulation`'s ``displacement_m`` (NaN
    where the simulation failed, unless ``failure_value_m`` [m] is given). Inputs as there:
    vertices (V, 3) [m] in the camera frame, faces (F, 3) integer indices."""
    return hasson_simulation(hand_vertices, hand_faces, obj_vertices, obj_faces,
                             failure_value_m=failure_value_m).displacement_m

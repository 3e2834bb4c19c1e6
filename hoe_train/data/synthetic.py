"""The built-in synthetic dataset: rendered hand-object grasps with full annotations.

Per batch (deterministic for ``(seed, batch index)``, whatever the number of workers):

1. objects drawn from the catalogue (the 22 CBF objects plus random procedural shapes, with
   the masses and frictions of :func:`~hoe_train.data.objects.hand_held`);
2. grasps from :func:`~hoe_train.data.grasps.sample_grasps`, in the palm frame, closed on each
   object's collision geometry (its convex parts, as the physics collides with them);
3. a camera: the palm turned by a uniformly random rotation and placed 0.35-0.9 m in front of a
   DexYCB-like pinhole camera (615 px focal length, 640x480), so the perspective matches the
   real data the network will meet (gravity is +Y of the camera);
4. every hand-and-object sample simulated as evaluation simulates its ground truth
   (:mod:`hoe_train.data.verdict`, on the backend registry's ``SynthConfig.backend``): its
   verdict (held), Disp. and SC are stored (flag ``simulation``); unless ``keep_unstable``, a
   grasp that drops the object is redrawn with its camera rotation from a stream of its own,
   and after half the rounds with another object (see ``_held_grasps``);
5. the crop: the square box around the projected hand and object, widened by 1.3, rendered
   directly at 256x256 with the crop's intrinsics (no resampling);
6. rendering by ray casting: the hand as its 16 ellipsoids, the object as its mesh; shading with
   skin tones, a random object colour and light, over random backgrounds; the visible masks come
   from the same rays;
7. a share of hand-only and object-only samples (stage 1 is semi-supervised): the absent part is
   not drawn and its annotations are marked absent (no verdict either).

Everything is in the OpenCV camera frame, metres. Each sample follows the canonical schema
(:mod:`hoe_train.data.schema`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import torch

from ..constant_cache import constant_cache
from ..geometry.rotations import matrix_to_axis_angle
from ..geometry.sphere import sphere_directions
from .grasps import (
    GraspBatch,
    GraspConfig,
    GraspObjects,
    grasp_objects,
    random_rotations,
    sample_grasps,
    shared_hand_model,
)
from .objects import ObjectSpec, catalogue, hand_held, object_mesh
from .schema import FIELDS, FLAGS, IMAGE_SIZE

__all__ = ["SynthConfig", "generate_batch", "generate_columns", "FULL_IMAGE_K",
           "GENERATOR_VERSION"]

# Raised whenever the same settings and seed give other samples (part of the default data's
# cache key, hoe_train.data.default). 2: rejected grasps retried with several candidates each.
# 3: grasps closed on the collision geometry, hand-held physics, held grasps kept. 4: the
# physics default's contact solref (0.01, 2) decides which grasps hold.
GENERATOR_VERSION = 4

F64 = torch.float64
# DexYCB's colour cameras: about 615 px focal length at 640x480.
FULL_IMAGE_K = np.array([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
# Skin tones (linear RGB in [0, 1]), light to dark.
_SKIN = np.array([[0.96, 0.80, 0.69], [0.92, 0.72, 0.58], [0.80, 0.58, 0.42],
                  [0.65, 0.45, 0.32], [0.45, 0.30, 0.20], [0.30, 0.20, 0.13]])


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Generation settings: shares of samples without object / without hand, the number of
    random procedural objects beside the CBF ones, the camera distance range [m], the crop
    margin, the grasp settings; and the physics verdicts: ``simulate`` every hand-and-object
    sample on ``backend`` (a registered name or "auto"), keeping only grasps that hold the
    object (redrawn up to ``hold_rounds`` rounds, ``hold_candidates`` at a time) unless
    ``keep_unstable``."""

    hand_only: float = 0.1
    object_only: float = 0.1
    n_random_objects: int = 40
    distance: tuple[float, float] = (0.35, 0.9)
    margin: float = 1.3
    grasp: GraspConfig = GraspConfig()
    simulate: bool = True
    keep_unstable: bool = False
    hold_rounds: int = 8
    hold_candidates: int = 4
    backend: str = "auto"

    def __post_init__(self) -> None:
        if not (0 <= self.hand_only and 0 <= self.object_only
                and self.hand_only + self.object_only < 1):
            raise ValueError(f"hand_only ({self.hand_only}) and object_only "
                             f"({self.object_only}) must be >= 0 and sum to less than 1")
        if not 0 < self.distance[0] < self.distance[1]:
            raise ValueError(f"distance must be an increasing pair of positive metres, got "
                             f"{self.distance}")
        for key in ("hold_rounds", "hold_candidates"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < (key == "hold_candidates"):
                raise ValueError(f"{key} must be an int >= {int(key == 'hold_candidates')}, "
                                 f"got {v!r}")


@functools.lru_cache(maxsize=4)
def _objects(n_random: int) -> tuple[tuple[ObjectSpec, ...], tuple, GraspObjects]:
    """The synthetic catalogue (hand-held physics), its meshes, and their collision geometry
    as the grasp sampler tests it (the parts the physics collides with)."""
    from ..physics.decompose import COLLISION, collision_parts

    specs = tuple(hand_held(s) for s in catalogue(n_random, seed=0))
    meshes = tuple(object_mesh(s) for s in specs)
    parts = [collision_parts(m, COLLISION["mesh"], name=s.id)
             for s, m in zip(specs, meshes, strict=True)]
    return specs, meshes, grasp_objects(parts, [s.size for s in specs])


@functools.lru_cache(maxsize=4)
def _priming_scenes(n_random: int) -> tuple:
    """One scene per catalogue object as the verdicts build theirs (the object's reference mesh
    and collision parts, ``evaluation.simulate.scenes_of``), beside the template hand: what a
    device backend prepares its shared Model with (``Backend.prepare``)."""
    from ..evaluation.simulate import object_mesh_of
    from ..physics.decompose import COLLISION
    from ..physics.scene import object_from_mesh, scene_from_state

    f32 = FIELDS["object_mass"][0].type, FIELDS["object_friction"][0].type  # as stored
    out = []
    for s in _objects(n_random)[0]:
        obj = object_from_mesh(object_mesh_of({"object_mesh": f"catalogue:{s.id}"}), np.eye(3),
                               np.array([0.0, 0.0, 0.1]), mass=float(f32[0](s.mass)),
                               friction=float(f32[1](s.friction)),
                               collision=COLLISION["mesh"], name=s.id)
        out.append(scene_from_state(np.zeros((16, 3)), np.zeros((16, 3)), obj=obj,
                                    name=f"catalogue-{s.id}"))
    return tuple(out)


@constant_cache(maxsize=4)
def _full_k(device: torch.device) -> torch.Tensor:
    return torch.tensor(FULL_IMAGE_K, dtype=F64, device=device)


_HAND_FLAGS = [FLAGS.index(f) for f in ("hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids")]
_OBJECT_FLAGS = [FLAGS.index(f) for f in ("object_pose", "object_mask", "object_physics")]
_SIM_FLAG = FLAGS.index("simulation")


def _project(points: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(..., N, 3) camera-frame points [m], intrinsics (3, 3) or per image (..., 3, 3) ->
    (..., N, 2) pixels."""
    uvw = points @ np.swapaxes(k, -1, -2)
    return uvw[..., :2] / uvw[..., 2:]


def _to_host(*tensors: torch.Tensor) -> list[np.ndarray]:
    """The tensors as numpy arrays, from a GPU with one synchronisation for all of them.
    ``non_blocking=True`` makes torch copy a CUDA tensor into page-locked memory (its caching
    host allocator, so the buffers are reused): the copies into pageable memory ran at about
    1.4 GB/s, 122 ms of the 167 ms of GPU time of a batch of 512 on an H100 (bench/RESULTS.md)."""
    host = [t.to("cpu", non_blocking=True) for t in tensors]
    cuda = [t.device for t in tensors if t.is_cuda]
    for d in set(cuda):
        torch.cuda.current_stream(d).synchronize()
    return [h.numpy() for h in host]


def generate_batch(seed: int, batch_index: int, batch_size: int,
                   config: SynthConfig | None = None, *, device="cpu",
                   threads: int | None = None) -> list[dict]:
    """``batch_size`` canonical samples, the same for the same (seed, batch_index): the rows of
    :func:`generate_columns` (views of its arrays)."""
    cols = generate_columns(seed, batch_index, batch_size, config, device=device,
                            threads=threads)
    return [{name: v[b] for name, v in cols.items()} for b in range(batch_size)]


def generate_columns(seed: int, batch_index: int, batch_size: int,
                     config: SynthConfig | None = None, *, device="cpu",
                     threads: int | None = None) -> dict:
    """``batch_size`` canonical samples, the same for the same (seed, batch_index), stacked
    field by field: each array field of the schema as a (batch_size, *shape) array of its
    dtype, each string field a list (what :meth:`ShardWriter.add_columns` takes). Grasps,
    kinematics and rendering run on ``device``, and the physics verdicts on
    ``config.backend`` there (``threads``: a CPU backend's threads); the random draws come
    from CPU generators, so the scenes do not depend on it."""
    from ..stages import stage  # named ranges (bench/synth.py --profile, --stages)

    with stage("synth.batch"):
        return _generate_columns(seed, batch_index, batch_size, config, device, threads)


def _generate_columns(seed, batch_index, batch_size, config, device, threads) -> dict:
    from ..render import backgrounds, crop_to_box, render, shade, visible_masks
    from ..stages import stage

    cfg = config or SynthConfig()
    rng = np.random.default_rng([seed, batch_index])
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    specs, meshes, geom = _objects(cfg.n_random_objects)
    choice = rng.integers(len(specs), size=batch_size)
    with stage("synth.grasps"):
        grasp = sample_grasps(geom.take(choice), generator=gen, config=cfg.grasp, device=device)
    kind = rng.choice(3, size=batch_size, p=[1 - cfg.hand_only - cfg.object_only,
                                              cfg.hand_only, cfg.object_only])
    # kind: 0 hand and object, 1 hand only, 2 object only

    rot = random_rotations(batch_size, gen, device)
    dist = rng.uniform(*cfg.distance, size=batch_size)
    lateral = rng.uniform(-0.15, 0.15, size=(batch_size, 2)) * dist[:, None]
    palm = torch.tensor(np.concatenate((lateral, dist[:, None]), 1), dtype=F64, device=device)
    ids = [f"synth-{seed}-{batch_index:06d}-{b:04d}" for b in range(batch_size)]
    verdict = None
    if cfg.simulate and (kind == 0).any():
        with stage("synth.simulate"):
            # Redraws of the dropped grasps from their own stream: the draws above and below
            # do not depend on how many there were.
            regen = torch.Generator().manual_seed(
                int(np.random.default_rng([seed, batch_index, 1]).integers(2**62)))
            grasp, rot, choice, verdict = _held_grasps(cfg, geom, specs, choice, kind, grasp,
                                                       rot, palm, ids, regen, device, threads)
    spec_rows = [specs[i] for i in choice]
    with stage("synth.pose_and_crop"):
        theta, state, obj_rot_t, obj_pos_t = _posed(grasp, rot, palm)
        cols = _columns_3d(kind, spec_rows, ids, grasp, theta, state, obj_rot_t, obj_pos_t, palm)
        obj_rot, obj_pos = cols.pop("_obj_rot"), cols.pop("_obj_pos")

        # The crop box: the projected hand surface and object mesh, for the parts drawn. The
        # hand's on the device, the objects' per distinct mesh of the batch (not per sample:
        # at the batch sizes a GPU wants, a Python loop over the samples costs more than the
        # kernels).
        u = sphere_directions(48, dtype=F64, device=device)
        hand_pts = (state.centres[:, 1:, None] + (u * state.radii[:, 1:, None])
                    @ state.rotations[:, 1:].transpose(-1, -2))
        uvw = hand_pts.reshape(batch_size, -1, 3) @ _full_k(torch.device(device)).T
        uv = uvw[..., :2] / uvw[..., 2:]
        (hand_box,) = _to_host(torch.cat((uv.amin(1), uv.amax(1)), -1))
        boxes = np.where((kind != 2)[:, None], hand_box, [np.inf, np.inf, -np.inf, -np.inf])
        with_object = kind != 1
        for m in np.unique(choice[with_object]):
            rows = np.flatnonzero(with_object & (choice == m))
            verts = np.asarray(meshes[m].vertices)
            uv = _project(np.einsum("bij,vj->bvi", obj_rot[rows], verts) + obj_pos[rows, None],
                          FULL_IMAGE_K)
            boxes[rows, :2] = np.minimum(boxes[rows, :2], uv.min(1))
            boxes[rows, 2:] = np.maximum(boxes[rows, 2:], uv.max(1))
        k_crop, _ = crop_to_box(torch.tensor(FULL_IMAGE_K).expand(batch_size, 3, 3),
                                torch.tensor(boxes), IMAGE_SIZE, margin=cfg.margin)
        k_crop = k_crop.numpy()

    keep = torch.ones(batch_size, 17, dtype=torch.bool)
    keep[:, 0] = False  # the object is drawn as its mesh, not its ellipsoid
    keep[torch.as_tensor(kind == 2), 1:] = False
    keep = keep.to(device)
    mesh_list = [meshes[choice[b]] if kind[b] != 1 else None for b in range(batch_size)]
    poses = torch.eye(4, dtype=F64).repeat(batch_size, 1, 1)
    poses[:, :3, :3] = torch.tensor(obj_rot)
    poses[:, :3, 3] = torch.tensor(obj_pos)
    with stage("synth.render"):
        out = render(state.centres.float(), state.radii.float(), state.rotations.float(),
                     torch.tensor(k_crop, dtype=torch.float32, device=device), IMAGE_SIZE,
                     IMAGE_SIZE, meshes=mesh_list, mesh_poses=poses.to(device),
                     ellipsoid_mask=keep)
        masks = visible_masks(out.ids, range(1, 17), [17])
    colours = np.empty((batch_size, 18, 3))
    skin = _SKIN[rng.integers(len(_SKIN), size=batch_size)]
    colours[:] = skin[:, None] * rng.uniform(0.92, 1.05, size=(batch_size, 18, 1))
    colours[:, 0] = colours[:, 17] = rng.uniform(0.05, 0.95, size=(batch_size, 3))
    light = rng.normal(size=(batch_size, 3)) + np.array([0.0, -1.0, -2.0])
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    with stage("synth.shade"):
        images = shade(out, base_colours=np.clip(colours, 0, 1), light_dir=light,
                       background=backgrounds(batch_size, IMAGE_SIZE, IMAGE_SIZE, rng=rng,
                                              device=device))

    with stage("synth.samples"):
        images, hand_mask, object_mask = _to_host(images, *masks)
        hand_rows, obj_rows = kind != 2, kind != 1
        cols["image"], cols["K"] = images, k_crop.astype(np.float32)
        cols["joints_2d"][hand_rows] = _project(cols["joints_3d"], k_crop)[hand_rows]
        cols["hand_mask"][hand_rows] = hand_mask[hand_rows]
        cols["object_centre_2d"][obj_rows] = _project(
            cols["object_centre_3d"][:, None], k_crop)[obj_rows, 0]
        cols["object_mask"][obj_rows] = object_mask[obj_rows]
        if verdict is not None:
            sim = kind == 0
            cols["held"][sim], cols["sim_displacement"][sim] = verdict[0], verdict[1]
            cols["stability_cost"][sim] = verdict[2]
            cols["has"][sim, _SIM_FLAG] = True
    return cols


def _posed(grasp: GraspBatch, rot: torch.Tensor, palm: torch.Tensor):
    """The grasps turned by the camera rotations ``rot`` (B, 3, 3) about their palms placed at
    ``palm`` (B, 3) [m]: theta with its root rotation, the posed state, and the object mesh
    frame's rotation and position, camera frame (device tensors)."""
    theta = grasp.theta.clone()
    theta[:, 0] = matrix_to_axis_angle(rot)
    state = shared_hand_model(rot.device)(grasp.beta, theta, grasp.phi, translation=palm)
    obj_rot = rot @ grasp.object_rotation
    obj_pos = (rot @ grasp.object_centre[..., None])[..., 0] + palm
    return theta, state, obj_rot, obj_pos


def _columns_3d(kind, spec_rows, ids, grasp, theta, state, obj_rot, obj_pos, palm) -> dict:
    """The schema's columns of B samples (kind (B,): 0 hand and object, 1 hand only, 2 object
    only) but for the image and what depends on the crop (K, 2D points, masks): the 3D
    annotations and flags, absent parts NaN / empty, and the strings; plus ``_obj_rot`` and
    ``_obj_pos``, the object poses in float64, for every row."""
    n = len(kind)
    (joints, beta, theta, palm, phi, centres, radii, rotations, obj_rot,
     obj_pos) = _to_host(state.joints, grasp.beta, theta, palm, grasp.phi, state.centres,
                         state.radii, state.rotations, obj_rot, obj_pos)
    cols = {name: np.full((n, *shape), np.nan if dtype.kind == "f" else 0, dtype)
            for name, (dtype, shape) in FIELDS.items()}
    hand_rows, obj_rows = kind != 2, kind != 1
    hand_values = {"joints_3d": joints, "beta": beta, "theta": theta, "palm_centre": palm}
    for name, v in hand_values.items():
        cols[name][hand_rows] = v[hand_rows]
    obj_values = {"object_centre_3d": obj_pos, "object_rotation": obj_rot, "phi": phi,
                  "object_mass": np.array([s.mass for s in spec_rows]),
                  "object_friction": np.array([s.friction for s in spec_rows])}
    for name, v in obj_values.items():
        cols[name][obj_rows] = v[obj_rows]
    drawn = np.ones((n, 17), dtype=bool)  # ellipsoid rows annotated per sample
    drawn[kind == 2, 1:] = False
    drawn[kind == 1, 0] = False
    for name, v in (("centres", centres), ("radii", radii), ("rotations", rotations)):
        cols[name][drawn] = v[drawn]
    cols["has"][np.ix_(hand_rows, _HAND_FLAGS)] = True
    cols["has"][np.ix_(obj_rows, _OBJECT_FLAGS)] = True
    cols["sample_id"] = list(ids)
    cols["source"] = ["synthetic"] * n
    names = [s.id if o else "" for s, o in zip(spec_rows, obj_rows, strict=True)]
    cols["object_id"] = names
    cols["object_mesh"] = [f"catalogue:{i}" if i else "" for i in names]
    cols["_obj_rot"], cols["_obj_pos"] = obj_rot, obj_pos
    return cols


def _held_grasps(cfg, geom, specs, choice, kind, grasp, rot, palm, ids, regen, device,
                 threads):
    """The hand-and-object rows' grasps simulated (their scenes as evaluation builds them from
    the stored values), and unless ``cfg.keep_unstable`` those that drop the object redrawn
    (grasp and camera rotation; same palm) for up to ``cfg.hold_rounds`` rounds, each failed
    row with up to ``cfg.hold_candidates`` candidates (the held one of least stability cost is
    kept). A row that
    dropped every grasp of the first half of the rounds draws another object each round after
    (some objects are all but unholdable for this hand: a 300 mm column 10 mm thick); one that
    never held keeps its last grasp, its verdict saying so. Returns the grasps, rotations and
    object choices (updated in place), and (held, Disp. [m], SC) of the rows of kind 0."""
    from ..stages import stage
    from .verdict import displacement, ground_truth_scenes, held_and_cost, shared_backend

    sim = np.flatnonzero(kind == 0)
    # Kept for the process: its compiled scenes, and on a GPU its Models and captured graphs,
    # serve the next batches (a new backend per batch would rebuild them all).
    backend = shared_backend(cfg.backend, str(device), threads)
    if backend.uses_devices:  # its shared Model holds every catalogue object from the start
        # (one captured graph per world count for the whole process)
        backend.prepare(_priming_scenes(cfg.n_random_objects), len(kind))

    def simulate(rows, g, r):  # rows: batch rows of the grasps g, rotations r (device)
        with stage("synth.simulate.scenes"):
            p = palm[torch.as_tensor(rows, device=palm.device)]
            theta, state, obj_rot, obj_pos = _posed(g, r, p)
            cols = _columns_3d(kind[rows], [specs[choice[b]] for b in rows],
                               [ids[b] for b in rows], g, theta, state, obj_rot, obj_pos, p)
            samples = [{k: v[j] for k, v in cols.items()} for j in range(len(rows))]
            scenes, _ = ground_truth_scenes(samples)
        with stage("synth.simulate.held"):
            return scenes, held_and_cost(scenes, backend)

    rows = torch.as_tensor(sim, device=rot.device)
    scenes, (held, cost) = simulate(sim, _rows(grasp, rows), rot[rows])
    final = dict(zip(sim.tolist(), scenes, strict=True))
    held_b = dict(zip(sim.tolist(), held.tolist(), strict=True))
    cost_b = dict(zip(sim.tolist(), cost.tolist(), strict=True))
    todo = sim[~held]
    for round_ in range(0 if cfg.keep_unstable else cfg.hold_rounds):
        if len(todo) == 0:
            break
        if round_ >= cfg.hold_rounds // 2:
            choice[todo] = torch.randint(len(specs), (len(todo),), generator=regen).numpy()
        k = max(1, min(cfg.hold_candidates, math.ceil(0.5 * len(sim) / len(todo))))
        rows = np.repeat(todo, k)  # the candidates of one row are adjacent
        with stage("synth.simulate.redraw"):
            g = sample_grasps(geom.take(choice[rows]), generator=regen, config=cfg.grasp,
                              device=device)
            r = random_rotations(len(rows), regen, device)
        scenes, (held, cost) = simulate(rows, g, r)
        # the held candidate of least stability cost (or the first, if none held)
        best = np.where(held, cost, np.inf).reshape(-1, k).argmin(1)
        for j, b in enumerate(todo.tolist()):
            c = j * k + int(best[j])
            _put(grasp, b, g, c)
            rot[b] = r[c]
            final[b], held_b[b], cost_b[b] = scenes[c], bool(held[c]), float(cost[c])
        todo = np.array([b for b in todo.tolist() if not held_b[b]], dtype=np.int64)
    with stage("synth.simulate.displacement"):
        disp = displacement([final[b] for b in sim.tolist()], backend)
    return grasp, rot, choice, (np.array([held_b[b] for b in sim.tolist()]), disp,
                                np.array([cost_b[b] for b in sim.tolist()]))


def _rows(g: GraspBatch, rows) -> GraspBatch:
    i = torch.as_tensor(rows, device=g.beta.device)
    return GraspBatch(*(getattr(g, f.name)[i] for f in dataclasses.fields(GraspBatch)))


def _put(g: GraspBatch, b: int, src: GraspBatch, c: int) -> None:
    for f in dataclasses.fields(GraspBatch):
        getattr(g, f.name)[b] = getattr(src, f.name)[c]

"""Frames -> canonical samples (:func:`make_samples`); camera frame, OpenCV axes, metres.

1. The hand: MANO posed with :class:`~hoe_train.mano.ManoLayer` (batched over frames that share
   a layer), then ``hand_to_camera``, then (``transl=None``) translated so that keypoint
   ``align_joint`` lands on ``joints_3d[align_joint]``; or ``Frame.hand_vertices`` as given
   (joints regressed with MANO's J_regressor plus the fingertip vertices; taken as right hands).
2. Left hands become right hands (the canonical format and the ellipsoid hand are
   right-handed): the LEFT model is posed as annotated and the result mirrored in the camera's
   x, ``M = diag(-1, 1, 1)``: points ``p -> M p``, the object's rotation ``R -> M R M`` with its
   mesh mirrored in its own frame, image and masks flipped left-right, ``K``'s ``c_x -> W - 1 -
   c_x`` and skew negated, so that every projection is the flipped one: ``u' = W - 1 - u``.
3. Ellipsoids (paper Sec. 3.1, "Mesh conversion") from :mod:`hoe_train.mano.to_ellipsoids`, in
   the layout of :mod:`hoe_train.data.synthetic`: ellipsoid 0 the object (its rest-pose box,
   posed), 1..16 the hand links; batched over hands that share a template and an object, each
   fitted against its template, from vertices rounded to 1 nm (see _place); (beta*, theta*)
   fitted to the boxes by least squares, whose residual per link is reported (``residuals``).
4. The crop: the square box (``margin`` x its longer side) around the projected hand vertices
   and posed object rest points (:func:`~hoe_train.render.crop_to_box`, :mod:`.crop`). Frames
   without an image (GRAB) are rendered at ``K_crop``: the hand as its 16 ellipsoids, the
   object as its mesh, fixed colours and light, a background seeded by the frame id.
5. The object: ``object_centre_3d`` / ``object_rotation`` the mesh frame's pose (what
   ``hoe-refine`` places the mesh by); a mesh file at another uniform scale than the rest
   points (ObMan's ShapeNet models) is scaled to them; scaled or mirrored meshes are written
   once to ``OUT/meshes/``. Mass measured, else 500 kg/m3 x the volume of a watertight mesh,
   else absent; friction measured, else 0.8 (paper Sec. 3.2).
6. ``max_distance_mm``: a frame with hand and object is skipped when the closest distance from
   the hand's vertices to the object's surface (mesh, or hull of the rest points) is larger
   (the paper's 5 mm filter).

``has`` flags only what the frame provides (masks whenever the dataset gives them, also of an
absent hand or object: an empty mask is still ground truth). An object-only frame keeps its
pose (``object_pose``, ellipsoid 0) with ``phi`` NaN: phi is relative to the palm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import zlib
from collections import defaultdict
from pathlib import Path

import numpy as np

from ...physics.config import PhysicsConfig
from ..schema import FLAGS, IMAGE_SIZE, check_sample, empty_sample
from .frame import Frame, FrameError

__all__ = ["SampleMaker", "make_samples", "RESIDUAL_KEYS"]

_M = np.array([-1.0, 1.0, 1.0])  # the mirror taking a left hand to a right one (camera x)
_FRICTION = PhysicsConfig.friction  # 0.8, paper Sec. 3.2, for objects without a measured one
_DENSITY = 500.0  # [kg/m3] paper Sec. 3.2 (as hoe_train.physics.scene.DEFAULT_DENSITY)
_SKIN, _OBJECT_RGB = (0.80, 0.58, 0.42), (0.35, 0.55, 0.75)
_DECIMALS = 9  # hand vertices are rounded to 1e-9 m before the fit (see _place)
# The label residual per hand link [m] (InverseResult's): centre distance, largest half-axis one.
RESIDUAL_KEYS = ("centre_error", "axis_error")


@dataclasses.dataclass
class SampleMaker:
    """What turning frames into samples needs (picklable: a worker process gets a copy, whose
    caches of MANO layers and object meshes it rebuilds). mano: {"right"/"left": ManoModel};
    out: the output folder (mirrored / scaled meshes go to ``out/meshes``); source: the
    samples' ``source``; max_distance_mm: the 5 mm filter (None: off); margin: the crop's side
    over the hand-object box's longer side."""

    mano: dict
    out: str
    source: str
    max_distance_mm: float | None = None
    margin: float = 1.3

    def __post_init__(self):
        self._layers, self._meshes, self._raw = {}, {}, {}

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.__post_init__()

    def model(self, frame: Frame, side: str):
        if side in self.mano:
            return self.mano[side]
        name = "MANO_RIGHT.pkl" if side == "right" else "MANO_LEFT.pkl"
        raise FrameError(frame.frame_id, f"no {side} MANO model was given (pass {name} with "
                         "--mano)", key="side")

    def layer(self, frame: Frame):
        from hoe_train.mano import ManoLayer

        h = frame.hand
        vt = None if h.v_template is None else hashlib.sha1(h.v_template.tobytes()).hexdigest()
        key = (h.side, h.use_pca, len(h.hand_pose), h.flat_hand_mean, frame.fingertips, vt)
        if key not in self._layers:
            model = self.model(frame, h.side)
            if vt is not None:
                model = dataclasses.replace(model, v_template=h.v_template)
            if len(self._layers) > 16:
                self._layers.clear()
            self._layers[key] = ManoLayer(model, use_pca=h.use_pca, n_pca=len(h.hand_pose),
                                          flat_hand_mean=h.flat_hand_mean,
                                          fingertips=frame.fingertips)
        return key, self._layers[key]

    def mesh(self, frame_id: str, path: str, rest: np.ndarray, mirrored: bool):
        """(trimesh in the object frame, scaled to ``rest`` and mirrored as needed; the
        reference written to ``object_mesh``, an absolute path; its volume [m3], NaN unless
        watertight)."""
        import trimesh

        path = str(Path(path).resolve())  # a relative path from a parser: valid from any cwd
        if path not in self._raw:
            try:
                raw = trimesh.load(path, force="mesh", process=False)
            except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
                raise FrameError(frame_id, f"cannot read the object mesh ({e})", path=path,
                                 key="mesh_path") from None
            if len(self._raw) > 64:
                self._raw.clear()
            self._raw[path] = raw
        raw = self._raw[path]
        scale = _mesh_scale(np.asarray(raw.vertices), rest)
        key = (path, scale, mirrored)
        if key not in self._meshes:
            mesh, ref = raw, path
            if scale != 1.0 or mirrored:
                m = scale * (_M if mirrored else np.ones(3))
                mesh = trimesh.Trimesh(raw.vertices * m, raw.faces[:, ::-1] if mirrored else
                                       raw.faces, process=False)
                ref = str(_write_mesh(Path(self.out), path, scale, mirrored, mesh))
            if len(self._meshes) > 64:
                self._meshes.clear()
            solid = mesh.copy()  # texture seams split vertices: merge them for the volume
            solid.merge_vertices(merge_tex=True, merge_norm=True)
            volume = float(solid.volume) if solid.is_watertight else float("nan")
            self._meshes[key] = (mesh, ref, volume if volume > 0 else float("nan"))
        return self._meshes[key]


def _mesh_scale(vertices: np.ndarray, rest: np.ndarray) -> float:
    """The uniform scale taking the mesh's box onto the rest points' box (1.0 when they agree
    within 1% or are not a uniform scaling of each other)."""
    ratio = np.ptp(rest, 0) / np.maximum(np.ptp(vertices, 0), 1e-12)
    s = float(np.median(ratio))
    if np.allclose(ratio, 1.0, rtol=0.01) or not np.allclose(ratio, s, rtol=0.01) or not \
            np.allclose(s * vertices.min(0), rest.min(0), atol=0.01 * np.ptp(rest, 0).max()):
        return 1.0
    return round(s, 9)


def _write_mesh(out: Path, path: str, scale: float, mirrored: bool, mesh) -> Path:
    tag = hashlib.sha1(f"{Path(path).resolve()}|{scale!r}".encode()).hexdigest()[:10]
    final = (out / "meshes" / f"{Path(path).stem}-{tag}{'-mirrored' if mirrored else ''}.ply")
    final = final.resolve()
    if not final.exists():
        final.parent.mkdir(exist_ok=True)
        tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
        mesh.export(tmp, file_type="ply")
        os.replace(tmp, final)
    return final


@dataclasses.dataclass
class _Hand:
    vertices: np.ndarray  # (778, 3) camera frame [m], a right hand
    joints: np.ndarray  # (21, 3) the dataset's joints, else MANO's, OpenPose order
    labels: np.ndarray  # (778,) segment of each vertex
    reference: np.ndarray  # (778, 3) the template it was posed from (mirrored with it)
    key: tuple  # hands with the same key share labels and reference


@dataclasses.dataclass
class _Object:
    R: np.ndarray
    t: np.ndarray
    rest: np.ndarray  # (N, 3) object frame
    mesh: object  # trimesh or None
    ref: str
    mass: float
    friction: float


def _states(items: list, fail) -> dict[str, dict]:
    """frame id -> the schema's ellipsoid fields (float32 numpy, no batch axis) for ``items``
    [(frame, hand or None, object or None)]: :func:`~hoe_train.mano.to_ellipsoids.
    mano_to_state` batched over hands that share a template and an object, each batch fitted
    against its template (``reference``), so that a frame's result does not depend on its
    batch, with the label residual (:data:`RESIDUAL_KEYS`, (16,) [m]) for a hand; object-only
    frames get rows 0 of centres, radii, rotations. A failing batch is redone frame by frame to
    name the frame."""
    from hoe_train.mano.to_ellipsoids import mano_to_state, object_ellipsoid

    groups = defaultdict(list)
    for f, h, o in items:
        rest = None if o is None else hashlib.sha1(o.rest.tobytes()).hexdigest()
        groups[None if h is None else (h.key, rest)].append((f, h, o))

    def fit(batch) -> dict:
        _, h0, o0 = batch[0]
        if h0 is None:
            out = {}
            for f, _, o in batch:
                st = {k: np.full(shape, np.nan) for k, shape in
                      (("centres", (17, 3)), ("radii", (17, 3)), ("rotations", (17, 3, 3)))}
                st["centres"][0], st["radii"][0], st["rotations"][0] = (
                    x.numpy() for x in object_ellipsoid(o.rest, o.R, o.t))
                out[f.frame_id] = st
            return out
        obj = None if o0 is None else (o0.rest, np.stack([o.R for _, _, o in batch]),
                                       np.stack([o.t for _, _, o in batch]))
        res, fit = mano_to_state(np.stack([h.vertices for _, h, _ in batch]), h0.labels, obj,
                                 reference=h0.reference, return_fit=True)
        for key in RESIDUAL_KEYS:
            res[key] = fit[key].numpy().astype(np.float32)
        return {f.frame_id: {k: v[b] for k, v in res.items()} for b, (f, _, _) in
                enumerate(batch)}

    states = {}
    for batch in groups.values():
        try:
            states.update(fit(batch))
        except Exception:  # noqa: BLE001
            for item in batch:
                try:
                    states.update(fit([item]))
                except Exception as e:  # noqa: BLE001
                    fail(item[0].frame_id, e)
    return states


def _pose(maker: SampleMaker, frames: list[Frame], fail) -> dict[str, _Hand]:
    """The posed (and mirrored) hands of ``frames`` by frame id; failures go to ``fail``."""
    from hoe_train.hand.topology import OPENPOSE_FROM_MANO21
    from hoe_train.mano import FINGERTIP_VERTEX_IDS, TIP_ORDER

    groups, out = defaultdict(list), {}
    for f in frames:
        try:
            if f.hand_vertices is not None:
                side = f.hand.side if f.hand is not None else "right"
                model = maker.mano.get(side) or next(iter(maker.mano.values()))
                v = f.hand_vertices
                tips = [FINGERTIP_VERTEX_IDS[f.fingertips][k] for k in TIP_ORDER]
                j = np.concatenate((model.J_regressor @ v, v[tips]))[list(OPENPOSE_FROM_MANO21)]
                out[f.frame_id] = _place(f, v, j, model, model.v_template, (side, model.side))
            elif f.hand is not None:
                key, layer = maker.layer(f)
                groups[key].append(f)
        except Exception as e:  # noqa: BLE001 - reported per frame
            fail(f.frame_id, e)
    for key, fs in groups.items():
        try:
            res = _pose_batch(maker.layer(fs[0])[1], fs)
        except Exception as e:  # noqa: BLE001 - each frame of the batch reports it
            for f in fs:
                fail(f.frame_id, e)
            continue
        model, template = maker.model(fs[0], fs[0].hand.side), maker.layer(fs[0])[1].v_template
        for i, f in enumerate(fs):
            try:
                out[f.frame_id] = _place(f, res.vertices[i].numpy(), res.joints[i].numpy(),
                                         model, template.numpy(), key)
            except Exception as e:  # noqa: BLE001
                fail(f.frame_id, e)
    return out


def _pose_batch(layer, fs: list[Frame]):
    """ManoLayer output (float64) for frames that share ``layer``; transl 0 where None."""
    import torch

    d = torch.float64
    pose = torch.tensor(np.stack([np.concatenate((f.hand.global_orient, f.hand.hand_pose))
                                  for f in fs]), dtype=d)
    betas, transl = torch.zeros(len(fs), 10, dtype=d), torch.zeros(len(fs), 3, dtype=d)
    for i, f in enumerate(fs):
        betas[i, :len(f.hand.betas)] = torch.from_numpy(f.hand.betas)
        if f.hand.transl is not None:
            transl[i] = torch.from_numpy(f.hand.transl)
    with torch.no_grad():
        return layer(pose, betas, transl)


def _place(f: Frame, v: np.ndarray, j: np.ndarray, model, template, key) -> _Hand:
    """MANO output -> camera frame (hand_to_camera, align_joint), mirrored if left."""
    from hoe_train.mano.to_ellipsoids import segment_labels

    h = f.hand
    if h is not None and f.hand_vertices is None:
        if h.hand_to_camera is not None:
            R, t = h.hand_to_camera[:3, :3], h.hand_to_camera[:3, 3]
            v, j = v @ R.T + t, j @ R.T + t
        if h.transl is None:
            d = f.joints_3d[h.align_joint] - j[h.align_joint]
            v, j = v + d, j + d
    if f.joints_3d is not None:
        j = f.joints_3d
    m = _M if h is not None and h.side == "left" else 1.0
    # Rounded to 1 nm: the box fit answers round-off-sized input changes (batch size, threads,
    # worker or not) with ones of up to millimetres, so unrounded the dataset would depend on
    # how it was computed, and a resumed run would not reproduce an uninterrupted one.
    return _Hand(np.round(v * m, _DECIMALS), j * m, segment_labels(model.weights).numpy(),
                 template * m, key)


def _mirror_frame(f: Frame) -> Frame:
    K = f.K.copy()
    K[0, 1] = -K[0, 1]
    if f.image is not None:  # without one, keep c_x: the mirror about the principal point
        K[0, 2] = f.image.shape[1] - 1 - K[0, 2]
    flip = [None if a is None else np.ascontiguousarray(a[:, ::-1])
            for a in (f.image, f.hand_mask, f.object_mask)]
    return dataclasses.replace(f, K=K, image=flip[0], hand_mask=flip[1], object_mask=flip[2])


def _object(maker: SampleMaker, f: Frame, mirrored: bool) -> _Object | None:
    o = f.object
    if o is None:
        return None
    u, _, vt = np.linalg.svd(o.rotation)  # the nearest rotation: float32 sources drift
    R, t, rest = u @ vt, o.translation, o.rest_points
    if mirrored:
        R, t, rest = R * np.outer(_M, _M), t * _M, rest * _M
    mesh, ref, volume = (maker.mesh(f.frame_id, o.mesh_path, o.rest_points, mirrored)
                         if o.mesh_path else (None, "", float("nan")))
    mass = o.mass if math.isfinite(o.mass) else _DENSITY * volume
    friction = o.friction if math.isfinite(o.friction) else _FRICTION
    return _Object(R, t, rest, mesh, ref, float(mass), float(friction))


def _distance_mm(hand: _Hand, obj: _Object) -> float:
    """Closest distance [mm] between the hand's vertices and the object's surface (its mesh, or
    the hull of its rest points)."""
    import trimesh

    surface = obj.mesh if obj.mesh is not None else trimesh.convex.convex_hull(obj.rest)
    local = (hand.vertices - obj.t) @ obj.R  # object frame
    _, dist, _ = trimesh.proximity.closest_point(surface, local)
    return 1000.0 * float(dist.min())


def _project(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    uvw = p @ K.T
    return uvw[..., :2] / uvw[..., 2:]


def _render(f: Frame, K: np.ndarray, with_hand: bool, state: dict, obj: _Object | None):
    """A rendered crop (image (256, 256, 3) uint8, hand_mask, object_mask (256, 256) bool) at
    the crop's intrinsics ``K``, for a frame without an image."""
    import torch

    from hoe_train.render import backgrounds, render, shade, visible_masks

    mesh = None if obj is None else obj.mesh
    keep = np.zeros(17, dtype=bool)
    keep[1:] = with_hand
    keep[0] = obj is not None and mesh is None  # else the object is drawn as its mesh
    c, r, R = (np.where(keep.reshape(-1, *[1] * (x.ndim - 1)), x, fill) for x, fill in
               zip((state[k] for k in ("centres", "radii", "rotations")),
                   ((0.0, 0.0, 1.0), 0.01, np.eye(3)), strict=True))
    pose = torch.eye(4, dtype=torch.float64)[None].clone()
    if mesh is not None:
        pose[0, :3, :3], pose[0, :3, 3] = torch.from_numpy(obj.R), torch.from_numpy(obj.t)
    t = [torch.tensor(x, dtype=torch.float32)[None] for x in (c, r, R, K)]
    out = render(*t[:3], t[3][0], IMAGE_SIZE, IMAGE_SIZE, meshes=[mesh], mesh_poses=pose,
                 ellipsoid_mask=torch.from_numpy(keep)[None])
    hand_mask, object_mask = visible_masks(out.ids, range(1, 17),
                                           [17] if mesh is not None else [0])
    colours = np.array([_OBJECT_RGB, *[_SKIN] * 16, _OBJECT_RGB])[None]
    rng = np.random.default_rng(zlib.crc32(f.frame_id.encode()))
    image = shade(out, base_colours=colours, light_dir=[[0.3, -0.5, -1.0]],
                  background=backgrounds(1, IMAGE_SIZE, IMAGE_SIZE, rng=rng))
    return image[0].numpy(), hand_mask[0].numpy(), object_mask[0].numpy()


def _sample(maker: SampleMaker, f: Frame, hand: _Hand | None, state: dict,
            obj: _Object | None) -> dict:
    """The canonical sample of one frame (mirrored already if it was a left hand)."""
    import torch

    from hoe_train.render import crop_to_box

    from .crop import crop_image, crop_mask

    pts = ([hand.vertices] if hand is not None else []) + (
        [obj.rest @ obj.R.T + obj.t] if obj is not None else [])
    pts = np.concatenate(pts)
    if not (pts[:, 2] > 1e-3).all():
        raise FrameError(f.frame_id, f"the hand or object reaches behind the camera (z down to "
                         f"{pts[:, 2].min():.3f} m)")
    uv = _project(pts, f.K)
    box = np.concatenate((uv.min(0), uv.max(0)))
    K_crop, affine = (x.numpy() for x in crop_to_box(torch.from_numpy(f.K),
                                                     torch.from_numpy(box), IMAGE_SIZE,
                                                     margin=maker.margin))
    s, has = empty_sample(), np.zeros(len(FLAGS), dtype=bool)
    if f.image is not None:
        image = crop_image(f.image, affine, IMAGE_SIZE)
        masks = [None if m is None else crop_mask(m, affine, IMAGE_SIZE)
                 for m in (f.hand_mask, f.object_mask)]
    else:
        image, *masks = _render(f, K_crop, hand is not None, state, obj)
    s.update(image=image, K=K_crop, sample_id=f.frame_id, source=maker.source)

    def flag(*names):
        has[[FLAGS.index(n) for n in names]] = True

    if hand is not None:
        s.update(joints_3d=hand.joints, joints_2d=_project(hand.joints, K_crop),
                 beta=state["beta"], theta=state["theta"], palm_centre=state["palm_centre"])
        for k in ("centres", "radii", "rotations"):
            s[k][1:] = state[k][1:]
        flag("hand_3d", "hand_2d", "hand_ellipsoids")
    if obj is not None:
        s.update(object_id=f.object.object_id, object_mesh=obj.ref)
        s.update(object_centre_3d=obj.t, object_centre_2d=_project(obj.t, K_crop),
                 object_rotation=obj.R)
        if hand is not None:  # phi: the object relative to the palm (NaN without a hand)
            s["phi"] = state["phi"]
        for k in ("centres", "radii", "rotations"):
            s[k][0] = state[k][0]
        flag("object_pose")
        if math.isfinite(obj.mass):
            s.update(object_mass=obj.mass, object_friction=obj.friction)
            flag("object_physics")
    for name, m in zip(("hand_mask", "object_mask"), masks, strict=True):
        if m is not None:
            s[name] = m
            flag(name)
    s["has"] = has
    return check_sample(s, where=f"frame {f.frame_id!r}")


def make_samples(maker: SampleMaker, frames: list[Frame], fail, done=None,
                 residuals: dict | None = None) -> list[dict]:
    """The canonical samples of ``frames`` (validated Frames, in order; batched where they
    share a MANO layer, template and object). A frame that cannot be converted is reported as
    ``fail(frame_id, exception, reason=None)`` (reason: the summary's group, else from the
    exception) and left out; ``done(frame_id)`` is called for each sample made. ``fail`` may
    raise to stop the run. ``residuals``: a dict to fill with each sample's label residual that
    has a hand, ``{sample_id: {key: (16,) float32 [m]}}`` for the keys of
    :data:`RESIDUAL_KEYS` (the hand ellipsoids of the fitted (beta*, theta*) against the boxes
    fitted to the mesh segments, :func:`~hoe_train.mano.to_ellipsoids.mano_to_state`)."""
    items = []
    for f in frames:
        try:
            left = f.hand is not None and f.hand.side == "left"
            items.append((f.frame_id, _mirror_frame(f) if left else f, _object(maker, f, left)))
        except Exception as e:  # noqa: BLE001 - reported per frame
            fail(f.frame_id, e)
    hands = _pose(maker, [f for _, f, _ in items], fail)
    keep = []
    for fid, f, obj in items:
        has_hand = f.hand is not None or f.hand_vertices is not None
        if has_hand and fid not in hands:
            continue  # posing failed, already reported
        hand = hands.get(fid)
        if maker.max_distance_mm is not None and hand is not None and obj is not None:
            try:
                d = _distance_mm(hand, obj)
            except Exception as e:  # noqa: BLE001
                fail(fid, e)
                continue
            if d > maker.max_distance_mm:
                lim = f"{maker.max_distance_mm:g} mm"
                fail(fid, ValueError(f"frame {fid!r}: hand-object distance {d:.1f} mm > {lim}"),
                     f"hand-object distance > {lim}")
                continue
        keep.append((f, hand, obj))
    states = _states(keep, fail)
    samples = []
    for f, hand, obj in keep:
        if f.frame_id in states:
            state = states[f.frame_id]
            try:
                samples.append(_sample(maker, f, hand, state, obj))
            except Exception as e:  # noqa: BLE001
                fail(f.frame_id, e)
                continue
            if residuals is not None and hand is not None:
                residuals[f.frame_id] = {k: state[k] for k in RESIDUAL_KEYS}
            if done is not None:
                done(f.frame_id)
    return samples

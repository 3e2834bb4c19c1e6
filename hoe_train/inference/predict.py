"""The Python inference API: images -> ellipsoid state, joints, object pose (paper Sec. 3.1),
optionally refined by the stability-driven sampler (paper Sec. 3.2).

    from hoe_train.export import load_bundle
    predictor = load_bundle("bundle/")
    results = predictor.predict(images, K=K, refine=True)

Image rule: with a hand box (``boxes``: x0, y0, x1, y1 [px] of the input image, around the
hand and the object it holds), the crop is the square of side ``margin`` x the box's longer
side centred on the box (the rule the synthetic and converted datasets are cropped by,
:func:`~hoe_train.render.crop_to_box`, margin ``SynthConfig.margin`` = 1.3), resampled to
256 x 256 (bilinear, box-filtered first where it shrinks 2x or more); where the square leaves
the image it is padded with black, as the converters' crops are (the hand stays centred at
the crop's scale rather than shifted). Without a box the image is centre-cropped to a square of
side ``min(H, W)`` (the longer side is cut equally on both ends, the lower end getting the odd
pixel) and resized to 256 x 256 (bilinear, antialiased); 256 x 256 images are used as they are.
A short side below :data:`MIN_IMAGE_SIDE` (32 px) is refused, and so is a box crop under it;
one below 256 px is upsampled (``crop["scale"]`` > 1; ``hoe-infer`` warns, see
:func:`check_image_size`). ``crop`` in each result records ``offset`` (x0, y0) [px],
``scale`` (256 / side) and ``box`` (or None) so that a crop pixel maps back as
``u = (u_crop + 0.5) / scale - 0.5 + x0`` (OpenCV pixel centres); K is mapped the same way.

Frames and units: every 3D output is in metres with camera axes (OpenCV: x right, y down,
z forward) and the palm centre at the origin; ``palm_translation`` [m] (camera frame) is
recovered only when K is given: the weak-perspective camera fitted between the regressed
joints and the predicted 2D joints gives the scale s [px/m], hence the depth ``z = f / s``, and
the palm's image ``t`` [px], back-projected through K.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

from ..data.schema import IMAGE_SIZE
from .image_size import MIN_IMAGE_SIDE, check_image_size

__all__ = ["Predictor", "prepare_images", "refine_results", "check_image_size", "IMAGE_SIZE",
           "MIN_IMAGE_SIDE"]


def _to_chw_float(img, where: str) -> torch.Tensor:
    t = img if isinstance(img, torch.Tensor) else torch.from_numpy(np.array(img))
    if t.ndim != 3:
        raise ValueError(f"{where}: expected an (H, W, 3) or (3, H, W) image, got shape "
                         f"{tuple(t.shape)}")
    if t.shape[0] != 3:
        if t.shape[-1] != 3:
            raise ValueError(f"{where}: no RGB channel dimension of size 3 in {tuple(t.shape)}")
        t = t.permute(2, 0, 1)
    if t.dtype == torch.uint8:
        return t.float() / 255.0  # the same arithmetic as models.network.normalise
    if not t.is_floating_point():
        raise ValueError(f"{where}: images must be uint8 or float in [0, 1], got {t.dtype}")
    return t.float()


def _as_intrinsics(K, n: int) -> torch.Tensor | None:
    """None, one (3, 3), (n, 3, 3) or a list of n (3, 3)-or-None -> (n, 3, 3) float64 with NaN
    matrices for the images without K, or None when none has one."""
    if K is None:
        return None
    if isinstance(K, (list, tuple)) and len(K) == n and any(k is None for k in K):
        if all(k is None for k in K):
            return None
        K = [np.full((3, 3), np.nan) if k is None else k for k in K]
    try:
        k = torch.as_tensor(np.asarray(K, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"predict: K must be (3, 3) or ({n}, 3, 3) numbers: {exc}") from exc
    k = k.expand(n, 3, 3) if k.shape == (3, 3) else k
    if k.shape != (n, 3, 3):
        raise ValueError(f"predict: K must be (3, 3) or ({n}, 3, 3), got {tuple(k.shape)}")
    return k


def _centre_affine(x0: int, y0: int, s: float) -> np.ndarray:
    """(3, 3) full-image to crop pixels of the centre crop whose first pixel is (x0, y0) at
    scale ``s``: ``u' = s (u - x0 + 1/2) - 1/2`` (OpenCV centres, as ``crop_to_box``)."""
    return np.array([[s, 0.0, -s * (x0 - 0.5) - 0.5], [0.0, s, -s * (y0 - 0.5) - 0.5],
                     [0.0, 0.0, 1.0]])


def prepare_images(images, K=None, boxes=None, *,
                   margin: float | None = None) -> tuple[torch.Tensor, list[dict],
                                                         torch.Tensor | None]:
    """Images -> (B, 3, 256, 256) float in [0, 1], per-image crop records, crop K (B, 3, 3).

    ``images``: a (B, 3, H, W) or (B, H, W, 3) tensor or array, or a list of (H, W, 3) /
    (3, H, W) images (sizes may differ); uint8 in [0, 255] or float in [0, 1]. ``K``: None,
    one (3, 3) for all images, (B, 3, 3) or a list of (3, 3)-or-None: intrinsics of the input
    images [px]; the crop K of an image without one is NaN (all None: crop K None). ``boxes``:
    None or per image None (centre crop) or (x0, y0, x1, y1) [px] of the input image, OpenCV
    pixel centres (pixel columns i0..i1 span x0 = i0 - 0.5 to x1 = i1 + 0.5); ``margin``: the
    crop's side over the box's longer side (None: ``SynthConfig.margin``). Raises ValueError
    naming the image for a short side below :data:`MIN_IMAGE_SIDE` or a bad box
    (:func:`~hoe_train.inference.boxes.check_box`).
    """
    from .boxes import check_box

    if isinstance(images, (torch.Tensor, np.ndarray)) and np.ndim(images) == 4:
        images = list(images)
    if not isinstance(images, (list, tuple)) or not images:
        raise ValueError("predict: images must be a non-empty batch or list of images")
    if boxes is not None and len(boxes) != len(images):
        raise ValueError(f"predict: boxes must have one entry (or None) per image: {len(boxes)} "
                         f"for {len(images)} images")
    if margin is None and boxes is not None and any(b is not None for b in boxes):
        from ..data.synthetic import SynthConfig

        margin = SynthConfig.margin
    batch, crops, affines = [], [], []
    for i, img in enumerate(images):
        x = _to_chw_float(img, f"image {i}")
        h, w = x.shape[-2:]
        check_image_size(h, w, f"image {i}")
        box = None if boxes is None else boxes[i]
        if box is not None:
            from ..data.convert.crop import crop_planes
            from ..render import crop_to_box

            box = check_box(box, w, h, margin, f"image {i}")[0]
            a = crop_to_box(torch.eye(3, dtype=torch.float64),
                            torch.tensor(box, dtype=torch.float64), IMAGE_SIZE,
                            margin=margin)[0].numpy()
            s = float(a[0, 0])
            x0, y0 = 0.5 - (a[0, 2] + 0.5) / s, 0.5 - (a[1, 2] + 0.5) / s
            x = crop_planes(x, a[:2], IMAGE_SIZE, antialias=True)
            crops.append({"source_size": [int(w), int(h)], "offset": [float(x0), float(y0)],
                          "scale": s, "box": [float(v) for v in box]})
        else:
            side = min(h, w)
            x0, y0 = (w - side) // 2, (h - side) // 2
            x = x[:, y0:y0 + side, x0:x0 + side]
            if side != IMAGE_SIZE:
                x = F.interpolate(x[None], size=(IMAGE_SIZE, IMAGE_SIZE), mode="bilinear",
                                  align_corners=False, antialias=True)[0]
            a = _centre_affine(x0, y0, IMAGE_SIZE / side)
            crops.append({"source_size": [int(w), int(h)], "offset": [int(x0), int(y0)],
                          "scale": IMAGE_SIZE / side, "box": None})
        batch.append(x)
        affines.append(a)
    k = _as_intrinsics(K, len(batch))
    k_crop = None if k is None else torch.as_tensor(np.stack(affines)) @ k
    return torch.stack(batch), crops, k_crop


class Predictor:
    """A bundled network (:func:`hoe_train.export.load_bundle` builds one) and its steps.

    net: :class:`HOENet`; joint_regressor: :class:`JointRegressor`; hand_model:
    :class:`HandModel` with the bundle's template; config: the bundle's config.yaml.
    """

    def __init__(self, net, joint_regressor, hand_model, *, config: dict, device="cpu"):
        self.device = torch.device(device)
        self.net = net.eval().to(self.device)
        self.joint_regressor = joint_regressor.eval().to(self.device)
        self.hand_model = hand_model.to(self.device)
        self.config = config

    @torch.no_grad()
    def network(self, images01: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, 3, 256, 256) float RGB in [0, 1] -> the raw HOENet outputs (``OUTPUT_KEYS``)."""
        from ..models.network import normalise

        return self.net(normalise(images01.to(self.device)))

    @torch.no_grad()
    def predict(self, images, K=None, *, boxes=None, refine: bool = False, refine_config=None,
                batch_size: int = 16) -> list[dict]:
        """Per image a dict (numpy arrays; see :func:`hoe_train.inference.outputs.write_json`
        for every key, shape and unit). ``K``, ``boxes``: as :func:`prepare_images` takes them
        (the crop rule: module docstring). ``refine``: run the physics sampler on each state
        (``refine_config``: a :class:`~hoe_train.refine.config.RefineConfig`, default the
        paper's settings; see :func:`refine_results`)."""
        x, crops, k_crop = prepare_images(images, K, boxes)
        results = []
        for lo in range(0, len(x), batch_size):
            results += self._decode(x[lo:lo + batch_size], crops[lo:lo + batch_size],
                                    None if k_crop is None else k_crop[lo:lo + batch_size])
        if refine:
            refine_results(results, refine_config)
        return results

    def _decode(self, x, crops, k_crop) -> list[dict]:
        from ..losses.projection import fit_weak_perspective
        from ..losses.targets import soft_argmax_2d

        out = {k: v.float() for k, v in self.network(x).items()}
        state = self.hand_model(out["beta"], out["theta"], out["phi"])
        joints = self.joint_regressor(out["beta"], out["theta"])  # (B, 21, 3) [m]
        uv = soft_argmax_2d(out["heatmaps"], image_size=IMAGE_SIZE)  # (B, 22, 2) crop px
        s, t, ok = fit_weak_perspective(joints, uv[:, :21], torch.ones_like(uv[:, :21, 0],
                                                                             dtype=torch.bool))
        masks = {k: (F.interpolate(out[f"{k}_mask"], size=(IMAGE_SIZE, IMAGE_SIZE),
                                   mode="bilinear", align_corners=False)[:, 0] > 0)
                 for k in ("hand", "object")}
        # One device-to-host copy per batch tensor, then numpy slices: per-sample .cpu() calls
        # were ~17 synchronising copies per image (4x the network's time at batch 64 on a GPU).
        host = {k: v.cpu().numpy() for k, v in (
            ("beta", out["beta"]), ("theta", out["theta"]), ("phi", out["phi"]),
            ("centres", state.centres), ("radii", state.radii),
            ("rotations", state.rotations), ("joints", joints), ("uv", uv), ("s", s),
            ("t", t), ("ok", ok), ("hand_mask", masks["hand"]),
            ("object_mask", masks["object"]),
            ("image", (x.permute(0, 2, 3, 1) * 255 + 0.5).clamp(0, 255).to(torch.uint8)))}
        res = []
        for i in range(x.shape[0]):
            r = dict(beta=host["beta"][i], theta=host["theta"][i], phi=host["phi"][i],
                     centres=host["centres"][i], radii=host["radii"][i],
                     rotations=host["rotations"][i], joints_3d=host["joints"][i],
                     joints_2d=host["uv"][i, :21], object_centre_2d=host["uv"][i, 21],
                     weak_perspective={"s": float(host["s"][i]), "t": host["t"][i],
                                       "ok": bool(host["ok"][i])},
                     crop=crops[i], image=host["image"][i], hand_mask=host["hand_mask"][i],
                     object_mask=host["object_mask"][i], palm_translation=None,
                     K_crop=None)
            if k_crop is not None and bool(torch.isfinite(k_crop[i]).all()):
                r["K_crop"] = k_crop[i].numpy()
            if r["K_crop"] is not None and bool(host["ok"][i]):
                k = k_crop[i].numpy()
                z = 0.5 * (k[0, 0] + k[1, 1]) / float(host["s"][i])
                tu, tv = host["t"][i].astype(np.float64)
                r["palm_translation"] = np.array([(tu - k[0, 2]) * z / k[0, 0],
                                                  (tv - k[1, 2]) * z / k[1, 1], z])
            res.append(r)
        return res


def refine_results(results: list[dict], config=None) -> None:
    """Refine each result's state in place with the stability-driven sampler (paper Sec. 3.2;
    ``config``: a :class:`~hoe_train.refine.config.RefineConfig`, default the paper's K = 30,
    N = 300, T = 120 on the "auto" backend) and add ``refined``: the sampler's pose
    (``vartheta``, root ``translation`` [m], ``theta``), the refined hand ellipsoids
    (``centres``/``radii``/``rotations`` of links 1..16, scene frame = palm-relative camera
    axes), ``cost`` and ``terms`` before and after (Eqs. 5-6), ``contacts`` (per contact
    the hand link, position [m], normal and force [N]), ``held`` (whether the refined grasp
    holds the object; ``failure`` says why not) and ``hand_displacement`` [m]. The object is
    the estimated object ellipsoid (no mesh is known from an image). A state whose scene
    cannot be built (a radius or mass outside :data:`~hoe_train.physics.config.BOUNDS`) is left
    unrefined: ``refined`` None and ``refine_error`` the reason."""
    from ..physics.scene import scene_from_state, vartheta_to_theta_np
    from ..refine.config import RefineConfig
    from ..refine.service import refine_states

    cfg = config or RefineConfig()
    dof = cfg.dof
    scenes, todo = [], []
    for i, r in enumerate(results):
        try:
            scenes.append(scene_from_state(r["beta"].astype(np.float64),
                                           r["theta"].astype(np.float64),
                                           r["phi"].astype(np.float64), dof=dof,
                                           links=cfg.links, name=f"image{i}"))
            todo.append(r)
        except ValueError as exc:
            r["refined"], r["refine_error"] = None, str(exc)
    if not scenes:
        return
    hand_model = None
    report = refine_states(scenes, cfg)
    for r, item in zip(todo, report.results, strict=True):
        res = item.result
        theta = vartheta_to_theta_np(res.vartheta, dof)
        if hand_model is None:
            from ..hand.model import HandModel

            hand_model = HandModel().double()
        st = hand_model(torch.as_tensor(r["beta"], dtype=torch.float64)[None],
                        torch.as_tensor(theta)[None],
                        translation=torch.as_tensor(res.translation)[None])
        r["refined"] = {
            "vartheta": res.vartheta, "translation": res.translation, "theta": theta,
            "centres": st.centres[0, 1:].numpy(), "radii": st.radii[0, 1:].numpy(),
            "rotations": st.rotations[0, 1:].numpy(), "cost": res.cost, "terms": res.terms,
            "initial_cost": res.initial_cost, "initial_terms": res.initial_terms,
            "failed_rollouts": res.failed, "object_position": res.object_pos,
            "object_quaternion_wxyz": res.object_quat, "contacts": item.contacts,
            "held": res.held, "failure": res.failure,
            "hand_displacement": res.hand_displacement,
            "backend": report.backend,
            "sampler": dataclasses.asdict(cfg.sampler())}

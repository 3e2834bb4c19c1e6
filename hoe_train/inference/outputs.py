"""Per-image inference outputs: a JSON of the state, an overlay PNG and a GLB of the 3D scene.

JSON (``format`` :data:`JSON_FORMAT`; metres, radians, newtons; 3D in camera axes with the
palm centre at the origin, 2D in crop pixels of the 256 x 256 network input):

- ``source``: the image file; ``crop``: ``source_size`` [w, h], ``offset`` [x0, y0] [px],
  ``scale`` (crop px per source px; a crop pixel u' is the source's
  ``(u' + 0.5) / scale - 0.5 + x0``), ``box`` [x0, y0, x1, y1] [px] (the hand box the crop was
  made around) or null (centre crop); ``K_crop`` (3, 3) or null;
- ``beta`` (16, 3) log-radius offsets, ``theta`` (16, 3) [rad] axis-angle, ``phi`` (9,): the
  state of paper Eq. 2;
- ``ellipsoids``: ``centres`` (17, 3) [m], ``radii`` (17, 3) [m], ``rotations`` (17, 3, 3)
  local-to-camera, index 0 the object, 1..16 the hand links (MANO order);
- ``joints_3d`` (21, 3) [m], OpenPose order, from the joint regressor J(beta, theta);
  ``joints_2d`` (21, 2) [px] soft-argmax of the heatmaps; ``object_centre_2d`` (2,) [px];
- ``object``: ``centre`` (3,) [m], ``rotation`` (3, 3), ``radii`` (3,) [m] (ellipsoid E_0);
- ``palm_translation`` (3,) [m] camera frame, or null without K; ``weak_perspective``: ``s``
  [px/m], ``t`` (2,) [px], ``ok``;
- ``mask_area``: hand and object pixel counts of the predicted masks;
- ``refined`` (with --refine): see :func:`hoe_train.inference.predict.refine_results`; null
  with ``refine_error`` (the reason) for a state that could not be simulated.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from ..atomic import write_bytes
from ..data.schema import IMAGE_SIZE as _CROP

__all__ = ["JSON_FORMAT", "result_json", "write_json", "overlay", "write_png", "scene_glb",
           "write_glb"]

JSON_FORMAT = "hoe_train.inference/1"
_BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10),
          (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18),
          (18, 19), (19, 20)]


def result_json(result: dict, source: str | None = None) -> dict:
    """The JSON-ready dict of one :meth:`Predictor.predict` result (keys: module docstring)."""
    out = {"format": JSON_FORMAT, "source": source, "crop": result["crop"],
           "K_crop": result["K_crop"], "beta": result["beta"], "theta": result["theta"],
           "phi": result["phi"],
           "ellipsoids": {k: result[k] for k in ("centres", "radii", "rotations")},
           "joints_3d": result["joints_3d"], "joints_2d": result["joints_2d"],
           "object_centre_2d": result["object_centre_2d"],
           "object": {"centre": result["centres"][0], "rotation": result["rotations"][0],
                      "radii": result["radii"][0]},
           "palm_translation": result["palm_translation"],
           "weak_perspective": result["weak_perspective"],
           "mask_area": {"hand": int(result["hand_mask"].sum()),
                         "object": int(result["object_mask"].sum())},
           "units": "metres, radians, newtons; 3D: camera axes, palm centre at the origin; "
                    "2D: pixels of the 256 x 256 crop"}
    if "refined" in result:
        out["refined"] = result["refined"]
    if "refine_error" in result:
        out["refine_error"] = result["refine_error"]
    return out


def write_json(result: dict, path, source: str | None = None) -> Path:
    """Write :func:`result_json` atomically (non-finite floats become null)."""
    from ..refine.io import write_results

    write_results(path, result_json(result, source))
    return Path(path)


def _crop_index(n: int, scale: float, offset: float) -> np.ndarray:
    """(n,) the crop pixel (nearest; -1 outside the crop) of each of n source pixels along one
    axis: ``u' = scale (u - offset + 1/2) - 1/2`` (``crop`` of :func:`prepare_images`)."""
    j = np.floor(scale * (np.arange(n) - offset + 0.5)).astype(np.int64)  # floor(u' + 1/2)
    return np.where((j >= 0) & (j < _CROP), j, -1)


def overlay(result: dict, image: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8: ``image`` (the full (H, W, 3) uint8 input the result was predicted
    from; None: the 256 x 256 crop) with the predicted hand mask tinted red and the object mask
    blue, the outline of the projected ellipsoid state (weak perspective fitted to the
    predicted 2D joints) in yellow, the 2D joints and bones in white, the object centre cyan
    and, on a full image, the network's square crop outlined in magenta. Crop-frame layers
    are mapped back through ``crop`` (``offset``, ``scale``); lines and dots thicken with the
    source pixels per crop pixel, so that they stay visible on a large photo."""
    from PIL import Image, ImageDraw

    from ..losses.projection import project_masks
    from ..training.grid import draw_dots, mask_outline

    if image is None:
        img, offset, scale = result["image"].copy(), (0.0, 0.0), 1.0
    else:
        img = np.array(image, dtype=np.uint8, copy=True)
        w, h = result["crop"]["source_size"]
        if img.shape != (h, w, 3):
            raise ValueError(f"overlay: image is {img.shape}, but the result was predicted "
                             f"from a {w} x {h} RGB image")
        offset, scale = result["crop"]["offset"], float(result["crop"]["scale"])
    cols = _crop_index(img.shape[1], scale, offset[0])
    rows = _crop_index(img.shape[0], scale, offset[1])
    u_in, v_in = np.flatnonzero(cols >= 0), np.flatnonzero(rows >= 0)
    window = np.ix_(v_in, u_in)  # the source pixels inside the crop
    ix = np.ix_(rows[v_in], cols[u_in])
    region = img[window].astype(np.float32)
    for key, colour in (("hand_mask", (255, 0, 0)), ("object_mask", (0, 80, 255))):
        m = result[key][ix]
        region[m] = 0.6 * region[m] + 0.4 * np.array(colour)
    region = region.astype(np.uint8)
    wp = result["weak_perspective"]
    if wp["ok"]:
        proj = project_masks(*(torch.as_tensor(result[k], dtype=torch.float32)[None]
                               for k in ("centres", "radii", "rotations")),
                             torch.tensor([wp["s"]]), torch.as_tensor(wp["t"])[None].float(),
                             size=_CROP, image_size=_CROP)[0].numpy() > 0.5
        region[mask_outline(proj[ix])] = (255, 230, 0)
    img[window] = region
    t = max(1, round(1.0 / scale))  # source pixels per crop pixel
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    if image is not None:
        x0, y0 = (o - 0.5 for o in offset)  # the crop's edges [px], pixel edges at -0.5
        side = _CROP / scale
        draw.rectangle([round(x0 + 0.5), round(y0 + 0.5), round(x0 + side - 0.5),
                        round(y0 + side - 0.5)], outline=(255, 0, 255), width=t)
    uv = (np.asarray(result["joints_2d"], np.float64) + 0.5) / scale - 0.5 + np.asarray(offset)
    for a, b in _BONES:
        if np.isfinite(uv[[a, b]]).all():
            draw.line([tuple(uv[a]), tuple(uv[b])], fill=(255, 255, 255), width=t)
    img = np.asarray(pil).copy()
    draw_dots(img, uv, (255, 255, 255), r=2 * t)
    c = (np.asarray(result["object_centre_2d"], np.float64) + 0.5) / scale - 0.5
    draw_dots(img, (c + np.asarray(offset))[None], (0, 255, 255), r=3 * t)
    return img


def write_png(result: dict, path, image: np.ndarray | None = None) -> Path:
    """Write :func:`overlay` (on ``image``, the full input, where given) as a PNG,
    atomically."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(overlay(result, image)).save(buf, format="PNG")
    return write_bytes(path, buf.getvalue())


def scene_glb(result: dict, *, segments: int = 24):
    """A trimesh.Scene [m], camera axes, palm centre at the origin: ``hand`` (the refined hand
    if present, else the estimate; the union of its 16 ellipsoids, paper Eq. 3), ``object``
    (ellipsoid E_0) and one 3 mm sphere ``contact_i`` per contact point of the refinement."""
    import trimesh

    from ..hand.mesh import hand_mesh, object_mesh
    from ..hand.model import EllipsoidState

    def state(c, r, rot):
        return EllipsoidState(*(torch.as_tensor(np.asarray(a, np.float64))[None]
                                for a in (c, r, rot)), torch.zeros(1, 21, 3))

    est = state(result["centres"], result["radii"], result["rotations"])
    hand_src = est
    ref = result.get("refined")
    if ref is not None:
        hand_src = state(np.concatenate([result["centres"][:1], ref["centres"]]),
                         np.concatenate([result["radii"][:1], ref["radii"]]),
                         np.concatenate([result["rotations"][:1], ref["rotations"]]))
    scene = trimesh.Scene()
    hand = hand_mesh(hand_src, segments=segments)
    hand.visual.face_colors = (230, 180, 150, 255)
    scene.add_geometry(hand, node_name="hand", geom_name="hand")
    obj = object_mesh(est, segments=segments)
    obj.visual.face_colors = (80, 130, 255, 255)
    scene.add_geometry(obj, node_name="object", geom_name="object")
    for i, c in enumerate((ref or {}).get("contacts", [])):
        ball = trimesh.creation.icosphere(subdivisions=1, radius=0.003)
        ball.apply_translation(np.asarray(c["position"], np.float64))
        ball.visual.face_colors = (255, 30, 30, 255)
        scene.add_geometry(ball, node_name=f"contact_{i}", geom_name=f"contact_{i}")
    return scene


def write_glb(result: dict, path, **kw) -> Path:
    """Write :func:`scene_glb` as binary glTF (.glb), atomically."""
    return write_bytes(path, scene_glb(result, **kw).export(file_type="glb"))

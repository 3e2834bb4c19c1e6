"""Per-image inference outputs: a JSON of the state, an overlay PNG and a GLB of the 3D scene.

JSON (``format`` :data:`JSON_FORMAT`; metres, radians, newtons; 3D in camera axes with the
palm centre at the origin, 2D in crop pixels of the 256 x 256 network input):

- ``source``: the image file; ``crop``: ``source_size`` [w, h], ``offset`` [x0, y0] [px],
  ``scale`` (crop px per source px); ``K_crop`` (3, 3) or null;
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


def _line(img: np.ndarray, a, b, colour) -> None:
    n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]), 1)) + 1
    h, w = img.shape[:2]
    for s in np.linspace(0.0, 1.0, n):
        u, v = int(round(a[0] + s * (b[0] - a[0]))), int(round(a[1] + s * (b[1] - a[1])))
        if 0 <= u < w and 0 <= v < h:
            img[v, u] = colour


def overlay(result: dict) -> np.ndarray:
    """(256, 256, 3) uint8: the crop with the predicted hand mask tinted red and the object mask
    blue, the outline of the projected ellipsoid state (weak perspective fitted to the predicted
    2D joints) in yellow, and the 2D joints and bones in white (object centre cyan)."""
    from ..losses.projection import project_masks
    from ..training.grid import draw_dots, mask_outline

    img = result["image"].astype(np.float32)
    for key, colour in (("hand_mask", (255, 0, 0)), ("object_mask", (0, 80, 255))):
        m = result[key]
        img[m] = 0.6 * img[m] + 0.4 * np.array(colour)
    img = img.astype(np.uint8)
    wp = result["weak_perspective"]
    if wp["ok"]:
        size = img.shape[0]
        proj = project_masks(*(torch.as_tensor(result[k], dtype=torch.float32)[None]
                               for k in ("centres", "radii", "rotations")),
                             torch.tensor([wp["s"]]), torch.as_tensor(wp["t"])[None].float(),
                             size=size, image_size=size)[0].numpy() > 0.5
        img[mask_outline(proj)] = (255, 230, 0)
    uv = result["joints_2d"]
    for a, b in _BONES:
        _line(img, uv[a], uv[b], (255, 255, 255))
    draw_dots(img, uv, (255, 255, 255), r=2)
    draw_dots(img, result["object_centre_2d"][None], (0, 255, 255), r=3)
    return img


def write_png(result: dict, path) -> Path:
    """Write :func:`overlay` as a PNG, atomically."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(overlay(result)).save(buf, format="PNG")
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

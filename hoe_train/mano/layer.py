"""MANO as a differentiable torch layer: blend shapes + linear blend skinning (LBS).

Written here rather than taken from smplx: smplx is not installed, its MANO loader goes through
chumpy-era code paths (pickled chumpy objects), and it silently turns PCA off when
``num_pca_comps == 45`` (formats.md). The maths is MANO's own (Romero et al. 2017):

    v_shaped = v_template + shapedirs . betas
    J        = J_regressor @ v_shaped                       (16 rest joints)
    R_k      = rodrigues(pose_k)                             k = 0..15 (0 = global orient)
    v_posed  = v_shaped + posedirs . vec(R_1..15 - I)
    G_k      = G_parent(k) [R_k | J_k - J_parent(k)]          (forward kinematics)
    v        = sum_k w_vk (G_k [I | -J_k]) v_posed + transl

Frames and units: MANO's model frame, metres, radians. The global rotation acts about the rest
wrist joint J_0 (as in MANO), then ``transl`` is added to every output point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from hoe_train.hand.topology import LEVELS, OPENPOSE_FROM_MANO21, PARENTS

from .loader import N_BETAS, N_JOINTS, N_POSE_BASIS, ManoModel

__all__ = ["FINGERTIP_VERTEX_IDS", "TIP_ORDER", "ManoOutput", "ManoLayer", "axis_angle_to_matrix"]

TIP_ORDER: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")  # MANO+tips 16..20

# Fingertip vertex ids by source (formats.md, "Joint orders"). Datasets regress their 21st-joint
# tips from different vertices, so pick the one matching the annotations being compared with.
FINGERTIP_VERTEX_IDS: dict[str, dict[str, int]] = {
    "manopth": {"thumb": 745, "index": 317, "middle": 444, "ring": 556, "pinky": 673},
    "dexycb": {"thumb": 745, "index": 317, "middle": 444, "ring": 556, "pinky": 673},
    "smplx": {"thumb": 744, "index": 320, "middle": 443, "ring": 554, "pinky": 671},
    "freihand": {"thumb": 744, "index": 320, "middle": 443, "ring": 555, "pinky": 672},
    "ho3d": {"thumb": 744, "index": 333, "middle": 444, "ring": 555, "pinky": 672},
    # ContactPose's own MANO utilities (read there, not yet checked against a real copy here)
    "contactpose": {"thumb": 745, "index": 333, "middle": 444, "ring": 555, "pinky": 672},
}


@dataclass
class ManoOutput:
    """Posed MANO hand, in metres in MANO's model frame (+ transl).

    Attributes:
        vertices: (B, 778, 3).
        joints: (B, 21, 3) in OpenPose order (wrist, thumb, index, middle, ring, little; base to
            tip), the 16 skeleton joints plus the 5 fingertip vertices.
        joints16: (B, 16, 3) skeleton joints in MANO order (0 wrist, 1-3 index, 4-6 middle,
            7-9 pinky, 10-12 ring, 13-15 thumb).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    joints16: torch.Tensor


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) axis-angle (radians) -> (..., 3, 3) rotation matrices.

    Exact to rounding everywhere and with finite gradients at r = 0 (Taylor series near 0).
    """
    theta2 = (r * r).sum(-1, keepdim=True)
    small = theta2 < 1e-4
    t2s = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, torch.sin(t) / t)
    half = torch.sin(0.5 * t)
    b = torch.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 2.0 * half * half / t2s)
    x, y, z = r.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*r.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def _tip_ids(fingertips: str | Mapping[str, int] | Sequence[int]) -> list[int]:
    if isinstance(fingertips, str):
        if fingertips not in FINGERTIP_VERTEX_IDS:
            raise ValueError(
                f"unknown fingertip set {fingertips!r}; known: {sorted(FINGERTIP_VERTEX_IDS)}"
            )
        fingertips = FINGERTIP_VERTEX_IDS[fingertips]
    if isinstance(fingertips, Mapping):
        missing = [k for k in TIP_ORDER if k not in fingertips]
        if missing:
            raise ValueError(f"fingertip ids miss {missing}")
        ids = [int(fingertips[k]) for k in TIP_ORDER]
    else:
        ids = [int(i) for i in fingertips]
    if len(ids) != 5 or min(ids) < 0 or max(ids) >= 778:
        raise ValueError(f"need 5 fingertip vertex ids in [0, 778), got {ids}")
    return ids


class ManoLayer(nn.Module):
    """Differentiable MANO: (pose, betas, transl) -> vertices and joints (metres).

    Args:
        model: a :class:`~hoe_train.mano.loader.ManoModel` (right or left; the maths is the same).
        use_pca: pose holds 3 global axis-angle values + ``n_pca`` PCA coefficients.
        n_pca: number of PCA components (1..45), used only with ``use_pca``.
        flat_hand_mean: False (MANO's default) adds ``hands_mean`` to the hand pose, so a zero
            pose is MANO's mean (slightly curled) hand; True makes a zero pose the flat template.
        fingertips: which vertices make the 5 tip keypoints: a key of
            :data:`FINGERTIP_VERTEX_IDS` (default "manopth"), a {finger: vertex id} mapping or
            5 ids in thumb, index, middle, ring, pinky order.

    Buffers are stored in float64 and cast to the input's dtype in ``forward``; move the module
    with ``.to(device)``.
    """

    def __init__(
        self,
        model: ManoModel,
        *,
        use_pca: bool = False,
        n_pca: int = 45,
        flat_hand_mean: bool = False,
        fingertips: str | Mapping[str, int] | Sequence[int] = "manopth",
    ):
        super().__init__()
        if use_pca and not 1 <= n_pca <= 45:
            raise ValueError(f"n_pca must be in 1..45, got {n_pca}")
        if tuple(int(p) for p in model.parents) != PARENTS:
            raise ValueError(f"model parents {model.parents.tolist()} are not MANO's")
        self.side = model.side
        self.use_pca = use_pca
        self.n_pca = n_pca
        self.flat_hand_mean = flat_hand_mean
        self.tip_ids = _tip_ids(fingertips)
        self._cast_cache: dict = {}

        def f64(a):
            return torch.as_tensor(a.copy(), dtype=torch.float64)

        self.register_buffer("v_template", f64(model.v_template))  # (778, 3)
        self.register_buffer("shapedirs", f64(model.shapedirs))  # (778, 3, 10)
        # (135, 778 * 3) so the pose correctives are one matmul
        self.register_buffer("posedirs", f64(model.posedirs.reshape(-1, N_POSE_BASIS).T))
        self.register_buffer("J_regressor", f64(model.J_regressor))  # (16, 778)
        self.register_buffer("weights", f64(model.weights))  # (778, 16)
        self.register_buffer("hands_mean", f64(model.hands_mean))  # (45,)
        self.register_buffer("hands_components", f64(model.hands_components))  # (45, 45)
        self.register_buffer("faces", torch.as_tensor(model.faces.copy(), dtype=torch.int64))
        self.register_buffer(
            "_openpose", torch.as_tensor(OPENPOSE_FROM_MANO21, dtype=torch.int64), persistent=False
        )
        self.register_buffer("_tips", torch.as_tensor(self.tip_ids), persistent=False)

    def _cast(self, name: str, dtype: torch.dtype) -> torch.Tensor:
        """Buffer ``name`` in ``dtype``, cached until the buffer or its device changes."""
        buf = getattr(self, name)
        if buf.dtype == dtype:
            return buf
        key = (name, dtype)
        tag = (buf.device, buf.data_ptr(), buf._version)
        hit = self._cast_cache.get(key)
        if hit is None or hit[0] != tag:
            hit = (tag, buf.to(dtype))
            self._cast_cache[key] = hit
        return hit[1]

    @property
    def pose_dim(self) -> int:
        """Width of the ``pose`` argument: 48, or 3 + n_pca with PCA."""
        return 3 + self.n_pca if self.use_pca else 3 + 3 * (N_JOINTS - 1)

    def full_pose(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, pose_dim) -> (B, 48) axis-angle (global 3 + 15 joints x 3), hands_mean included."""
        dt = pose.dtype
        hand = pose[:, 3:]
        if self.use_pca:
            hand = hand @ self._cast("hands_components", dt)[: self.n_pca]
        if not self.flat_hand_mean:
            hand = hand + self._cast("hands_mean", dt)
        return torch.cat([pose[:, :3], hand], dim=1)

    def forward(
        self, pose: torch.Tensor, betas: torch.Tensor, transl: torch.Tensor | None = None
    ) -> ManoOutput:
        """Pose the hand.

        Args:
            pose: (B, 48) axis-angle in radians (3 global orient, about the rest wrist joint, then
                15 joints x 3 in MANO joint order 1..15, relative to hands_mean unless
                flat_hand_mean), or (B, 3 + n_pca) with ``use_pca``.
            betas: (B, k) shape coefficients, k <= 10 (missing ones are 0).
            transl: (B, 3) translation in metres added to every point, or None.

        Returns:
            ManoOutput with vertices (B, 778, 3), joints (B, 21, 3) OpenPose order and
            joints16 (B, 16, 3) MANO order, metres.
        """
        if pose.ndim != 2 or pose.shape[1] != self.pose_dim:
            raise ValueError(f"pose must be (B, {self.pose_dim}), got {tuple(pose.shape)}")
        if not pose.is_floating_point():
            raise ValueError(f"pose must be a floating tensor, got {pose.dtype}")
        B, dt = pose.shape[0], pose.dtype
        if betas.ndim != 2 or betas.shape[0] != B or betas.shape[1] > N_BETAS:
            raise ValueError(f"betas must be (B={B}, k<={N_BETAS}), got {tuple(betas.shape)}")
        if transl is not None and tuple(transl.shape) != (B, 3):
            raise ValueError(f"transl must be (B={B}, 3), got {tuple(transl.shape)}")
        betas = betas.to(dt)

        # Shape blend shapes and rest joints.
        k = betas.shape[1]
        v_shaped = self._cast("v_template", dt).expand(B, -1, -1)
        if k:  # k = 0: a subject template without betas (GRAB)
            sd = self._cast("shapedirs", dt)[..., :k].reshape(-1, k)  # (778 * 3, k)
            v_shaped = v_shaped + (betas @ sd.T).reshape(B, -1, 3)
        J = self._cast("J_regressor", dt) @ v_shaped  # (B, 16, 3)

        # Pose blend shapes.
        R = axis_angle_to_matrix(self.full_pose(pose).reshape(B, N_JOINTS, 3))  # (B, 16, 3, 3)
        eye = torch.eye(3, dtype=dt, device=pose.device)
        feat = (R[:, 1:] - eye).reshape(B, N_POSE_BASIS)
        v_posed = v_shaped + (feat @ self._cast("posedirs", dt)).reshape(B, -1, 3)

        # Forward kinematics, one vectorised step per tree level.
        G_R = [None] * N_JOINTS
        G_t = [None] * N_JOINTS
        G_R[0], G_t[0] = R[:, 0], J[:, 0]
        for level in LEVELS:
            ps = [PARENTS[c] for c in level]
            GRp = torch.stack([G_R[p] for p in ps], 1)  # (B, 5, 3, 3)
            Gtp = torch.stack([G_t[p] for p in ps], 1)
            rel = J[:, list(level)] - J[:, ps]
            GRc = GRp @ R[:, list(level)]
            Gtc = Gtp + (GRp @ rel[..., None])[..., 0]
            for i, c in enumerate(level):
                G_R[c], G_t[c] = GRc[:, i], Gtc[:, i]
        GR = torch.stack(G_R, dim=1)  # (B, 16, 3, 3)
        Gt = torch.stack(G_t, dim=1)  # (B, 16, 3): posed joints
        # Skinning transforms map rest-pose points: x -> GR (x - J) + Gt; blend them per vertex.
        At = Gt - (GR @ J[..., None])[..., 0]
        G12 = torch.cat([GR.reshape(B, N_JOINTS, 9), At], dim=2)  # (B, 16, 12)
        T = self._cast("weights", dt) @ G12  # (B, 778, 12)
        TR = T[..., :9].reshape(B, -1, 3, 3)
        verts = (TR * v_posed[:, :, None, :]).sum(-1) + T[..., 9:]

        joints16 = Gt
        if transl is not None:
            transl = transl.to(dt)[:, None, :]
            verts = verts + transl
            joints16 = joints16 + transl
        tips = verts[:, self._tips]
        joints = torch.cat([joints16, tips], dim=1)[:, self._openpose]
        return ManoOutput(vertices=verts, joints=joints, joints16=joints16)

"""The joint regressor J(beta, theta) of paper Sec. 3.1: surface samples of the 16 hand
ellipsoids -> 21 joints.

The paper: "joint regressor J(beta, theta) is required to regress the joint position between
adjacent ellipsoids. It is designed as a two-layer MLP and used to regress joint coordinates
X in R^{3 x 21} from the explicit mesh vertices of each ellipsoid", and "J is trained
independently ... we obtain a large amount of pairwise training data through the forward
dynamic of our hand model". Here the training pairs come from :class:`HandModel`'s forward
kinematics (its own joints, which lie on the adjacent ellipsoids' surfaces).

Structure: ``J(x) = W x + b + s * MLP(x / p)``, x the flattened (16 * n_dirs * 3,) surface points
[m]. Every joint of our hand model is an *affine* function of its parent ellipsoid's surface
samples (a joint is ``c + R diag(r) a`` for a fixed unit-coordinate point ``a``, and ``a`` is an
affine combination of any four non-coplanar sample directions), so the linear baseline (W, b),
fitted in closed form by least squares on forward-kinematics samples, is already exact to
rounding; the paper's two-layer MLP (Linear-ReLU-Linear, zero-initialised output layer) learns
the residual on top. Inputs to the MLP are divided by ``p`` = 5 cm and its outputs multiplied by
``s`` = 1 cm so both are of order one.

Frames and units: points and joints in the state's frame (palm centre at the origin, axes those
``theta[:, 0]`` rotates into), metres; joints in OpenPose order. float32 throughout training.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from ..atomic import atomic_open
from ..geometry.ellipsoid import surface_points as _ellipsoid_surface_points
from ..geometry.rotations import quaternion_to_axis_angle
from ..geometry.sphere import sphere_directions
from ..hand.dof import joint_limits, vartheta_to_theta
from ..hand.model import EllipsoidState, HandModel
from ..hand.topology import N_LINKS

__all__ = [
    "FORMAT",
    "JointRegressor",
    "fit_joint_regressor",
    "load_joint_regressor",
    "sample_hand_params",
    "save_joint_regressor",
    "surface_points",
]

FORMAT = "hoe_train.joint_regressor/1"
N_JOINTS = 21
_POINT_SCALE = 0.05  # [m] input scale of the MLP
_RESIDUAL_SCALE = 0.01  # [m] output scale of the MLP


def surface_points(state_hand: EllipsoidState, n_dirs: int) -> torch.Tensor:
    """Points on the 16 hand ellipsoids, (B, 16 * n_dirs, 3) [m], link-major (MANO link order).

    ``state_hand``: a :class:`HandModel` output, either the full 17-ellipsoid state (index 0,
    the object, is dropped) or its ``.hand`` (16 links). Directions are the fixed Fibonacci set
    :func:`sphere_directions(n_dirs) <hoe_train.geometry.sphere.sphere_directions>`, mapped by
    ``x = c + R diag(r) u``; points are in the state's frame (palm centre at the origin).
    """
    centres, radii, rotations = state_hand.centres, state_hand.radii, state_hand.rotations
    if centres.ndim != 3 or centres.shape[1] not in (N_LINKS, N_LINKS + 1):
        raise ValueError(f"surface_points: expected a state with 16 or 17 ellipsoids, got centres "
                         f"of shape {tuple(centres.shape)}")
    if centres.shape[1] == N_LINKS + 1:
        centres, radii, rotations = centres[:, 1:], radii[:, 1:], rotations[:, 1:]
    dirs = sphere_directions(n_dirs, dtype=centres.dtype, device=centres.device)
    pts = _ellipsoid_surface_points(centres, radii, rotations, dirs)  # (B, 16, n_dirs, 3)
    return pts.reshape(centres.shape[0], -1, 3)


class JointRegressor(nn.Module):
    """J(beta, theta) -> (B, 21, 3) joints [m], palm-relative, OpenPose order (paper Sec. 3.1).

    Holds a :class:`HandModel` (non-persistent buffers) to pose the ellipsoids; the state_dict
    holds the linear baseline (buffers ``linear_weight`` (63, D), ``linear_bias`` (63,)) and the
    two-layer MLP ``mlp`` (D -> hidden -> 63), D = 16 * n_dirs * 3. An untrained regressor
    outputs zeros; :func:`fit_joint_regressor` fits it.
    """

    def __init__(self, n_dirs: int = 32, hidden: int = 512) -> None:
        super().__init__()
        if n_dirs < 4:
            raise ValueError(f"JointRegressor: n_dirs must be >= 4 (an affine basis), got {n_dirs}")
        self.n_dirs, self.hidden = int(n_dirs), int(hidden)
        self.hand_model = HandModel()
        self.in_features = N_LINKS * self.n_dirs * 3
        self.register_buffer("linear_weight", torch.zeros(N_JOINTS * 3, self.in_features))
        self.register_buffer("linear_bias", torch.zeros(N_JOINTS * 3))
        self.mlp = nn.Sequential(
            nn.Linear(self.in_features, self.hidden),
            nn.ReLU(),
            nn.Linear(self.hidden, N_JOINTS * 3),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def features(self, beta: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """beta (B, 16, 3), theta (B, 16, 3) [rad] -> flattened surface points (B, D) [m]."""
        return surface_points(self.hand_model(beta, theta), self.n_dirs).flatten(1)

    def regress(self, points: torch.Tensor) -> torch.Tensor:
        """Flattened surface points (B, D) [m] -> joints (B, 21, 3) [m]."""
        w = self.linear_weight.to(points.dtype)
        b = self.linear_bias.to(points.dtype)
        linear = torch.addmm(b, points, w.t())
        residual = self.mlp(points / _POINT_SCALE) * _RESIDUAL_SCALE
        return (linear + residual.to(points.dtype)).view(-1, N_JOINTS, 3)

    def forward(self, beta: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """beta (B, 16, 3), theta (B, 16, 3) axis-angle [rad] -> joints (B, 21, 3) [m]."""
        return self.regress(self.features(beta, theta))


def sample_hand_params(
    batch: int,
    generator: torch.Generator,
    *,
    dof: int = 20,
    beta_std: float = 0.1,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (beta (B, 16, 3), theta (B, 16, 3) [rad]) float32 for fitting the regressor.

    beta ~ N(0, beta_std^2) per entry; the local hinges of vartheta uniform within
    :func:`joint_limits(dof) <hoe_train.hand.dof.joint_limits>`, theta = vartheta_to_theta; the
    root rotation (theta[:, 0]) uniform on SO(3) (a normalised Gaussian quaternion). The draw
    is a function of ``generator``'s state only (it must live on ``device``).
    """
    kw = {"generator": generator, "device": device, "dtype": torch.float32}
    beta = beta_std * torch.randn(batch, N_LINKS, 3, **kw)
    lo, hi = joint_limits(dof, dtype=torch.float32, device=device)
    vartheta = lo + (hi - lo) * torch.rand(batch, lo.shape[0], **kw)
    theta = vartheta_to_theta(vartheta, dof)
    quat = torch.randn(batch, 4, **kw)
    quat = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    theta = torch.cat((quaternion_to_axis_angle(quat)[:, None], theta[:, 1:]), 1)
    return beta, theta


def _mpjpe(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target).norm(dim=-1).mean()


@torch.no_grad()
def _fit_linear(model: JointRegressor, points: torch.Tensor, joints: torch.Tensor) -> None:
    """Least-squares (W, b) from points (N, D) to joints (N, 63), in float64 on the CPU."""
    x = points.detach().to("cpu", torch.float64)
    y = joints.detach().to("cpu", torch.float64).flatten(1)
    x_mean, y_mean = x.mean(0), y.mean(0)
    # Centred min-norm solve; gelsd handles the rank deficiency (the points span a ~200-dim
    # affine subspace of R^D: 12 affine parameters per ellipsoid).
    sol = torch.linalg.lstsq(x - x_mean, y - y_mean, rcond=1e-12, driver="gelsd").solution
    model.linear_weight.copy_(sol.t().to(model.linear_weight))
    model.linear_bias.copy_((y_mean - x_mean @ sol).to(model.linear_bias))


def fit_joint_regressor(
    *,
    steps: int = 500,
    batch: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    device: str | torch.device = "cpu",
    dof: int = 20,
    progress: Callable[[int, float], None] | None = None,
    n_dirs: int = 32,
    hidden: int = 512,
    n_train: int = 8192,
    n_linear: int = 1024,
    n_val: int = 2048,
    eval_every: int = 100,
    threads: int | None = 1,
) -> tuple[JointRegressor, dict]:
    """Fit J on forward-kinematics samples of the hand model (paper Sec. 3.1, "J is trained
    independently").

    1. Draw ``n_val`` held-out and ``n_train`` training samples (:func:`sample_hand_params`,
       beta ~ N(0, 0.1^2), hinges uniform within the ``dof``-form limits, uniform root
       rotation); targets are ``HandModel(beta, theta).joints`` (palm-relative, OpenPose order).
       Posing them once up front (rather than every step) keeps the fit to seconds on a CPU.
    2. Solve the linear baseline in closed form on the first ``n_linear`` training samples
       (least squares, float64; exact to rounding, see the module docstring).
    3. Train the MLP residual with Adam (``lr``, cosine decay to lr / 100) for ``steps`` steps
       on batches of ``batch`` training samples, minimising the squared joint error; the held-out
       error is checked every ``eval_every`` steps (and before the first) and the best state
       is kept, so the residual can never make the baseline worse.

    Deterministic for a given ``seed`` and device (one :class:`torch.Generator`). ``progress``,
    if given, is called as ``progress(step, loss)`` at every evaluation, loss the mean squared
    joint error [m^2] of the last batch. Returns ``(model, metrics)`` with the model in eval mode
    on ``device``; metrics: ``val_mpjpe_m`` (held-out mean per-joint error [m] of the returned
    model), ``val_max_error_m``, ``val_mpjpe_linear_m`` (baseline alone), ``best_step``,
    ``final_train_loss``, ``steps``, ``batch``, ``n_train``, ``n_linear``, ``n_val``, ``seconds``.

    ``threads``: torch's intra-op thread count during a CPU fit (restored afterwards); the
    batches are small, and one thread is as fast as two on a 2-core machine and far steadier
    when other processes share it (2 threads: 4 to 50 s, 1 thread: ~6 s). None: unchanged.
    """
    device = torch.device(device)
    if threads is None or device.type != "cpu":
        return _fit(steps, batch, lr, seed, device, dof, progress, n_dirs, hidden, n_train,
                    n_linear, n_val, eval_every)
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        return _fit(steps, batch, lr, seed, device, dof, progress, n_dirs, hidden, n_train,
                    n_linear, n_val, eval_every)
    finally:
        torch.set_num_threads(before)


def _fit(steps, batch, lr, seed, device, dof, progress, n_dirs, hidden, n_train, n_linear, n_val,
         eval_every) -> tuple[JointRegressor, dict]:
    t0 = time.perf_counter()
    gen = torch.Generator(device=device).manual_seed(int(seed))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(int(seed))  # the MLP's initialisation
        model = JointRegressor(n_dirs=n_dirs, hidden=hidden).to(device)

    def draw(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        beta, theta = sample_hand_params(n, gen, dof=dof, device=device)
        with torch.no_grad():
            state = model.hand_model(beta, theta)
            return surface_points(state, n_dirs).flatten(1), state.joints

    val_x, val_y = draw(n_val)
    train_x, train_y = draw(max(n_train, n_linear))
    _fit_linear(model, train_x[:n_linear], train_y[:n_linear])

    @torch.no_grad()
    def evaluate() -> tuple[float, float]:
        model.eval()
        err = (model.regress(val_x) - val_y).norm(dim=-1)
        model.train()
        return err.mean().item(), err.max().item()

    linear_err, _ = evaluate()

    def snapshot() -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in model.mlp.state_dict().items()}

    best = (linear_err, 0, snapshot())
    opt = torch.optim.Adam(model.mlp.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(s / max(steps, 1), 1))))
    loss_value = float("nan")
    if progress is not None:
        progress(0, float("nan"))
    model.train()
    for step in range(1, steps + 1):
        idx = torch.randint(train_x.shape[0], (batch,), generator=gen, device=device)
        x, y = train_x[idx], train_y[idx]
        loss = ((model.regress(x) - y) ** 2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % eval_every == 0 or step == steps:
            loss_value = loss.item()
            err, _ = evaluate()
            if err < best[0]:
                best = (err, step, snapshot())
            if progress is not None:
                progress(step, loss_value)
    model.mlp.load_state_dict(best[2])
    val_err, val_max = evaluate()
    model.eval()  # evaluate() leaves the model in train mode
    metrics = {
        "val_mpjpe_m": val_err,
        "val_max_error_m": val_max,
        "val_mpjpe_linear_m": linear_err,
        "best_step": best[1],
        "final_train_loss": loss_value,
        "steps": steps,
        "batch": batch,
        "n_train": max(n_train, n_linear),
        "n_linear": n_linear,
        "n_val": n_val,
        "seconds": time.perf_counter() - t0,
    }
    return model, metrics


def save_joint_regressor(model: JointRegressor, path: str | Path) -> Path:
    """Write ``{"format", "n_dirs", "hidden", "state_dict"}`` (CPU tensors) to ``path``
    atomically (a temporary file in the same folder, then ``os.replace``). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "n_dirs": model.n_dirs,
        "hidden": model.hidden,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    with atomic_open(path, "wb") as fh:
        torch.save(payload, fh)
    return path


def load_joint_regressor(path: str | Path, map_location="cpu") -> JointRegressor:
    """Read a file written by :func:`save_joint_regressor`; returns the model in eval mode.

    Raises FileNotFoundError for a missing file and ValueError naming the file (and the
    offending key) for anything else wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"joint regressor: no such file {str(path)!r}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise ValueError(f"joint regressor {str(path)!r}: not a readable torch file "
                         f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict):
        raise ValueError(f"joint regressor {str(path)!r}: expected a dict, "
                         f"got {type(payload).__name__}")
    if payload.get("format") != FORMAT:
        raise ValueError(f"joint regressor {str(path)!r}: key 'format' is "
                         f"{payload.get('format')!r}, expected {FORMAT!r}")
    for key in ("n_dirs", "hidden"):
        if not isinstance(payload.get(key), int) or payload[key] < 1:
            raise ValueError(f"joint regressor {str(path)!r}: key {key!r} must be a positive "
                             f"int, got {payload.get(key)!r}")
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise ValueError(f"joint regressor {str(path)!r}: key 'state_dict' missing or not a dict")
    model = JointRegressor(n_dirs=payload["n_dirs"], hidden=payload["hidden"])
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"joint regressor {str(path)!r}: key 'state_dict' does not match "
                         f"JointRegressor(n_dirs={payload['n_dirs']}, "
                         f"hidden={payload['hidden']}): {exc}") from exc
    return model.to(map_location if isinstance(map_location, (str, torch.device)) else "cpu").eval()

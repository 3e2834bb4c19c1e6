"""Settings of the stability-driven refinement (paper Sec. 3.2): the cost, the sampler, and
:class:`RefineConfig`, the one record every entry point (``hoe-refine``, ``eval.py``,
``hoe-infer --refine``) builds its run from.

Plain dataclasses (Hydra structured configs can wrap them); every field is in SI units and
radians. Defaults follow the paper where it gives a value; each lives here once
(``conf/refine/paper.yaml`` repeats them for Hydra, and a test checks that they agree).
"""

from __future__ import annotations

import dataclasses
import math

from ..physics.config import LINK_MODES, PhysicsConfig, positive
from ..physics.decompose import OBJECT_MODES

__all__ = ["CostConfig", "SamplerConfig", "RefineConfig", "TERMS", "COST_FORMS", "INITIAL_SPREAD",
           "parse_workers", "parse_devices"]

# The cost terms of C = C_S + C_R (Eqs. 5-6), in the order results list them, and the held
# form's penetration term C_P (not in the paper; see CostConfig).
TERMS = ("object_translation", "object_rotation", "hand_pose", "hand_translation", "force",
         "torque", "contacts", "penetration")


# The forms of the cost: "held" (this project's default) or "paper" (Eq. 6 as published).
COST_FORMS = ("held", "paper")
# The sampler's initial spread (pose [rad], root translation [m]) for each form: the paper's
# "0.1 pi" and "0.05"; for "held", about the trust region's scale (CostConfig.hand_scale) and a
# tenth of a radian, since samples far outside it cannot win.
INITIAL_SPREAD = {"paper": (0.1 * math.pi, 0.05), "held": (0.1, 0.01)}


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """The stability cost C = C_S + C_R (paper Eqs. 5-6); each term can be switched off.

    ``form`` "paper" is Eq. 6 as published. Terms of C_S: ``object_translation``
    ||p_hat - p_tilde|| [m] and ``object_rotation`` the angle of q_hat^-1 q_tilde [rad], both
    after the last step (so after the last reset); ``hand_pose``
    ||vartheta_hat - vartheta_tilde||_1 / |vartheta| [rad], ``hand_translation``
    ||t_hat - t_tilde|| [m]. Terms of C_R (means over the T steps): ``force`` ||f(t) - M a||^2 /
    ||M g||^2 with f(t) the resultant force on the object (hand contacts plus gravity) and
    a = 0; ``torque`` ||tau(t) - I alpha||^2 / tau_ref^2 with tau the contact torque about the
    object's centre of mass and alpha = 0; ``contacts`` exp(-m(t)).

    ``form`` "held" (the default) keeps the terms' names and meaning but puts every one in units
    of a tolerance, so that letting the object go never pays and the hand stays near the
    estimate: the object terms are the *largest* excursion over the rollout (a reset happens at
    or beyond ``reset_distance``, so a rollout that was reset pays at least ``reset_distance /
    displacement_scale``) over ``displacement_scale`` [m] and ``rotation_scale`` [rad]; the hand
    terms are the mean squared displacement of the 21 hand keypoints
    (:func:`~hoe_train.physics.link_meshes.hand_keypoints`) from the estimate's, by the pose
    (root translation held) and by the root translation, over ``hand_scale``^2 [m^2]: a trust
    region of the estimate's uncertainty. C_R is the paper's. The held form adds C_P,
    ``penetration``: (d / ``penetration_scale``)^2 with d [m] the deepest hand-object
    interpenetration of the sampled state (``RolloutResult.depth`` at step 0). C_R alone does
    not see penetration where opposing fingers squeeze the object (their push-out forces
    cancel), so a sample that grips by sinking into the object would cost as little as one
    that touches it. The paper's form reports C_P in metres and never adds it. Where no sample
    holds the object, none is chosen as held anyway (``sampler.py``).

    The paper divides the torque term by ||I_o alpha||^2 with alpha = 0, which is undefined.
    Here ``tau_ref = M ||g|| L`` (the object's weight acting at arm L): ``torque_length``
    "size" takes L as the object's mean half-extent, a number takes it in metres. So a held
    object scores 0 on both terms, a dropped one 1 on the force term.

    ``objective``: "stability" (C above) or "displacement" (the paper's "Opt. with Disp.": the
    object's final distance from its start, in metres, alone). Resets (paper Sec. 3.2): an
    object farther than ``reset_distance`` [m] or turned more than ``reset_angle`` [rad] from its
    start is put back at rest in its start pose during a rollout.
    """

    object_translation: bool = True
    object_rotation: bool = True
    hand_pose: bool = True
    hand_translation: bool = True
    force: bool = True
    torque: bool = True
    contacts: bool = True
    penetration: bool = True
    torque_length: str | float = "size"
    objective: str = "stability"
    reset_distance: float = 0.1
    reset_angle: float = 0.3 * math.pi
    form: str = "held"
    # What a held grasp tolerates: the held verdict's 2 cm (physics.rollout.HELD_DISPLACEMENT)
    # and about 11 degrees. hand_scale: chosen by measurement against the paper's hand error
    # (MPJPE 9-11 mm, Table 1): at 1 cm the refined hand moved a median 11.4 mm (largest
    # keypoint), at 6 mm 9.4 mm with Inter. still cut 4x (bench/RESULTS.md).
    displacement_scale: float = 0.02
    rotation_scale: float = 0.2
    hand_scale: float = 0.006
    # Chosen by measurement (bench/RESULTS.md, "Refinement that holds"): at 2 mm the hand
    # leaves the object further than the estimate's error; at 4 mm Inter. still falls 4x.
    penetration_scale: float = 0.004

    def __post_init__(self):
        if self.objective not in ("stability", "displacement"):
            raise ValueError("CostConfig.objective must be 'stability' or 'displacement', got "
                             f"{self.objective!r}")
        if self.form not in COST_FORMS:
            raise ValueError(f"CostConfig.form must be one of {COST_FORMS}, got {self.form!r}")
        if self.torque_length != "size":
            positive("CostConfig", torque_length=self.torque_length)
        positive("CostConfig", reset_distance=self.reset_distance, reset_angle=self.reset_angle,
                 displacement_scale=self.displacement_scale,
                 rotation_scale=self.rotation_scale, hand_scale=self.hand_scale,
                 penetration_scale=self.penetration_scale)


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """The iterative sampler (paper "Iterative sampling").

    iterations K, samples N, steps T (paper: 30, 300, 120). init_std_pose [rad] and
    init_std_translation [m]: the initial spread of vartheta and t; None: the cost form's
    (:data:`INITIAL_SPREAD`: for "paper" its "0.1 pi" and "0.05", which it calls variances, but
    a variance of 0.1 pi rad^2, a 32-degree deviation, would throw the fingers across their
    whole range, so they are read as standard deviations).
    temperature: weights are exp(-(C - C_min) / (temperature * (median(C) - C_min))), so the
    weighting does not depend on the cost's scale. min_std_*: floors that keep the search
    alive. The first iteration's sample 0 is the estimate itself, so the result never costs
    more than a start that held (``sampler.py``: held samples win). seed: every draw comes
    from it. stop_patience (off: None): end the run early once no scene's best cost has fallen
    by more than ``stop_tolerance`` (relative) over the last ``stop_patience`` iterations (a
    scene with no finite cost yet has not converged).
    """

    iterations: int = 30
    samples: int = 300
    steps: int = 120
    dof: int = 20
    init_std_pose: float | None = None
    init_std_translation: float | None = None
    min_std_pose: float = 0.005
    min_std_translation: float = 0.001
    temperature: float = 0.5
    sample_root_rotation: bool = True
    seed: int = 0
    stop_patience: int | None = None
    stop_tolerance: float = 0.01

    def __post_init__(self):
        for key in ("iterations", "samples", "steps"):
            v = getattr(self, key)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"SamplerConfig.{key} must be a positive integer, got {v!r}")
        p = self.stop_patience
        if p is not None and not (isinstance(p, int) and not isinstance(p, bool) and p >= 1):
            raise ValueError(f"SamplerConfig.stop_patience must be None or a positive integer, "
                             f"got {p!r}")
        if not (isinstance(self.stop_tolerance, (int, float)) and 0 <= self.stop_tolerance < 1):
            raise ValueError("SamplerConfig.stop_tolerance must be in [0, 1), got "
                             f"{self.stop_tolerance!r}")
        if self.dof not in (20, 45):
            raise ValueError(f"SamplerConfig.dof must be 20 or 45, got {self.dof}")
        given = {k: getattr(self, k) for k in ("init_std_pose", "init_std_translation")
                 if getattr(self, k) is not None}
        positive("SamplerConfig", **given, min_std_pose=self.min_std_pose,
                 min_std_translation=self.min_std_translation, temperature=self.temperature)

    def initial_spread(self, form: str) -> tuple[float, float]:
        """(pose [rad], translation [m]) standard deviations of the first iteration, for the
        cost form ``form`` where not set here."""
        pose, trans = INITIAL_SPREAD[form]
        return (pose if self.init_std_pose is None else self.init_std_pose,
                trans if self.init_std_translation is None else self.init_std_translation)


def parse_workers(text) -> int | str | None:
    """``workers``: None, a positive integer or "auto" (also from a string, e.g. a CLI flag)."""
    if text is None or (isinstance(text, int) and not isinstance(text, bool) and text >= 1):
        return text
    if isinstance(text, str):
        if text.strip().lower() == "auto":
            return "auto"
        if text.strip().isdigit() and int(text) >= 1:
            return int(text)
    raise ValueError(f"workers must be a positive integer or 'auto', got {text!r}")


def parse_devices(text) -> tuple[int, ...] | str | None:
    """``devices``: None, "all", or distinct CUDA devices as a comma-separated string
    ("cuda:0,cuda:1"; a bare "1" is "cuda:1") or a sequence of such entries or indices."""
    if text is None:
        return None
    if isinstance(text, str) and text.strip().lower() == "all":
        return "all"
    items = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for item in items:
        entry = str(item).strip().lower()
        num = entry[5:] if entry.startswith("cuda:") else entry
        if isinstance(item, bool) or not num.isdigit():
            raise ValueError(f"devices must be 'all' or a comma-separated list such as "
                             f"'cuda:0,cuda:1', got {text!r} (bad entry {entry!r})")
        out.append(int(num))
    if not out or len(set(out)) != len(out):
        raise ValueError(f"devices must list distinct devices, got {text!r}")
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """One refinement run: the sampler, the cost, the scenes' collision shapes, the backend and
    how the scenes are spread over workers. ``refine_states`` (``service.py``) takes it;
    ``hoe-refine``'s flags, ``eval.py``'s ``refine`` group and ``hoe-infer --refine-*`` fill it.

    iterations K, samples N, steps T, dof, seed, stop_patience and stop_tolerance (the
    convergence stop, off by default): :class:`SamplerConfig`'s. objective, cost (the cost's
    form: "held", or "paper" for Eq. 6 as published), without (cost terms switched off,
    :data:`TERMS`), hand_scale [m] (the held form's trust region: the estimate's uncertainty)
    and penetration_scale [m]: :class:`CostConfig`'s. links ("ellipsoid"
    or "mesh": the hand links as mesh segments, Table 3 "w/o Ellipsoids") and object ("mesh":
    its convex hull if convex, else a convex decomposition; "hull", "decompose", "ellipsoid"):
    how callers build scenes from states. backend: a registered name
    (``physics.backend.backend_names()``) or "auto" (mujoco-warp on CUDA where a GPU is visible,
    else MuJoCo C); device: the backend's Warp device ("cpu", "cuda", "cuda:N"); threads: MuJoCo
    C threads per worker (default: the cores divided among the workers); workers: processes
    (None: 1, or one per ``devices`` entry; "auto": one per visible GPU on a device backend);
    devices: GPUs to spread the scenes over ("all" or indices). batch_scenes: scenes whose
    samples share one backend launch. contacts: also report each refined state's contacts
    (from MuJoCo C).
    """

    iterations: int = SamplerConfig.iterations
    samples: int = SamplerConfig.samples
    steps: int = SamplerConfig.steps
    dof: int = SamplerConfig.dof
    seed: int = SamplerConfig.seed
    stop_patience: int | None = SamplerConfig.stop_patience
    stop_tolerance: float = SamplerConfig.stop_tolerance
    objective: str = CostConfig.objective
    cost: str = CostConfig.form
    without: tuple[str, ...] = ()
    hand_scale: float = CostConfig.hand_scale
    penetration_scale: float = CostConfig.penetration_scale
    links: str = "ellipsoid"
    object: str = "mesh"
    backend: str = "auto"
    device: str | None = None
    threads: int | None = None
    workers: int | str | None = None
    devices: tuple[int, ...] | str | None = None
    batch_scenes: int = 64
    contacts: bool = True

    def __post_init__(self):
        from ..physics.backend import AUTO, backend_names

        def need(key, good, expected):
            if not good:
                raise ValueError(f"refine.{key}={getattr(self, key)!r}: expected {expected}")

        for key in ("iterations", "samples", "steps", "batch_scenes"):
            v = getattr(self, key)
            need(key, isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                 "an integer >= 1")
        need("seed", isinstance(self.seed, int) and self.seed >= 0, "an integer >= 0")
        need("dof", self.dof in (20, 45), "20 or 45")
        need("objective", self.objective in ("stability", "displacement"),
             "'stability' or 'displacement'")
        need("cost", self.cost in COST_FORMS, " or ".join(map(repr, COST_FORMS)))
        for key in ("hand_scale", "penetration_scale"):
            v = getattr(self, key)
            need(key, isinstance(v, (int, float)) and not isinstance(v, bool)
                 and math.isfinite(v) and v > 0, "a length > 0 in metres")
        need("links", self.links in LINK_MODES, " or ".join(map(repr, LINK_MODES)))
        need("object", self.object in OBJECT_MODES, " or ".join(map(repr, OBJECT_MODES)))
        names = (*backend_names(), AUTO)
        need("backend", self.backend in names, " or ".join(map(repr, names)))
        need("device", self.device is None or isinstance(self.device, str),
             "null, 'cpu', 'cuda' or 'cuda:N'")
        need("threads", self.threads is None or (isinstance(self.threads, int)
                                                 and self.threads >= 1), "null or an integer >= 1")
        need("contacts", isinstance(self.contacts, bool), "true or false")
        without = (self.without,) if isinstance(self.without, str) else tuple(self.without)
        bad = [t for t in without if t not in TERMS]
        if bad:
            raise ValueError(f"refine.without={list(without)!r}: unknown terms {bad}; "
                             f"expected some of {list(TERMS)}")
        object.__setattr__(self, "without", without)
        for key, parse in (("workers", parse_workers), ("devices", parse_devices)):
            try:
                object.__setattr__(self, key, parse(getattr(self, key)))
            except ValueError as exc:
                raise ValueError(f"refine.{exc}") from None
        try:  # the sampler's own rules (stop_patience, stop_tolerance)
            self.sampler()
        except ValueError as exc:
            raise ValueError(f"refine.{str(exc).removeprefix('SamplerConfig.')}") from None

    @classmethod
    def from_mapping(cls, values) -> RefineConfig:
        """From a dict (e.g. the Hydra ``refine`` group); unknown keys are an error."""
        fields = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(values) - fields)
        if extra:
            raise ValueError(f"refine: unknown keys {extra}; expected some of {sorted(fields)}")
        return cls(**dict(values))

    def sampler(self) -> SamplerConfig:
        return SamplerConfig(iterations=self.iterations, samples=self.samples,
                             steps=self.steps, dof=self.dof, seed=self.seed,
                             stop_patience=self.stop_patience,
                             stop_tolerance=self.stop_tolerance)

    def cost_config(self) -> CostConfig:
        return CostConfig(objective=self.objective, form=self.cost,
                          hand_scale=float(self.hand_scale),
                          penetration_scale=float(self.penetration_scale),
                          **{t: False for t in self.without})

    def physics(self) -> PhysicsConfig:
        """The simulated scene's settings (every entry point simulates the defaults)."""
        return PhysicsConfig()

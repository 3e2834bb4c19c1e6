"""Settings of the physics scene, the stability cost and the sampler (paper Sec. 3.2).

Plain dataclasses (Hydra structured configs can wrap them); every field is in SI units and
radians. Defaults follow the paper where it gives a value and ../shared/reference/physics.md
where it measured one; the others are chosen here and say why.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["PhysicsConfig", "CostConfig", "SamplerConfig", "PhysicalBounds", "BOUNDS"]


def _positive(owner: str, **values) -> None:
    for key, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{owner}.{key} must be a positive finite number, got {v!r}")


@dataclasses.dataclass(frozen=True)
class PhysicalBounds:
    """Plausible ranges (closed intervals, SI units) of the bodies a scene simulates.

    A value outside them is a unit mistake or a diverged estimate: MuJoCo refuses a zero radius
    or a mass below 1e-15, and a finite but absurd one (a finger of 1e15 m) simulates nonsense.
    Every scene constructor of ``scene.py`` checks them, so each entry point (``hoe-refine``,
    evaluation, ``hoe-infer --refine``) refuses such a scene before simulating it.

    hand_radius [m]: each semi-axis of each hand link. The template spans 6 mm (the little
    finger's tip, across) to 48 mm (the palm, along); 1 mm (a sixth of the thinnest) to 0.2 m
    (four times the palm) admits any human hand, a toddler's included.
    object_radius [m]: each semi-axis of an ellipsoid object, or half-extent of a mesh object's
    bounding box: 0.5 mm (half the 1 mm half-thickness of CBF's disk E2) to 1 m (an object
    2 m across, more than one hand holds).
    object_mass [kg]: measured or density x volume: 10 mg (a 60th of CBF's lightest object,
    A2's 0.64 g) to 50 kg (more than one hand lifts).
    friction: the hand-object Coulomb coefficient: 0.001 (below any real pair: PTFE on steel
    is ~0.04, CBF's lowest A0's 0.010; zero could hold nothing) to 2 (beyond any dry skin
    contact, as the object catalogue's limit).
    object_distance [m]: the farthest the object's frame may lie from the palm centre (the
    scene origin): 2 m, out of any hand's reach even for the largest object; farther is a unit
    mistake (millimetres as metres).
    """

    hand_radius: tuple[float, float] = (1e-3, 0.2)
    object_radius: tuple[float, float] = (5e-4, 1.0)
    object_mass: tuple[float, float] = (1e-5, 50.0)
    friction: tuple[float, float] = (1e-3, 2.0)
    object_distance: float = 2.0

    def __post_init__(self):
        for key in ("hand_radius", "object_radius", "object_mass", "friction"):
            lo, hi = getattr(self, key)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"PhysicalBounds.{key} must be 0 < low < high, finite, "
                                 f"got {(lo, hi)}")
        _positive("PhysicalBounds", object_distance=self.object_distance)


BOUNDS = PhysicalBounds()  # the one set every scene is checked against


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """The simulated scene.

    timestep [s]: 1/240, Bullet's default that the paper keeps. gravity [m/s^2]: along +Y of the
    image (camera) frame, the paper's convention. kp [N m/rad], kv [N m s/rad]: the PD joint
    drive holding each hinge at its target. armature [kg m^2]: reflected rotor inertia on every
    hinge; the finger links weigh a few grams, so without it the PD loop at 240 Hz is unstable
    (physics.md: PyBullet's explicit PD needed it too). friction: hand-object Coulomb coefficient
    where the object has no measured one (paper: 0.8). solref (time constant [s], damping ratio):
    contact softness; physics.md measured 3.6 mm palm penetration at MuJoCo's default and 1.5 mm
    at (0.01, 1). condim: 3 (sliding friction) or 4 (plus torsional) or 6 (plus rolling).
    iterations / ls_iterations: the constraint solver's caps. MuJoCo has no restitution
    coefficient (the paper sets 1.0 in Bullet): contacts here are inelastic.
    """

    timestep: float = 1.0 / 240.0
    gravity: tuple[float, float, float] = (0.0, 9.81, 0.0)
    kp: float = 5.0
    kv: float = 0.05
    armature: float = 2e-3
    friction: float = 0.8
    solref: tuple[float, float] = (0.01, 1.0)
    condim: int = 3
    iterations: int = 50
    ls_iterations: int = 20
    integrator: str = "implicitfast"

    def __post_init__(self):
        _positive("PhysicsConfig", timestep=self.timestep, kp=self.kp, kv=self.kv,
                  armature=self.armature, friction=self.friction,
                  iterations=self.iterations, ls_iterations=self.ls_iterations)
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"PhysicsConfig.gravity must be 3 finite numbers, got {self.gravity}")
        if self.condim not in (3, 4, 6):
            raise ValueError(f"PhysicsConfig.condim must be 3, 4 or 6, got {self.condim}")
        if self.integrator not in ("euler", "implicitfast", "implicit"):
            raise ValueError("PhysicsConfig.integrator must be euler, implicitfast or implicit, "
                             f"got {self.integrator!r}")
        if self.solref[0] < 2 * self.timestep:
            raise ValueError(f"PhysicsConfig.solref time constant {self.solref[0]} s is below "
                             f"twice the timestep ({2 * self.timestep:.4g} s): contacts go "
                             "unstable")


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """The stability cost C = C_S + C_R (paper Eqs. 5-6); each term can be switched off.

    Terms of C_S: ``object_translation`` ||p_hat - p_tilde|| [m], ``object_rotation`` the angle
    of q_hat^-1 q_tilde [rad], ``hand_pose`` ||vartheta_hat - vartheta_tilde||_1 / |vartheta|,
    ``hand_translation`` ||t_hat - t_tilde|| [m]. Terms of C_R (means over the T steps):
    ``force`` ||f(t) - M a||^2 / ||M g||^2 with f(t) the resultant force on the object (hand
    contacts plus gravity) and a = 0; ``torque`` ||tau(t) - I alpha||^2 / tau_ref^2 with tau the
    contact torque about the object's centre of mass and alpha = 0; ``contacts`` exp(-m(t)).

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
    torque_length: str | float = "size"
    objective: str = "stability"
    reset_distance: float = 0.1
    reset_angle: float = 0.3 * math.pi

    def __post_init__(self):
        if self.objective not in ("stability", "displacement"):
            raise ValueError("CostConfig.objective must be 'stability' or 'displacement', got "
                             f"{self.objective!r}")
        if self.torque_length != "size":
            _positive("CostConfig", torque_length=self.torque_length)
        _positive("CostConfig", reset_distance=self.reset_distance, reset_angle=self.reset_angle)


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """The iterative sampler (paper "Iterative sampling").

    iterations K, samples N, steps T (paper: 30, 300, 120). init_std_pose [rad] and
    init_std_translation [m]: the initial spread of vartheta and t (the paper's "0.1 pi" and
    "0.05"; it calls them variances, but a variance of 0.1 pi rad^2, a 32-degree deviation, would
    throw the fingers across their whole range, so they are read as standard deviations).
    temperature: weights are exp(-(C - C_min) / (temperature * (median(C) - C_min))), so the
    weighting does not depend on the cost's scale. min_std_*: floors that keep the search
    alive. The first iteration's sample 0 is the estimate itself, so the result never costs
    more than the start. seed: every draw comes from it.
    """

    iterations: int = 30
    samples: int = 300
    steps: int = 120
    dof: int = 20
    init_std_pose: float = 0.1 * math.pi
    init_std_translation: float = 0.05
    min_std_pose: float = 0.005
    min_std_translation: float = 0.001
    temperature: float = 0.5
    sample_root_rotation: bool = True
    seed: int = 0

    def __post_init__(self):
        for key in ("iterations", "samples", "steps"):
            v = getattr(self, key)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"SamplerConfig.{key} must be a positive integer, got {v!r}")
        if self.dof not in (20, 45):
            raise ValueError(f"SamplerConfig.dof must be 20 or 45, got {self.dof}")
        _positive("SamplerConfig", init_std_pose=self.init_std_pose,
                  init_std_translation=self.init_std_translation,
                  min_std_pose=self.min_std_pose, min_std_translation=self.min_std_translation,
                  temperature=self.temperature)

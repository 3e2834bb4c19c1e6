"""Settings of the simulated physics scene (paper Sec. 3.2) and the bounds every scene is checked
against.

Plain dataclasses (Hydra structured configs can wrap them); every field is in SI units and
radians. Defaults follow the paper where it gives a value and ../shared/reference/physics.md
where it measured one; the others are chosen here and say why.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["PhysicsConfig", "PhysicalBounds", "BOUNDS", "LINK_MODES", "positive"]

# How the hand links collide: their ellipsoids, or the convex hulls of mesh segments (paper
# Table 3 "w/o Ellipsoids"; ``link_meshes.py``).
LINK_MODES = ("ellipsoid", "mesh")


def positive(owner: str, **values) -> None:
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
        positive("PhysicalBounds", object_distance=self.object_distance)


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
    contact softness; (0.01, 2) has the stiffness of MuJoCo's default (0.02, 1) and twice its
    damping (overdamped), chosen by agreement of the held verdicts with PyBullet
    (``bench/friction_agreement.py``, RESULTS.md "contact softness", 2026-12-21; 684 rollouts):
    91.8 % against 85.8 % for (0.01, 1), whose stiffer contacts push an object that starts
    inside the hand out at twice PyBullet's speed (median peak 0.32-0.34 against 0.18 m/s) and
    eject objects PyBullet keeps; (0.01, 2) resolves such starts at PyBullet's speed (0.17
    m/s); softer ones, (0.02, 2) or (0.01, 4), agree as often but resolve them slower (0.12-0.13
    m/s) and let the held validation objects move more (3.4-3.6 against 3.3 mm). A held
    validation object rests 0.3-0.5 mm deep in the hand.
    condim: 3 (sliding friction) or 4 (plus torsional) or 6 (plus rolling).
    iterations / ls_iterations: the constraint solver's caps. MuJoCo has no restitution
    coefficient (the paper sets 1.0 in Bullet): contacts here are inelastic. The friction model:
    cone "pyramidal" or "elliptic", impratio (frictional-to-normal impedance ratio; above 1
    makes friction stiffer, so held objects creep less) and noslip_iterations (a post-solve
    that removes slip; 0: off). Defaults elliptic, 10, 0, chosen by agreement of the held
    verdicts with PyBullet, the paper's engine (``bench/friction_agreement.py``, RESULTS.md
    2026-12-21, at solref (0.01, 1); 684 rollouts of validation scenes and synthetic grasps,
    mostly perturbed): 87.6 % against 81.1 % for MuJoCo's own pyramidal, 1, 0, whose
    disagreements were almost all "MuJoCo drops, PyBullet holds". impratio 1 agreed as often,
    but objects both engines held ended farther from PyBullet's; impratio 100 agreed less; 10
    noslip iterations gained no more than noise; at solref (0.01, 2) they rank alike (elliptic
    1 or 10, with or without noslip, within 5 of 684 rollouts; pyramidal 87.3 %). Every
    validation scene keeps its expected verdict.
    """

    timestep: float = 1.0 / 240.0
    gravity: tuple[float, float, float] = (0.0, 9.81, 0.0)
    kp: float = 5.0
    kv: float = 0.05
    armature: float = 2e-3
    friction: float = 0.8
    solref: tuple[float, float] = (0.01, 2.0)
    condim: int = 3
    iterations: int = 50
    ls_iterations: int = 20
    integrator: str = "implicitfast"
    cone: str = "elliptic"
    impratio: float = 10.0
    noslip_iterations: int = 0

    def __post_init__(self):
        positive("PhysicsConfig", timestep=self.timestep, kp=self.kp, kv=self.kv,
                  armature=self.armature, friction=self.friction,
                  iterations=self.iterations, ls_iterations=self.ls_iterations)
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"PhysicsConfig.gravity must be 3 finite numbers, got {self.gravity}")
        if self.condim not in (3, 4, 6):
            raise ValueError(f"PhysicsConfig.condim must be 3, 4 or 6, got {self.condim}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"PhysicsConfig.cone must be 'pyramidal' or 'elliptic', got "
                             f"{self.cone!r}")
        positive("PhysicsConfig", impratio=self.impratio)
        n = self.noslip_iterations
        if not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
            raise ValueError(f"PhysicsConfig.noslip_iterations must be an integer >= 0, got "
                             f"{n!r}")
        if self.integrator not in ("euler", "implicitfast", "implicit"):
            raise ValueError("PhysicsConfig.integrator must be euler, implicitfast or implicit, "
                             f"got {self.integrator!r}")
        if self.solref[0] < 2 * self.timestep:
            raise ValueError(f"PhysicsConfig.solref time constant {self.solref[0]} s is below "
                             f"twice the timestep ({2 * self.timestep:.4g} s): contacts go "
                             "unstable")

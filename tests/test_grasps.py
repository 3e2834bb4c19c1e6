"""Synthetic grasps: deterministic, within limits, barely penetrating, in contact, and their
ground truth phi reproduces the object ellipsoid through S(beta, theta, phi)."""

import pytest
import torch

from hoe_train.data.grasps import GraspConfig, max_penetration_depth, sample_grasps
from hoe_train.geometry import ellipsoid_matrix, sphere_directions
from hoe_train.hand import HandModel, joint_limits

SIZES = torch.tensor([[0.05, 0.05, 0.05], [0.066, 0.066, 0.066], [0.03, 0.058, 0.245],
                      [0.152, 0.152, 0.02], [0.049, 0.049, 0.077], [0.023, 0.023, 0.075]] * 4,
                     dtype=torch.float64)


@pytest.fixture(scope="module")
def grasps():
    return sample_grasps(SIZES, generator=torch.Generator().manual_seed(0))


def test_deterministic_for_a_seed(grasps):
    again = sample_grasps(SIZES, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again.vartheta, grasps.vartheta, rtol=0, atol=0)
    other = sample_grasps(SIZES, generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(other.vartheta, grasps.vartheta)


def test_limits_penetration_and_contact(grasps):
    lo, hi = joint_limits(20, dtype=torch.float64)
    assert (grasps.vartheta[:, 3:] >= lo[3:]).all() and (grasps.vartheta[:, 3:] <= hi[3:]).all()
    assert (grasps.vartheta[:, :3] == 0).all()  # palm frame: no root rotation
    assert grasps.penetration.max() <= GraspConfig().max_penetration
    # recompute the depth independently, and check that fingers do reach the object
    state = HandModel()(grasps.beta, grasps.theta)
    u = sphere_directions(200, dtype=torch.float64)
    pts = (state.centres[:, 1:, None] + (u * state.radii[:, 1:, None])
           @ state.rotations[:, 1:].transpose(-1, -2))
    obj = (grasps.object_centre, grasps.object_radii, grasps.object_rotation)
    depth = max_penetration_depth(pts.reshape(len(SIZES), -1, 3), *obj)
    assert depth.max() < GraspConfig().max_penetration + 1e-3
    grown = (obj[0], obj[1] + 0.002, obj[2])  # within 2 mm of the surface counts as touching
    touching = torch.stack([max_penetration_depth(pts[:, k], *grown) > 0
                            for k in (3, 6, 9, 12, 15, 2, 5, 8, 11)], -1)  # finger segments
    assert (touching.sum(-1) >= 2).float().mean() > 0.8


def test_phi_reproduces_the_object_ellipsoid(grasps):
    s = HandModel()(grasps.beta, grasps.theta, grasps.phi)
    torch.testing.assert_close(s.centres[:, 0], grasps.object_centre)
    torch.testing.assert_close(ellipsoid_matrix(s.radii[:, 0], s.rotations[:, 0]),
                               ellipsoid_matrix(grasps.object_radii, grasps.object_rotation))


def test_bad_sizes_and_exhausted_rounds():
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match=r"object_sizes must be \(N, 3\)"):
        sample_grasps(torch.zeros(2, 3), generator=gen)
    with pytest.raises(RuntimeError, match="still exceed max_penetration"):
        sample_grasps(SIZES[:4], generator=gen,
                      config=GraspConfig(max_penetration=-1.0, max_rounds=2))


def test_retries_keep_each_samples_object_and_pass(monkeypatch):
    """Rejected samples are redrawn as several candidates each; the one kept is a passing
    candidate of the same sample (its own object), and the wide retry rounds need fewer rounds
    than one candidate each."""
    from hoe_train.data import grasps as grasps_mod

    sizes = torch.linspace(0.03, 0.09, 48, dtype=torch.float64)[:, None].repeat(1, 3)
    sizes[:, 2] *= 1.5  # distinct objects per row
    cfg = GraspConfig(max_penetration=0.002)  # strict: many retries
    rounds = {}

    def run(config, key):
        original = grasps_mod._one_round
        rounds[key] = []

        def counted(n, *a, **kw):
            rounds[key].append(n)
            return original(n, *a, **kw)

        monkeypatch.setattr(grasps_mod, "_one_round", counted)
        out = sample_grasps(sizes, generator=torch.Generator().manual_seed(3), config=config)
        monkeypatch.setattr(grasps_mod, "_one_round", original)
        return out

    g = run(cfg, "wide")
    torch.testing.assert_close(g.object_radii, sizes / 2, rtol=0, atol=0)
    assert g.penetration.max() <= 0.002
    s = HandModel()(g.beta, g.theta, g.phi)  # each row's phi still describes its own object
    torch.testing.assert_close(ellipsoid_matrix(s.radii[:, 0], s.rotations[:, 0]),
                               ellipsoid_matrix(g.object_radii, g.object_rotation))
    run(GraspConfig(max_penetration=0.002, retry_candidates=1), "narrow")
    # the same first round (same draws); then several candidates per rejected sample
    assert rounds["wide"][0] == rounds["narrow"][0] == len(sizes)
    assert rounds["wide"][1] >= 2 * rounds["narrow"][1] > 0
    assert len(rounds["wide"]) < len(rounds["narrow"])
    with pytest.raises(ValueError, match="retry_share"):
        GraspConfig(retry_share=0.0)

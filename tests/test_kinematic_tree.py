"""The kinematic tree, its URDF and pytorch-kinematics chain, and the Euler forms vartheta."""

import math
import xml.etree.ElementTree as ET

import pytest
import torch

from hoe_train.hand import (
    HandChain,
    HandModel,
    clamp_vartheta,
    hand_tree,
    hand_urdf,
    hinges,
    joint_limits,
    theta_to_vartheta,
    vartheta_to_theta,
)
from hoe_train.hand.dof import vartheta_dim
from hoe_train.hand.topology import LINK_NAMES, MCP_LINKS


def _in_limits(gen, batch, dof, root=1.0):
    lo, hi = joint_limits(dof, dtype=torch.float64)
    v = lo + (hi - lo) * torch.rand(batch, 3 + dof, generator=gen, dtype=torch.float64)
    v[:, :3] = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) - 0.5) * 2 * root
    return v


def _wide(gen, batch):
    """45-DoF poses well inside the Euler range (|middle angle| < pi/2)."""
    return (torch.rand(batch, 48, generator=gen, dtype=torch.float64) - 0.5) * 2.8


def test_dof_layouts():
    assert vartheta_dim(20) == 23 and vartheta_dim(45) == 48  # the paper's |vartheta|
    h20 = hinges(20)
    assert len(h20) == 20
    assert sum(h.axis == 1 for h in h20) == 15  # flexion on all 15 joints
    assert sorted(h.link for h in h20 if h.axis == 2) == sorted(MCP_LINKS)  # spread on 5
    assert len(hinges(45)) == 45
    with pytest.raises(ValueError, match="dof must be 20"):
        hinges(21)


@pytest.mark.parametrize("dof", [20, 45])
def test_vartheta_theta_round_trip(gen, dof):
    v = _in_limits(gen, 64, dof) if dof == 20 else _wide(gen, 64)
    theta = vartheta_to_theta(v, dof)
    assert theta.shape == (64, 16, 3)
    torch.testing.assert_close(theta_to_vartheta(theta, dof, clamp=False), v)


def test_twenty_dof_limits_hold(gen):
    theta = 1.5 * torch.randn(256, 16, 3, generator=gen, dtype=torch.float64)
    v = theta_to_vartheta(theta, 20)
    lo, hi = joint_limits(20, dtype=torch.float64)
    assert (v >= lo).all() and (v <= hi).all()
    assert ((v == lo) | (v == hi)).any()  # the random poses did need clipping
    # a pose inside the limits is left as it is, and one outside comes back to the boundary
    inside = _in_limits(gen, 8, 20)
    torch.testing.assert_close(clamp_vartheta(inside, 20), inside)
    outside = inside.clone()
    outside[:, 3] = hi[3] + 0.5
    assert (clamp_vartheta(outside, 20)[:, 3] == hi[3]).all()
    # anatomical limits: flexion mostly forward, spread symmetric and small
    for h in hinges(20):
        assert h.lower < h.upper
        if h.axis == 1:
            assert h.upper > 0.9 and h.lower > -0.7, h.name
        else:
            assert h.upper <= 0.8 and h.lower >= -0.6, h.name


def test_theta_to_vartheta_projects_twenty_dof(gen):
    """A 20-DoF pose survives theta -> vartheta; an added twist is dropped."""
    v = _in_limits(gen, 16, 20)
    theta = vartheta_to_theta(v, 20)
    torch.testing.assert_close(theta_to_vartheta(theta, 20), v)
    twisted = vartheta_to_theta(v, 20)
    twisted[:, 2, 0] += 0.2  # a twist of the index PIP: not a 20-DoF motion
    back = vartheta_to_theta(theta_to_vartheta(twisted, 20), 20)
    assert (back - twisted).abs().max() > 0.05


def test_bad_vartheta_is_named():
    with pytest.raises(ValueError, match=r"vartheta must have shape \(B, 23\)"):
        vartheta_to_theta(torch.zeros(2, 48), 20)


def test_urdf_structure():
    urdf = hand_urdf(dof=20)
    root = ET.fromstring(urdf)
    links = {el.get("name"): el for el in root.findall("link")}
    for name in LINK_NAMES:
        el = links[name]
        assert el.find("inertial/mass") is not None and float(el.find("inertial/mass").get(
            "value")) > 0
        assert el.find("collision/geometry/mesh").get("scale")
    joints = root.findall("joint")
    kinds = [j.get("type") for j in joints]
    assert kinds.count("prismatic") == 3 and kinds.count("revolute") == 23
    assert kinds.count("fixed") == 6  # the wrist and five tips
    for j in joints:
        if j.get("type") == "revolute":
            lim = j.find("limit")
            assert float(lim.get("lower")) < float(lim.get("upper"))
    assert len([j for j in ET.fromstring(hand_urdf(dof=45)).findall("joint")
                if j.get("type") == "revolute"]) == 48


def test_personalised_tree_scales_with_beta():
    beta = torch.zeros(16, 3, dtype=torch.float64)
    beta[4, 0] = math.log(1.2)  # middle proximal segment 20 % longer
    t0, t1 = hand_tree(), hand_tree(beta)
    assert t1.links[5].joint_xyz[0] == pytest.approx(1.2 * t0.links[5].joint_xyz[0])
    assert t1.links[4].mass == pytest.approx(1.2 * t0.links[4].mass)
    with pytest.raises(ValueError, match=r"beta must have shape \(16, 3\)"):
        hand_tree(torch.zeros(2, 16, 3))


@pytest.mark.parametrize("dof", [20, 45])
def test_pytorch_kinematics_chain_matches_hand_model(gen, dof):
    beta = 0.15 * torch.randn(16, 3, generator=gen, dtype=torch.float64)
    v = _in_limits(gen, 32, dof) if dof == 20 else _wide(gen, 32)
    t = 0.05 * torch.randn(32, 3, generator=gen, dtype=torch.float64)
    chain = HandChain(beta, dof=dof, dtype=torch.float64)
    assert len(chain.joint_names) == 3 + vartheta_dim(dof)
    pose = chain(v, t)
    ref = HandModel()(beta.expand(32, -1, -1), vartheta_to_theta(v, dof), translation=t)
    # pytorch-kinematics parses URDF origins in float32, hence the 1e-6 m tolerance
    torch.testing.assert_close(pose.centres, ref.centres[:, 1:], atol=1e-6, rtol=0)
    torch.testing.assert_close(pose.joints, ref.joints, atol=1e-6, rtol=0)
    torch.testing.assert_close(pose.rotations, ref.rotations[:, 1:], atol=1e-6, rtol=0)
    torch.testing.assert_close(pose.radii, ref.radii[0, 1:])

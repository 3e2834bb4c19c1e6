import math

import pytest
import torch

from hoe_train.geometry import ellipsoid_volume
from hoe_train.hand import HandModel, vartheta_to_theta
from hoe_train.hand.mesh import SMOOTHING_PAIRS, hand_mesh, object_mesh


@pytest.fixture(scope="module")
def grasp():
    model = HandModel()
    v = torch.zeros(1, 23, dtype=torch.float64)
    v[0, 3:] = torch.tensor([0.6, 0.1, 1.4, 1.0, 0.7, 0.0, 1.5, 1.1, 0.8, -0.1, 1.3, 0.9, 0.7,
                             -0.05, 1.4, 1.0, 0.4, 0.3, 0.6, 0.8], dtype=torch.float64)
    phi = torch.zeros(1, 9, dtype=torch.float64)
    phi[0, :3] = math.log(0.5)
    beta = torch.zeros(1, 16, 3, dtype=torch.float64)
    return model(beta, vartheta_to_theta(v, 20), phi)


@pytest.mark.parametrize("method", ["manifold", "marching_cubes"])
def test_hand_mesh_watertight_and_plausible(grasp, method):
    mesh = hand_mesh(grasp, method=method)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    total = ellipsoid_volume(grasp.radii[0, 1:]).sum().item()
    # the union is at most the sum of the links and, with thin joints, not far below it
    assert 0.85 * total < mesh.volume < 1.001 * total
    # An adult hand is about 400 cm3; ellipsoids inscribed in its segments' boxes (the paper's
    # conversion) hold about half of that.
    assert 1.5e-4 < mesh.volume < 3e-4


def test_smoothing_fills_flexed_joints(grasp):
    plain = hand_mesh(grasp)
    smooth = hand_mesh(grasp, smooth=True)
    assert smooth.is_watertight
    assert smooth.volume > plain.volume * 1.01
    assert len(SMOOTHING_PAIRS) == 10


def test_object_mesh_and_bad_index(grasp):
    obj = object_mesh(grasp, segments=96)
    assert obj.is_watertight
    assert obj.volume == pytest.approx(ellipsoid_volume(grasp.radii[0, 0]).item(), rel=0.01)
    with pytest.raises(ValueError, match="index 3 is outside"):
        hand_mesh(grasp, 3)

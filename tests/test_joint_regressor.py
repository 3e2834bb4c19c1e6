import pytest
import torch

from hoe_train.geometry import ellipsoid_implicit
from hoe_train.hand import HandModel
from hoe_train.models import (
    JointRegressor,
    fit_joint_regressor,
    load_joint_regressor,
    sample_hand_params,
    save_joint_regressor,
    surface_points,
)
from hoe_train.models.joint_regressor import FORMAT


@pytest.fixture(scope="module")
def fitted():
    return fit_joint_regressor()


def _randomised(n_dirs=8, hidden=16, seed=0):
    """An untrained regressor with every parameter and buffer non-zero."""
    torch.manual_seed(seed)
    model = JointRegressor(n_dirs=n_dirs, hidden=hidden)
    with torch.no_grad():
        for t in (*model.parameters(), *model.buffers(recurse=False)):
            t.normal_(std=0.05)
    return model.eval()


def test_surface_points_lie_on_the_ellipsoids(gen):
    model = HandModel()
    beta, theta = sample_hand_params(8, gen)
    beta, theta = beta.double(), theta.double()
    state = model(beta, theta)
    n = 24
    pts = surface_points(state, n)
    assert pts.shape == (8, 16 * n, 3) and pts.dtype == torch.float64
    torch.testing.assert_close(surface_points(state.hand, n), pts, rtol=0, atol=0)
    hand = state.hand
    e = ellipsoid_implicit(pts.view(8, 16, n, 3), hand.centres[:, :, None],
                           hand.radii[:, :, None], hand.rotations[:, :, None])
    assert e.abs().max() < 1e-10
    # each link's samples are centred on it (the Fibonacci set is near-balanced)
    centroid = pts.view(8, 16, n, 3).mean(2)
    assert (centroid - hand.centres).norm(dim=-1).max() < 2e-3
    with pytest.raises(ValueError):
        surface_points(state._replace(centres=state.centres[:, :3]), n)


def test_regressor_shapes_state_dict_and_gradients(gen):
    model = _randomised()
    keys = set(model.state_dict())
    assert keys == {"linear_weight", "linear_bias", "mlp.0.weight", "mlp.0.bias",
                    "mlp.2.weight", "mlp.2.bias"}
    assert not torch.any(JointRegressor(n_dirs=8, hidden=16)(*sample_hand_params(2, gen)))
    beta, theta = sample_hand_params(3, gen)
    beta.requires_grad_(True)
    theta.requires_grad_(True)
    joints = model(beta, theta)
    assert joints.shape == (3, 21, 3) and joints.dtype == torch.float32
    joints.square().sum().backward()
    assert beta.grad.abs().sum() > 0 and theta.grad.abs().sum() > 0


@pytest.mark.slow
def test_fit_reaches_3mm_on_held_out_poses(fitted):
    model, metrics = fitted
    assert metrics["val_mpjpe_m"] < 3e-3
    # fresh poses from another stream, and out of the training distribution: the 45-DoF form
    # and three times the shape spread (the linear part is exact for any ellipsoids)
    gen = torch.Generator().manual_seed(99)
    for dof, beta_std in ((20, 0.1), (45, 0.3)):
        beta, theta = sample_hand_params(512, gen, dof=dof, beta_std=beta_std)
        with torch.no_grad():
            err = (model(beta, theta) - model.hand_model(beta, theta).joints).norm(dim=-1)
        assert err.mean() < 3e-3, (dof, beta_std, err.mean())


def test_fit_is_deterministic():
    kw = {"steps": 4, "batch": 16, "n_train": 256, "n_linear": 256, "n_val": 64, "eval_every": 1,
          "n_dirs": 6, "hidden": 8, "seed": 3}
    threads = torch.get_num_threads()
    (a, ma), (b, mb) = fit_joint_regressor(**kw), fit_joint_regressor(**kw)
    assert torch.get_num_threads() == threads  # the fit's thread setting is restored
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert ma["val_mpjpe_m"] == mb["val_mpjpe_m"]


def test_save_load_round_trip(tmp_path, gen):
    model = _randomised()
    path = save_joint_regressor(model, tmp_path / "sub" / "j.pt")
    assert path.is_file() and [p.name for p in path.parent.iterdir()] == ["j.pt"]
    loaded = load_joint_regressor(path)
    assert (loaded.n_dirs, loaded.hidden) == (8, 16) and not loaded.training
    beta, theta = sample_hand_params(4, gen)
    with torch.no_grad():
        assert torch.equal(loaded(beta, theta), model(beta, theta))


def test_load_rejects_bad_files(tmp_path):
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00not a checkpoint")
    with pytest.raises(ValueError, match="corrupt.pt"):
        load_joint_regressor(corrupt)

    model = _randomised()
    good = {"format": FORMAT, "n_dirs": 8, "hidden": 16, "state_dict": model.state_dict()}
    cases = {
        "format": {**good, "format": "something/else"},
        "hidden": {**good, "hidden": "16"},
        "state_dict": {**good, "hidden": 32},
    }
    for key, payload in cases.items():
        path = tmp_path / f"bad_{key}.pt"
        torch.save(payload, path)
        with pytest.raises(ValueError, match=f"bad_{key}.pt") as err:
            load_joint_regressor(path)
        assert repr(key) in str(err.value), key
    with pytest.raises(FileNotFoundError):
        load_joint_regressor(tmp_path / "missing.pt")

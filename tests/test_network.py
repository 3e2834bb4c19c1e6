import copy

import pytest
import torch
import torchvision

from hoe_train.models import IMAGENET_MEAN, IMAGENET_STD, OUTPUT_KEYS, HOENet, NetConfig, normalise

PARAM_KEYS = ("beta", "theta", "phi")


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return HOENet()


def _images(batch=2, size=256, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, size, size, generator=gen)


def test_output_shapes_and_keys(net):
    with torch.no_grad():
        out = net.eval()(_images())
    assert set(out) == set(OUTPUT_KEYS)
    shapes = {
        "heatmaps": (2, 22, 64, 64),
        "zmaps": (2, 22, 64, 64),
        "hand_mask": (2, 1, 64, 64),
        "object_mask": (2, 1, 64, 64),
        "beta": (2, 16, 3),
        "theta": (2, 16, 3),
        "phi": (2, 9),
    }
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
        assert out[key].dtype == torch.float32 and torch.isfinite(out[key]).all(), key


def test_initial_parameters_are_the_template(net):
    for mode in (net.eval, net.train):
        mode()
        with torch.no_grad():
            out = net(_images(seed=1))
        for key in PARAM_KEYS:
            assert torch.equal(out[key], torch.zeros_like(out[key])), key
    net.eval()


def test_heatmap_size_resamples():
    net = HOENet(NetConfig(heatmap_size=32, decoder_channels=(32, 16, 8), head_hidden=16)).eval()
    with torch.no_grad():
        out = net(_images(batch=1, size=128))
    assert out["heatmaps"].shape == (1, 22, 32, 32) and out["object_mask"].shape == (1, 1, 32, 32)


def test_pretrained_round_trip(tmp_path):
    torch.manual_seed(7)
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)  # with the fc.* keys, which are ignored
    net = HOENet(NetConfig(pretrained=str(path)))
    assert torch.equal(net.encoder.conv1.weight, ref.conv1.weight)
    assert torch.equal(net.encoder.layer4[1].conv2.weight, ref.layer4[1].conv2.weight)
    assert torch.equal(net.encoder.bn1.running_var, ref.bn1.running_var)


def test_pretrained_bad_files(tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a torch file")
    with pytest.raises(ValueError, match="garbage.pth"):
        HOENet(NetConfig(pretrained=str(garbage)))

    state = torchvision.models.resnet18(weights=None).state_dict()
    del state["layer2.0.conv1.weight"]
    state["extra.weight"] = torch.zeros(1)
    partial = tmp_path / "partial.pth"
    torch.save(state, partial)
    with pytest.raises(ValueError, match="partial.pth") as err:
        HOENet(NetConfig(pretrained=str(partial)))
    assert "layer2.0.conv1.weight" in str(err.value) and "extra.weight" in str(err.value)

    resnet34 = tmp_path / "resnet34.pth"
    torch.save(torchvision.models.resnet34(weights=None).state_dict(), resnet34)
    with pytest.raises(ValueError, match="resnet34.pth"):
        HOENet(NetConfig(pretrained=str(resnet34)))

    with pytest.raises(FileNotFoundError, match="missing.pth"):
        HOENet(NetConfig(pretrained=str(tmp_path / "missing.pth")))


def test_gradients_reach_the_encoder_from_every_head(net):
    net = copy.deepcopy(net).train()
    images = _images(seed=2, size=128)  # smaller than nominal to keep the test quick
    out = net(images)
    # At initialisation the zero last layer blocks the parameter heads' gradients (by design):
    # the encoder gets none from them, only that layer itself does.
    params = sum(out[key].sum() for key in PARAM_KEYS)
    grads = torch.autograd.grad(params, [*net.encoder.parameters(), net.param_mlp[-1].weight],
                                allow_unused=True)
    assert all(g is None or not g.any() for g in grads[:-1]) and grads[-1].any()
    # Once the last layer is non-zero (after a first optimiser step), every head reaches it.
    with torch.no_grad():
        torch.nn.init.normal_(net.param_mlp[-1].weight, std=1e-2)
    out = net(images)
    for key in OUTPUT_KEYS:
        grads = torch.autograd.grad(out[key].sum(), [net.encoder.conv1.weight,
                                                     net.encoder.layer4[1].conv2.weight],
                                    retain_graph=True)
        assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads), key


def test_channels_last_matches_contiguous(net):
    images = _images(seed=3)
    ref_net = copy.deepcopy(net).eval()
    cl_net = copy.deepcopy(net).eval().to(memory_format=torch.channels_last)
    with torch.no_grad():
        ref = ref_net(images)
        out = cl_net(images.contiguous(memory_format=torch.channels_last))
    for key in OUTPUT_KEYS:
        torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-4, msg=key)


def test_cpu_autocast_bf16(net):
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = copy.deepcopy(net).eval()(_images(batch=1, size=128))
    assert out["heatmaps"].shape == (1, 22, 64, 64)
    for key in OUTPUT_KEYS:
        assert torch.isfinite(out[key].float()).all(), key


@pytest.mark.cuda
def test_cuda_channels_last_autocast(net):
    model = copy.deepcopy(net).cuda().to(memory_format=torch.channels_last).train()
    images = _images().cuda().contiguous(memory_format=torch.channels_last)
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = model(images)
        loss = sum(out[k].float().square().mean() for k in OUTPUT_KEYS)
    loss.backward()
    assert model.encoder.conv1.weight.grad is not None
    for key in OUTPUT_KEYS:
        assert torch.isfinite(out[key].float()).all(), key


def test_normalise():
    gen = torch.Generator().manual_seed(4)
    hwc = torch.randint(0, 256, (2, 8, 8, 3), generator=gen, dtype=torch.uint8)
    chw = hwc.permute(0, 3, 1, 2).float() / 255.0
    a, b = normalise(hwc), normalise(chw)
    assert a.shape == (2, 3, 8, 8) and a.dtype == torch.float32 and a.is_contiguous()
    torch.testing.assert_close(a, b)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    torch.testing.assert_close(a, (chw - mean) / std)
    assert normalise(chw[0]).shape == (3, 8, 8)
    with pytest.raises(ValueError):
        normalise(torch.zeros(2, 4, 8, 8))

"""Observation encoders: shapes, spatial-softmax geometry, GroupNorm, gradient flow, input checks."""

import pytest
import torch
from torch import nn

from torchrl_frmd.encoders import ImageEncoder, ObservationEncoder, ResNet18GN, SpatialSoftmax, StateEncoder


def _tiny_resnet(**kw):
    return ResNet18GN(out_dim=kw.pop("out_dim", 16), base_width=8, num_keypoints=4, **kw)


# -- SpatialSoftmax ---------------------------------------------------------------------------------
def test_spatial_softmax_recovers_peak_coordinates():
    h, w = 5, 9
    pool = SpatialSoftmax(2, num_keypoints=None)
    maps = torch.full((1, 2, h, w), -1e4)
    maps[0, 0, 0, w - 1] = 0.0  # top-right
    maps[0, 1, 3, 2] = 0.0  # row 3, column 2
    out = pool(maps)[0]
    expected = torch.tensor([1.0, -1.0, -1 + 2 * 2 / (w - 1), -1 + 2 * 3 / (h - 1)])
    torch.testing.assert_close(out, expected)


def test_spatial_softmax_uniform_map_is_centre_and_range():
    pool = SpatialSoftmax(3, num_keypoints=None)
    torch.testing.assert_close(pool(torch.zeros(2, 3, 4, 6)), torch.zeros(2, 6), atol=1e-6, rtol=0)
    out = SpatialSoftmax(8, num_keypoints=5)(10 * torch.randn(4, 8, 7, 3))
    assert out.shape == (4, 10) and out.abs().max() <= 1.0


# -- ResNet18GN -------------------------------------------------------------------------------------
@pytest.mark.parametrize("size", [64, 96])
def test_resnet_shapes_at_64_and_96_px(size):
    net = _tiny_resnet()
    assert net(torch.rand(2, 3, size, size)).shape == (2, 16)


def test_resnet_full_width_has_groupnorm_no_batchnorm():
    net = ResNet18GN()  # the paper's encoder: 64..512 channels, 128-d output
    kinds = {type(m) for m in net.modules()}
    assert nn.GroupNorm in kinds and not any(issubclass(k, nn.modules.batchnorm._BatchNorm) for k in kinds)
    assert isinstance(net.pool, SpatialSoftmax)
    assert net(torch.rand(1, 3, 64, 64)).shape == (1, 128)
    n_params = sum(p.numel() for p in net.parameters())
    assert 11.0e6 < n_params < 11.4e6, n_params  # ResNet-18 conv trunk is 11.2 M


def test_resnet_batch_independent_and_grads_reach_every_parameter():
    net = _tiny_resnet()
    x = torch.rand(3, 3, 64, 64)
    out = net(x)
    # GroupNorm normalises per sample: a sample's features do not depend on the rest of the batch
    torch.testing.assert_close(net(x[:1]), out[:1], atol=1e-5, rtol=1e-5)
    out.pow(2).sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_resnet_rejects_wrong_rank():
    with pytest.raises(ValueError, match="expects"):
        _tiny_resnet()(torch.rand(3, 64, 64))


# -- ImageEncoder -----------------------------------------------------------------------------------
def test_image_encoder_scales_uint8_and_keeps_frames_apart():
    enc = ImageEncoder((3, 64, 64), out_dim=8, base_width=8, num_keypoints=4)
    pix = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    out = enc(pix)
    assert out.shape == (2, 3, 8)
    torch.testing.assert_close(enc(pix.float() / 255), out)  # uint8 is scaled to [0, 1] inside
    changed = pix.clone()
    changed[:, 0] = 255 - changed[:, 0]  # alter frame 0 only
    out2 = enc(changed)
    assert not torch.allclose(out2[:, 0], out[:, 0]) and torch.allclose(out2[:, 1:], out[:, 1:])


def test_image_encoder_two_cameras():
    enc = ImageEncoder((3, 64, 64), num_cameras=2, out_dim=8, base_width=8, num_keypoints=4)
    pix = torch.randint(0, 256, (2, 3, 2, 3, 64, 64), dtype=torch.uint8)
    out = enc(pix)
    assert out.shape == (2, 3, 16)
    second = enc.backbones[1](pix[:, :, 1].reshape(6, 3, 64, 64) / 255.).reshape(2, 3, 8)
    torch.testing.assert_close(out[..., 8:], second)
    with pytest.raises(ValueError, match="pixels must be"):
        enc(pix[:, :, 0])  # one camera given, two expected


# -- StateEncoder / ObservationEncoder ----------------------------------------------------------------
def test_state_encoder_variants():
    x = torch.randn(4, 3, 5)
    assert StateEncoder(5, 7, hidden=16)(x).shape == (4, 3, 7)
    assert isinstance(StateEncoder(5, 7, mlp=False).net, nn.Linear)
    with pytest.raises(ValueError, match="features"):
        StateEncoder(6, mlp=False)(x)


def test_observation_encoder_fusion_and_errors():
    enc = ObservationEncoder(5, (3, 64, 64), out_dim=12, image_feature_dim=8, base_width=8, num_keypoints=4)
    obs, pix = torch.randn(2, 3, 5), torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    out = enc(obs, pix)
    assert out.shape == (2, 3, 12) and enc.uses_state and enc.uses_pixels
    out.sum().backward()
    assert all(p.grad is not None for p in enc.image.parameters())
    with pytest.raises(ValueError, match="pixels=None"):
        enc(obs, None)
    with pytest.raises(ValueError, match="needs a state"):
        ObservationEncoder()
    state_only = ObservationEncoder(5)
    assert state_only.out_dim == 5 and torch.equal(state_only(obs), obs)  # MPD's pass-through

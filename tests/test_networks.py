"""MPDDenoiser: shapes, ProDMP validity, sigma broadcasting, gradient routing, config round trip, optim groups."""

import json

import pytest
import torch
from torch import nn

from torchrl_frmd.networks import BACKBONE_PRESETS, MPDDenoiser, as_batch_sigma

S, D, H, M = 5, 3, 12, 3


def _net(backbone="transformer", **kw):
    size = dict(n_layers=2, d_model=32, n_heads=2) if backbone != "mlp" else dict(n_layers=1, d_model=16)
    return MPDDenoiser(S, D, dt=0.0125, backbone=backbone, **{**size, **kw})


def _inputs(b=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, H, D, generator=g)
    obs = torch.randn(b, M, S, generator=g)
    y0, dy0 = torch.rand(b, D, generator=g) * 2 - 1, torch.randn(b, D, generator=g) * 20
    return x, obs, y0, dy0


@pytest.mark.parametrize("backbone", ["transformer", "transformer_light", "mlp", "encoder", "encoder_pool"])
def test_shapes_and_output_is_a_prodmp_trajectory(backbone):
    net = _net(backbone).eval()
    x, obs, y0, dy0 = _inputs()
    for sigma in (0.05, 1.0, 10.0):
        traj, params = net(10 * x, torch.full((5,), sigma), obs, y0, dy0)
        assert traj.shape == (5, H, D) and params.shape == (5, D, 13)
        torch.testing.assert_close(traj, net.decoder(params, y0, dy0))
        # the boundary conditions hold whatever sigma and input (c_skip = 0: no noise leaks through)
        p0, v0 = net.decoder.decode_at(torch.zeros(1), params, y0, dy0)
        torch.testing.assert_close(p0[:, 0], y0, atol=1e-5, rtol=0)
        torch.testing.assert_close(v0[:, 0], dy0, atol=1e-3, rtol=1e-5)


def test_light_preset_and_alias():
    net = MPDDenoiser(S, D, dt=0.1, backbone="light")
    cfg = net.config
    assert cfg["backbone"] == "transformer_light"
    assert (cfg["n_layers"], cfg["d_model"]) == (BACKBONE_PRESETS["transformer_light"]["n_layers"], 128)
    with pytest.raises(ValueError, match="backbone"):
        MPDDenoiser(S, D, dt=0.1, backbone="unet")


def test_encoder_backbone_attends_everywhere_and_reads_out_the_sigma_token():
    torch.manual_seed(0)
    net = _net("encoder", dropout_attn=0.0).eval()
    enc = net.backbone
    assert isinstance(enc.layers, nn.TransformerEncoder) and enc.readout == "sigma"
    memory, actions = torch.randn(5, 2 + M, 32), torch.randn(5, H, 32, requires_grad=True)
    out = enc(actions, memory)
    # full attention: the sigma token's output has a gradient from every action token, the first and the last
    (grad,) = torch.autograd.grad(out.sum(), actions)
    assert bool((grad.abs().sum(dim=(0, 2)) > 0).all())
    # the read-out is token 0 of the full sequence (the sigma token), not the last token or the mean
    with torch.no_grad():
        full = enc.layers(torch.cat([enc.memory_mlp(memory), actions], dim=1))
        torch.testing.assert_close(out, full[:, 0])
        pool = _net("encoder_pool", dropout_attn=0.0).eval()
        pool.load_state_dict(net.state_dict())
        torch.testing.assert_close(pool.backbone(actions, memory), full.mean(dim=1))
    assert net.config["backbone"] == "encoder" and MPDDenoiser.from_config(net.config).backbone.readout == "sigma"


def test_paper_size_parameter_count():
    # docs/prodmp.md §Denoiser tokens: ~7.41 M parameters for S = 20, D = 7, N = 12 (ours adds the init token)
    n = sum(p.numel() for p in MPDDenoiser(20, 7, dt=0.1).parameters())
    assert 7.38e6 < n < 7.45e6, n


def test_defaults_are_the_papers():
    cfg = MPDDenoiser(S, D, dt=0.1).config
    assert (cfg["n_layers"], cfg["n_heads"], cfg["d_model"], cfg["dropout_attn"]) == (6, 4, 256, 0.3)
    assert cfg["auto_scale_basis"] and cfg["num_basis"] == 12 and cfg["relative_goal"]


@pytest.mark.parametrize("b", [5, 1])
def test_sigma_shapes_are_equivalent(b):
    net = _net().eval()
    x, obs, y0, dy0 = _inputs(b)
    ref, _ = net(x, torch.full((b, 1, 1), 0.7), obs, y0, dy0)
    for sigma in (0.7, torch.tensor(0.7), torch.full((b,), 0.7), torch.full((b, 1), 0.7)):
        torch.testing.assert_close(net(x, sigma, obs, y0, dy0)[0], ref)


def test_per_sample_sigma_is_not_broadcast_against_dof():
    # B = 5, D = 3: a (B,) sigma mistakenly broadcast against the last dim would fail or mix samples
    net = _net().eval()
    x, obs, y0, dy0 = _inputs(5)
    sig = torch.tensor([0.05, 0.3, 1.0, 3.0, 10.0])
    out, _ = net(x, sig, obs, y0, dy0)
    for i in range(5):
        one, _ = net(x[i:i + 1], sig[i:i + 1], obs[i:i + 1], y0[i:i + 1], dy0[i:i + 1])
        torch.testing.assert_close(out[i:i + 1], one, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="sigma"):
        as_batch_sigma(torch.ones(D), 5, x)


def test_network_sees_noise_level_observation_and_init_conditions():
    net = _net().eval()
    x, obs, y0, dy0 = _inputs()
    _, p = net(x, 1.0, obs, y0, dy0)
    assert not torch.allclose(net(x, 2.0, obs, y0, dy0)[1], p)
    assert not torch.allclose(net(x, 1.0, obs + 1, y0, dy0)[1], p)
    # docs/calibration.md §Trap 5: the *parameters* (not only the decoder) depend on y0 and dy0
    assert not torch.allclose(net(x, 1.0, obs, y0 + 0.5, dy0)[1], p)
    assert not torch.allclose(net(x, 1.0, obs, y0, dy0 + 10)[1], p)
    # causal readout: the last token has seen the first noisy action
    x2 = x.clone()
    x2[:, 0] += 1
    assert not torch.allclose(net(x2, 1.0, obs, y0, dy0)[1], p)


@pytest.mark.parametrize("backbone", ["transformer", "encoder"])
def test_without_the_init_token_the_network_is_blind_to_the_previous_action(backbone):
    """init_token=False: the parameters depend on the observation and the noisy chunk, not on (y0, dy0); the
    decoded chunk still meets y(0) = y0 (the boundary terms); a relative goal is refused (Trap 5)."""
    net = _net(backbone, init_token=False, relative_goal=False).eval()
    x, obs, y0, dy0 = _inputs()
    _, p = net(x, 1.0, obs, y0, dy0)
    torch.testing.assert_close(net(x, 1.0, obs, y0 + 0.5, dy0 - 10)[1], p, atol=0, rtol=0)
    assert not torch.allclose(net(x, 1.0, obs + 1, y0, dy0)[1], p)
    pos, _ = net.decoder.decode_at(torch.zeros(1), p, y0, dy0)
    torch.testing.assert_close(pos[:, 0], y0, atol=1e-5, rtol=0)
    assert not torch.allclose(net.decoder(p, y0 + 0.5, dy0), net.decoder(p, y0, dy0))  # the chunk starts at y0
    assert MPDDenoiser.from_config(net.config).init_token is False
    with pytest.raises(ValueError, match="relative_goal=False"):
        _net(backbone, init_token=False)


@pytest.mark.parametrize("backbone", ["transformer", "mlp", "encoder", "encoder_pool"])
def test_gradients_reach_every_parameter_and_no_buffer(backbone):
    net = _net(backbone, encoder_kwargs=dict(state_mlp=True, state_hidden=8))
    x, obs, y0, dy0 = _inputs()
    traj, _ = net(x, torch.rand(5) * 5 + 0.05, obs, y0, dy0)
    traj.pow(2).mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing
    assert any(n.startswith("encoder.") for n, _ in net.named_parameters())
    assert not list(net.decoder.parameters())  # the ProDMP basis is fixed
    assert all(not b.requires_grad for b in net.buffers())


def test_image_denoiser_grads_reach_resnet():
    net = MPDDenoiser(None, D, dt=0.1, n_layers=1, d_model=16, n_heads=2, image_shape=(3, 64, 64),
                      image_feature_dim=8, encoder_kwargs=dict(base_width=8, num_keypoints=4))
    assert net.uses_pixels and not net.uses_state
    x, _, y0, dy0 = _inputs(2)
    pix = torch.randint(0, 256, (2, M, 3, 64, 64), dtype=torch.uint8)
    traj, _ = net(x, 1.0, None, y0, dy0, pixels=pix)
    traj.sum().backward()
    assert all(p.grad is not None for p in net.encoder.image.parameters())


def test_config_round_trip_is_json_and_identical():
    net = _net(encoder_kwargs=dict(state_mlp=True, state_hidden=8), init_vel_scale=0.05).eval()
    cfg = json.loads(json.dumps(net.config))
    net2 = MPDDenoiser.from_config(cfg)
    net2.load_state_dict(net.state_dict())
    net2.eval()
    x, obs, y0, dy0 = _inputs()
    torch.testing.assert_close(net2(x, 0.5, obs, y0, dy0)[0], net(x, 0.5, obs, y0, dy0)[0], atol=0, rtol=0)
    with pytest.raises(ValueError, match="unknown"):
        MPDDenoiser.from_config({**cfg, "bogus": 1})


def test_bad_inputs_raise():
    net = _net()
    x, obs, y0, dy0 = _inputs()
    with pytest.raises(ValueError, match="x must be"):
        net(x[:, :10], 1.0, obs, y0, dy0)
    with pytest.raises(ValueError, match="init_pos"):
        net(x, 1.0, obs, y0[:, :2], dy0)
    with pytest.raises(ValueError, match="frames"):
        net(x, 1.0, obs[:, :2], y0, dy0)


def test_mpd_init_and_optim_groups():
    net = _net(encoder_kwargs=dict(state_mlp=True, state_hidden=8))
    assert abs(float(net.head.weight.detach().std()) - 0.02) < 0.004
    assert float(net.action_emb.bias.detach().abs().max()) == 0.0
    groups = net.optim_groups(1e-3, encoder_weight_decay=1e-6)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(net.parameters()))  # each parameter exactly once
    wd = {id(p): g["weight_decay"] for g in groups for p in g["params"]}
    assert wd[id(net.head.weight)] == 1e-3 and wd[id(net.action_pos)] == 0.0 and wd[id(net.head_norm.weight)] == 0.0
    assert wd[id(net.action_emb.bias)] == 0.0
    attn = next(m for m in net.modules() if isinstance(m, nn.MultiheadAttention))
    assert wd[id(attn.in_proj_weight)] == 1e-3 and wd[id(attn.in_proj_bias)] == 0.0
    enc_lin = next(m for m in net.encoder.modules() if isinstance(m, nn.Linear))
    assert wd[id(enc_lin.weight)] == 1e-6 and wd[id(enc_lin.bias)] == 0.0
    torch.optim.AdamW(groups, lr=1e-4)  # accepted by the optimiser

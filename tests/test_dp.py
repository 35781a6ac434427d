"""Diffusion Policy baseline: schedule maths, network shapes, loss behaviour, bimodality, engine round trip."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_frmd.baselines.diffusion_policy import (DDPMSchedule, DiffusionPolicy, DiffusionPolicyLoss,
                                                     DiffusionUnet, dp_size_for,
                                                     squaredcos_cap_v2_betas)
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.stages.dp import build as build_dp


def env_td(B, obs_dim=5, D=2, m=3):
    return TensorDict({"observation": torch.randn(B, m, obs_dim), ("mp", "prev_action"): torch.zeros(B, 2, D),
                       ("mp", "num_prev"): torch.zeros(B, 1, dtype=torch.int64)}, [B])


def test_cosine_schedule_matches_its_closed_form():
    T = 100
    abar = torch.cumprod(1 - squaredcos_cap_v2_betas(T), 0)
    def f(t):
        return math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2
    for t in (0, 10, 50, 90):  # abar_t = f(t+1)/f(0) while no beta is capped
        assert math.isclose(float(abar[t]), f(t + 1) / f(0), rel_tol=1e-9)
    assert float(abar[-1]) < 1e-3  # almost pure noise at t = T-1


def test_samplers_recover_x0_with_an_oracle_and_ddim_steps():
    sch = DDPMSchedule(100)
    x0 = torch.rand(3, 12, 2) * 1.6 - 0.8

    def oracle(x, t):
        a = sch.abar[t].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    assert torch.allclose(sch.ddim_sample(oracle, torch.randn(3, 12, 2), 10), x0, atol=1e-5)
    assert torch.allclose(sch.ddim_sample(oracle, torch.randn(3, 12, 2), 1), x0, atol=1e-5)
    assert torch.allclose(sch.ddpm_sample(oracle, torch.randn(3, 12, 2)), x0, atol=1e-4)
    assert sch.ddim_timesteps(10).tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError, match="num_steps"):
        sch.ddim_timesteps(0)


def test_network_and_policy_shapes_ranges_and_nfe():
    net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
    assert net(torch.randn(4, 12, 2), torch.randint(0, 100, (4,)), torch.randn(4, 3, 5)).shape == (4, 12, 2)
    norm = Normalizer(torch.zeros(5), torch.ones(5), torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 0.5]))
    pol = DiffusionPolicy(net, norm, dt=0.1).eval()
    with pytest.raises(ValueError, match="one fixed rate"):  # no ProDMP parameters: no control-rate upsampling
        pol.set_upsample(2)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = pol(env_td(3))
        again = pol(td.clone())["action_chunk"]
    chunk = td["action_chunk"]
    assert chunk.shape == (3, 12, 2)
    assert torch.equal(chunk, again)  # fixed latent: repeatable
    assert bool((chunk >= norm.action_min).all() and (chunk <= norm.action_max).all())
    assert pol.nfe == 10 and DiffusionPolicy(net, norm, 0.1, sampler="ddpm").nfe == 100
    with pytest.raises(ValueError, match="sampler"):
        DiffusionPolicy(net, norm, 0.1, sampler="euler")
    with pytest.raises(ValueError, match="divisible"):
        DiffusionUnet(5, 2, down_dims=(16, 32, 64))(torch.randn(1, 10, 2), torch.zeros(1, dtype=torch.long),
                                                    torch.randn(1, 3, 5))
    with pytest.raises(ValueError, match="features"):
        pol(env_td(1, obs_dim=7))


@pytest.mark.parametrize("backend", ["jit", "eager"])
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_compiled_whole_call_matches_eager(sampler, backend):
    """``compile("jit")`` traces DDIM/DDPM sampling as one graph (and dynamo captures it as one graph:
    ``fullgraph=True`` raises on a break); DDPM's per-step noise enters as graph inputs, so a seeded RANDOM call
    reproduces the eager chunk and a DETERMINISTIC call the noise-free one."""
    torch.manual_seed(0)
    net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
    pol = DiffusionPolicy(net, Normalizer.identity(5, 2), dt=0.1, sampler=sampler, num_steps=4,
                          num_train_timesteps=8).eval()
    td = env_td(2)
    with torch.no_grad():
        for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
            with set_exploration_type(mode):
                ref = pol.eager().set_seed(1)(td.clone())["action_chunk"]
                kw = {} if backend == "jit" else {"fullgraph": True}
                fast = pol.compile(backend, **kw).set_seed(1)(td.clone())["action_chunk"]
            torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)


def batch(B=32, pad_last=0):
    td = TensorDict({"observation": torch.randn(B, 3, 5), "action_chunk": torch.rand(B, 12, 2) * 2 - 1,
                     "action_is_pad": torch.zeros(B, 12, dtype=torch.bool)}, [B])
    if pad_last:
        td["action_is_pad"][:, -pad_last:] = True
    return td


def test_loss_gradients_reach_only_the_network_and_keys_remap():
    net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
    loss = DiffusionPolicyLoss(net)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in net.parameters()}
    out = loss(batch())
    out["loss_diffusion"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert not out["t_mean"].requires_grad
    loss.set_keys(action_chunk="target")
    td = batch()
    td.rename_key_("action_chunk", "target")
    assert "target" in loss.in_keys and torch.isfinite(loss(td)["loss_diffusion"])


def test_pad_mask_averages_over_valid_steps_only():
    net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
    td = batch(pad_last=5)
    torch.manual_seed(0)
    masked = DiffusionPolicyLoss(net, mask_padding=True)(td)["loss_diffusion"]
    torch.manual_seed(0)
    plain = DiffusionPolicyLoss(net)(td)["loss_diffusion"]
    # replay the loss's draws (t first, then eps) and reduce by hand
    torch.manual_seed(0)
    t = torch.randint(0, 100, (32,))
    eps = torch.randn_like(td["action_chunk"])
    x_t = DDPMSchedule(100).add_noise(td["action_chunk"], eps, t)
    with torch.no_grad():
        err = (net(x_t, t, td["observation"]) - eps).pow(2)  # (B, H, D)
    assert torch.allclose(masked, err[:, :7].mean(), rtol=1e-5)
    assert torch.allclose(plain, err.mean(), rtol=1e-5)


def test_loss_decreases_on_a_fixed_dataset():
    torch.manual_seed(0)
    net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
    loss = DiffusionPolicyLoss(net)
    data = batch(64)
    data["action_chunk"] = torch.tanh(data["observation"][:, -1, :2]).unsqueeze(1).expand(64, 12, 2).clone()

    def held_out():
        with torch.no_grad():
            torch.manual_seed(123)
            return float(sum(loss(data)["loss_diffusion"] for _ in range(4)) / 4)

    before = held_out()
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    for _ in range(40):
        opt.zero_grad()
        loss(data)["loss_diffusion"].backward()
        opt.step()
    assert held_out() < 0.5 * before


def test_toy_bimodal_samples_cover_both_modes():
    """Chunks are +0.6 or -0.6 (plus a ramp) with equal probability; an L2 regressor would predict 0."""
    torch.manual_seed(0)
    net = DiffusionUnet(2, 2, down_dims=(16, 32, 64))
    loss = DiffusionPolicyLoss(net)
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    ramp = torch.linspace(-1, 1, 12).view(1, 12, 1)
    for _ in range(250):
        sign = torch.randint(0, 2, (64, 1, 1)).float() * 2 - 1
        td = TensorDict({"observation": torch.zeros(64, 3, 2),
                         "action_chunk": sign * 0.6 + 0.2 * ramp.expand(64, 12, 2),
                         "action_is_pad": torch.zeros(64, 12, dtype=torch.bool)}, [64])
        opt.zero_grad()
        loss(td)["loss_diffusion"].backward()
        opt.step()
    pol = DiffusionPolicy(net, Normalizer.identity(2, 2), dt=0.1).eval().set_seed(0)
    obs = env_td(200, obs_dim=2)
    obs["observation"].zero_()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        m = pol(obs)["action_chunk"].mean((1, 2))  # (200,) chunk means: about +-0.6
    hi, lo, mid = (m > 0.3).float().mean(), (m < -0.3).float().mean(), (m.abs() < 0.3).float().mean()
    assert hi > 0.1 and lo > 0.1, (hi, lo)  # both modes are sampled (measured: 0.18 / 0.80)
    assert mid < 0.1, mid  # and (almost) nothing in between (measured: 0.015)


@pytest.fixture
def tiny_dataset(tmp_path, toy_dataset):
    from torchrl_frmd.data.dataset import DemoDataset

    return DemoDataset(toy_dataset(tmp_path / "demo"), batch_size=16, horizon=12, seed=0)


def test_builder_engine_checkpoint_round_trip(tmp_path, tiny_dataset):
    from torchrl_frmd.checkpoint import CheckpointError
    from torchrl_frmd.presets import DPConfig
    from torchrl_frmd.engine import Engine
    from torchrl_frmd.stages import TrainingSetup

    ds = tiny_dataset
    cfg = DPConfig.preset("micro", steps=4, ckpt_every=4, eval_episodes=0, logger="none")
    assert dp_size_for(cfg) == (16, 32, 64)
    setup = TrainingSetup(*build_dp(ds, cfg))
    engine = Engine(setup.loss_module, ds, cfg, model=setup.model, run_dir=str(tmp_path / "run"), kind="dp",
                    normalizer=ds.normalizer, metadata=dict(ds.metadata))
    engine.run()
    pol = DiffusionPolicy.from_checkpoint(str(tmp_path / "run"))
    ref = setup.policy_factory(engine.eval_model)
    assert pol.num_steps == cfg.eval_num_steps and pol.schedule.num_train_timesteps == cfg.num_train_timesteps
    td = env_td(2)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.allclose(pol(td.clone())["action_chunk"], ref.eval()(td.clone())["action_chunk"], atol=1e-6)
    with pytest.raises(CheckpointError, match="expected a 'teacher'"):
        from torchrl_frmd.teacher import MPDTeacher
        MPDTeacher.from_checkpoint(str(tmp_path / "run"))
    with pytest.raises(ValueError, match="horizon"):
        build_dp(ds, DPConfig.preset("micro", horizon=10, frame_stack=3))


def test_down_dims_field_sets_the_unet_widths(tiny_dataset):
    """``DPConfig.down_dims`` (``--down-dims 8 16``) overrides the widths derived from ``d_model``."""
    import argparse

    from torchrl_frmd.presets import DPConfig, add_config_args, config_from_args

    parser = argparse.ArgumentParser()
    add_config_args(parser, DPConfig)
    cfg = config_from_args(DPConfig.preset("micro"), parser.parse_args(["--down-dims", "8", "16"]))
    assert cfg.down_dims == (8, 16) and dp_size_for(cfg) == (8, 16)
    assert dp_size_for(DPConfig.preset("micro")) == (16, 32, 64)  # empty: derived from d_model
    net = build_dp(tiny_dataset, cfg)[1]
    widths = [m.out_channels for m in net.modules() if isinstance(m, torch.nn.Conv1d)]
    assert max(widths) == 16 and 32 not in widths
    with pytest.raises(ValueError, match="down_dims"):
        DPConfig.preset("micro", down_dims=(8, 0))

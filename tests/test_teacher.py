"""MPDTeacher: keys/shapes/scales, exploration types, samplers and step counts, checkpoints, and a bimodal toy.

The toy: observation-independent demo chunks that rise or fall (a quarter sine to +-0.8 from rest, 50/50).
A 1-layer, 32-wide teacher trained with MPDLoss for 300 steps must put samples on both modes.
"""

import math
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_frmd.checkpoint import CheckpointError, save_checkpoint
from torchrl_frmd.losses import MPDLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.teacher import MPDTeacher

S, D, H = 2, 1, 12
MODE = 0.8 * torch.sin(math.pi / 2 * torch.arange(1, H + 1) / H)  # (H,) the "up" chunk


def _toy_batch(n: int, g: torch.Generator) -> TensorDict:
    sign = torch.randint(0, 2, (n, 1, 1), generator=g) * 2 - 1.0
    return TensorDict({"observation": torch.zeros(n, 3, S), "action_chunk": sign * MODE[None, :, None],
                       ("mp", "init_pos"): torch.zeros(n, D), ("mp", "init_vel"): torch.zeros(n, D)}, [n])


def _env_td(n: int, obs_dim: int = S, act_dim: int = D, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(n, 3, obs_dim, generator=g),
                       ("mp", "prev_action"): torch.rand(n, 2, act_dim, generator=g),
                       ("mp", "num_prev"): torch.full((n, 1), 2)}, [n])


@pytest.fixture(scope="module")
def trained():
    """Train the toy teacher once (300 steps, batch 64): returns (teacher, first losses, last losses)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=32, n_heads=2, dropout_attn=0.0)
    loss = MPDLoss(net)
    steps = 300
    opt = torch.optim.AdamW(net.optim_groups(1e-3), lr=4e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1 + math.cos(math.pi * min(i, steps) / steps)))
    history = []
    for _ in range(steps):
        out = loss(_toy_batch(64, g))
        opt.zero_grad()
        out["loss_diffusion"].backward()
        opt.step()
        sched.step()
        history.append((float(out["loss_diffusion"].detach()), float(out["mse_low_sigma"])))
    teacher = MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, num_steps=10)
    return teacher, history[:10], history[-50:]


def test_loss_falls(trained):
    _, first, last = trained
    mean = lambda xs, i: sum(x[i] for x in xs) / len(xs)  # noqa: E731
    assert mean(last, 0) < 0.8 * mean(first, 0)
    # below the median sigma the posterior is nearly one mode: that error must fall a lot
    assert mean(last, 1) < 0.4 * mean(first, 1)


def test_teacher_reproduces_both_modes(trained):
    teacher, _, _ = trained
    teacher.set_seed(0)
    td = TensorDict({"observation": torch.zeros(300, 3, S), ("mp", "prev_action"): torch.zeros(300, 2, D),
                     ("mp", "num_prev"): torch.zeros(300, 1, dtype=torch.long)}, [300])
    with set_exploration_type(ExplorationType.RANDOM):
        chunks = teacher(td)["action_chunk"][..., 0]  # (300, H)
    up = chunks[:, -1] > 0
    assert 0.3 < float(up.float().mean()) < 0.7  # both modes, in about the demo proportion
    err = (chunks - torch.where(up, 1.0, -1.0)[:, None] * MODE).abs().amax(-1)  # distance to the nearest mode
    assert float((err < 0.1).float().mean()) > 0.9
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # zero initial noise: one fixed chunk, on a mode
        det = teacher(td[:2])["action_chunk"][..., 0]
    assert torch.equal(det[0], det[1])
    assert float((det[0].abs() - MODE).abs().max()) < 0.15


def test_more_steps_get_closer_to_a_fine_reference(trained):
    teacher, _, _ = trained
    n = 100
    x_t = 10.0 * torch.randn(n, H, D, generator=torch.Generator().manual_seed(1))
    obs, zero = torch.zeros(n, 3, S), torch.zeros(n, D)
    ref, _ = teacher.configure(sampler="heun", num_steps=40).sample(obs, None, zero, zero, noise=x_t)
    err = {}
    for sampler in ("euler", "ddim", "dpmpp_2m", "heun"):
        for steps in (2, 5, 10):
            y, _ = teacher.configure(sampler=sampler, num_steps=steps).sample(obs, None, zero, zero, noise=x_t)
            err[sampler, steps] = float((y - ref).pow(2).mean().sqrt())
    for sampler in ("euler", "dpmpp_2m", "heun"):
        assert err[sampler, 2] > err[sampler, 5] > err[sampler, 10]
    assert err["ddim", 10] == pytest.approx(err["euler", 10], abs=1e-5)  # equal for the VE ODE
    assert err["dpmpp_2m", 10] < err["euler", 10] and err["heun", 10] < err["euler", 10]  # 2nd order
    teacher.configure(sampler="dpmpp_2m", num_steps=10)
    karras = teacher.configure(schedule="karras").sigmas()
    assert not torch.allclose(karras, teacher.configure(schedule="exponential").sigmas())


def test_keys_shapes_env_scale_and_init_conditions():
    torch.manual_seed(0)
    obs_dim, act_dim = 5, 3
    net = MPDDenoiser(obs_dim, act_dim, dt=0.1, n_layers=1, d_model=16, n_heads=2)
    norm = Normalizer(torch.randn(obs_dim), torch.rand(obs_dim) + 0.5, -torch.full((act_dim,), 2.0),
                      torch.tensor([4.0, 2.0, 6.0]))
    teacher = MPDTeacher(net, norm, dt=0.1, num_steps=3, clip=False)
    assert teacher.nfe == 3
    td = _env_td(6, obs_dim, act_dim).reshape(2, 3)  # two batch dims
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = teacher(td.clone())
    assert out["action_chunk"].shape == (2, 3, H, act_dim) and out["mp", "params"].shape == (2, 3, act_dim, 13)
    flat = td.reshape(-1)
    obs_n = norm.normalize_obs(flat["observation"])
    prev_n = norm.normalize_action(flat["mp", "prev_action"])
    y0, dy0 = prev_n[:, -1], (prev_n[:, -1] - prev_n[:, -2]) / 0.1
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chunk_n, params = teacher.sample(obs_n, None, y0, dy0)
    torch.testing.assert_close(out["action_chunk"].reshape(6, H, act_dim), norm.unnormalize_action(chunk_n))
    # the emitted chunk starts from the previous action: the ProDMP joins consecutive chunks
    p0, _ = net.decoder.decode_at(torch.zeros(1), params, y0, dy0)
    torch.testing.assert_close(p0[:, 0], y0, atol=1e-5, rtol=0)
    assert teacher.in_keys == ["observation", ("mp", "prev_action"), ("mp", "num_prev"), "is_init"]


def test_exploration_types_and_seeds():
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2)
    teacher = MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, num_steps=2)
    td = _env_td(4)
    run = lambda: teacher(td.clone())["action_chunk"]  # noqa: E731
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = run(), run()
    assert torch.equal(a, b)
    with set_exploration_type(ExplorationType.RANDOM):
        c, d = run(), run()
        assert not torch.allclose(c, d) and not torch.allclose(c, a)
        teacher.set_seed(7)
        e = run()
        teacher.set_seed(7)
        assert torch.equal(run(), e)


def test_sampling_uses_eval_mode_and_restores_it():
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2, dropout_attn=0.5)
    teacher = MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, num_steps=2)
    net.train()
    td = _env_td(3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = teacher(td.clone())["action_chunk"], teacher(td.clone())["action_chunk"]
    assert torch.equal(a, b) and net.training  # no dropout while sampling; the caller's mode is kept


def test_bad_options_raise():
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2)
    norm = Normalizer.identity(S, D)
    with pytest.raises(ValueError, match="sampler"):
        MPDTeacher(net, norm, dt=0.1, sampler="ddpm")
    with pytest.raises(ValueError, match="schedule"):
        MPDTeacher(net, norm, dt=0.1, schedule="linear")
    with pytest.raises(ValueError, match="dt"):
        MPDTeacher(net, norm, dt=0.05)
    with pytest.raises(ValueError, match="action dims"):
        MPDTeacher(net, Normalizer.identity(S, D + 1), dt=0.1)
    with pytest.raises(ValueError, match="observation features"):
        MPDTeacher(net, Normalizer.identity(S + 1, D), dt=0.1)


def test_from_checkpoint_round_trip_and_errors(tmp_path):
    torch.manual_seed(0)
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2)
    ema = MPDDenoiser.from_config(net.config)  # different (random) weights stand in for the EMA copy
    norm = Normalizer(torch.randn(S), torch.rand(S) + 0.5, -torch.ones(D) * 3, torch.ones(D) * 2)
    payload = dict(kind="teacher", step=5, config={"eval_sampler": "heun", "eval_num_steps": 4},
                   model_config=net.config, model=net.state_dict(), ema=ema.state_dict(),
                   normalizer=norm.state_dict(), metadata={"dt": 0.1, "task": "toy"})
    path = save_checkpoint(tmp_path / "checkpoints" / "best.pt", payload)
    loaded = MPDTeacher.from_checkpoint(tmp_path)  # a run directory -> checkpoints/best.pt
    assert (loaded.sampler, loaded.num_steps) == ("heun", 4)
    reference = MPDTeacher(ema, norm, dt=0.1, sampler="heun", num_steps=4)
    td = _env_td(5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(loaded(td.clone())["action_chunk"], reference(td.clone())["action_chunk"],
                                   atol=0, rtol=0)
        online = MPDTeacher.from_checkpoint(path, use_ema=False, num_steps=2)
        assert online.num_steps == 2
        reference = MPDTeacher(net, norm, dt=0.1, sampler="heun", num_steps=2)
        torch.testing.assert_close(online(td.clone())["action_chunk"], reference(td.clone())["action_chunk"])
    save_checkpoint(tmp_path / "student.pt", {**payload, "kind": "frmd"})
    with pytest.raises(CheckpointError, match="expected a 'teacher'"):
        MPDTeacher.from_checkpoint(tmp_path / "student.pt")
    data = path.read_bytes()
    (tmp_path / "torn.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        MPDTeacher.from_checkpoint(tmp_path / "torn.pt")
    bad = {**payload, "model_config": {**net.config, "d_model": 32}}
    save_checkpoint(tmp_path / "bad.pt", bad)
    with pytest.raises(ValueError, match="do not fit"):
        MPDTeacher.from_checkpoint(tmp_path / "bad.pt")


def test_pixel_teacher_reads_pixels():
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2, image_shape=(3, 64, 64), image_feature_dim=8,
                      encoder_kwargs=dict(base_width=8, num_keypoints=4))
    teacher = MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, num_steps=2)
    assert teacher.in_keys == ["observation", "pixels", ("mp", "prev_action"), ("mp", "num_prev"), "is_init"]
    td = _env_td(2)
    td["pixels"] = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = teacher(td.clone())["action_chunk"]
        td["pixels"] = 255 - td["pixels"]
        b = teacher(td.clone())["action_chunk"]
    assert a.shape == (2, H, D) and not torch.allclose(a, b)  # the chunk depends on the images
    with pytest.raises(ValueError, match="image input"):
        MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, use_pixels=False)


@pytest.mark.parametrize("backend", [
    "jit", "aot_eager",
    pytest.param("inductor", marks=pytest.mark.skipif(
        os.environ.get("FRMD_SLOW_TESTS") != "1",
        reason="the first inductor compile takes ~50 s on this 2-core CPU; set FRMD_SLOW_TESTS=1"))])
def test_compiled_fast_path_matches_eager(backend):
    """``compile`` (``ChunkPolicy``: the whole sampler loop as one graph, same API as ``FRMDActor``) gives the
    eager chunk within 1e-5, and a compiled call no longer runs the eager denoiser.

    The unit test runs ``"jit"`` and ``torch.compile(backend="aot_eager")`` (dynamo + AOT autograd tracing,
    ~3 s); inductor's code generation is left to ``benchmarks/bench_latency.py`` (or FRMD_SLOW_TESTS=1).
    """
    torch.manual_seed(0)
    net = MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2)
    teacher = MPDTeacher(net, Normalizer.identity(S, D), dt=0.1, num_steps=3, sampler="heun")  # nfe = 5
    keys = set(teacher.state_dict())
    td = _env_td(3)
    calls = []
    net.head.register_forward_hook(lambda *a: calls.append(1))  # counts eager denoiser evaluations (one head each)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        ref = teacher(td.clone())
        assert len(calls) == teacher.nfe
        kwargs = {} if backend == "jit" else {"fullgraph": True}  # one dynamo graph: a break would raise
        assert teacher.compile(backend=backend, **kwargs) is teacher and set(teacher.state_dict()) == keys
        teacher(td.clone())  # builds the graph
        calls.clear()
        fast = teacher(td.clone())
        if backend == "jit":  # a frozen TorchScript graph never calls back into the eager module
            assert calls == []
        again = teacher.eager()(td.clone())
    torch.testing.assert_close(fast["action_chunk"], ref["action_chunk"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fast["mp", "params"], ref["mp", "params"], atol=1e-5, rtol=1e-5)
    assert torch.equal(again["action_chunk"], ref["action_chunk"]) and teacher._fast is None

"""ConsistencyDistillationLoss: Algorithm 1 of FRMD, gradient routing, EMA target, toy problems."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from tensordict.nn import InteractionType
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_frmd import edm
from torchrl_frmd.actor import ConsistencyModel, FRMDActor
from torchrl_frmd.losses import ConsistencyDistillationLoss, consistency_grid, pseudo_huber_distance
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.teacher import MPDTeacher

S_OBS, D, H = 5, 2, 12


def _batch(b=16, d=D, h=H, obs_dim=S_OBS, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(b, 3, obs_dim, generator=g),
        "action_chunk": torch.rand(b, h, d, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, h, dtype=torch.bool),
        ("mp", "init_pos"): torch.randn(b, d, generator=g) * 0.1,
        ("mp", "init_vel"): torch.randn(b, d, generator=g) * 0.1,
    }, [b])


def _tiny_teacher(dropout=0.0, seed=0):
    torch.manual_seed(seed)
    return MPDDenoiser(S_OBS, D, dt=0.1, n_layers=1, d_model=32, n_heads=4, dropout_attn=dropout)


# -- Gaussian toy: closed-form teacher and closed-form consistency map --------------------------------
class GaussianDenoiser(nn.Module):
    """Exact denoiser of data N(m, s² I): D(x, σ) = m + s²/(s² + σ²)·(x − m)."""

    def __init__(self, m=0.3, s=0.5):
        super().__init__()
        self.m, self.s = m, s
        self.dummy = nn.Parameter(torch.zeros(()))  # so that a student copied from it has a parameter

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        return self.m + self.s ** 2 / (self.s ** 2 + sigma ** 2) * (x - self.m) + 0 * self.dummy, None


def exact_ode_map(m, s):
    """The exact PF-ODE flow between noise levels for N(m, s²): x − m scales with √(s² + σ²)."""
    def solver(denoiser, x, sigma, sigma_next):
        return m + ((s ** 2 + sigma_next ** 2) / (s ** 2 + sigma ** 2)).sqrt() * (x - m)
    return solver


class ExactConsistencyF(nn.Module):
    """F such that c_skip·x + c_out·F is the exact consistency map f*(x, σ) = flow(x, σ → σ_min)."""

    def __init__(self, m, s, sigma_min=0.05, beta=100.0, gamma=0.5):
        super().__init__()
        self.m, self.s, self.sigma_min, self.beta, self.gamma = m, s, sigma_min, beta, gamma
        self.dummy = nn.Parameter(torch.zeros(()))  # something for the optimiser / gradient checks

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        f_star = self.m + ((self.s ** 2 + self.sigma_min ** 2) / (self.s ** 2 + sigma ** 2)).sqrt() * (x - self.m)
        c_skip, c_out = edm.consistency_scalings(sigma, self.sigma_min, self.beta, self.gamma)
        safe = torch.where(c_out > 0, c_out, torch.ones_like(c_out))
        return torch.where(c_out > 0, (f_star - c_skip * x) / safe, torch.zeros_like(x)) + 0 * self.dummy, None


def test_grid_and_index_convention():
    g = consistency_grid(40, 0.05, 10.0)
    assert g.shape == (40,) and float(g[0]) == pytest.approx(0.05) and float(g[-1]) == pytest.approx(10.0)
    assert bool((g[1:] > g[:-1]).all())
    ge = consistency_grid(10, 0.05, 10.0, schedule="exponential")
    ratios = ge[1:] / ge[:-1]
    assert torch.allclose(ratios, ratios[0].expand_as(ratios), rtol=1e-4)  # log-uniform
    with pytest.raises(ValueError, match="skip"):
        ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), num_scales=4, skip=4)
    with pytest.raises(ValueError, match="metric"):
        ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), metric="l1")
    with pytest.raises(ValueError, match="levels"):
        ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), levels="paper")


@pytest.mark.parametrize("skip", [1, 2, 3])
def test_levels_every_target_above_sigma_min_is_also_trained(skip):
    n_scales = 8
    torch.manual_seed(0)
    drawn = {}
    for levels in ("all", "eq12"):
        loss = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), num_scales=n_scales, skip=skip,
                                                        levels=levels)
        n, j = loss.levels_of(20000)
        assert int(n.min()) >= 1 and int(j.max()) <= n_scales and bool((j > n).all())
        assert bool((j - n <= skip).all())
        drawn[levels] = (set(n.tolist()), set(j.tolist()))
        if levels == "eq12":
            assert bool((j - n == skip).all())  # Eq. 12 as written
        else:
            assert bool(((j - n == skip) | (n == 1)).all())  # a shorter jump only onto sigma_min
    targets, online = drawn["all"]
    assert online == set(range(2, n_scales + 1))  # every level above sigma_min is trained
    assert targets - {1} <= online
    targets, online = drawn["eq12"]
    assert online == set(range(skip + 1, n_scales + 1))
    assert (targets - {1}) - online == set(range(2, skip + 1))  # t_2..t_k: targets, never trained


class BumpedConsistencyF(ExactConsistencyF):
    """The exact consistency map plus a learnable error b_i·(x − m) per grid level, non-zero at level index 1 only:
    a teacher-initialised student's start-up bump next to σ_min."""

    def __init__(self, m, s, grid, bump=0.5):
        super().__init__(m, s)
        self.register_buffer("grid", grid.clone())
        self.b = nn.Parameter(torch.zeros(len(grid)))
        with torch.no_grad():
            self.b[1] = bump

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        exact, _ = super().forward(x, sigma, observation, init_pos, init_vel)
        level = (sigma.reshape(-1, 1) - self.grid).abs().argmin(-1)  # (B,) the grid index of each sigma
        return exact + self.b[level].view(-1, 1, 1) * (x - self.m), None


@pytest.mark.parametrize("levels", ["all", "eq12"])
def test_levels_a_bump_next_to_sigma_min_is_repaired_or_copied_upwards(levels):
    m, s, n_scales = 0.3, 0.5, 10
    student = ConsistencyModel(BumpedConsistencyF(m, s, consistency_grid(n_scales, 0.05, 10.0)))
    loss = ConsistencyDistillationLoss(student, GaussianDenoiser(m, s), num_scales=n_scales, skip=2, levels=levels,
                                       solver=exact_ode_map(m, s))
    updater = SoftUpdate(loss, eps=0.9)
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    torch.manual_seed(0)
    for i in range(200):
        opt.zero_grad()
        loss(_batch(256, seed=i))["loss_consistency"].backward()
        opt.step()
        updater.step()
    b = loss.actor_network_params.get(("denoiser", "b")).detach()
    if levels == "all":  # level 1 learns from its exact target at sigma_min, so nothing is copied upwards
        assert float(b.abs().max()) < 0.05
    else:  # level 1 is never trained, and level 3 (target at level 1) learns its error
        assert float(b[1]) == 0.5
        assert float(b[3].abs()) > 0.1


def test_gradients_reach_only_the_student():
    teacher = _tiny_teacher()
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10)
    SoftUpdate(loss, eps=0.95)
    # perturb the student so that student != target != teacher and the loss is not ~0
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(0.05 * torch.randn_like(p))
    out = loss(_batch())
    assert out["loss_consistency"].grad_fn is not None and float(out["loss_consistency"].detach()) > 0
    assert [k for k in out.keys() if k.startswith("loss_")] == ["loss_consistency"]  # what engines optimise
    for k in out.keys():
        if k != "loss_consistency":
            assert not out[k].requires_grad, k
    out["loss_consistency"].backward()
    names = [n for n, _ in loss.named_parameters()]
    assert names and all(n.startswith("actor_network_params.") for n in names)
    grad_norm = torch.stack([p.grad.norm() for p in loss.parameters() if p.grad is not None]).norm()
    assert float(grad_norm) > 0
    for td in (loss.target_actor_network_params, loss.teacher_network_params):
        for v in td.values(True, True):
            assert v.grad is None and not v.requires_grad
    assert all(p.grad is None for p in teacher.parameters())  # the caller's teacher object is untouched


def test_target_moves_only_through_soft_update():
    loss = ConsistencyDistillationLoss.from_teacher(_tiny_teacher(), num_scales=10)
    updater = SoftUpdate(loss, eps=0.95)
    opt = torch.optim.SGD(loss.parameters(), lr=0.5)
    target0 = loss.target_actor_network_params.clone()
    teacher0 = loss.teacher_network_params.clone()
    assert (target0 == loss.actor_network_params.data).all()  # initialised from the (teacher-copied) student
    loss(_batch())["loss_consistency"].backward()
    opt.step()
    assert (loss.target_actor_network_params == target0).all()  # optimiser + forward never touch θ⁻
    online = loss.actor_network_params.data.clone()
    assert not (online == target0).all()
    updater.step()
    expected = target0.apply(lambda t, o: 0.95 * t + 0.05 * o, online)
    # lerp and mul-add round differently: allow 2 float32 ulps of relative error, nothing more
    torch.testing.assert_close(loss.target_actor_network_params.to_dict(), expected.to_dict(), atol=1e-9, rtol=2.5e-7)
    assert (loss.teacher_network_params == teacher0).all()  # the teacher is never EMA'd nor trained


def test_student_and_target_start_from_the_teacher():
    teacher = _tiny_teacher(seed=3)
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10)
    for key, value in loss.teacher_network_params.items(True, True):
        key = key if isinstance(key, tuple) else (key,)
        assert torch.equal(loss.actor_network_params.get(("denoiser",) + key), value)
    with pytest.raises(ValueError, match="share parameters"):
        ConsistencyDistillationLoss(ConsistencyModel(teacher), teacher)


@pytest.mark.parametrize("teacher_steps", ["one", "k"])
@pytest.mark.parametrize("metric", ["l2", "pseudo_huber"])
def test_loss_is_zero_for_the_exact_consistency_map(teacher_steps, metric):
    m, s = 0.3, 0.5
    student = ConsistencyModel(ExactConsistencyF(m, s))
    loss = ConsistencyDistillationLoss(student, GaussianDenoiser(m, s), num_scales=40, skip=2,
                                       solver=exact_ode_map(m, s), teacher_steps=teacher_steps, metric=metric)
    SoftUpdate(loss, eps=0.95)
    out = loss(_batch(64))
    assert float(out["teacher_step_norm"]) > 0.1  # the teacher really moved the sample
    assert float(out["loss_consistency"].detach()) < 1e-9  # float32 round-off only
    # control: the same student with a first-order teacher step is *not* exactly consistent
    loss_euler = ConsistencyDistillationLoss(student, GaussianDenoiser(m, s), num_scales=40, skip=2, solver="euler",
                                             metric=metric)
    SoftUpdate(loss_euler, eps=0.95)
    assert float(loss_euler(_batch(64))["loss_consistency"].detach()) > 1e-7


def test_teacher_steps_one_vs_k():
    m, s = 0.3, 0.5
    mk = lambda steps, solver: ConsistencyDistillationLoss.from_teacher(  # noqa: E731
        GaussianDenoiser(m, s), num_scales=20, skip=3, solver=solver, teacher_steps=steps)
    x, n = torch.randn(8, H, D) * 3, torch.randint(1, 18, (8,))
    cond = (None, None, torch.zeros(8, D), torch.zeros(8, D))
    exact = exact_ode_map(m, s)
    # the exact flow composes: one jump == k grid steps
    torch.testing.assert_close(mk("one", exact).teacher_estimate(x, n, cond),
                               mk("k", exact).teacher_estimate(x, n, cond))
    # Euler does not: k small steps are closer to the exact flow than one big one
    ref = mk("one", exact).teacher_estimate(x, n, cond)
    err_one = (mk("one", "euler").teacher_estimate(x, n, cond) - ref).abs().max()
    err_k = (mk("k", "euler").teacher_estimate(x, n, cond) - ref).abs().max()
    assert float(err_k) < float(err_one)


def test_metric_and_weighting_values():
    diff = torch.tensor([[[3.0, 4.0]], [[0.0, 0.0]]])
    c = 0.5
    assert torch.allclose(pseudo_huber_distance(diff, c), torch.tensor([(25 + 0.25) ** 0.5 - 0.5, 0.0]))
    loss = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), metric="pseudo_huber", weighting="ict")
    online, target = torch.zeros(2, H, D), torch.ones(2, H, D)
    c = 0.00054 * (H * D) ** 0.5  # iCT's constant for a 12 x 2 sample
    assert torch.allclose(loss.distance(online, target), torch.full((2,), (H * D + c * c) ** 0.5 - c))
    pad = torch.zeros(2, H, dtype=torch.bool)
    pad[:, 6:] = True
    assert torch.allclose(loss.distance(online, target, pad), torch.full((2,), (6 * D + c * c) ** 0.5 - c))
    sn, snk = torch.tensor([0.1, 1.0]), torch.tensor([0.2, 3.0])
    assert torch.allclose(loss.weight(sn, snk), torch.tensor([10.0, 0.5]))
    l2 = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser())
    assert torch.allclose(l2.distance(online, 3 * target), torch.full((2,), 9.0))  # mean squared error
    assert torch.allclose(l2.distance(online, 3 * target, pad), torch.full((2,), 9.0))


class _MaskRecorder(nn.Module):
    """A denoiser whose output depends on a dropout mask, which it records on every call."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(D, D)
        self.drop = nn.Dropout(0.5)
        self.masks = []

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        mask = self.drop(torch.ones_like(x))
        self.masks.append(mask.detach().clone())
        return self.lin(x) * mask, None


@pytest.mark.parametrize("share", [True, False])
def test_online_and_target_share_dropout_masks(share):
    teacher = _MaskRecorder()
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10, share_dropout_rng=share)
    SoftUpdate(loss, eps=0.95)
    loss.train()
    student = loss.actor_network.denoiser
    torch.manual_seed(0)
    loss(_batch(32))
    assert len(teacher.masks) == 1 and bool((teacher.masks[0] == 1).all())  # the teacher ran in eval mode
    online_mask, target_mask = student.masks
    assert not bool((online_mask == 1).all())  # dropout really was active in the student
    assert torch.equal(online_mask, target_mask) is share
    # the target branch alone is repeatable under a seed
    x, s = torch.randn(4, H, D), torch.full((4, 1, 1), 1.0)
    outs = []
    for _ in range(2):
        torch.manual_seed(7)
        target = loss.target_actor_network_params
        with torch.no_grad(), target.to_module(loss.actor_network, preserve_module_state=False):
            outs.append(loss.actor_network(x, s, None, torch.zeros(4, D), torch.zeros(4, D))[0])
    assert torch.equal(outs[0], outs[1])


def test_set_keys_and_reset():
    loss = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), num_scales=10)
    SoftUpdate(loss, eps=0.95)
    padded = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), mask_padding=True)
    SoftUpdate(padded, eps=0.95)
    td = _batch()
    td.rename_key_("action_chunk", "demo_chunk")
    loss.set_keys(action_chunk="demo_chunk")
    assert "demo_chunk" in loss.in_keys
    assert torch.isfinite(loss(td)["loss_consistency"])
    loss.set_keys(action_chunk=None)  # back to the default (default_keys is the class)
    assert loss.tensor_keys.action_chunk == "action_chunk"
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(KeyError, match="action_is_pad"):
        padded(_batch().exclude("action_is_pad"))


def test_state_dict_round_trip_resume():
    loss = ConsistencyDistillationLoss.from_teacher(_tiny_teacher(), num_scales=10)
    updater = SoftUpdate(loss, eps=0.95)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        loss(_batch())["loss_consistency"].backward()
        opt.step()
        updater.step()
    state = copy.deepcopy(loss.state_dict())
    assert any(k.startswith("target_actor_network_params") for k in state)
    assert any(k.startswith("teacher_network_params") for k in state)
    fresh = ConsistencyDistillationLoss.from_teacher(_tiny_teacher(), num_scales=10)
    SoftUpdate(fresh, eps=0.95)  # the updater first (its init copies online -> target), then the state
    fresh.load_state_dict(state)
    assert (fresh.target_actor_network_params == loss.target_actor_network_params).all()
    assert (fresh.actor_network_params == loss.actor_network_params).all()


# -- the student you train is the actor you deploy ---------------------------------------------------
def _policy_batch(b=4):
    return TensorDict({"observation": torch.randn(b, 3, S_OBS, generator=torch.Generator().manual_seed(5)),
                       ("mp", "prev_action"): torch.zeros(b, 2, D), ("mp", "num_prev"): torch.ones(b, 1)}, [b])


def _chunk(actor):
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return actor(_policy_batch())["action_chunk"]


def _train(loss, updater, steps=2):
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for i in range(steps):
        opt.zero_grad()
        loss(_batch(seed=i).reshape(2, 8))["loss_consistency"].backward()  # any leading batch dims
        opt.step()
        updater.step()


def test_an_frmd_actor_student_and_an_mpd_teacher_policy():
    norm = Normalizer.identity(S_OBS, D)
    teacher = MPDTeacher(_tiny_teacher(seed=1), norm, dt=0.1)
    actor = FRMDActor(ConsistencyModel(_tiny_teacher(seed=2)), norm, dt=0.1).eval()
    loss = ConsistencyDistillationLoss(actor, teacher, num_scales=10)
    updater = SoftUpdate(loss, eps=0.9)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}  # the optimiser steps these
    teacher0 = copy.deepcopy(teacher.denoiser.state_dict())
    before = _chunk(actor)
    _train(loss, updater)
    deployed = loss.deployable_actor()
    assert deployed is actor and not torch.allclose(_chunk(actor), before)  # the trained weights, in the actor
    assert all(torch.equal(v, teacher.denoiser.state_dict()[k]) for k, v in teacher0.items())  # teacher frozen
    with pytest.raises(TypeError, match="the student.*FRMDActor or a ConsistencyModel, got MPDTeacher"):
        ConsistencyDistillationLoss(teacher, _tiny_teacher())
    with pytest.raises(TypeError, match="teacher_network must be an MPDTeacher or its denoiser.*got FRMDActor"):
        ConsistencyDistillationLoss(ConsistencyModel(_tiny_teacher()), actor)
    other = FRMDActor(ConsistencyModel(_tiny_teacher()), Normalizer.identity(S_OBS, D), dt=0.05)
    with pytest.raises(ValueError, match=r"share the demo data's normaliser and dt; they differ in \['dt'\]"):
        ConsistencyDistillationLoss(other, teacher)


def test_deployable_actor_holds_the_trained_and_the_target_weights():
    norm = Normalizer.identity(S_OBS, D)
    loss = ConsistencyDistillationLoss.from_teacher(MPDTeacher(_tiny_teacher(), norm, dt=0.1), num_scales=10)
    updater = SoftUpdate(loss, eps=0.9)
    _train(loss, updater)
    actor = loss.deployable_actor().eval()
    assert isinstance(actor, FRMDActor) and actor.normalizer is norm and actor.dt == 0.1
    # a resumed loss (fresh objects, then the state) deploys the same policy: the weights are re-bound
    fresh = ConsistencyDistillationLoss.from_teacher(MPDTeacher(_tiny_teacher(seed=4), norm, dt=0.1), num_scales=10)
    SoftUpdate(fresh, eps=0.9)
    fresh.load_state_dict(loss.state_dict())
    torch.testing.assert_close(_chunk(fresh.deployable_actor().eval()), _chunk(actor))
    # target=True: a frozen copy holding θ⁻, not θ
    ema = loss.deployable_actor(target=True)
    assert ema is not actor and not ema.training and not any(p.requires_grad for p in ema.parameters())
    got = TensorDict.from_module(ema.consistency_model).data
    assert (got == loss.target_actor_network_params.data).all()
    assert not (got == loss.actor_network_params.data).all()
    # from a bare ConsistencyModel: the deployment facts must be given (dt comes from the ProDMP denoiser)
    bare = ConsistencyDistillationLoss.from_teacher(_tiny_teacher(), num_scales=10)
    SoftUpdate(bare, eps=0.9)
    with pytest.raises(ValueError, match="pass normalizer="):
        bare.deployable_actor()
    built = bare.deployable_actor(norm, num_steps=2)
    assert built.dt == 0.1 and built.num_steps == 2 and built.consistency_model is bare.actor_network
    assert {id(p) for p in built.parameters()} == {id(p) for p in bare.parameters()}


def test_reduction_none_keeps_the_leading_batch_dims():
    loss = ConsistencyDistillationLoss.from_teacher(GaussianDenoiser(), num_scales=10, reduction="none")
    SoftUpdate(loss, eps=0.95)
    assert loss(_batch(16).reshape(2, 8))["loss_consistency"].shape == (2, 8)


# -- 2-D Gaussian mixture: the one-step student reproduces the teacher's multi-step samples ------------
MEANS = torch.tensor([[-2.0, 0.0], [2.0, 0.0]])
STD = 0.25


class GMMDenoiser(nn.Module):
    """Exact posterior-mean denoiser of the two-mode mixture ½N(μ₁, s²I) + ½N(μ₂, s²I)."""

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        v = STD ** 2 + sigma ** 2  # (B, 1, 1)
        d2 = ((x[:, :, None, :] - MEANS) ** 2).sum(-1)  # (B, 1, K)
        w = torch.softmax(-d2 / (2 * v), dim=-1)  # (B, 1, K) responsibilities
        comp = MEANS + (STD ** 2 / v)[..., None] * (x[:, :, None, :] - MEANS)  # (B, 1, K, 2)
        return (w[..., None] * comp).sum(2), None


class MLPDenoiser(nn.Module):
    def __init__(self, width=64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
                                 nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 2))

    def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        c_in = (sigma ** 2 + 0.25).rsqrt()  # (B, 1, 1)
        h = torch.cat([x * c_in, (sigma.log() / 4).expand(-1, x.shape[1], 1)], -1)  # (B, 1, 3)
        return self.net(h), None


def _energy_distance(a, b):
    return float(2 * torch.cdist(a, b).mean() - torch.cdist(a, a).mean() - torch.cdist(b, b).mean())


def test_gaussian_mixture_one_step_student_matches_multistep_teacher():
    torch.manual_seed(0)
    teacher, student = GMMDenoiser(), ConsistencyModel(MLPDenoiser())
    # a from-scratch student (the closed-form teacher has no weights to copy), N = 20, k = 1, mu = 0.9
    loss = ConsistencyDistillationLoss(student, teacher, num_scales=20, skip=1, solver="euler")
    updater = SoftUpdate(loss, eps=0.9)
    opt = torch.optim.Adam(loss.parameters(), lr=2e-3)
    b = 256
    zeros = TensorDict({"observation": torch.zeros(b, 1, 1), ("mp", "init_pos"): torch.zeros(b, 2),
                        ("mp", "init_vel"): torch.zeros(b, 2)}, [b])
    for _ in range(800):
        x0 = (MEANS[torch.randint(0, 2, (b,))] + STD * torch.randn(b, 2))[:, None]  # (B, 1, 2)
        opt.zero_grad()
        loss(zeros.clone().set("action_chunk", x0))["loss_consistency"].backward()
        opt.step()
        updater.step()

    n = 2000
    z = 10.0 * torch.randn(n, 1, 2, generator=torch.Generator().manual_seed(1))  # τ_T ~ N(0, σ_max²)
    zero = torch.zeros(n, 2)
    bind = lambda net: (lambda x, s: net(x, s, None, zero, zero)[0])  # noqa: E731
    with torch.no_grad():
        teacher_35 = edm.sample(bind(teacher), z, edm.karras_schedule(35, 0.05, 10.0), "heun")[:, 0]  # (n, 2)
        teacher_1 = edm.sample(bind(teacher), z, torch.tensor([10.0, 0.0]), "euler")[:, 0]
        loss.target_actor_network_params.to_module(student)  # evaluate the EMA student
        one_step = student(z, torch.full((n, 1, 1), 10.0), None, zero, zero)[0][:, 0]
    # measured: energy distance ~0.01 (student) vs ~1.36 (1-step teacher, which lands between the modes)
    assert _energy_distance(one_step, teacher_35) < 0.05
    assert _energy_distance(teacher_1, teacher_35) > 1.0
    right = one_step[:, 0] > 0
    assert 0.4 < float(right.float().mean()) < 0.6  # both modes, balanced
    for mode, sel in ((MEANS[1], right), (MEANS[0], ~right)):
        assert float((one_step[sel].mean(0) - mode).norm()) < 0.15
    assert float((one_step[:, 0].abs() < 1.0).float().mean()) < 0.05  # little mass between the modes


def test_the_student_of_a_teacher_policy_keeps_its_deployment_settings():
    teacher = MPDTeacher(_tiny_teacher(), Normalizer.identity(S_OBS, D), dt=0.1, on_nonfinite="hold",
                         far_observation=None, default_interaction_type=InteractionType.DETERMINISTIC)
    teacher.set_keys(observation="state", action_chunk=("plan", "chunk")).set_deterministic_latent("zero")
    teacher.env_kwargs = {"control_mode": "pd_joint_pos"}
    actor = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10).deployable_actor()
    assert (actor.on_nonfinite, actor.far_observation, actor.default_interaction_type) == (
        "hold", None, InteractionType.DETERMINISTIC)
    assert actor.in_keys == teacher.in_keys and actor.out_keys[0] == ("plan", "chunk")
    assert actor.deterministic_latent == "zero" and actor.env_kwargs == {"control_mode": "pd_joint_pos"}
    assert actor.env_kwargs is not teacher.env_kwargs
    # the defaults stay the defaults
    plain = ConsistencyDistillationLoss.from_teacher(MPDTeacher(_tiny_teacher(), Normalizer.identity(S_OBS, D),
                                                                dt=0.1), num_scales=10).deployable_actor()
    assert plain.on_nonfinite == "raise" and plain.in_keys[0] == "observation"

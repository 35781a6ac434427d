"""benchmarks/control_rate.py: one policy rolled out at its training rate and 2x faster (ManiSkill, one episode).

The script had drifted from :func:`torchrl_frmd.evaluation.evaluate` (it built its own env and never said the
control rate, which evaluate now checks against the policy's): this runs it end to end on an untrained actor, so
such a drift fails here. Success and smoothness values are not asserted (the actor is random).
"""

import importlib.util
from pathlib import Path

import torch

from torchrl_frmd.actor import ConsistencyModel, FRMDActor
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.tasks import get_task

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "control_rate.py"
spec = importlib.util.spec_from_file_location("_control_rate", _PATH)
cr = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cr)
TASK = "maniskill/PushCube-v1"


def _untrained_actor():
    task = get_task(TASK)
    torch.manual_seed(0)
    net = MPDDenoiser(task.obs_dim, task.action_dim, dt=task.dt, backbone="encoder", n_layers=1, d_model=16,
                      n_heads=2, dropout_attn=0.0)
    norm = Normalizer(torch.zeros(task.obs_dim), torch.ones(task.obs_dim), -torch.ones(task.action_dim),
                      torch.ones(task.action_dim))
    return FRMDActor(ConsistencyModel(net), norm, task.dt).eval()


def test_control_rate_runs_each_factor_at_its_own_rate(monkeypatch):
    loads = []

    def load_policy(checkpoint):
        loads.append(checkpoint)
        return _untrained_actor(), {}

    monkeypatch.setattr(cr, "load_policy", load_policy)
    rows = cr.run("CKPT", TASK, [1, 2], episodes=1, split="validation", exploration="deterministic")
    assert loads == ["CKPT", "CKPT"]  # a fresh policy per factor: set_upsample does not leak into the next
    limit = get_task(TASK).max_steps
    assert [r["factor"] for r in rows] == [1, 2] and [r["control_hz"] for r in rows] == [20, 40]
    for r in rows:
        assert r["episodes"] == 1 and 0 <= r["success_rate"] <= 1
        # the same seconds at either rate: the episode limit scales with the factor
        assert 0 < r["mean_length_s"] <= limit * get_task(TASK).dt + 1e-9
        # smoothness over all episodes and over the successful ones (NaN when none succeeded)
        assert set(r["native_success"]) == set(r["native"]) == {"nonsmooth_robust", "ldlj"}


def test_velocity_over_period_takes_the_velocity_over_one_training_period():
    actor = _untrained_actor().set_upsample(3)
    seen = []
    original = actor.chunk_from_raw

    def recording(obs, pix, prev, num_prev, is_init=None):
        seen.append(prev.clone())
        return original(obs, pix, prev, num_prev, is_init)

    actor.chunk_from_raw = recording
    cr.velocity_over_period(actor)
    task = get_task(TASK)
    obs = torch.zeros(1, actor.obs_frames, task.obs_dim)
    prev = torch.rand(1, 2, task.action_dim)
    two, zero = torch.tensor([[2]]), torch.tensor([[0]])
    first, _, _ = actor.chunk_from_raw(obs, None, prev, zero)  # episode start: nothing replaced
    assert torch.equal(seen[-1], prev)
    now = first[:, -1]  # the env executed the whole chunk: its last action is the next previous one
    actor.chunk_from_raw(obs, None, torch.stack([first[:, -2], now], 1), two)
    # the policy's formula (a_(t-1) - a_(t-2)) / (dt / k) now gives the backward average over dt
    vel = (seen[-1][:, 1] - seen[-1][:, 0]) / (task.dt / 3)
    assert torch.allclose(seen[-1][:, 1], now)
    assert torch.allclose(vel, (now - first[:, -4]) / task.dt, atol=1e-5)
    assert not torch.allclose(vel, (now - first[:, -2]) / (task.dt / 3), atol=1e-5)  # not the fine-step one
    actor.chunk_from_raw(obs, None, prev, two, torch.tensor([[True]]))  # a reset: the env's actions again
    assert torch.equal(seen[-1], prev)

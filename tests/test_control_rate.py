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

"""Smoke runs of ``examples/prodmp_head.py``: a tiny ProbabilisticActor over ProDMP weights, no training."""

import importlib.util
import pathlib

import pytest
import torch
from tensordict import TensorDict

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location("prodmp_head_example", ROOT / "examples" / "prodmp_head.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_prodmp_head_in_a_metaworld_collector_meets_the_initial_conditions(tmp_path, capsys):
    pytest.importorskip("metaworld")
    # 2 envs x 24 steps: two chunks per env, so each env's second chunk is checked against the end of its first
    out = _example().main(["--total-frames", "48", "--frames-per-batch", "48", "--max-steps", "30", "--hidden", "8",
                           "--upsample", "2", "--plot-chunks", "2", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert out["ok"] and out["finite"], printed
    assert out["frames"] == 48 and out["calls"] == 2 and out["joins"] == 2  # one batched call per 12 steps
    assert out["pos0"] < 1e-5 and out["join_pos"] < 1e-5 and out["executed"] == 0.0 and out["upsample_err"] == 0.0
    assert pathlib.Path(out["plot"]).is_file() and pathlib.Path(out["plot"]).parent == tmp_path
    assert "('mp', 'params')                   (2, 4, 13)" in printed and "boundary conditions met" in printed


@pytest.mark.parametrize("dist", ["tanh_normal", "normal"])
def test_prodmp_head_policy_without_an_env(dist):
    """The same policy on a hand-made batch (no simulator): bounded weights, a chunk that starts at init_pos."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(0)
    policy, decoder = _example().make_policy(3, 5, 2, 0.0125, hidden=8, dist=dist, weight_scale=0.2)
    prev = torch.rand(4, 2, 2) * 0.4 - 0.2
    td = TensorDict({"observation": torch.randn(4, 3, 5), ("mp", "prev_action"): prev,
                     ("mp", "num_prev"): torch.tensor([[0], [1], [2], [2]])}, [4])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = policy(td)
    params, y0, dy0 = out["mp", "params"], out["mp", "init_pos"], out["mp", "init_vel"]
    assert params.shape == (4, 2, 13) and out["action_chunk"].shape == (4, 12, 2)
    if dist == "tanh_normal":
        assert params.abs().max() <= 0.2
    assert torch.equal(y0[0], torch.zeros(2)) and torch.equal(y0[2], prev[2, 1])
    assert torch.allclose(dy0[3], (prev[3, 1] - prev[3, 0]) / 0.0125)
    p0, v0 = decoder.decode_at(torch.zeros(1), params, y0, dy0)
    assert torch.allclose(p0[:, 0], y0, atol=1e-6) and torch.allclose(v0[:, 0], dy0, atol=1e-4)

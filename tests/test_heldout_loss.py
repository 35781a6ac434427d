"""benchmarks/heldout_loss.py: a policy's loss on its training demos and on held-out demos, per checkpoint.

The comparison is only meaningful if both sets see the same noise draws and the checkpoint's own normaliser:
scoring the training set against itself must give a ratio of exactly 1, and another dataset a different loss.
"""

import importlib.util
import re
from pathlib import Path

import pytest

from torchrl_frmd.stages.cli import cli_train_dp, cli_train_teacher

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "heldout_loss.py"
spec = importlib.util.spec_from_file_location("_heldout_loss", _PATH)
hl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(hl)
_SUMMARY = importlib.util.spec_from_file_location("_summarize_runs", _PATH.parent / "summarize_runs.py")
summarize_runs = importlib.util.module_from_spec(_SUMMARY)
_SUMMARY.loader.exec_module(summarize_runs)


def _rows(text):
    return [line.split("|")[1:-1] for line in text.splitlines() if line.startswith("| ") and ".pt" in line]


@pytest.mark.parametrize("train", [cli_train_teacher, cli_train_dp], ids=["teacher", "dp"])
def test_heldout_loss_scores_every_checkpoint_at_the_same_noise(tmp_path, capsys, toy_dataset, train):
    data = toy_dataset(tmp_path / "data", seed=0)
    other = toy_dataset(tmp_path / "other", seed=1)
    run = tmp_path / "run"
    assert train(["--data", str(data), "--out", str(run), "--preset", "micro", "--eval-episodes", "0",
                              "--steps", "4", "--ckpt-every", "2", "--no-progress"]) == 0
    capsys.readouterr()
    assert hl.main([str(run), str(data), str(data), "--windows", "64"]) == 0
    same = _rows(capsys.readouterr().out)
    steps = sorted(int(r[1]) for r in same)
    assert steps[-1] == 4 and len(same) == len(list((run / "checkpoints").glob("*.pt")))
    assert all(r[2].strip() == r[3].strip() and r[4].strip() == "1.00" for r in same)
    assert hl.main([str(run), str(data), str(other), "--windows", "64"]) == 0
    diff = _rows(capsys.readouterr().out)
    assert [r[2] for r in diff] == [r[2] for r in same]  # the training column does not depend on the other set
    assert all(r[2].strip() != r[3].strip() for r in diff)


# ------------------------------------------------------------------------------------- --heldout-data in training
REACH = {"task": "metaworld/reach-v3", "obs_dim": 39, "action_dim": 4, "dt": 0.0125}


def _demos(path, toy_dataset, *, rng_seed, seed_offset, task=REACH["task"]):
    return toy_dataset(path, lengths=(20, 25, 22), seed=rng_seed, obs_dim=REACH["obs_dim"],
                       action_dim=REACH["action_dim"], task=task, dt=REACH["dt"], first_seed=seed_offset)


def _no_rollouts(monkeypatch):
    """The rollouts replaced by a constant (the held-out loss is what is tested; no simulator)."""
    from torchrl_frmd.stages import run as run_mod

    monkeypatch.setattr(run_mod, "rollout_evaluator", lambda *a, **k: (lambda model, step: {"success_rate": 0.5}))


def test_heldout_data_logs_both_losses_at_every_evaluation(tmp_path, toy_dataset, monkeypatch, capsys):
    import json

    from torchrl_frmd.presets import TeacherConfig
    from torchrl_frmd.stages import run_stage

    _no_rollouts(monkeypatch)
    data = _demos(tmp_path / "data", toy_dataset, rng_seed=0, seed_offset=0)
    held = _demos(tmp_path / "held", toy_dataset, rng_seed=1, seed_offset=1000)
    out = tmp_path / "run"
    cfg = TeacherConfig.preset("micro", steps=4, eval_every=2, eval_episodes=1, ckpt_every=2, progress=False,
                               heldout_data=str(held), heldout_windows=16)
    run_stage("teacher", data, out, cfg)
    history = [json.loads(line) for line in (out / "eval_history.jsonl").read_text().splitlines()]
    assert [h["step"] for h in history] == [2, 4]
    assert all(h["heldout_loss"] > 0 and h["train_loss"] > 0 and h["heldout_loss"] != h["train_loss"]
               for h in history)
    assert history[0]["train_loss"] != history[1]["train_loss"]  # the model changed between the two
    # the benchmark script scores the saved EMA weights the same way: the logged values at step 4
    step, train, heldout = hl.score(out / "checkpoints" / "last.pt", str(data), str(held), windows=16, seed=0)
    assert step == 4
    assert abs(train - history[1]["train_loss"]) < 1e-6 and abs(heldout - history[1]["heldout_loss"]) < 1e-6
    # the study table shows them at the best evaluation (ties: the later step, 4)
    summarize_runs.main([str(out)])
    row = capsys.readouterr().out.splitlines()[-1]
    assert row.endswith(f"| {history[1]['heldout_loss']:.4g} / {history[1]['train_loss']:.4g} |")


@pytest.mark.parametrize("case", ["same data", "shared seeds", "other task", "no evaluation"])
def test_heldout_data_that_is_not_held_out_is_refused_before_training(tmp_path, toy_dataset, monkeypatch, case):
    from torchrl_frmd.presets import TeacherConfig
    from torchrl_frmd.stages import run_stage

    _no_rollouts(monkeypatch)
    data = _demos(tmp_path / "data", toy_dataset, rng_seed=0, seed_offset=0)
    other = {"shared seeds": dict(rng_seed=1, seed_offset=2), "other task": dict(rng_seed=1, seed_offset=1000,
             task="metaworld/push-v3"), "no evaluation": dict(rng_seed=1, seed_offset=1000)}
    held = data if case == "same data" else _demos(tmp_path / "held", toy_dataset, **other[case])
    episodes = 0 if case == "no evaluation" else 1
    message = {"same data": "holds the training demos themselves",
               "shared seeds": "shares 1 demo seeds with the training demos (e.g. [2])",
               "other task": "task: metaworld/reach-v3 (training) vs metaworld/push-v3",
               "no evaluation": "which are off (--eval-episodes 0)"}[case]
    out = tmp_path / "run"
    cfg = TeacherConfig.preset("micro", steps=2, eval_episodes=episodes, heldout_data=str(held))
    with pytest.raises(ValueError, match=re.escape(message)):
        run_stage("teacher", data, out, cfg)
    assert not out.exists()


def test_a_stage_without_a_training_loss_to_report_refuses_heldout_data(tmp_path, toy_dataset):
    from torchrl_frmd.data import DemoDataset
    from torchrl_frmd.presets import DistillConfig
    from torchrl_frmd.stages.run import heldout_evaluator

    ds = DemoDataset(toy_dataset(tmp_path / "d"))
    cfg = DistillConfig.preset("micro", heldout_data=str(tmp_path / "elsewhere"))
    with pytest.raises(ValueError, match="this stage has no training loss"):
        heldout_evaluator(lambda model, step: {"success_rate": 0.0}, None, ds, cfg)


def test_heldout_logging_leaves_the_training_unchanged(tmp_path, toy_dataset, monkeypatch):
    """Scoring the held-out and training windows at every evaluation (seeded noise, eval mode) must not move
    the training: the same run without --heldout-data ends with the same weights, bit for bit."""
    import torch

    from torchrl_frmd.presets import TeacherConfig
    from torchrl_frmd.stages import run_stage

    _no_rollouts(monkeypatch)
    data = _demos(tmp_path / "data", toy_dataset, rng_seed=0, seed_offset=0)
    held = _demos(tmp_path / "held", toy_dataset, rng_seed=1, seed_offset=1000)
    weights = []
    for name, extra in [("run_plain", {}), ("run_held", {"heldout_data": str(held), "heldout_windows": 16})]:
        cfg = TeacherConfig.preset("micro", steps=6, eval_every=2, eval_episodes=1, ckpt_every=6, progress=False,
                                   **extra)
        run_stage("teacher", data, tmp_path / name, cfg)
        weights.append(torch.load(tmp_path / name / "checkpoints" / "last.pt", weights_only=True))
    for section in ("model", "ema"):
        a, b = (w[section] for w in weights)
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), section

"""benchmarks/expert_gap.py: the on-policy gap to MetaWorld's scripted policy, by phase and outcome.

The scripted policy scored against itself must have no gap at all; a barely trained policy must have one; the copy
probe moves a teacher (its denoiser sees the previous action) and not Diffusion Policy (it does not); a task
without a scripted policy is a usage error before any rollout.
"""

import importlib.util
from pathlib import Path

import pytest

from torchrl_frmd.stages.cli import cli_train_dp, cli_train_teacher

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "expert_gap.py"
spec = importlib.util.spec_from_file_location("_expert_gap", _PATH)
eg = importlib.util.module_from_spec(spec)
spec.loader.exec_module(eg)


def _row(text: str, name: str) -> list[str]:
    rows = [line.split("|")[1:-1] for line in text.splitlines()
            if line.startswith(f"| {name} |") and "episodes" not in line]  # not the header
    assert len(rows) == 1, text
    return [c.strip() for c in rows[0]]


def _gaps(row: list[str]) -> list[float]:
    return [float(v) for cell in row[-3:] for v in cell.split(" / ") if v != "-"]


def test_the_scripted_policy_has_no_gap_and_a_trained_one_has(tmp_path, toy_dataset, capsys):
    data = toy_dataset(tmp_path / "data", lengths=(20, 25), obs_dim=39, action_dim=4, task="metaworld/reach-v3",
                       dt=0.0125)
    run = tmp_path / "run"
    assert cli_train_teacher(["--data", str(data), "--out", str(run), "--preset", "micro", "--steps", "2",
                              "--warmup-steps", "1", "--eval-episodes", "0", "--no-progress"]) == 0
    capsys.readouterr()
    assert eg.main([str(run), "--expert", "--episodes", "2", "--max-steps", "24"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("metaworld/reach-v3, 2 validation episodes (seeds 200000+)")
    expert, policy = _row(out, "scripted expert"), _row(out, "run")
    for row in (expert, policy):
        assert row[1] == "2" and sum(int(c) for c in row[3:7]) == 2  # every episode in one outcome class
    assert _gaps(expert) and all(g == 0.0 for g in _gaps(expert))
    assert _gaps(policy) and max(_gaps(policy)) > 0.01  # random demos, two steps: far from the expert


def test_a_task_without_a_scripted_policy_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        eg.main(["--expert", "--task", "maniskill/PushCube-v1", "--episodes", "1"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "maniskill/PushCube-v1" in err and "scripted policy" in err
    assert "Traceback" not in err


def test_the_copy_probe_moves_a_policy_that_reads_the_previous_action_and_not_one_that_does_not(tmp_path,
                                                                                                 toy_dataset, capsys):
    data = toy_dataset(tmp_path / "data", lengths=(20, 25), obs_dim=39, action_dim=4, task="metaworld/reach-v3",
                       dt=0.0125)
    args = ["--data", str(data), "--preset", "micro", "--steps", "2", "--warmup-steps", "1", "--eval-episodes", "0",
            "--no-progress"]
    assert cli_train_teacher([*args, "--out", str(tmp_path / "teacher")]) == 0
    assert cli_train_dp([*args, "--out", str(tmp_path / "dp")]) == 0
    capsys.readouterr()
    assert eg.main([str(tmp_path / "teacher"), str(tmp_path / "dp"), "--episodes", "1", "--max-steps", "24",
                    "--probe-copy"]) == 0
    probe = capsys.readouterr().out.split("Copy probe")[1]
    teacher, dp = _row(probe, "teacher"), _row(probe, "dp")
    assert int(teacher[1]) == int(dp[1]) == 2  # 24 steps, 12-step chunks
    assert teacher[2] != teacher[3]
    assert dp[2] == dp[3]

"""benchmarks/heldout_loss.py: a policy's loss on its training demos and on held-out demos, per checkpoint.

The comparison is only meaningful if both sets see the same noise draws and the checkpoint's own normaliser:
scoring the training set against itself must give a ratio of exactly 1, and another dataset a different loss.
"""

import importlib.util
from pathlib import Path

import pytest

from torchrl_frmd.stages.cli import cli_train_dp, cli_train_teacher

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "heldout_loss.py"
spec = importlib.util.spec_from_file_location("_heldout_loss", _PATH)
hl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(hl)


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

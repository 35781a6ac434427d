"""Each stage declares the demo windows it trains on: the teacher and Diffusion Policy from their config,
distillation from the teacher checkpoint (the student copies the teacher's network)."""

from __future__ import annotations

import dataclasses

import pytest

from torchrl_frmd import cli
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.presets import TrainConfig
from torchrl_frmd.registry import get_stage
from torchrl_frmd.stages import Stage


def test_distilling_a_teacher_of_other_windows_runs_end_to_end(tmp_path, capsys):
    """A teacher trained with ``--horizon 16 --frame-stack 2`` distils (micro) and its student evaluates."""
    data, teacher, student = tmp_path / "data", tmp_path / "teacher", tmp_path / "student"
    collect_demos("metaworld/reach-v3", 3, data, progress=False)
    micro = ["--data", str(data), "--preset", "micro", "--steps", "2", "--eval-episodes", "0", "--logger", "none"]
    assert cli.main(["train-teacher", *micro, "--out", str(teacher), "--horizon", "16", "--frame-stack", "2"]) == 0
    assert cli.main(["distill", *micro, "--out", str(student), "--teacher", str(teacher)]) == 0, capsys.readouterr()
    ckpt = load_checkpoint(student, expected_kind="student", which="last")
    assert (ckpt["metadata"]["horizon"], ckpt["metadata"]["frame_stack"]) == (16, 2)
    capsys.readouterr()
    assert cli.main(["evaluate", str(student), "--episodes", "1", "--max-steps", "16", "--n-exec", "16",
                     "--no-progress"]) == 0
    assert "metaworld/reach-v3: success " in capsys.readouterr().out  # one episode rolled out on 2-frame windows


def test_stage_windows_come_from_the_config_or_the_stage():
    teacher = get_stage("teacher")
    assert teacher.data_windows(teacher.preset("micro", horizon=8, frame_stack=1)) == (8, 1)

    @dataclasses.dataclass
    class NoWindows(TrainConfig):
        pass

    with pytest.raises(TypeError, match="horizon/frame_stack"):
        Stage(name="nowin", kind="nowin", config=NoWindows, build=lambda *a: None, policy=object)
    stage = Stage(name="win", kind="win", config=NoWindows, build=lambda *a: None, policy=object,
                  windows=lambda cfg, **inputs: (5, 2))
    assert stage.data_windows(NoWindows()) == (5, 2)

"""What a stage owns: the demo windows it trains on (the teacher and Diffusion Policy from their config,
distillation from the teacher checkpoint, whose network the student copies) and its presets (its config
class's); a stage name is resolved once and the object passed down."""

from __future__ import annotations

import dataclasses
import json

import pytest

from torchrl_frmd import cli, presets, registry
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.presets import DistillConfig, DPConfig, TeacherConfig, TrainConfig
from torchrl_frmd.registry import get_stage
from torchrl_frmd.stages import Stage
from torchrl_frmd.stages import cli as stage_cli
from torchrl_frmd.stages import run as stage_run


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    data = tmp_path_factory.mktemp("windows") / "data"
    collect_demos("metaworld/reach-v3", 3, data, progress=False)
    return data


def test_distilling_a_teacher_of_other_windows_runs_end_to_end(demos, tmp_path, capsys):
    """A teacher trained with ``--horizon 16 --frame-stack 2`` distils (micro) and its student evaluates."""
    data, teacher, student = demos, tmp_path / "teacher", tmp_path / "student"
    micro = ["--data", str(data), "--preset", "micro", "--steps", "2", "--eval-episodes", "0", "--logger", "none"]
    assert cli.main(["train-teacher", *micro, "--out", str(teacher), "--horizon", "16", "--frame-stack", "2"]) == 0
    assert cli.main(["distill", *micro, "--out", str(student), "--teacher", str(teacher)]) == 0, capsys.readouterr()
    ckpt = load_checkpoint(student, expected_kind="frmd", which="last")
    assert (ckpt["metadata"]["horizon"], ckpt["metadata"]["frame_stack"]) == (16, 2)
    capsys.readouterr()
    assert cli.main(["evaluate", str(student), "--episodes", "1", "--max-steps", "16", "--n-exec", "16",
                     "--no-progress"]) == 0
    assert "metaworld/reach-v3: success " in capsys.readouterr().out  # one episode rolled out on 2-frame windows
    # by default the whole 16-action chunk runs; RANDOM noise is seeded by the first episode seed (a re-run repeats it)
    runs = []
    for i in range(2):
        out = tmp_path / f"random{i}.json"
        assert cli.main(["evaluate", str(student), "--episodes", "1", "--max-steps", "16", "--exploration", "random",
                         "--no-progress", "--out", str(out)]) == 0
        runs.append(json.loads(out.read_text()))
    assert runs[0]["n_exec"] == 16 and runs[0]["actions"] == runs[1]["actions"]


def test_stage_windows_come_from_the_config_or_the_stage():
    teacher = get_stage("teacher")
    assert teacher.data_windows(teacher.config.preset("micro", horizon=8, frame_stack=1)) == (8, 1)

    @dataclasses.dataclass
    class NoWindows(TrainConfig):
        pass

    with pytest.raises(TypeError, match="horizon/frame_stack"):
        Stage(name="nowin", kind="nowin", config=NoWindows, build=lambda *a: None, policy=object)
    stage = Stage(name="win", kind="win", config=NoWindows, build=lambda *a: None, policy=object,
                  windows=lambda cfg, **inputs: (5, 2))
    assert stage.data_windows(NoWindows()) == (5, 2)


def test_a_stage_name_is_resolved_once(demos, tmp_path, monkeypatch):
    calls = []

    def counting(name):
        calls.append(name)
        return registry.get_stage(name)

    for module in (stage_cli, stage_run):
        monkeypatch.setattr(module, "get_stage", counting)
    assert stage_cli.cli_train_teacher(["--data", str(demos), "--out", str(tmp_path / "t"), "--preset", "micro",
                                        "--steps", "1", "--eval-episodes", "0", "--logger", "none"]) == 0
    assert calls == ["teacher"]


def test_the_presets_live_on_the_config_classes():
    assert not hasattr(presets, "get_preset") and not hasattr(presets, "STAGES") and not hasattr(presets, "PRESETS")
    assert "presets" not in {f.name for f in dataclasses.fields(Stage)}
    for cls, name in ((TeacherConfig, "teacher"), (DistillConfig, "frmd"), (DPConfig, "dp")):
        assert set(cls.PRESETS) == {"micro", "cpu-small", "cpu-long", "cpu-pixels", "paper"}
        assert get_stage(name).config is cls
        assert get_stage(name).preset("micro", steps=3) == cls.preset("micro", steps=3)
    with pytest.raises(ValueError, match="unknown preset 'huge' for TeacherConfig"):
        TeacherConfig.preset("huge")

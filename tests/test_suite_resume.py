"""``frmd bench suite`` resumed with other settings, ``--out`` a file, ``--<stage>-run`` for a task not run.

Every piece of work is stubbed (demos, training writes an empty ``best.pt``, evaluation, latency, the report), so
these tests check only the suite's bookkeeping: what it refuses before any work, and what it redoes on a resume.
"""

import json
import os
import pathlib
import re

import pytest
import torch

pytest.importorskip("metaworld")

from torchrl_frmd import suite  # noqa: E402
from torchrl_frmd.evaluation import EvalResult  # noqa: E402
from torchrl_frmd.suite import SUITE_PRESETS, SuiteError, cli, run_suite, run_task  # noqa: E402

TASK, SLUG = "metaworld/reach-v3", "metaworld_reach-v3"
ALL = "['dp', 'frmd', 'teacher']"


class _Latency:
    def to_dict(self):
        return {"p50_ms": 1.0, "nfe": 1}


@pytest.fixture
def work(monkeypatch):
    """The suite with its work stubbed; records what was trained (stage, cfg.progress), evaluated and timed."""
    done = {"train": [], "eval": [], "latency": 0}

    def demos(task, task_dir, *args, **kwargs):
        (task_dir / "data").mkdir(parents=True, exist_ok=True)
        return task_dir / "data"

    def finish_stage(stage, data, run_dir, cfg, **inputs):
        done["train"].append((stage.name, cfg.progress))
        ckpt = pathlib.Path(run_dir) / "checkpoints" / "best.pt"
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.touch()
        return ckpt

    def evaluate(policy, task, seeds, **kwargs):
        done["eval"].append(policy)
        n = len(seeds)
        return EvalResult(task, seeds=list(seeds), success=[True] * n, lengths=[5] * n, first_success=[2] * n,
                          paths=None, actions=[], call_times=[], n_exec=1, dt=0.1)

    def latency(specs, preset, **kwargs):
        done["latency"] += 1
        return {m: _Latency() for m in specs}

    prev = torch.get_num_threads()
    monkeypatch.setattr(suite, "_task_demos", demos)
    monkeypatch.setattr(suite, "finish_stage", finish_stage)
    monkeypatch.setattr(suite, "load_policy", lambda path, kind, **kw: (path, None))  # the "policy" is its path
    monkeypatch.setattr(suite, "evaluate", evaluate)
    monkeypatch.setattr(suite, "measure_latency", latency)
    monkeypatch.setattr(suite, "_external_run",
                        lambda run, stage, steps, task, preset: pathlib.Path(run) / "checkpoints" / "best.pt")
    monkeypatch.setattr(suite, "write_report", lambda out: {})
    yield done
    torch.set_num_threads(prev)


def _quiet(**kw):
    return dict(progress=False, log=lambda msg: None, **kw)


def test_a_resume_with_other_stages_or_teacher_runs_is_refused_naming_them(work, tmp_path):
    out = tmp_path / "S"
    run_suite([TASK], out, "micro", stages=["teacher"], **_quiet())
    meta = json.loads((out / "suite.json").read_text())
    assert meta["stages"] == ["teacher"] and meta["teacher_runs"] == meta["dp_runs"] == {}
    before = {k: list(v) if isinstance(v, list) else v for k, v in work.items()}
    with pytest.raises(SuiteError, match=rf"stages \['teacher'\], now \{ALL}"):  # not: teacher rows only
        run_suite([TASK], out, "micro", **_quiet())
    with pytest.raises(SuiteError, match=re.escape(f"teacher_runs.{TASK} 'unset', now '{tmp_path / 'T'}'")):
        run_suite([TASK], out, "micro", stages=["teacher"], reuse_runs={"teacher": {"reach-v3": str(tmp_path / "T")}},
                  **_quiet())
    assert work == before  # refused before any work


def test_an_old_results_dir_counts_as_all_stages_and_no_teacher_runs(work, tmp_path):
    out = tmp_path / "S"
    run_suite([TASK], out, "micro", **_quiet())
    meta = json.loads((out / "suite.json").read_text())
    for key in ("stages", "teacher_runs", "frmd_runs", "dp_runs"):  # written before these were recorded
        meta.pop(key)
    (out / "suite.json").write_text(json.dumps(meta))
    trained = list(work["train"])
    run_suite([TASK], out, "micro", **_quiet())
    assert work["train"] == trained
    with pytest.raises(SuiteError, match=rf"stages \{ALL}, now \['dp'\]"):
        run_suite([TASK], out, "micro", stages=["dp"], **_quiet())


def test_progress_is_no_setting_of_the_results_and_reaches_every_stage(work, tmp_path):
    args = ["suite", "--preset", "cpu-small", "--tasks", TASK, "--stages", "dp", "--out", str(tmp_path / "S")]
    assert cli([*args, "--no-progress"]) == 0
    assert work["train"] == [("dp", False)] and len(work["eval"]) == 1
    meta = json.loads((tmp_path / "S" / "suite.json").read_text())
    assert "progress" not in meta["preset_fields"]["stage_overrides"]["dp"]
    os.remove(tmp_path / "S" / SLUG / "task_result.json")
    assert cli(args) == 0  # accepted
    assert work["train"][-1] == ("dp", True) and len(work["eval"]) == 1  # same checkpoint: its evaluation reused


def test_the_refusal_names_every_differing_field_with_both_values(work, tmp_path):
    import dataclasses

    micro = SUITE_PRESETS["micro"]
    dp = {**micro.stage_overrides["dp"], "steps": 7}
    changed = dataclasses.replace(micro, episodes=3, stage_overrides={**micro.stage_overrides, "dp": dp})
    run_suite([TASK], tmp_path / "S", changed, preset_name="micro", stages=["dp"], **_quiet())
    with pytest.raises(SuiteError) as e:
        run_suite([TASK], tmp_path / "S", "micro", stages=["dp"], **_quiet())
    assert "episodes 3, now 2" in str(e.value) and "stage_overrides.dp.steps 7, now 'unset'" in str(e.value)
    with pytest.raises(SuiteError, match="preset 'micro', now 'cpu-small'"):
        run_suite([TASK], tmp_path / "S", "cpu-small", stages=["dp"], **_quiet())


def test_an_evaluation_of_another_checkpoint_is_redone_and_a_result_of_other_stages_finished_again(
        work, tmp_path, monkeypatch):
    task_dir = tmp_path / SLUG
    run_task(TASK, task_dir, SUITE_PRESETS["micro"], stages=["dp"], **_quiet())
    ckpt, ev = str(task_dir / "dp_s0" / "checkpoints" / "best.pt"), task_dir / "eval" / "dp_s0.json"
    monkeypatch.chdir(tmp_path)
    for recorded, evaluations in ((os.path.relpath(ckpt), 1), ("/elsewhere/best.pt", 2)):  # the same file, another
        res = json.loads(ev.read_text())
        res["info"]["checkpoint"] = recorded
        ev.write_text(json.dumps(res))
        os.remove(task_dir / "task_result.json")
        run_task(TASK, task_dir, SUITE_PRESETS["micro"], stages=["dp"], **_quiet())
        assert len(work["eval"]) == evaluations
    assert work["eval"][-1] == ckpt and json.loads(ev.read_text())["info"]["checkpoint"] == ckpt
    assert work["latency"] == 1  # the same checkpoint: latency.json reused
    result = run_task(TASK, task_dir, SUITE_PRESETS["micro"], **_quiet())  # task_result.json has the dp rows only
    assert set(result["methods"]) == {"teacher", "teacher-1", "frmd", "dp"} and work["latency"] == 2
    assert sorted(os.path.basename(os.path.dirname(os.path.dirname(p))) for p in work["eval"][2:]) == [
        "frmd_s0", "teacher_s0", "teacher_s0"]  # dp's evaluation of this checkpoint is reused


def test_out_that_is_a_file_is_refused_by_name(work, tmp_path, capsys):
    f = tmp_path / "results.txt"
    f.write_text("mine")
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(f), "--no-progress"]) == 1
    assert f"--out {f} is a file, not a results directory" in capsys.readouterr().err
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(f / "sub"), "--no-progress"]) == 1
    assert f"cannot create the results directory --out {f / 'sub'}" in capsys.readouterr().err
    assert f.read_text() == "mine" and work["train"] == []


@pytest.mark.parametrize("flags, message", [
    (["--teacher-run", "metaworld_reach-v3=T"], f"'metaworld_reach-v3' is not a task id (tasks being run: {TASK})"),
    (["--teacher-run", "metaworld/drawer-open-v3=T"],
     f"'metaworld/drawer-open-v3' is not among the tasks being run (tasks being run: {TASK})"),
    (["--teacher-run", f"{TASK}=T", "--stages", "dp"], "the stages trained (dp) do not include the teacher"),
    (["--dp-run", f"{TASK}=T", "--stages", "teacher"], "the stages trained (teacher) do not include the dp"),
    (["--frmd-run", f"{TASK}=S"], f"--frmd-run {TASK}=S: the frmd trains from the teacher, which this suite would "
                                  f"train anew for {TASK}; give the teacher run it was trained from too"),
    (["--dp-run", f"{TASK}=A", "--dp-run", "reach-v3=B"], f"--dp-run reach-v3=B: {TASK} is given a dp run twice"),
])
def test_a_teacher_run_that_would_be_ignored_is_refused_before_any_work(work, tmp_path, capsys, flags, message):
    out = tmp_path / "S"
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(out), "--no-progress", *flags]) == 1
    assert message in capsys.readouterr().err
    assert not out.exists() and work["train"] == []


def test_a_teacher_run_given_by_its_bare_task_name_is_used_and_recorded(work, tmp_path):
    out, teacher = tmp_path / "S", tmp_path / "T"
    with pytest.raises(SystemExit):  # given twice: a usage error
        cli(["suite", "--tasks", TASK, "--teacher-run", "reach-v3=A", "--teacher-run", "reach-v3=B"])
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(out), "--no-progress", "--teacher-run",
                f"reach-v3={teacher}"]) == 0
    assert [s for s, _ in work["train"]] == ["dp", "frmd"]  # the teacher is reused, not trained
    assert json.loads((out / "suite.json").read_text())["teacher_runs"] == {TASK: str(teacher)}
    assert json.loads((out / SLUG / "task_result.json").read_text())["reused_runs"] == {"teacher": str(teacher)}


def test_a_dp_run_is_reused_and_a_resume_without_it_is_refused(work, tmp_path):
    """Diffusion Policy kept from an earlier run while the teacher is trained again (a new teacher recipe)."""
    out, dp = tmp_path / "S", tmp_path / "D"
    args = ["suite", "--preset", "micro", "--tasks", TASK, "--out", str(out), "--no-progress"]
    assert cli([*args, "--dp-run", f"{TASK}={dp}"]) == 0
    assert [s for s, _ in work["train"]] == ["teacher", "frmd"]  # the dp is reused, not trained
    assert sorted(os.path.basename(os.path.dirname(os.path.dirname(p))) for p in work["eval"]) == [
        "D", "frmd_s0", "teacher_s0", "teacher_s0"]  # its row evaluates the reused checkpoint
    meta = json.loads((out / "suite.json").read_text())
    assert meta["dp_runs"] == {TASK: str(dp)} and meta["teacher_runs"] == {}
    assert json.loads((out / SLUG / "task_result.json").read_text())["reused_runs"] == {"dp": str(dp)}
    with pytest.raises(SuiteError, match=re.escape(f"dp_runs.{TASK} '{dp}', now 'unset'")):
        run_suite([TASK], out, "micro", **_quiet())  # it would train a dp and mix the two in one table
    assert [s for s, _ in work["train"]] == ["teacher", "frmd"]


@pytest.mark.parametrize("preset, trained_on, message", [
    ("micro", "metaworld/drawer-open-v3", f"was trained on 'metaworld/drawer-open-v3', not {TASK}"),
    ("cpu-pixels", TASK, "was trained on 'state' observations but the preset trains on 'proprio+pixels'"),
])
def test_a_reused_run_of_another_task_or_other_observations_is_refused_before_any_work(
        tmp_path, capsys, monkeypatch, toy_dataset, preset, trained_on, message):
    """A real (2-step) Diffusion Policy run, not a stub: its rows would score it on what it never saw."""
    from torchrl_frmd.presets import DPConfig
    from torchrl_frmd.stages import run_stage

    data = toy_dataset(tmp_path / "data", obs_dim=39, action_dim=4, task=trained_on)
    run_stage("dp", data, tmp_path / "D", DPConfig.preset("micro", steps=2, eval_episodes=0, progress=False))
    monkeypatch.setattr(suite, "run_task", lambda *a, **k: pytest.fail("a task ran before the refusal"))
    out = tmp_path / "S"
    assert cli(["suite", "--preset", preset, "--tasks", TASK, "--out", str(out), "--no-progress",
                "--dp-run", f"{TASK}={tmp_path / 'D'}"]) == 1
    assert f"--dp-run {TASK}={tmp_path / 'D'}: dp run {tmp_path / 'D'} {message}" in capsys.readouterr().err
    assert not out.exists()

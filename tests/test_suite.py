"""``frmd bench suite`` end to end (micro preset, one MetaWorld task), resumability, report files, latency."""

import json
import math
import os

import pytest
import torch

pytest.importorskip("metaworld")

from torchrl_frmd import plots  # noqa: E402
from torchrl_frmd.suite import (METHODS, SUITE_PRESETS, SuiteError, aggregate_success, cli,  # noqa: E402
                                run_suite, write_report)

TASK = "metaworld/drawer-open-v3"
SLUG = "metaworld_drawer-open-v3"


@pytest.fixture(scope="module")
def suite_dir(tmp_path_factory):
    prev = torch.get_num_threads()
    out = tmp_path_factory.mktemp("suite") / "results"
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(out), "--no-progress"]) == 0
    torch.set_num_threads(prev)
    return out


def test_every_table_and_plot_is_written(suite_dir):
    import matplotlib.image as mpimg

    for name in ("success_table.md", "latency_table.md", "smoothness_table.md", "results.json", "report.md",
                 "suite.json"):
        assert (suite_dir / name).stat().st_size > 100, name
    for kind in ("learning_curves", "trajectories", "latency"):
        png = suite_dir / f"{kind}_{SLUG}.png"
        img = mpimg.imread(str(png))
        assert img.ndim == 3 and img.shape[0] > 150 and img.shape[1] > 300, (kind, img.shape)
        assert img[..., :3].std() > 0.01  # not a blank canvas
        assert png.stat().st_size < 300_000  # small enough to commit
        assert f"({png.name})" in (suite_dir / "report.md").read_text()
    table = (suite_dir / "success_table.md").read_text()
    assert "mean of tier means" in table and "mean over tasks" in table and "teacher, 1 step" in table
    assert TASK in (suite_dir / "smoothness_table.md").read_text()


def test_results_hold_every_method_with_latency_and_metrics(suite_dir):
    res = json.loads((suite_dir / SLUG / "task_result.json").read_text())
    assert res["tier"] == "easy" and res["episodes"] == SUITE_PRESETS["micro"].episodes
    assert set(res["methods"]) == set(METHODS)
    for m in METHODS:
        run = res["methods"][m]["0"]
        assert run["episodes"] == 2 and 0 <= run["success_rate"] <= 1
        assert "nonsmooth_robust/all" in run["metrics"]
    lat = res["latency"]
    assert [lat[m]["nfe"] for m in METHODS] == [2, 1, 1, 2]  # micro: teacher 2 steps, DP 2 DDIM steps
    assert all(lat[m]["flops"] > 0 and lat[m]["p50_ms"] > 0 for m in METHODS)
    assert lat["teacher"]["flops"] == pytest.approx(2 * lat["teacher-1"]["flops"], rel=0.05)  # NFE-proportional
    for m in ("teacher", "frmd", "dp"):  # the engine evaluated at the end of training: one curve point
        steps, values = res["curves"][m]["0"]
        assert steps[-1] == 30 and len(values) == len(steps)


def test_plots_have_the_expected_series(suite_dir):
    import matplotlib.pyplot as plt

    res = json.loads((suite_dir / SLUG / "task_result.json").read_text())
    curves = {m: [tuple(v) for v in res["curves"][m].values()] for m in ("teacher", "frmd", "dp")}
    fig = plots.plot_learning_curves(curves)
    assert [ln.get_label().split(" ")[0] for ln in fig.axes[0].lines] == ["teacher", "frmd", "dp"]
    plt.close(fig)
    fig = plots.plot_latency(res["latency"])
    assert len(fig.axes[0].patches) == len(METHODS)
    plt.close(fig)


def test_resume_skips_finished_work_and_redoes_only_what_is_missing(suite_dir):
    ckpt = suite_dir / SLUG / "teacher_s0" / "checkpoints" / "last.pt"
    mtime = ckpt.stat().st_mtime_ns
    logs = []
    run_suite([TASK], suite_dir, "micro", progress=False, log=logs.append)
    assert logs == []  # a finished task is never recomputed
    os.remove(suite_dir / SLUG / "task_result.json")
    os.remove(suite_dir / SLUG / "eval" / "dp_s0.json")
    run_suite([TASK], suite_dir, "micro", progress=False, log=logs.append)
    assert [m for m in logs if "evaluating" in m] == [f"{TASK}: evaluating dp seed 0 on 2 episodes"]
    assert ckpt.stat().st_mtime_ns == mtime  # training was not redone
    assert (suite_dir / SLUG / "task_result.json").exists()


def test_results_dir_from_another_version_or_preset_is_rejected(suite_dir, tmp_path):
    meta = json.loads((suite_dir / "suite.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / "suite.json").write_text(json.dumps({**meta, "suite_format_version": 999}))
    with pytest.raises(SuiteError, match="another version"):
        run_suite([TASK], other, "micro", progress=False)
    with pytest.raises(SuiteError, match="preset"):
        run_suite([TASK], suite_dir, "cpu-small", progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("x")
    with pytest.raises(SuiteError, match="not a suite results directory"):
        run_suite([TASK], junk, "micro", progress=False)
    with pytest.raises(ValueError, match="unknown task"):
        run_suite(["metaworld/drawer-opn-v3"], tmp_path / "new", "micro", progress=False)


def test_a_results_dir_without_the_newer_preset_fields_still_resumes(suite_dir, tmp_path):
    """A results directory written before a preset field existed resumes: the field counts as its default."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(suite_dir, old)
    meta = json.loads((old / "suite.json").read_text())
    for field in ("obs", "image_size", "camera"):  # the fields the pixel presets added
        meta["preset_fields"].pop(field)
    (old / "suite.json").write_text(json.dumps(meta))
    logs = []
    run_suite([TASK], old, "micro", progress=False, log=logs.append)
    assert logs == []  # accepted, and the finished task is not recomputed
    meta["preset_fields"]["episodes"] += 1  # a real difference is still refused
    (old / "suite.json").write_text(json.dumps(meta))
    with pytest.raises(SuiteError, match="with other settings"):
        run_suite([TASK], old, "micro", progress=False)


def test_report_can_be_rebuilt_from_results(suite_dir):
    files = write_report(suite_dir)
    assert set(files) >= {"success_table.md", "latency_table.md", "smoothness_table.md", "report.md"}


def test_both_aggregations_reproduce_the_paper_convention():
    """Tier means 99.2 / 66.3 / 29.0 over 4 / 5 / 3 tasks: mean of tier means 64.8, mean over tasks 67.9."""
    def task(i, tier, rate):
        run = {"success_rate": rate, "successes": round(rate * 1000), "episodes": 1000}
        return {"task": f"t{i}", "tier": tier, "methods": {"m": {"0": run}}}

    rs = ([task(i, "easy", 0.992) for i in range(4)] + [task(i + 4, "medium", 0.663) for i in range(5)]
          + [task(i + 9, "hard", 0.290) for i in range(3)])
    agg = aggregate_success(rs, "m")
    assert math.isclose(agg["mean_of_tier_means"], (0.992 + 0.663 + 0.290) / 3)
    assert round(100 * agg["mean_of_tier_means"], 1) == 64.8 and round(100 * agg["task_mean"], 1) == 67.9
    lo, hi = agg["mot_ci95"]
    assert lo < agg["mean_of_tier_means"] < hi and hi - lo < 0.05
    assert agg["task_ci95"][0] < agg["task_mean"] < agg["task_ci95"][1]


def test_isolated_latency_of_checkpoints(suite_dir):
    from torchrl_frmd.bench import time_isolated

    ck = suite_dir / SLUG
    specs = {"frmd": {"path": str(ck / "frmd_s0"), "kind": "frmd"},
             "dp": {"path": str(ck / "dp_s0"), "kind": "dp"}}
    stats = time_isolated("checkpoints", {"checkpoints": specs}, threads=1,
                          interleaved=True, warmup=2, iters=4, rounds=2)
    assert set(stats) == {"frmd", "dp"} and stats["dp"].nfe == 2 and stats["frmd"].nfe == 1
    assert len(stats["frmd"].times_ms) == 4 and stats["frmd"].threads == 1


@pytest.fixture(scope="module")
def two_seed_dir(tmp_path_factory):
    """Diffusion Policy alone (the fastest stage) with training seeds 0 and 1."""
    prev = torch.get_num_threads()
    out = tmp_path_factory.mktemp("suite2") / "results"
    assert cli(["suite", "--preset", "micro", "--tasks", TASK, "--stages", "dp", "--seeds", "0", "1", "--out",
                str(out), "--no-progress"]) == 0
    torch.set_num_threads(prev)
    return out


def test_every_training_seed_is_trained_evaluated_and_aggregated(two_seed_dir):
    task = two_seed_dir / SLUG
    assert (task / "dp_s0" / "checkpoints" / "last.pt").is_file() and (task / "dp_s1" / "checkpoints").is_dir()
    assert sorted(p.name for p in (task / "eval").iterdir()) == ["dp_s0.json", "dp_s1.json"]
    res = json.loads((two_seed_dir / "results.json").read_text())["results"][0]
    assert res["seeds"] == [0, 1] and set(res["methods"]["dp"]) == {"0", "1"}
    dp = res["smoothness"]["methods"]["dp"]
    assert dp["seeds"] == 2 and dp["episodes"] == 4  # 2 episodes per seed, pooled
    rates = [res["methods"]["dp"][s]["success_rate"] for s in ("0", "1")]
    agg = json.loads((two_seed_dir / "results.json").read_text())["aggregates"]["dp"]
    assert agg["tier_seed_means"]["easy"] == pytest.approx({"0": rates[0], "1": rates[1]})
    row = next(ln for ln in (two_seed_dir / "success_table.md").read_text().splitlines() if ln.startswith(f"| {TASK}"))
    assert " ± " in row


def test_reevaluate_suite_rescores_every_seed_with_the_same_tables(two_seed_dir):
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "reevaluate_suite.py"
    spec = importlib.util.spec_from_file_location("_reevaluate_suite", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(two_seed_dir), "--latent", "zero"]) == 0
    evals = two_seed_dir / SLUG / "eval_zero"
    assert sorted(p.name for p in evals.iterdir()) == ["dp_s0.json", "dp_s1.json"]
    det = json.loads((two_seed_dir / SLUG / "eval" / "dp_s1.json").read_text())
    again = json.loads((evals / "dp_s1.json").read_text())
    assert again["info"]["checkpoint"] == det["info"]["checkpoint"] and "dp_s1" in again["info"]["checkpoint"]
    assert again["info"]["max_steps"] == det["info"]["max_steps"] == SUITE_PRESETS["micro"].eval_max_steps
    smooth = (two_seed_dir / "smoothness_table_zero.md").read_text()
    assert f"| {TASK} | Diffusion Policy | " in smooth and " / 4 |" in smooth
    assert " ± " in (two_seed_dir / "success_table_zero.md").read_text()


def test_held_out_demos_are_collected_once_and_reach_the_stages_that_train_from_demos(tmp_path):
    import dataclasses

    from torchrl_frmd.data import DemoDataset
    from torchrl_frmd.registry import get_stage
    from torchrl_frmd.suite import _stage_config, run_task
    from torchrl_frmd.tasks import HELDOUT_SEED_BASE

    preset = dataclasses.replace(SUITE_PRESETS["micro"], heldout_demos=2)
    held = tmp_path / "h"
    # distillation trains from the teacher, not from demos alone: it gets no held-out data
    assert _stage_config(get_stage("teacher"), preset, 0, None, held).heldout_data == str(held)
    assert _stage_config(get_stage("dp"), preset, 0, None, held).heldout_data == str(held)
    assert _stage_config(get_stage("frmd"), preset, 0, None, held).heldout_data == ""
    task_dir = tmp_path / SLUG
    run_task(TASK, task_dir, preset, stages=["teacher"], progress=False, log=lambda msg: None)
    seeds = DemoDataset(task_dir / "heldout").raw["episode_seed"].unique().tolist()
    assert len(seeds) == 2 and min(seeds) >= HELDOUT_SEED_BASE
    last = json.loads((task_dir / "teacher_s0" / "eval_history.jsonl").read_text().splitlines()[-1])
    assert last["heldout_loss"] > 0 and last["train_loss"] > 0
    assert SUITE_PRESETS["cpu-long"].heldout_demos == 50 and SUITE_PRESETS["cpu-small"].heldout_demos == 0

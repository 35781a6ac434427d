"""benchmarks/bench_latency.py: the paired per-round ratio and a tiny end-to-end run (timings are not asserted)."""

import importlib.util
import json
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_latency.py"
spec = importlib.util.spec_from_file_location("_bench_latency", _PATH)
bl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bl)


def test_paired_ratio_is_taken_within_each_round():
    # round 2 is a slow minute for both sides: the pooled medians would mix it, the paired ratio does not
    teacher = {"round_p50": [10.0, 30.0, 9.0]}
    frmd = {"round_p50": [1.0, 3.0, 1.0]}
    lo, med, hi = bl._paired(teacher, frmd, ceiling=10)
    assert (lo, med, hi) == pytest.approx((0.9, 1.0, 1.0))
    assert bl._paired({"round_p50": [1.0]}, {"round_p50": [1.0, 2.0]}, 1) is None  # mismatched rounds
    assert bl._paired({}, frmd, 1) is None  # results written before the column existed


def test_tiny_run_writes_rounds_and_the_paired_column(tmp_path, capsys):
    out = tmp_path / "lat.json"
    rc = bl.main(["--threads", "1", "--modes", "eager", "--steps", "2", "--warmup", "1", "--iters", "4",
                  "--rounds", "2", "--arch", "obs_dim=5,action_dim=2,dt=0.1,n_layers=1,d_model=16,n_heads=2",
                  "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())[0]["modes"]["eager"]
    assert set(res) == {"frmd_1", "teacher_2", "bare_forward"}
    assert len(res["teacher_2"]["round_p50"]) == 2 and res["teacher_2"]["nfe"] == 2
    printed = capsys.readouterr().out
    row = next(line for line in printed.splitlines() if line.startswith("| eager | teacher_2 |"))
    assert row.count("|") == 16 and "(" in row.split("|")[-2]  # the paired "median (min-max)" cell is filled


def test_check_cost_times_each_policy_beside_its_unchecked_twin(tmp_path, capsys):
    out = tmp_path / "lat.json"
    rc = bl.main(["--threads", "1", "--modes", "eager", "--steps", "2", "--warmup", "1", "--iters", "4",
                  "--rounds", "2", "--arch", "obs_dim=5,action_dim=2,dt=0.1,n_layers=1,d_model=16,n_heads=2",
                  "--check-cost", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())[0]
    assert set(res["modes"]["eager"]) == {"frmd_1", "teacher_2", "bare_forward"}  # twins stay out of the rounds
    cost = res["check_cost"]["eager"]
    assert set(cost) == {"frmd_1", "teacher_2"} and cost["frmd_1"]["pairs"] == 4
    printed = capsys.readouterr().out
    assert any(line.startswith("| eager | frmd_1 | 4 |") for line in printed.splitlines())

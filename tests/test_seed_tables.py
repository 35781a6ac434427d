"""benchmarks/seed_tables.py: per-seed suite results kept as small summaries, merged back into the suite's tables.

The pooled smoothness of the merged table must equal what the report computes from the concatenated episodes
(:func:`torchrl_frmd.report.smoothness_stats` over every seed's evaluation), and the success cells the mean ± std
over seeds with the pooled Wilson interval; these are checked on hand-made evaluations of two seed directories.
"""

import importlib.util
import json
import pathlib

import pytest

from torchrl_frmd.evaluation import EvalResult
from torchrl_frmd.report import smoothness_stats

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "seed_tables.py"
spec = importlib.util.spec_from_file_location("_seed_tables", _PATH)
st = importlib.util.module_from_spec(spec)
spec.loader.exec_module(st)
TASK, SLUG = "metaworld/dial-turn-v3", "metaworld_dial-turn-v3"


def _eval(success, robust):
    n = len(success)
    return EvalResult(TASK, seeds=list(range(n)), success=success, lengths=[10] * n,
                      first_success=[3 if s else -1 for s in success], paths=None, actions=[], call_times=[],
                      n_exec=12, dt=0.0125, metrics={"nonsmooth_robust": robust, "ldlj": [-10.0] * n})


def _suite_dir(root: pathlib.Path, seed: int, evals: dict) -> pathlib.Path:
    task_dir = root / SLUG
    for sub, rows in evals.items():
        (task_dir / sub).mkdir(parents=True)
        for row, ev in rows.items():
            ev.to_json(str(task_dir / sub / f"{row}_s{seed}.json"))
    rows = evals["eval"]
    (task_dir / "task_result.json").write_text(json.dumps({
        "task": TASK, "tier": "easy", "seeds": [seed], "labels": {"frmd": "FRMD (1 step)", "dp": "Diffusion Policy"},
        "methods": {m: {str(seed): {}} for m in rows}, "curves": {"frmd": {str(seed): [[500], [0.5]]}}}))
    return root


def test_summaries_merge_into_the_suite_tables_with_pooled_episodes(tmp_path, capsys):
    a = {"frmd": _eval([True, True, False, True], [1, 2, 9, 3]), "dp": _eval([True, False, False, False], [4, 8, 8, 8])}
    b = {"frmd": _eval([True, False, False, False], [5, 7, 7, 7]), "dp": _eval([True, True, True, False], [2, 2, 2, 6])}
    d0 = _suite_dir(tmp_path / "s0", 0, {"eval": a, "eval_random": a})
    d1 = _suite_dir(tmp_path / "s1", 1, {"eval": b})
    out = tmp_path / "seeds"
    written = st.summarize([d0, d1], out)
    assert sorted(p.name for p in written) == [f"{SLUG}_s0_deterministic.json", f"{SLUG}_s0_random.json",
                                               f"{SLUG}_s1_deterministic.json"]
    merged = st.merge([json.loads(p.read_text()) for p in written])
    det = merged["deterministic"][0]
    assert det["seeds"] == [0, 1] and det["methods"]["frmd"]["1"]["success_rate"] == 0.25
    for row in ("frmd", "dp"):  # pooled from means and counts = computed from the concatenated episodes
        assert det["smoothness"]["methods"][row]["metrics"] == smoothness_stats([a[row], b[row]])["metrics"]
    ratio = det["smoothness"]["ratios"]["frmd/dp"]["success"]
    assert ratio == pytest.approx((1 + 2 + 3 + 5) / 4 / ((4 + 2 + 2 + 2) / 4))
    assert [r["seeds"] for r in merged["random"]] == [[0]]
    assert st.main(["table", *map(str, written)]) == 0
    text = capsys.readouterr().out
    # seeds 0 and 1: FRMD 75 % and 25 %, mean 50 ± 35.4 over seeds, 4 of 8 pooled
    assert "50.0 ± 35.4" in text and "| metaworld/dial-turn-v3 | 1 | 25.0 | 75.0 |" in text


def test_a_seed_summarised_twice_or_a_foreign_file_is_refused(tmp_path):
    a = {"frmd": _eval([True], [1])}
    written = st.summarize([_suite_dir(tmp_path / "s0", 0, {"eval": a})], tmp_path / "seeds")
    again = json.loads(written[0].read_text())
    with pytest.raises(ValueError, match=r"seed\(s\) \[0\] summarised twice"):
        st.merge([again, again])
    (tmp_path / "notes.json").write_text("{}")
    with pytest.raises(SystemExit):
        st.main(["table", str(tmp_path / "notes.json")])
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / f"{SLUG}_s0_deterministic.json").write_text("my notes")
    (tmp_path / "s0" / "suite.json").write_text("{}")
    with pytest.raises(SystemExit):  # never overwrites a file it did not write: a usage error, before any write
        st.main(["summarize", str(tmp_path / "s0"), "--out", str(tmp_path / "mine")])
    assert (tmp_path / "mine" / f"{SLUG}_s0_deterministic.json").read_text() == "my notes"

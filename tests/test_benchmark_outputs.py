"""Every benchmark script that writes a result file refuses, before any work, a path holding a file it did not
write: one usage error (exit 2), no traceback, the file untouched (``torchrl_frmd.files.check_writable``).

The scripts run in this process with arguments that name nothing real: a script that did its work before the
check would fail on them first, with another error.
"""

import importlib.util
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
# script -> (arguments before the output flag, the output flag)
SCRIPTS = {
    "bench_before_after": (["NO_CHECKOUT"], "--json"),
    "bench_latency": ([], "--json"),
    "cd_per_level": (["--teacher", "NO_CKPT", "--student", "NO_CKPT", "--data", "NO_DATA"], "--out"),
    "control_rate": (["NO_CKPT"], "--out"),
    "control_rate_replay": (["NO_DATA"], "--json"),
    "sampler_steps": (["NO_RUN"], "--out"),
}


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_a_benchmark_refuses_to_overwrite_a_user_file(name, tmp_path, capsys):
    before, flag = SCRIPTS[name]
    user_file = tmp_path / "notes.json"
    user_file.write_text("my own notes")
    with pytest.raises(SystemExit) as exit_info:
        _load(name).main([*before, flag, str(user_file)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Traceback" not in err
    assert str(user_file) in err and "left untouched" in err
    assert user_file.read_text() == "my own notes"

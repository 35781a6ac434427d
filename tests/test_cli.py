"""The ``frmd`` dispatcher and the generated API reference."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_frmd import cli

ROOT = Path(__file__).resolve().parents[1]


def test_help_lists_every_command(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_suggests_close_matches(capsys):
    assert cli.main(["trian-teacher"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'trian-teacher'" in err and "train-teacher" in err


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_every_command_target_exists(name):
    module_name, func_name = cli.COMMANDS[name][0].split(":")
    assert callable(getattr(importlib.import_module(module_name), func_name))


def test_demo_prodmp_runs_as_installed_script():
    out = subprocess.run([sys.executable, "-m", "torchrl_frmd.cli", "demo-prodmp", "--batch", "8"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert "max |pos(0) - init_pos| = 0.00e+00" in out


def test_api_reference_is_up_to_date():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        make_api = importlib.import_module("make_api")
    finally:
        sys.path.pop(0)
    assert (ROOT / "docs" / "api.md").read_text() == make_api.render(), "run: python docs/make_api.py"

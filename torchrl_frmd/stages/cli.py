"""The training CLIs: ``frmd train STAGE``, and ``frmd train-teacher`` / ``distill`` / ``train-dp`` (its aliases).

Every flag comes from the stage: ``--preset`` from ``Stage.presets``, one ``--field-name`` per field of
``Stage.config`` (:func:`torchrl_frmd.presets.add_config_args`), one ``--<input>`` per ``Stage.inputs``; a new
registered stage gets its command with no edit here. Under ``torchrun`` the process group is set up here
(:func:`torchrl_frmd.engine.init_distributed`) and torn down at the end.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

from torchrl_frmd.checkpoint import CheckpointError
from torchrl_frmd.engine import NonFiniteLossError
from torchrl_frmd.engine.distributed import destroy_distributed, init_distributed
from torchrl_frmd.presets import add_config_args, config_from_args
from torchrl_frmd.registry import get_stage, stage_names
from torchrl_frmd.stages.run import run_stage

__all__ = ["train_cli", "cli_train", "cli_train_teacher", "cli_distill", "cli_train_dp", "stage_parser"]


def stage_parser(name: str, prog: str | None = None) -> argparse.ArgumentParser:
    """The argparse parser of stage ``name`` (module docstring)."""
    stage = get_stage(name)
    p = argparse.ArgumentParser(prog=prog or f"frmd train {name}", description=stage.description or None,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="demo dataset directory (written by `frmd collect`)")
    p.add_argument("--out", required=True, help="run directory (checkpoints/, logs/, config.json)")
    presets = sorted(stage.presets)
    p.add_argument("--preset", default="cpu-small" if "cpu-small" in presets else (presets or [None])[0],
                   choices=presets or None,
                   help="field values to start from (see torchrl_frmd.presets); flags below override them")
    p.add_argument("--resume", action="store_true",
                   help="continue RUN_DIR/checkpoints/last.pt exactly (the config must match)")
    for item in stage.inputs:
        p.add_argument(f"--{item.replace('_', '-')}", dest=f"input_{item}", required=True,
                       help=f"{item} run directory or checkpoint file (trained by the {item!r} stage)")
    add_config_args(p, stage.config)
    return p


def train_cli(name: str, argv: Sequence[str], prog: str | None = None) -> int:
    """Parse ``argv`` for stage ``name``, train it with :func:`run_stage`; returns the exit code."""
    prog = prog or f"frmd train {name}"
    stage = get_stage(name)
    args = stage_parser(name, prog).parse_args(list(argv))
    try:
        base = stage.preset(args.preset) if args.preset else stage.config()
        cfg = config_from_args(base, args)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    inputs = {item: getattr(args, f"input_{item}") for item in stage.inputs}
    ctx = init_distributed(cfg.device)
    try:
        res = run_stage(name, args.data, args.out, cfg, resume=args.resume, **inputs)
    except (ValueError, CheckpointError, NonFiniteLossError, FileNotFoundError, ImportError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; continue with the same command plus --resume", file=sys.stderr)
        return 130
    finally:
        destroy_distributed(ctx)
    if ctx.is_main:
        best = "n/a" if res.best_success_rate is None else f"{res.best_success_rate:.2f} at step {res.best_step}"
        print(f"{prog}: {res.step} steps in {res.seconds:.0f} s; final loss {res.losses[-1] if res.losses else 'n/a'}; "
              f"best success rate {best}")
        print(f"  checkpoints: {res.best_checkpoint or res.last_checkpoint}")
        if cfg.logger == "csv":
            print(f"  logs: {pathlib.Path(args.out) / 'logs' / 'scalars'}")
    return 0


def cli_train(argv: Sequence[str]) -> int:
    """``frmd train STAGE --data DIR --out RUN_DIR [--preset ...] [--resume] [stage flags]``."""
    argv = list(argv)
    names = stage_names()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in names:
        p = argparse.ArgumentParser(prog="frmd train", description="Train a registered stage (method).")
        p.add_argument("stage", choices=names, help="; ".join(f"{n}: {get_stage(n).description}" for n in names))
        p.parse_args(argv[:1])  # prints the usage (or the error) and exits
        return 2  # pragma: no cover - argparse exits above
    return train_cli(argv[0], argv[1:])


def cli_train_teacher(argv: Sequence[str]) -> int:
    """``frmd train-teacher --data DIR --out RUN_DIR [--preset cpu-small|paper|micro] [--steps N] [--resume]``."""
    return train_cli("teacher", argv, "frmd train-teacher")


def cli_distill(argv: Sequence[str]) -> int:
    """``frmd distill --teacher RUN_DIR --data DIR --out RUN_DIR [--preset ...] [--resume]``."""
    return train_cli("distill", argv, "frmd distill")


def cli_train_dp(argv: Sequence[str]) -> int:
    """``frmd train-dp --data DIR --out RUN_DIR [--preset ...] [--resume]``."""
    return train_cli("dp", argv, "frmd train-dp")

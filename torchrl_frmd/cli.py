"""``frmd`` command line: a lazy dispatcher.

Each subcommand lives beside the code it runs and is imported only when called, so ``frmd --help``
is instant and a missing optional simulator only matters for the commands that need it.

Signals (:mod:`torchrl_frmd.interrupt`): :func:`main` handles SIGINT and SIGTERM from its first line, before the
command's (heavy) imports. A command with safe points (training, collection, the suite) stops at one and says
what it kept; any other moment stops at once with one line, no traceback. The exit code is 130 for SIGINT and
143 for SIGTERM, also when the signal came as the command was finishing (its work is then complete).
``RL_WARNINGS`` (read by torchrl at import) is checked here first: a value torchrl cannot read is named.
"""

from __future__ import annotations

import difflib
import importlib
import os
import sys

from torchrl_frmd import interrupt

#: subcommand -> (``module:function(argv)``, one-line help)
COMMANDS = {
    "demo-prodmp": ("torchrl_frmd.prodmp:cli_demo", "decode a random ProDMP chunk and print its boundary errors"),
    "collect": ("torchrl_frmd.data.collect:cli", "collect expert demonstrations into a dataset directory"),
    "import-demos": ("torchrl_frmd.data.importers:cli", "write ManiSkill/Minari/LeRobot/robomimic demos as a dataset"),
    "fit-report": ("torchrl_frmd.data.dataset:cli_fit_report", "ProDMP fit error of a dataset's chunks per num_basis"),
    "train": ("torchrl_frmd.stages.cli:cli_train", "train any registered stage: frmd train STAGE --data ... --out ..."),
    "train-teacher": ("torchrl_frmd.stages.cli:cli_train_teacher", "train the MPD teacher on a demo dataset"),
    "distill": ("torchrl_frmd.stages.cli:cli_distill", "distil a teacher into the one-step FRMD student"),
    "train-dp": ("torchrl_frmd.stages.cli:cli_train_dp", "train the Diffusion Policy baseline"),
    "evaluate": ("torchrl_frmd.evaluation.cli:cli", "roll out a checkpoint in its env and report success/smoothness"),
    "bench": ("torchrl_frmd.suite:cli", "benchmark suite: collect, train, distil, evaluate, report"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: frmd <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `frmd <command> --help` for the options of one command."]
    return "\n".join(lines)


#: the values torchrl's ``strtobool`` accepts for ``RL_WARNINGS``
_BOOLEANS = ("y", "yes", "t", "true", "on", "1", "n", "no", "f", "false", "off", "0")


def main(argv: list[str] | None = None) -> int:
    """Run ``frmd <command> [options]``; the command's exit code (module docstring: signals)."""
    with interrupt.command_guard() as guard:  # from here on a signal is recorded
        interrupt.signal_point("startup")
        argv = list(sys.argv[1:] if argv is None else argv)
        prog = "frmd" + (f" {argv[0]}" if argv and argv[0] in COMMANDS else "")
        try:
            rc = guard.call(_dispatch, argv)  # it raises inside; what follows is never cut short
        except SystemExit:
            raise
        except BaseException as e:
            if not (guard.requested or isinstance(e, KeyboardInterrupt)):
                raise
            print(f"{prog}: interrupted by {guard.signal_name}; nothing was written; run the same command again",
                  file=sys.stderr)
            return guard.exit_code
        if guard.requested and rc not in (130, 143):  # a signal the command did not report
            print(f"{prog}: {guard.signal_name} arrived as the command finished; its work is complete" if rc == 0 else
                  f"{prog}: interrupted by {guard.signal_name}; run the same command again", file=sys.stderr)
            return guard.exit_code
        return rc


def _dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    rl_warnings = os.environ.get("RL_WARNINGS")
    if rl_warnings is not None and rl_warnings.lower() not in _BOOLEANS:
        print(f"frmd: the environment variable RL_WARNINGS={rl_warnings!r} is not a boolean torchrl can read; set it "
              f"to 0 (no torchrl warnings) or 1, or unset it", file=sys.stderr)
        return 2
    if name not in COMMANDS:
        close = difflib.get_close_matches(name, COMMANDS, n=3)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        print(f"frmd: unknown command {name!r}.{hint}\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[name]
    module_name, func_name = target.split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    return int(func(rest) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

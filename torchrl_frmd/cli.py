"""``frmd`` command line: a lazy dispatcher.

Each subcommand lives beside the code it runs and is imported only when called, so ``frmd --help``
is instant and a missing optional simulator only matters for the commands that need it.
"""

from __future__ import annotations

import difflib
import importlib
import sys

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
    "evaluate": ("torchrl_frmd.eval:cli", "roll out a checkpoint in its env and report success/smoothness"),
    "bench": ("torchrl_frmd.suite:cli", "benchmark suite: collect, train, distil, evaluate, report"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: frmd <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `frmd <command> --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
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

"""Latency of the policies of two versions of this package, timed in one process, interleaved call by call.

A code change to the policy path (e.g. splitting ``MPDDenoiser.forward`` into encoder / head / decoder for the
TensorDictModules of :mod:`torchrl_frmd.modules`) must not slow the policies down. Timing the two versions in
two runs on a shared CPU mixes the change with the load of the moment; here both are imported side by side:
the *before* tree is copied into a temporary directory with its package renamed (``torchrl_frmd`` ->
``torchrl_frmd_before``), both versions build the same policies from the **same weights**, and each policy of
each version is timed (batch 1, ``inference_mode``, eager, 1 thread,
DETERMINISTIC): the policies are called in turn, call by call, in a freshly shuffled order each time (no version
always runs after the same call, e.g. a cache-flushing teacher call), so each after / before pair shares the
load of its moment; the paired ratio is summarised by its median and interquartile range.
The composed ``FRMDActor.sequential()`` of the *after* version is timed beside them.

Usage::

    git worktree add BEFORE_DIR <commit>           # the version to compare against
    python benchmarks/bench_before_after.py BEFORE_DIR --iters 300 --json out.json
    python benchmarks/bench_before_after.py BEFORE_DIR --student RUN_DIR --teacher TEACHER_RUN   # trained weights
"""

from __future__ import annotations

import argparse
import importlib
import random
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.files import check_writable_arg, json_text, marker


def import_renamed(tree: str, name: str = "torchrl_frmd_before"):
    """Import ``<tree>/torchrl_frmd`` as the package ``name`` (a renamed copy in a temporary directory)."""
    src = Path(tree) / "torchrl_frmd"
    if not (src / "__init__.py").is_file():
        raise FileNotFoundError(f"{src} is not a torchrl_frmd package (pass the root of a checkout)")
    tmp = Path(tempfile.mkdtemp(prefix="frmd_before_"))
    shutil.copytree(src, tmp / name)
    for f in (tmp / name).rglob("*.py"):
        f.write_text(re.sub(r"\btorchrl_frmd\b", name, f.read_text()))
    sys.path.insert(0, str(tmp))
    return importlib.import_module(name), tmp


def build(pkg, arch: dict, steps: int, state: dict | None):
    """FRMD (1 step) and the teacher (``steps`` steps) of package ``pkg``; weights from ``state`` if given."""
    networks = importlib.import_module(f"{pkg.__name__}.networks")
    actor = importlib.import_module(f"{pkg.__name__}.actor")
    teacher = importlib.import_module(f"{pkg.__name__}.teacher")
    normalize = importlib.import_module(f"{pkg.__name__}.normalize")
    torch.manual_seed(0)
    den = networks.MPDDenoiser(arch["obs_dim"], arch["action_dim"], dt=arch["dt"], backbone=arch["backbone"],
                               n_layers=arch["n_layers"], d_model=arch["d_model"], n_heads=arch["n_heads"],
                               dropout_attn=0.0)
    if state is not None:
        den.load_state_dict(state)
    norm = normalize.Normalizer.identity(arch["obs_dim"], arch["action_dim"])
    frmd = actor.FRMDActor(networks.ConsistencyModel(den), norm, arch["dt"]).eval()
    mpd = teacher.MPDTeacher(den, norm, arch["dt"], num_steps=steps).eval()
    return {"frmd_1": frmd, f"teacher_{steps}": mpd}, den.state_dict()


def build_from_checkpoints(pkg, student: str, teacher: str | None, steps: int):
    """FRMD from the ``student`` checkpoint (and the teacher at ``steps`` steps from ``teacher``) of package ``pkg``:
    both versions load the same files, so they hold the same weights."""
    actor = importlib.import_module(f"{pkg.__name__}.actor")
    policies = {"frmd_1": actor.FRMDActor.from_checkpoint(student)}
    if teacher is not None:
        mpd = importlib.import_module(f"{pkg.__name__}.teacher")
        policies[f"teacher_{steps}"] = mpd.MPDTeacher.from_checkpoint(teacher, num_steps=steps)
    return policies


def example(arch: dict):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    return TensorDict({"observation": torch.randn(1, 3, arch["obs_dim"], generator=g),
                       ("mp", "prev_action"): torch.rand(1, 2, arch["action_dim"], generator=g) * 2 - 1,
                       ("mp", "num_prev"): torch.full((1, 1), 2)}, [1])


class _Seq(TensorDictModuleBase):
    in_keys, out_keys = [], []

    def __init__(self, seq):
        super().__init__()
        self.seq = seq

    def forward(self, td):
        return self.seq(td)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", help="root of a checkout of the version to compare against")
    p.add_argument("--arch", default="obs_dim=39,action_dim=4,dt=0.0125,n_layers=4,d_model=128,n_heads=4,"
                                     "backbone=encoder", help="the cpu-small teacher/student network")
    p.add_argument("--steps", type=int, default=10, help="teacher sampler steps")
    p.add_argument("--iters", type=int, default=300, help="timed calls per policy and version")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--student", default=None, help="a trained FRMD checkpoint or run directory (instead of random "
                                                  "weights of --arch)")
    p.add_argument("--teacher", default=None, help="with --student: the teacher checkpoint or run directory")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.json:
        check_writable_arg(p, a.json, "evaluation", hint="give a new file name for --json")  # before the timings
    arch = {k: v for k, v in (kv.split("=") for kv in a.arch.split(","))}
    arch = {k: (v if k == "backbone" else (float(v) if k == "dt" else int(v))) for k, v in arch.items()}
    torch.set_num_threads(1)

    import torchrl_frmd as after_pkg
    before_pkg, tmp = import_renamed(a.before)
    try:
        if a.student is not None:
            after = build_from_checkpoints(after_pkg, a.student, a.teacher, a.steps)
            before = build_from_checkpoints(before_pkg, a.student, a.teacher, a.steps)
            norm = after["frmd_1"].normalizer
            arch.update(obs_dim=norm.obs_dim, action_dim=norm.action_dim)
        else:
            after, state = build(after_pkg, arch, a.steps, None)
            before, _ = build(before_pkg, arch, a.steps, state)
        td = example(arch)
        with torch.inference_mode(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for name in after:  # the two versions give the same chunk from the same weights
                diff = (after[name](td.clone())["action_chunk"] - before[name](td.clone())["action_chunk"]).abs().max()
                print(f"{name}: max |after - before| chunk difference {float(diff):.2e}")
        policies = {f"{n}/before": before[n] for n in before}
        policies.update({f"{n}/after": after[n] for n in after})
        policies["frmd_1/after-sequential"] = _Seq(after["frmd_1"].sequential())
        times: dict[str, list[float]] = {n: [] for n in policies}
        with torch.inference_mode(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(a.warmup):
                for pol in policies.values():
                    pol(td.clone())
            order, rng = list(policies), random.Random(0)
            for _ in range(a.iters):  # call by call, each policy in turn: adjacent calls share the load; the
                rng.shuffle(order)  # order is shuffled every time, so no version always follows the same call
                for name in order:
                    pol, x = policies[name], td.clone()
                    t0 = time.perf_counter()
                    pol(x)
                    times[name].append(1e3 * (time.perf_counter() - t0))

        def paired(num: str, den: str) -> dict:
            r = sorted(x / y for x, y in zip(times[num], times[den]))
            q = lambda f: r[min(len(r) - 1, int(f * len(r)))]  # noqa: E731
            return {"p50_ms": statistics.median(times[num]), "p10_ms": sorted(times[num])[len(r) // 10],
                    "ratio_median": statistics.median(r), "ratio_q25": q(0.25), "ratio_q75": q(0.75)}

        rows = {}
        print(f"\n| policy | before p50 / p10 (ms) | after p50 / p10 (ms) | after / before, paired per call: median "
              f"[IQR] over {a.iters} pairs |\n|---|---|---|---|")
        for base in after:
            b, f = paired(f"{base}/before", f"{base}/after"), paired(f"{base}/after", f"{base}/before")
            rows[base] = {"before": b, "after": f}
            print(f"| {base} | {b['p50_ms']:.3f} / {b['p10_ms']:.3f} | {f['p50_ms']:.3f} / {f['p10_ms']:.3f} | "
                  f"{f['ratio_median']:.3f} [{f['ratio_q25']:.3f}, {f['ratio_q75']:.3f}] |")
        q = paired("frmd_1/after-sequential", "frmd_1/before")
        rows["frmd_1_sequential"] = q
        print(f"| frmd_1, composed sequential() (after) | - | {q['p50_ms']:.3f} / {q['p10_ms']:.3f} | "
              f"{q['ratio_median']:.3f} [{q['ratio_q25']:.3f}, {q['ratio_q75']:.3f}] |")
        if a.json:
            atomic_write_text(a.json, json_text({**marker("evaluation"), "arch": arch, "iters": a.iters,
                                                  "rows": rows}, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

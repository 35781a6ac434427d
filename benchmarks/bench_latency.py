"""Latency of FRMD's one-step student vs the MPD teacher at 3/10/35 steps, with the bare network as the floor.

Protocol (``torchrl_frmd.bench``, ``docs/protocol.md`` §Latency): batch 1, fp32,
``torch.inference_mode()``, DETERMINISTIC exploration, inputs built before the clock, >= 30 warm-up calls and
>= 300 timed calls per policy, p50/p90/p99 per call and per env step (n_exec = 12 actions per call).

All policies of one thread setting are timed in **one process**, interleaved in rounds (FRMD, teacher-3,
teacher-10, ..., then again), so a burst of load from other jobs on this shared 2-core machine hits every
policy alike instead of biasing one ratio. Each thread count (1, 2) runs in its own fresh process
(``OMP_NUM_THREADS`` set before torch is imported).

Ratios: ``teacher_k / FRMD`` against the ceiling ``NFE_k / NFE_FRMD`` (= k for the DDIM/Euler teacher):
the policies share all per-call overhead except the network evaluations, so the ratio can only approach
the ceiling. Also ``FRMD / bare forward``: the cost of everything around the one network evaluation
(normalisation, init conditions, scalings, un-normalisation, TensorDict wiring). The last column,
``teacher_k / (k * bare forward)``, is the fraction of the ceiling that a one-NFE policy with *no* overhead at all
(the bare network call) would reach: when it is below 1, the teacher's back-to-back network evaluations inside
one call are cheaper than a stand-alone one (warm caches, one graph entry), which no one-step policy can recover.
The *paired* ratio is computed within each round (the policies' medians in that round, timed back to back) and
summarised by its median and range over the rounds: the spread of one run, which the pooled p50 hides.

p10 is printed beside the protocol's quantiles: on a shared, overloaded machine it is the least
contaminated estimate of the uncontended call time (report it as such, not as the protocol's number).

Modes: ``eager`` and a compiled fast path applied to **every** policy alike (never only one side):
``jit`` (``torch.jit.trace`` + ``freeze``) and, with ``--inductor``, ``torch.compile``. In a compiled mode each
policy compiles its whole call as one graph (``ChunkPolicy.compile``: normalisation, every network evaluation
and sampler update, un-normalisation); the bare floor compiles the network alone. ``jit-net`` traces only the
network inside every policy, for comparison (the sampler loop and the wiring stay eager).

Cost of the finite check (``--check-cost``): every policy also gets a twin with ``check_finite = False``
(``ChunkPolicy``'s screen of the inputs and the chunk for NaN/inf and a valid ``num_prev``), compiled the same way.
After the rounds, each policy and its twin are called alternately, call by call, ``--iters`` times each in the
same process, and a second table gives the per-pair difference (median and IQR) relative to the eager call
without the check and to the same mode's call. The difference is a few microseconds: only adjacent calls
resolve it on a shared CPU, where blocks of calls drift by more than that.

Usage::

    python benchmarks/bench_latency.py                      # random weights, cpu-small architecture
    python benchmarks/bench_latency.py --check-cost --steps 10 --threads 1   # what the finite check costs
    python benchmarks/bench_latency.py --teacher RUNS/teacher_drawer-open --student RUN_DIR
    python benchmarks/bench_latency.py --threads 1 2 --modes eager jit --inductor --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def build_policies(teacher: str | None, student: str | None, arch: dict, steps: list[int], sampler: str,
                   device: str = "cpu", check_cost: bool = False):
    """``{name: (policy, nfe)}`` plus the example input on ``device``; the bare network is a TensorDict module too.

    With ``check_cost`` every policy gets a twin ``"<name>/nocheck"`` (a copy with ``check_finite = False``).
    """
    import copy

    import torch
    from tensordict.nn import TensorDictModuleBase

    from torchrl_frmd.actor import ConsistencyModel, FRMDActor
    from torchrl_frmd.bench import example_input
    from torchrl_frmd.networks import MPDDenoiser
    from torchrl_frmd.normalize import Normalizer
    from torchrl_frmd.teacher import MPDTeacher

    if teacher is not None:
        from torchrl_frmd.checkpoint import load_checkpoint

        den, norm, dt = MPDTeacher.parts_from_checkpoint(load_checkpoint(teacher, expected_kind="teacher"))
    else:
        torch.manual_seed(0)
        den = MPDDenoiser(arch["obs_dim"], arch["action_dim"], dt=arch["dt"], n_layers=arch["n_layers"],
                          d_model=arch["d_model"], n_heads=arch["n_heads"], dropout_attn=0.1)
        norm, dt = Normalizer.identity(arch["obs_dim"], arch["action_dim"]), arch["dt"]
    if student is not None:
        frmd = FRMDActor.from_checkpoint(student)
    else:  # same architecture as the teacher: what distillation produces
        frmd = FRMDActor(ConsistencyModel(copy.deepcopy(den)), norm, dt)
    policies = {"frmd_1": (frmd.eval(), 1)}
    for k in steps:
        policies[f"teacher_{k}"] = (MPDTeacher(copy.deepcopy(den), norm, dt, num_steps=k, sampler=sampler).eval(),
                                    k if sampler != "heun" else 2 * k - 1)

    class Bare(TensorDictModuleBase):
        """The network alone on pre-normalised tensors: the floor of any one-NFE policy call."""

        in_keys, out_keys = [], []

        def __init__(self, net, td):
            super().__init__()
            self.net = net
            obs_n, _, y0, dy0, _ = frmd.normalized_inputs(td)
            self.args = (torch.zeros(1, den.horizon, den.action_dim, device=y0.device),
                         torch.full((1, 1, 1), 10.0, device=y0.device), obs_n, y0, dy0)

        def forward(self, td):
            self.net(*self.args)
            return td

    if check_cost:
        for name in list(policies):
            twin = copy.deepcopy(policies[name][0])
            twin.check_finite = False
            policies[f"{name}/nocheck"] = (twin, policies[name][1])
    td = example_input(frmd).to(device)  # built on the CPU (seeded generator), then moved
    for policy, _ in policies.values():
        policy.to(device)
    policies["bare_forward"] = (Bare(copy.deepcopy(den).eval().to(device), td), 1)
    return policies, td


def apply_fast_path(policies: dict, mode: str) -> None:
    """Compile every policy the same way (``jit`` or ``inductor``): each ChunkPolicy compiles its whole call
    (normalisation, sampler loop, un-normalisation: ``ChunkPolicy.compile``); the bare floor compiles the network."""
    import torch
    from torch import nn

    from torchrl_frmd.bench import TracedNetwork
    from torchrl_frmd.policy import ChunkPolicy

    class Swap(nn.Module):
        def __init__(self, orig, fast):
            super().__init__()
            self.orig, self.fast = orig, fast
            self.horizon = getattr(orig, "horizon", None)

        def forward(self, *args, **kwargs):
            return self.fast(*args, **kwargs)

    for name, (policy, _) in policies.items():
        if mode == "jit-net":  # the network alone, traced inside every policy; wiring and sampler loop eager
            if name == "bare_forward":
                owner, attr = policy, "net"
            elif name.startswith("teacher_"):
                owner, attr = policy, "denoiser"
            else:
                owner, attr = policy.consistency_model, "denoiser"
            net = getattr(owner, attr).eval()
            setattr(owner, attr, Swap(net, TracedNetwork(net)))
        elif isinstance(policy, ChunkPolicy):
            policy.compile(backend="jit" if mode == "jit" else "inductor")
        else:  # bare forward
            net = policy.net.eval()
            policy.net = Swap(net, TracedNetwork(net) if mode == "jit" else torch.compile(net, dynamic=False))


def worker(spec: dict) -> dict:
    import torch

    from torchrl_frmd.bench import hardware_string, set_threads, time_policy

    set_threads(spec["threads"])
    out = {"threads": spec["threads"], "hardware": hardware_string(), "modes": {}}
    for mode in spec["modes"]:
        policies, td = build_policies(spec["teacher"], spec["student"], spec["arch"], spec["steps"], spec["sampler"],
                                      spec.get("device", "cpu"), spec.get("check_cost", False))
        if mode != "eager":
            t0 = time.perf_counter()
            apply_fast_path(policies, mode)
            for policy, _ in policies.values():  # compile / trace outside the clock (and check agreement)
                with torch.inference_mode():
                    policy(td.clone())
            out.setdefault("compile_s", {})[mode] = time.perf_counter() - t0
        twins = {name: policies.pop(name)[0] for name in list(policies) if name.endswith("/nocheck")}
        times = {name: [] for name in policies}
        round_p50 = {name: [] for name in policies}  # per-round medians, for the paired ratios
        rounds = spec["rounds"]
        for r in range(rounds):
            for name, (policy, nfe) in policies.items():
                stats = time_policy(policy, td, warmup=spec["warmup"] if r == 0 else 5,
                                    iters=-(-spec["iters"] // rounds), threads=None, n_exec=spec["n_exec"],
                                    nfe=nfe, flops=False, name=name)
                times[name] += stats.times_ms
                round_p50[name].append(stats.p50_ms)
        res = {}
        for name, (_, nfe) in policies.items():
            t = torch.tensor(times[name], dtype=torch.float64)
            q = {f"p{p}": float(torch.quantile(t, p / 100)) for p in (10, 50, 90, 99)}
            res[name] = {"nfe": nfe, "calls": len(times[name]), **q,
                         "per_step_p50": q["p50"] / spec["n_exec"], "round_p50": round_p50[name]}
        out["modes"][mode] = res
        if twins:
            out.setdefault("check_cost", {})[mode] = {
                name: check_cost(policies[name][0], twins[f"{name}/nocheck"], td, spec["iters"], spec["warmup"])
                for name in policies if f"{name}/nocheck" in twins}
    return out


def check_cost(checked, unchecked, td, pairs: int, warmup: int) -> dict:
    """Time ``checked`` and its ``check_finite = False`` twin call by call, alternating which goes first, for
    ``pairs`` pairs: adjacent calls share the machine's state, so their difference resolves a few microseconds
    that block-wise timing on a shared CPU cannot. Times in ms; ``diff_*`` are quantiles of the per-pair
    differences (with - without)."""
    import torch

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.inference_mode(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(warmup):
            checked(td.clone()), unchecked(td.clone())
        a, b = [], []
        for i in range(pairs):
            for policy, times in ((checked, a), (unchecked, b)) if i % 2 else ((unchecked, b), (checked, a)):
                x = td.clone()
                t0 = time.perf_counter()
                policy(x)
                times.append((time.perf_counter() - t0) * 1e3)
    ta, tb = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    diff = ta - tb
    q = lambda t, p: float(torch.quantile(t, p / 100))  # noqa: E731
    return {"pairs": pairs, "with_p10": q(ta, 10), "with_p50": q(ta, 50), "without_p10": q(tb, 10),
            "without_p50": q(tb, 50), "diff_p25": q(diff, 25), "diff_p50": q(diff, 50), "diff_p75": q(diff, 75)}


def _paired(teacher: dict, frmd: dict, ceiling: float):
    """(min, median, max) over rounds of ``teacher_p50 / FRMD_p50 / ceiling`` within each round, or None.

    Each round times every policy back to back, so a slow minute of the shared machine hits both sides of a
    round's ratio alike; the spread over rounds shows how far one run can be trusted.
    """
    a, b = teacher.get("round_p50"), frmd.get("round_p50")
    if not a or not b or len(a) != len(b):
        return None
    ratios = sorted(x / y / ceiling for x, y in zip(a, b))
    n = len(ratios)
    median = ratios[n // 2] if n % 2 else (ratios[n // 2 - 1] + ratios[n // 2]) / 2
    return ratios[0], median, ratios[-1]


def table(results: list[dict], n_exec: int) -> str:
    lines = []
    for res in results:
        lines.append(f"\n### {res['threads']} thread(s) — {res['hardware']}\n")
        if res.get("compile_s"):
            lines.append("compile/trace time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in res["compile_s"].items())
                         + "\n")
        lines.append("| mode | policy | NFE | p50 ms | p90 ms | p99 ms | per env step p50 ms (n_exec=%d) | "
                     "teacher/FRMD p50 | ceiling | ratio/ceiling | vs bare forward | p10 ms | ratio/ceiling p10 | "
                     "teacher/bare p50 / ceiling | paired ratio/ceiling, median (range) over rounds |" % n_exec)
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for mode, rows in res["modes"].items():
            f = rows["frmd_1"]["p50"]
            bare = rows["bare_forward"]["p50"]
            f10, bare10 = rows["frmd_1"]["p10"], rows["bare_forward"]["p10"]
            for name, r in rows.items():
                ratio = ceil = rc = vs = rc10 = rb = rp = ""
                if name.startswith("teacher_"):
                    ratio, ceil = r["p50"] / f, r["nfe"] / rows["frmd_1"]["nfe"]
                    rc, rc10 = f"{ratio / ceil:.3f}", f"{r['p10'] / f10 / ceil:.3f}"
                    rb = f"{r['p50'] / bare / r['nfe']:.3f}"  # what a one-NFE call with no overhead would reach
                    paired = _paired(r, rows["frmd_1"], ceil)
                    rp = "" if paired is None else f"{paired[1]:.3f} ({paired[0]:.3f}-{paired[2]:.3f})"
                    ratio, ceil = f"{ratio:.2f}x", f"{ceil:.0f}x"
                if name == "frmd_1":
                    vs = f"{f / bare:.3f}x (p10 {f10 / bare10:.3f}x)"
                lines.append(f"| {mode} | {name} | {r['nfe']} | {r['p50']:.3f} | {r['p90']:.3f} | {r['p99']:.3f} | "
                             f"{r['per_step_p50']:.4f} | {ratio} | {ceil} | {rc} | {vs} | {r['p10']:.3f} | {rc10} | "
                             f"{rb} | "
                             f"{rp} |")
        lines += check_cost_table(res)
    return "\n".join(lines)


def check_cost_table(res: dict) -> list[str]:
    """The finite check's cost per mode and policy (empty when the run had no ``--check-cost``).

    The cost is relative to the policy's **eager** call without the check (what the ≤ 3 % target refers to) and
    to the same mode's call."""
    costs = res.get("check_cost")
    if not costs:
        return []
    lines = ["", "finite check: each call with and without ChunkPolicy's NaN/inf screen, alternated call by call", "",
             "| mode | policy | pairs | p50 ms with | p50 ms without | p10 ms with | p10 ms without | "
             "per-pair difference, median (IQR) us | / eager call | / this mode's call |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    eager = costs.get("eager", {})
    for mode, rows in costs.items():
        for name, c in rows.items():
            base = eager.get(name, c)["without_p50"]
            d = c["diff_p50"]
            lines.append(f"| {mode} | {name} | {c['pairs']} | {c['with_p50']:.3f} | {c['without_p50']:.3f} | "
                         f"{c['with_p10']:.3f} | {c['without_p10']:.3f} | {d * 1e3:+.1f} "
                         f"({c['diff_p25'] * 1e3:+.1f} to {c['diff_p75'] * 1e3:+.1f}) | {d / base * 100:+.2f}% | "
                         f"{d / c['without_p50'] * 100:+.2f}% |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--teacher", default=None, help="teacher run dir / checkpoint (default: random cpu-small net)")
    p.add_argument("--student", default=None, help="student run dir / checkpoint (default: a copy of the teacher)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--modes", nargs="+", default=["eager", "jit"], choices=["eager", "jit", "jit-net", "inductor"],
                   help="jit: each policy's whole call traced (ChunkPolicy.compile); jit-net: only the network "
                        "traced inside each policy (the wiring and the sampler loop stay eager)")
    p.add_argument("--inductor", action="store_true", help="add the torch.compile mode (minutes to compile here)")
    p.add_argument("--steps", type=int, nargs="+", default=[3, 10, 35], help="teacher sampler steps")
    p.add_argument("--sampler", default="ddim", help="teacher sampler (ddim/euler: 1 NFE per step)")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds per policy (iters split over them)")
    p.add_argument("--n-exec", type=int, default=12)
    p.add_argument("--device", default="cpu", help="cpu or cuda (GPU timings synchronise before each clock read)")
    p.add_argument("--arch", default="obs_dim=39,action_dim=4,dt=0.0125,n_layers=4,d_model=128,n_heads=4",
                   help="random-network architecture when no --teacher is given (cpu-small preset, MetaWorld)")
    p.add_argument("--check-cost", action="store_true",
                   help="also time every policy without its finite check (check_finite=False), side by side")
    p.add_argument("--json", default=None, help="also write the raw results here")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker is not None:
        print(json.dumps(worker(json.loads(a.worker))))
        return 0
    from torchrl_frmd.checkpoint import atomic_write_text  # here, not at the top: a worker sets its threads first
    from torchrl_frmd.files import check_writable_arg, json_text

    if a.json:  # a new file (its list of results carries no marker to prove an older one is ours)
        check_writable_arg(p, a.json, "evaluation", hint="give a new file name for --json")
    if a.warmup < 30 or a.iters < 300:
        print("note: below the protocol's 30 warm-up / 300 timed calls", file=sys.stderr)
    arch = {}
    for item in a.arch.split(","):
        k, v = item.split("=")
        arch[k] = float(v) if k == "dt" else int(v)
    modes = list(dict.fromkeys(a.modes + (["inductor"] if a.inductor else [])))
    results = []
    for threads in a.threads:
        spec = dict(threads=threads, modes=modes, teacher=a.teacher, student=a.student, arch=arch, steps=a.steps,
                    sampler=a.sampler, warmup=a.warmup, iters=a.iters, rounds=a.rounds, n_exec=a.n_exec,
                    device=a.device, check_cost=a.check_cost)
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], capture_output=True,
                              text=True, env=env)
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
            return 1
        results.append(json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1]))
        print(table(results[-1:], a.n_exec), flush=True)
    if a.json:
        atomic_write_text(a.json, json_text(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

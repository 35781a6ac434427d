"""Inference-latency protocol of ``docs/protocol.md`` §Latency: how a policy call is timed.

One *policy call* is what :class:`~torchrl_frmd.policy.ChunkPolicy` does per chunk: observation
normalisation, initial conditions, every network evaluation (NFE), the ProDMP decode (if any) and the
un-normalisation -- everything but ``env.step``. The protocol (``docs/protocol.md`` §Timing procedure):

1. **isolation and threads**: a dedicated process (:func:`time_isolated`), ``torch.set_num_threads(t)``,
   ``set_num_interop_threads(1)`` and ``OMP_NUM_THREADS=MKL_NUM_THREADS=t`` set *before* torch is imported;
   t = 1 is the primary number, 2 threads a secondary one (unstable tails on shared vCPUs);
2. ``model.eval()``, ``torch.inference_mode()``, batch 1, fp32, DETERMINISTIC exploration, inputs built
   before the clock starts;
3. >= 30 warm-up calls (oneDNN primitive creation, allocator growth), then >= 300 timed calls (or
   ``min_time_s``) with ``time.perf_counter``; ``torch.cuda.synchronize()`` before each clock read on GPU;
4. report p50/p90/p99 per call and **per env step** = per call / n_exec (n_exec stated), NFE per call and
   FLOPs per call counted by ``torch.utils.flop_counter.FlopCounterMode`` with the fused
   ``nn.MultiheadAttention`` fast path **disabled** (``torch.backends.mha.set_fastpath_enabled(False)``;
   otherwise the attention kernel is invisible to the counter: 101 instead of 151 MFLOP on a 6-layer,
   256-wide transformer, ``docs/protocol.md`` §FLOPs).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> lin = TensorDictModule(torch.nn.Linear(8, 8), in_keys=["observation"], out_keys=["action_chunk"])
    >>> td = TensorDict(observation=torch.randn(1, 8), batch_size=[1])
    >>> stats = time_policy(lin, td, warmup=3, iters=20, n_exec=4, nfe=1)
    >>> stats.flops, stats.nfe, len(stats.times_ms), stats.per_step_ms["p50"] == stats.p50_ms / 4
    (128, 1, 20, True)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_frmd import keys as K
from torchrl_frmd.envs import make_env
from torchrl_frmd.evaluation.load import load_policy
from torchrl_frmd.evaluation.rollout import default_n_exec, policy_env_kwargs
from torchrl_frmd.fastpath import present_inputs, trace_frozen
from torchrl_frmd.registry import get_stage, register_stage, stage_names

__all__ = ["TracedNetwork", "LatencyStats", "time_policy", "time_interleaved", "count_flops", "set_threads",
           "example_input",
           "time_isolated", "hardware_string", "policy_from_checkpoint", "policies_from_checkpoints"]


@dataclasses.dataclass
class LatencyStats:
    """Timings of one policy under the latency protocol (``docs/protocol.md`` §Latency), in milliseconds.

    Attributes:
        name: label (method and setting). ``times_ms``: every timed call.
        n_exec: actions executed per call (per-step numbers divide by it).
        nfe: network evaluations per call (``policy.nfe`` when it has one). ``flops``: FLOPs per call.
        threads, warmup, iters, batch: the protocol settings. ``hardware``: CPU/GPU name and torch version.
    """

    name: str
    times_ms: list
    n_exec: int
    nfe: int | None
    flops: int | None
    threads: int
    warmup: int
    iters: int
    batch: int = 1
    hardware: str = ""
    mode: str = "inference_mode"

    def quantile(self, q: float) -> float:
        t = torch.tensor(self.times_ms, dtype=torch.float64)
        return float(torch.quantile(t, q))

    @property
    def p50_ms(self) -> float:
        return self.quantile(0.5)

    @property
    def p90_ms(self) -> float:
        return self.quantile(0.9)

    @property
    def p99_ms(self) -> float:
        return self.quantile(0.99)

    @property
    def mean_ms(self) -> float:
        return float(torch.tensor(self.times_ms, dtype=torch.float64).mean())

    @property
    def per_step_ms(self) -> dict:
        """p50/p90/p99 per env step (per call / n_exec)."""
        return {k: v / self.n_exec for k, v in (("p50", self.p50_ms), ("p90", self.p90_ms), ("p99", self.p99_ms))}

    def summary(self) -> dict:
        return {"name": self.name, "p50_ms": self.p50_ms, "p90_ms": self.p90_ms, "p99_ms": self.p99_ms,
                "mean_ms": self.mean_ms, "per_step_ms": self.per_step_ms, "n_exec": self.n_exec, "nfe": self.nfe,
                "flops": self.flops, "threads": self.threads, "warmup": self.warmup, "iters": self.iters,
                "batch": self.batch, "hardware": self.hardware, "mode": self.mode}

    def to_dict(self) -> dict:
        return {**self.summary(), "times_ms": list(map(float, self.times_ms))}

    @classmethod
    def from_dict(cls, d: dict) -> "LatencyStats":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def __str__(self) -> str:
        flops = "n/a" if self.flops is None else f"{self.flops / 1e6:.1f} MFLOP"
        return (f"{self.name}: p50 {self.p50_ms:.2f} / p90 {self.p90_ms:.2f} / p99 {self.p99_ms:.2f} ms per call, "
                f"{self.per_step_ms['p50']:.3f} ms per step (n_exec={self.n_exec}), NFE {self.nfe}, {flops}, "
                f"{self.threads} thread(s)")


def hardware_string() -> str:
    """CPU model (from ``/proc/cpuinfo``) or CUDA device, core count and torch version."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    return f"{cpu} ({os.cpu_count()} logical cores){gpu}, torch {torch.__version__}"


def set_threads(threads: int) -> None:
    """``torch.set_num_threads(threads)`` and, where still allowed, ``set_num_interop_threads(1)``."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(int(threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable before the first inter-op parallel work; fine in a fresh process
        pass


def _call(policy, td: TensorDictBase):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td)


def count_flops(policy, example_td: TensorDictBase) -> int:
    """FLOPs of one call, with the fused MHA fast path disabled so attention is counted
    (``docs/protocol.md`` §FLOPs)."""
    from torch.utils.flop_counter import FlopCounterMode

    mha = getattr(torch.backends, "mha", None)
    prev = mha.get_fastpath_enabled() if mha is not None else None
    try:
        if mha is not None:
            mha.set_fastpath_enabled(False)
        with torch.inference_mode(), FlopCounterMode(display=False) as counter:
            _call(policy, example_td.clone())
        return int(counter.get_total_flops())
    finally:
        if mha is not None:
            mha.set_fastpath_enabled(prev)


def time_policy(policy, example_td: TensorDictBase, *, warmup: int = 30, iters: int = 300, min_time_s: float = 0.0,
                threads: int | None = 1, n_exec: int | None = None, nfe: int | None = None, name: str | None = None,
                flops: bool = True, mode: str = "inference_mode") -> LatencyStats:
    """Time ``policy(example_td)`` under the latency protocol in *this* process (see :func:`time_isolated`).

    Args:
        policy: a TensorDict module (a ChunkPolicy); put in eval mode.
        example_td: one input (batch 1 for the protocol), built beforehand; each call gets a fresh clone
            made outside the clock.

    Keyword Args:
        warmup, iters: untimed and timed calls (protocol: >= 30 and >= 300).
        min_time_s: keep timing until this much time has passed (protocol: >= 2 s or >= 300 calls).
        threads: ``torch.set_num_threads``; ``None`` leaves the setting alone.
        n_exec: actions executed per call, for the per-step numbers; default the policy's whole chunk
            (:func:`~torchrl_frmd.evaluation.rollout.default_n_exec`, as :func:`~torchrl_frmd.evaluation.evaluate`
            runs it).
        nfe: network evaluations per call; default ``policy.nfe`` when it has one.
        flops: also count FLOPs per call (:func:`count_flops`).
        mode: ``"inference_mode"`` (protocol), ``"no_grad"`` or ``"grad"`` (to show the cost of mistakes).
    """
    if iters < 1 or warmup < 0:
        raise ValueError(f"need iters >= 1 and warmup >= 0, got {iters}, {warmup}")
    if threads is not None:
        set_threads(threads)
    if hasattr(policy, "eval"):
        policy.eval()
    ctx = {"inference_mode": torch.inference_mode, "no_grad": torch.no_grad,
           "grad": lambda: torch.enable_grad()}.get(mode)
    if ctx is None:
        raise ValueError(f"mode must be inference_mode, no_grad or grad, got {mode!r}")
    cuda = example_td.device is not None and example_td.device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    with ctx():
        for _ in range(warmup):
            _call(policy, example_td.clone())
        sync()
        times = []
        start = time.perf_counter()
        while len(times) < iters or (time.perf_counter() - start) < min_time_s:
            td = example_td.clone()
            sync()
            t0 = time.perf_counter()
            _call(policy, td)
            sync()
            times.append((time.perf_counter() - t0) * 1e3)
    if nfe is None:
        v = getattr(policy, "nfe", None)
        nfe = int(v) if isinstance(v, int) else None
    n_flops = count_flops(policy, example_td) if flops else None
    n_exec = default_n_exec(policy) if n_exec is None else n_exec
    return LatencyStats(name=name or type(policy).__name__, times_ms=times, n_exec=int(n_exec), nfe=nfe,
                        flops=n_flops, threads=int(torch.get_num_threads()), warmup=int(warmup), iters=len(times),
                        batch=int(example_td.batch_size[0]) if example_td.batch_size else 1,
                        hardware=hardware_string(), mode=mode)


def time_interleaved(policies: dict, example_td: TensorDictBase, *, warmup: int = 30, iters: int = 300,
                     rounds: int = 10, threads: int | None = 1, n_exec: int | None = None, flops: bool = True,
                     nfe: dict | None = None) -> dict:
    """Time several policies in one process, interleaved in ``rounds`` (each gets ``iters/rounds`` per round).

    A burst of load from other jobs on a shared machine then hits every policy alike instead of biasing
    one ratio. Returns ``{name: LatencyStats}`` (same protocol as :func:`time_policy`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> mk = lambda n: TensorDictModule(torch.nn.Linear(n, n), in_keys=["observation"], out_keys=["action_chunk"])
        >>> td = TensorDict(observation=torch.randn(1, 4), batch_size=[1])
        >>> out = time_interleaved({"a": mk(4), "b": mk(4)}, td, warmup=2, iters=10, rounds=5)
        >>> sorted(out), len(out["a"].times_ms), out["b"].flops
        (['a', 'b'], 10, 32)
    """
    if rounds < 1 or iters < rounds:
        raise ValueError(f"need 1 <= rounds <= iters, got rounds={rounds}, iters={iters}")
    if threads is not None:
        set_threads(threads)
    per_round = [iters // rounds + (1 if r < iters % rounds else 0) for r in range(rounds)]
    times: dict = {name: [] for name in policies}
    with torch.inference_mode():
        for pol in policies.values():
            if hasattr(pol, "eval"):
                pol.eval()
            for _ in range(warmup):
                _call(pol, example_td.clone())
        for k in per_round:
            for name, pol in policies.items():
                for _ in range(k):
                    td = example_td.clone()
                    t0 = time.perf_counter()
                    _call(pol, td)
                    times[name].append((time.perf_counter() - t0) * 1e3)
    out = {}
    for name, pol in policies.items():
        v = (nfe or {}).get(name, getattr(pol, "nfe", None))
        out[name] = LatencyStats(name=name, times_ms=times[name],
                                 n_exec=int(default_n_exec(pol) if n_exec is None else n_exec),
                                 nfe=int(v) if isinstance(v, int) else None,
                                 flops=count_flops(pol, example_td) if flops else None,
                                 threads=int(torch.get_num_threads()), warmup=int(warmup), iters=len(times[name]),
                                 batch=int(example_td.batch_size[0]) if example_td.batch_size else 1,
                                 hardware=hardware_string())
    return out


def example_input(policy=None, *, task: str | None = None, obs_dim: int | None = None,
                  action_dim: int | None = None, frame_stack: int | None = None, batch: int = 1, seed: int = 0,
                  obs: str | None = None) -> TensorDictBase:
    """A batch-``batch`` env-like input (raw keys) for timing, built before the clock.

    With ``task``, the observation is a real reset of :func:`torchrl_frmd.envs.make_env` (seed 100000) in the
    policy's env (:func:`~torchrl_frmd.evaluation.rollout.policy_env_kwargs`: mode, image size, camera, controller);
    otherwise it is drawn around the policy normaliser's mean, and a pixel policy gets uint8 noise images of its
    training size. ``frame_stack`` defaults to the policy's history. Two previous actions (inside the demo action
    range) are set, so the initial-velocity path of the ProDMP policies is exercised.
    """
    g = torch.Generator().manual_seed(seed)
    norm = getattr(policy, "normalizer", None)
    frame_stack = int(frame_stack or getattr(policy, "obs_frames", None) or 3)
    setup = policy_env_kwargs(policy, obs) if policy is not None else {"obs": obs or "state"}
    if task is not None:
        env = make_env(task, seed=100000, frame_stack=frame_stack, **setup)
        td = env.reset().unsqueeze(0).expand(batch).clone()
        env.close()
        action_dim = action_dim or env.action_spec.shape[-1]
    else:
        obs_dim = obs_dim or (norm.obs_dim if norm is not None else None)
        action_dim = action_dim or (norm.action_dim if norm is not None else None)
        if obs_dim is None or action_dim is None:
            raise ValueError("example_input needs a task, a policy with a normalizer, or obs_dim and action_dim")
        loc = norm.obs_loc if norm is not None else torch.zeros(obs_dim)
        scale = norm.obs_scale if norm is not None else torch.ones(obs_dim)
        o = loc + scale * torch.randn(batch, frame_stack, obs_dim, generator=g)  # (B, m, S)
        td = TensorDict({K.OBSERVATION: o, K.IS_INIT: torch.zeros(batch, 1, dtype=torch.bool)}, batch_size=[batch])
        if getattr(policy, "use_pixels", False):
            size = setup.get("image_size")
            if size is None:
                raise ValueError("example_input for a pixel policy needs a task or the policy's image size "
                                 "(env_kwargs, set when it is loaded from a checkpoint)")
            td.set(K.PIXELS, torch.randint(0, 256, (batch, frame_stack, 3, size, size), generator=g,
                                           dtype=torch.uint8))  # (B, m, 3, h, w)
    lo = norm.action_min if norm is not None else -torch.ones(action_dim)
    hi = norm.action_max if norm is not None else torch.ones(action_dim)
    prev = lo + (hi - lo) * torch.rand(batch, 2, action_dim, generator=g)  # (B, 2, D)
    td.set(K.PREV_ACTION, prev)
    td.set(K.NUM_PREV, torch.full((batch, 1), 2, dtype=torch.int64))
    td.set(K.IS_INIT, torch.zeros(batch, 1, dtype=torch.bool))
    return td


def policy_from_checkpoint(path: str, *, num_steps: int | None = None, task: str | None = None,
                           frame_stack: int | None = None, kind: str | None = None):
    """``(policy, example_input)`` for a checkpoint: the default builder of :func:`time_isolated`."""
    policy, _ = load_policy(path, kind=kind, num_steps=num_steps)
    return policy, example_input(policy, task=task, frame_stack=frame_stack)


def policies_from_checkpoints(checkpoints: dict, *, task: str | None = None, frame_stack: int | None = None,
                              stages: dict | None = None):
    """``({name: policy}, example_input)`` for ``{name: {"path": ..., "kind": ..., **policy overrides}}``.

    The builder of interleaved isolated timing (``time_isolated(..., interleaved=True)``); the example input
    is built from the first policy's normaliser (all must share the task). ``stages``: ``{name: "module:attr"}``
    registered first where unknown here (the plugin stages of the parent process, for an isolated worker).
    """
    for name, target in (stages or {}).items():
        if name not in stage_names():
            register_stage(name, target)
        get_stage(name)  # imports the plugin's module, which defines its policy class (and so its kind)
    pols = {}
    for name, spec in checkpoints.items():
        overrides = {k: v for k, v in spec.items() if k not in ("path", "kind")}  # num_steps, ...
        pols[name] = load_policy(spec["path"], kind=spec.get("kind"), **overrides)[0]
    frames = {getattr(p, "obs_frames", None) for p in pols.values()}
    if frame_stack is None and len(frames) > 1:
        raise ValueError(f"the policies read different observation histories {sorted(map(str, frames))}: one "
                         "example input cannot serve them all")
    seen = {json.dumps(policy_env_kwargs(p), sort_keys=True) for p in pols.values()}
    if len(seen) > 1:
        raise ValueError(f"the policies read different observations or command different controllers {sorted(seen)}: "
                         "one example input cannot serve them all")
    return pols, example_input(next(iter(pols.values())), task=task, frame_stack=frame_stack)


#: the builders a :func:`time_isolated` worker may call, by name (they cross the process boundary as JSON)
BUILDERS = {"checkpoint": policy_from_checkpoint, "checkpoints": policies_from_checkpoints}


def time_isolated(builder: str = "checkpoint", builder_kwargs: dict | None = None,
                  *, threads: int = 1, timeout: float = 900.0, interleaved: bool = False,
                  **timing_kwargs):
    """Run :func:`time_policy` in a fresh Python process with the thread variables set before import.

    ``builder`` (a name of :data:`BUILDERS`) is called there with ``builder_kwargs`` and returns
    ``(policy, example_td)``; ``timing_kwargs`` go to :func:`time_policy`. With ``interleaved=True`` the
    builder returns ``({name: policy}, example_td)`` (``"checkpoints"``: :func:`policies_from_checkpoints`), the
    policies are timed by :func:`time_interleaved` and a ``{name: LatencyStats}`` dict is returned. Everything
    crosses the process boundary as JSON.
    """
    if builder not in BUILDERS:
        raise ValueError(f"unknown builder {builder!r}; choose from {sorted(BUILDERS)}")
    spec = {"builder": builder, "builder_kwargs": builder_kwargs or {}, "threads": int(threads),
            "timing": timing_kwargs, "interleaved": bool(interleaved)}
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    proc = subprocess.run([sys.executable, "-m", "torchrl_frmd.bench", "--worker", json.dumps(spec)],
                          capture_output=True, text=True, env=env, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"isolated timing failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"isolated timing printed no result:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    result = json.loads(lines[-1])
    if interleaved:
        return {name: LatencyStats.from_dict(d) for name, d in result.items()}
    return LatencyStats.from_dict(result)


def _worker(spec: dict) -> dict:
    set_threads(spec["threads"])
    built, example = BUILDERS[spec["builder"]](**spec["builder_kwargs"])
    if spec.get("interleaved"):
        stats = time_interleaved(built, example, threads=spec["threads"], **spec["timing"])
        return {name: s.to_dict() for name, s in stats.items()}
    return time_policy(built, example, threads=spec["threads"], **spec["timing"]).to_dict()


def main(argv: list[str] | None = None) -> int:
    """``python -m torchrl_frmd.bench CHECKPOINT [--num-steps N] [--threads 1] [--iters 300]`` (or ``--worker``)."""
    p = argparse.ArgumentParser(prog="python -m torchrl_frmd.bench", description=main.__doc__)
    p.add_argument("checkpoint", nargs="?", help="checkpoint file or run directory")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--num-steps", type=int, default=None, help="sampler steps (teacher / dp)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--n-exec", type=int, default=None, help="actions per call (default: the policy's whole chunk)")
    p.add_argument("--task", default=None, help="build the input from a real env reset of this task")
    a = p.parse_args(argv)
    if a.worker is not None:
        print(json.dumps(_worker(json.loads(a.worker))))
        return 0
    if a.checkpoint is None:
        p.error("give a checkpoint")
    stats = time_isolated(builder_kwargs={"path": a.checkpoint, "num_steps": a.num_steps, "task": a.task},
                          threads=a.threads, warmup=a.warmup, iters=a.iters, n_exec=a.n_exec)
    print(stats)
    return 0


class TracedNetwork:
    """``torch.jit.trace`` + ``freeze`` of a bare denoiser ``(x, sigma, observation, init_pos, init_vel[, pixels])
    -> (traj, params)``, re-traced per input-shape signature: the compiled floor of a one-NFE policy call
    (``benchmarks/bench_latency.py``). Policies compile their whole call instead (``ChunkPolicy.compile``)."""

    def __init__(self, model: torch.nn.Module):
        self.model = model
        self._cache: dict = {}

    def __call__(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        args = present_inputs(x, sigma, observation, init_pos, init_vel, pixels)
        layout = (observation is not None, pixels is not None)
        key = (layout, tuple(a.shape for a in args), tuple(a.dtype for a in args))
        fn = self._cache.get(key)
        if fn is None:  # shape checks become constants in the trace: the key re-traces whenever a shape changes
            fn = self._cache[key] = trace_frozen(_FlatCall(self.model, layout).eval(), args)
        out = fn(*args)
        return (out[0], out[1]) if len(out) == 2 else (out[0], None)


class _FlatCall(torch.nn.Module):
    """Positional-only view of a consistency network (what ``torch.jit.trace`` can record)."""

    def __init__(self, model: torch.nn.Module, layout: tuple[bool, bool]):
        super().__init__()
        self.model, self.layout = model, layout

    def forward(self, *flat):
        it = iter(flat)
        x, sigma = next(it), next(it)
        observation = next(it) if self.layout[0] else None
        init_pos, init_vel = next(it), next(it)
        pixels = next(it) if self.layout[1] else None
        f, params = self.model(x, sigma, observation, init_pos, init_vel, pixels)
        return (f, params) if params is not None else (f,)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

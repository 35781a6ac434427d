"""Training throughput / peak memory of the engine, and teacher inference latency, per preset.

Every training configuration runs in its own subprocess (so that peak RSS is that configuration's), through
the real :class:`torchrl_frmd.engine.Engine` (AdamW, schedule, EMA, grad clipping included) on synthetic
in-memory batches shaped like the demo windows (MetaWorld: S = 39, D = 4, m = the preset's frame stack, H = 12;
``proprio+pixels``: S = 4 and the preset's image encoder). Warm-up steps are excluded from the timing.

Columns: ``steps/s`` (median step time), ``peak RSS`` (``resource.getrusage`` max RSS of the process) and
``train delta`` (peak RSS minus the RSS before the first step: what training itself adds), or
``torch.cuda.max_memory_allocated`` on GPU.

Usage::

    python benchmarks/bench_train.py                       # cpu-small + paper, state + pixels, batch 128/256
    python benchmarks/bench_train.py --presets cpu-small --obs state --batch 128 --steps 10 --threads 2
    python benchmarks/bench_train.py --device cuda         # on a GPU machine
    python benchmarks/bench_train.py --presets cpu-pixels cpu-pixels/resnet18 --obs proprio+pixels --batch 128 \
        --image-size 64 --threads 1           # the cpu-pixels encoder against the paper's ResNet-18, same teacher
    python benchmarks/bench_train.py --presets cpu-small cpu-small/d256 --obs state --batch 128 --steps 10 \
        --threads 1                           # the cpu-small teacher at width 128 and 256
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

OBS_DIM, ACTION_DIM, DT = 39, 4, 0.0125
PROPRIO_DIM = 4  # MetaWorld's hand position and gripper (``--obs proprio+pixels``)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _obs_dim(obs: str) -> int | None:
    """S of the synthetic windows of an observation mode."""
    return {"state": OBS_DIM, "pixels": None, "proprio+pixels": PROPRIO_DIM}[obs]


def _model(cfg, obs: str, image_size: int):
    """The preset's teacher network, with its image encoder (``image_*`` fields) when ``obs`` has pixels."""
    from torchrl_frmd.networks import MPDDenoiser

    pixels = "pixels" in obs
    return MPDDenoiser(_obs_dim(obs), ACTION_DIM, horizon=cfg.horizon, obs_frames=cfg.frame_stack,
                       dt=DT, backbone=cfg.backbone, n_layers=cfg.n_layers, n_heads=cfg.n_heads,
                       d_model=cfg.d_model, dropout_attn=cfg.dropout_attn, num_basis=cfg.num_basis,
                       image_shape=(3, image_size, image_size) if pixels else None,
                       **(cfg.image_network_kwargs() if pixels else {}))


def _batch_fn(b: int, cfg, obs: str, image_size: int, device):
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    data = {"action_chunk": torch.rand(b, cfg.horizon, ACTION_DIM, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(b, cfg.horizon, dtype=torch.bool),
            ("mp", "init_pos"): torch.zeros(b, ACTION_DIM), ("mp", "init_vel"): torch.zeros(b, ACTION_DIM)}
    if "pixels" in obs:
        data["pixels"] = torch.randint(0, 256, (b, cfg.frame_stack, 3, image_size, image_size), generator=g,
                                       dtype=torch.uint8)
    if _obs_dim(obs) is not None:
        data["observation"] = torch.randn(b, cfg.frame_stack, _obs_dim(obs), generator=g)
    td = TensorDict(data, batch_size=[b]).to(device)
    return lambda: td


def teacher_config(name: str, **overrides):
    """The teacher config of a preset; ``PRESET/resnet18`` is that preset with the paper's image encoder (the
    ResNet-18 with GroupNorm, 64 channels, 128 features), so the encoder's cost is seen alone, and ``PRESET/d256``
    is that preset at the paper's transformer width (``d_model`` 256)."""
    from torchrl_frmd.presets import TeacherConfig

    preset, _, variant = name.partition("/")
    if variant not in ("", "resnet18", "d256"):
        raise ValueError(f"unknown variant {variant!r} of {preset!r} (only /resnet18 and /d256)")
    if variant == "d256":
        overrides = {"d_model": 256, **overrides}
    elif variant:
        paper = TeacherConfig.preset("paper")
        overrides = {**{f: getattr(paper, f) for f in ("image_encoder", "image_width", "image_keypoints",
                                                       "image_feature_dim")}, **overrides}
    return TeacherConfig.preset(preset, **overrides)


def run_one(preset: str, obs: str, batch: int, steps: int, warmup: int, image_size: int, device: str) -> dict:
    """One training configuration in this process (called in a subprocess by :func:`main`)."""
    import torch

    from torchrl_frmd.losses import MPDLoss
    from torchrl_frmd.engine import Engine

    cfg = teacher_config(preset, steps=warmup + steps, batch_size=batch, eval_episodes=0, ckpt_every=0,
                         logger="none", progress=False, device=device)
    torch.manual_seed(0)
    net = _model(cfg, obs, image_size)
    n_params = sum(p.numel() for p in net.parameters())
    times: list[float] = []
    last = [None]

    def tick(engine, step, td):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        now = time.perf_counter()
        if last[0] is not None and step > warmup:
            times.append(now - last[0])
        last[0] = now

    with tempfile.TemporaryDirectory() as d:
        engine = Engine(MPDLoss(net), _batch_fn(batch, cfg, obs, image_size, engine_device(device)), cfg,
                        model=net, run_dir=d, kind="teacher", callbacks=[tick])
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        rss0 = _rss_mb()
        engine.run()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
    out = {"preset": preset, "obs": obs, "batch": batch, "params_M": n_params / 1e6,
           "step_s": statistics.median(times), "steps_timed": len(times), "peak_rss_mb": peak,
           "train_delta_mb": peak - rss0}
    if device.startswith("cuda"):
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def engine_device(device: str):
    import torch

    return torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                        ("cpu" if device == "auto" else device))


def latency(preset: str, num_steps_list, calls: int, device: str, sampler: str) -> list[dict]:
    """Teacher (state obs) latency per action chunk at batch 1, ``inference_mode``, median of ``calls``."""
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_frmd.normalize import Normalizer
    from torchrl_frmd.teacher import MPDTeacher

    cfg = teacher_config(preset)
    dev = engine_device(device)
    net = _model(cfg, "state", 0).to(dev).eval()
    norm = Normalizer.identity(OBS_DIM, ACTION_DIM).to(dev)
    td = TensorDict({"observation": torch.randn(1, cfg.frame_stack, OBS_DIM),
                     ("mp", "prev_action"): torch.zeros(1, 2, ACTION_DIM),
                     ("mp", "num_prev"): torch.full((1, 1), 2)}, [1]).to(dev)
    rows = []
    for n in num_steps_list if calls > 0 else []:
        teacher = MPDTeacher(net, norm, DT, num_steps=n, sampler=sampler).to(dev)
        ts = []
        with torch.inference_mode(), set_exploration_type(ExplorationType.RANDOM):
            for i in range(calls + 10):
                t0 = time.perf_counter()
                teacher(td.clone())
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                if i >= 10:
                    ts.append(time.perf_counter() - t0)
        ts.sort()
        rows.append({"preset": preset, "num_steps": n, "p50_ms": 1e3 * ts[len(ts) // 2],
                     "p90_ms": 1e3 * ts[int(0.9 * len(ts))]})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["cpu-small", "paper"])
    p.add_argument("--obs", nargs="+", default=["state", "pixels"], choices=["state", "pixels", "proprio+pixels"])
    p.add_argument("--batch", nargs="+", type=int, default=[128, 256])
    p.add_argument("--steps", type=int, default=5, help="timed steps per configuration (cpu-small, state)")
    p.add_argument("--paper-steps", type=int, default=3, help="timed steps for paper / pixel configurations")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--latency-calls", type=int, default=50)
    p.add_argument("--latency-steps", nargs="+", type=int, default=[1, 3, 10])
    p.add_argument("--sampler", default="ddim")
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one configuration, print JSON
    a = p.parse_args(argv)

    import torch

    torch.set_num_threads(a.threads)
    if a.one:
        preset, obs, batch, steps = a.one.split(",")
        print("RESULT " + json.dumps(run_one(preset, obs, int(batch), int(steps), a.warmup, a.image_size,
                                             a.device)))
        return 0

    print(f"# bench_train: torch {torch.__version__}, {a.threads} thread(s), device {a.device}, "
          f"load avg {os.getloadavg()[0]:.1f}, image {a.image_size}px")
    rows = []
    for preset in a.presets:
        for obs in a.obs:
            for batch in a.batch:
                steps = a.steps if (preset == "cpu-small" and obs == "state") else a.paper_steps
                cmd = [sys.executable, __file__, "--one", f"{preset},{obs},{batch},{steps}", "--warmup",
                       str(a.warmup), "--image-size", str(a.image_size), "--threads", str(a.threads),
                       "--device", a.device]
                t0 = time.time()
                proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "RL_WARNINGS": "0"})
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode or not line:
                    print(f"{preset} {obs} {batch}: FAILED\n{proc.stderr[-2000:]}", file=sys.stderr)
                    continue
                r = json.loads(line[0][7:])
                rows.append(r)
                print(f"  done {preset:9s} {obs:6s} B={batch:<4d} in {time.time() - t0:.0f} s", file=sys.stderr)

    cuda = any("cuda_peak_mb" in r for r in rows)
    print("\n| preset | obs | batch | params (M) | s/step | steps/s | peak RSS (MB) | train delta (MB) |"
          + (" CUDA peak (MB) |" if cuda else ""))
    print("|---|---|---|---|---|---|---|---|" + ("---|" if cuda else ""))
    for r in rows:
        extra = f" {r['cuda_peak_mb']:.0f} |" if cuda else ""
        print(f"| {r['preset']} | {r['obs']} | {r['batch']} | {r['params_M']:.2f} | {r['step_s']:.3f} | "
              f"{1 / r['step_s']:.2f} | {r['peak_rss_mb']:.0f} | {r['train_delta_mb']:.0f} |{extra}")

    print(f"\nTeacher latency per chunk, batch 1, state obs, sampler {a.sampler}, {a.threads} thread(s), "
          f"median/p90 of {a.latency_calls} calls:\n")
    print("| preset | steps (NFE) | p50 (ms) | p90 (ms) |\n|---|---|---|---|")
    for preset in a.presets:
        for r in latency(preset, a.latency_steps, a.latency_calls, a.device, a.sampler):
            print(f"| {r['preset']} | {r['num_steps']} | {r['p50_ms']:.2f} | {r['p90_ms']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Policy latency with images: FRMD (1 step) vs the MPD teacher (10 steps) vs Diffusion Policy (10 DDIM steps).

With pixels, every policy runs its image encoder once per call (per action chunk) and the teacher's and Diffusion
Policy's sampler steps then reuse the encoded observation, so a share of each call is the same for all three
and the teacher / FRMD ratio falls below the state-only one (the paper reports 9.8x with images on a GPU).
This script measures that, side by side in one process per configuration, with random weights (latency does not
depend on them): the ``cpu-small`` state networks, the ``cpu-pixels`` networks (proprioception + 64 px images,
the small :class:`~torchrl_frmd.encoders.ConvEncoder`), and the same networks with the paper's ResNet-18 encoder.

Protocol (``torchrl_frmd.bench``, ``docs/protocol.md`` §Latency): batch 1, fp32, ``inference_mode``, inputs built
before the clock, warm-up calls, then the policies interleaved in rounds (a burst of load from other jobs hits
them alike), p50 per call.

Usage::

    python benchmarks/bench_pixel_latency.py                   # 1 thread, 30 warm-up + 300 timed calls each
    python benchmarks/bench_pixel_latency.py --threads 2 --iters 100 --configs state cpu-pixels
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform

import torch

from torchrl_frmd.actor import FRMDActor
from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionUnet, dp_size_for
from torchrl_frmd.bench import example_input, time_interleaved
from torchrl_frmd.networks import ConsistencyModel, MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.presets import DPConfig, TeacherConfig
from torchrl_frmd.teacher import MPDTeacher

ACTION_DIM, DT, IMAGE = 4, 0.0125, 64
#: configuration -> (observation size, stage preset, image backbone override or None for the preset's)
CONFIGS = {"state": (39, "cpu-small", None), "cpu-pixels": (4, "cpu-pixels", None),
           "resnet18-pixels": (4, "cpu-pixels", {"image_encoder": "resnet18", "image_width": 64,
                                                 "image_feature_dim": 128})}


def build(config: str, steps: int) -> tuple[dict, object]:
    """``{name: policy}`` (FRMD, teacher at ``steps``, DP at ``steps``) and the example input of ``config``."""
    obs_dim, preset, over = CONFIGS[config]
    t_cfg, d_cfg = TeacherConfig.preset(preset, **(over or {})), DPConfig.preset(preset, **(over or {}))
    pixels = "pixels" in config
    image = dict(image_shape=(3, IMAGE, IMAGE), **t_cfg.image_network_kwargs()) if pixels else {}
    torch.manual_seed(0)
    den = MPDDenoiser(obs_dim, ACTION_DIM, horizon=t_cfg.horizon, obs_frames=t_cfg.frame_stack, dt=DT,
                      backbone=t_cfg.backbone, n_layers=t_cfg.n_layers, n_heads=t_cfg.n_heads, d_model=t_cfg.d_model,
                      dropout_attn=0.0, num_basis=t_cfg.num_basis, **image).eval()
    student = MPDDenoiser.from_config(den.config)
    student.load_state_dict(den.state_dict())
    d_image = dict(image_shape=(3, IMAGE, IMAGE), **d_cfg.image_network_kwargs()) if pixels else {}
    unet = DiffusionUnet(obs_dim, ACTION_DIM, horizon=d_cfg.horizon, obs_frames=d_cfg.frame_stack,
                         down_dims=dp_size_for(d_cfg), kernel_size=d_cfg.kernel_size, n_groups=d_cfg.n_groups,
                         **d_image).eval()
    norm = Normalizer.identity(obs_dim, ACTION_DIM)
    policies = {"FRMD": FRMDActor(ConsistencyModel(student), norm, DT, num_steps=1),
                f"teacher-{steps}": MPDTeacher(den, norm, DT, num_steps=steps, sampler="ddim"),
                f"DP-{steps}": DiffusionPolicy(unet, norm, DT, num_steps=steps, sampler="ddim")}
    for p in policies.values():
        p.env_kwargs = {"obs": "proprio+pixels", "image_size": IMAGE} if pixels else {"obs": "state"}
    return policies, example_input(policies["FRMD"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--steps", type=int, default=10, help="sampler steps of the teacher and Diffusion Policy")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--rounds", type=int, default=10)
    a = p.parse_args(argv)
    print(f"# bench_pixel_latency: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, torch "
          f"{torch.__version__}, {platform.processor() or platform.machine()}, {a.threads} thread(s), load avg "
          f"{os.getloadavg()[0]:.1f}, batch 1, {a.warmup} warm-up + {a.iters} timed calls in {a.rounds} rounds")
    teacher, dp = f"teacher-{a.steps}", f"DP-{a.steps}"
    print(f"\n| observations | FRMD p50 (ms) | {teacher} p50 (ms) | {dp} p50 (ms) | {teacher} / FRMD | "
          f"{dp} / FRMD |")
    print("|---|---|---|---|---|---|")
    for config in a.configs:
        policies, td = build(config, a.steps)
        stats = time_interleaved(policies, td, warmup=a.warmup, iters=a.iters, rounds=a.rounds, threads=a.threads,
                                 flops=False)
        f, t, d = (stats[n].p50_ms for n in ("FRMD", teacher, dp))
        print(f"| {config} | {f:.2f} | {t:.2f} | {d:.2f} | {t / f:.2f} | {d / f:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

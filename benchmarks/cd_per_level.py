"""Consistency error per noise level: how far each student checkpoint is from its teacher's ODE map, level by level.

The consistency function of a teacher maps a noisy chunk x_σ = τ⁰ + σ·ε to the end of the teacher's probability-flow
ODE (FRMD Sec. III-C). For every level of the distillation grid this script draws x_σ from dataset windows,
integrates the teacher's ODE from σ to σ_min with ``--ode-steps`` Heun steps on a Karras grid and ends on the
teacher's denoiser output (as its sampler does), and prints the mean squared error of each student's f_θ(x_σ, σ) to
that end point (normalised action units), beside the teacher's own one-step estimate D(x_σ, σ). The levels start
above σ_min, where f(x, σ_min) = x holds by construction. A student that distils well comes closer to the ODE map at
every level; one that copies an error from the levels next to σ_min upwards gets worse from the bottom up
(``docs/frmd.md`` §The untrained levels). Offline only: no rollouts, so it ranks nothing for deployment.

Usage::

    python benchmarks/cd_per_level.py --teacher RUN/teacher/checkpoints/best.pt --data RUN/data \\
        --student RUN/frmd/checkpoints/step_0000500.pt RUN/frmd/checkpoints/step_0001000.pt [--out levels.json]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

from torchrl_frmd import edm
from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.data.dataset import DemoDataset
from torchrl_frmd.evaluation import load_policy
from torchrl_frmd.files import check_writable_arg, json_text, marker
from torchrl_frmd.losses import consistency_grid
from torchrl_frmd.networks import conditioned_denoiser


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", required=True, help="teacher checkpoint")
    p.add_argument("--student", nargs="+", required=True, help="FRMD checkpoints (labelled by their file paths)")
    p.add_argument("--data", required=True, help="dataset directory the windows come from")
    p.add_argument("--windows", type=int, default=256)
    p.add_argument("--num-scales", type=int, default=40, help="N of the grid whose levels are reported")
    p.add_argument("--ode-steps", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="also write the table as JSON here (a new file)")
    a = p.parse_args(argv)
    if a.out:
        check_writable_arg(p, a.out, "evaluation", hint="give a new file name for --out")  # before any work
    torch.set_num_threads(1)

    teacher = load_policy(a.teacher)[0].eval()
    students = {path: load_policy(path)[0].eval() for path in a.student}
    ds = DemoDataset(a.data, batch_size=a.windows, horizon=teacher.horizon, frame_stack=teacher.denoiser.obs_frames,
                     seed=a.seed, normalizer=teacher.normalizer)
    batch = ds.sample()
    obs = batch.get("observation", None) if teacher.denoiser.uses_state else None
    pixels = batch.get("pixels", None) if teacher.denoiser.uses_pixels else None
    y0, dy0, x0 = batch["mp", "init_pos"], batch["mp", "init_vel"], batch["action_chunk"]  # (B, D), (B, D), (B, H, D)
    bound = conditioned_denoiser(teacher.denoiser, obs, pixels, y0, dy0)
    teacher_x0 = lambda x, s: bound(x, s)[0]  # noqa: E731
    cm = next(iter(students.values())).consistency_model
    grid = consistency_grid(a.num_scales, cm.sigma_min, cm.sigma_max)  # (N,) ascending
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(a.seed))  # the same draw for any students
    rows = []
    print(f"{'index':>5} {'sigma':>8} {'teacher D':>10} " + " ".join(f"{pathlib.Path(s).name:>20}" for s in students))
    with torch.no_grad():
        for i in sorted({1, 2, 3, 5, 8, 12, 16, 20, 25, 30, 35, a.num_scales - 1} & set(range(a.num_scales))):
            s = float(grid[i])
            x = x0 + s * eps
            end = edm.sample(teacher_x0, x, edm.karras_schedule(a.ode_steps, cm.sigma_min, s), "heun")  # σ -> 0
            sig = torch.full((x.shape[0], 1, 1), s)
            row = {"index": i, "sigma": s, "teacher_D": float((teacher_x0(x, sig) - end).pow(2).mean())}
            for path, st in students.items():
                f, _ = st.consistency_model(x, sig, obs, y0, dy0, pixels=pixels)
                row[path] = float((f - end).pow(2).mean())
            rows.append(row)
            print(f"{i:5d} {s:8.3f} {row['teacher_D']:10.6f} " + " ".join(f"{row[k]:20.6f}" for k in students),
                  flush=True)
    if a.out:
        table = {**marker("evaluation"), "teacher": a.teacher, "data": a.data, "windows": a.windows, "rows": rows}
        atomic_write_text(a.out, json_text(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

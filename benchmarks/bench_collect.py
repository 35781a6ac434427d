"""Demo collection and window sampling throughput (issue 3 benchmark).

Prints one markdown table: demos/s and recorded frames (env steps) per second per task with 1 and 2 workers (wall
clock of ``collect_demos``, including env construction and worker start-up), the mean time per episode inside a
worker, sampled windows/s from ``DemoDataset`` at batch 256 (target >= 20k windows/s so data never bounds
training) and, with ``--eval-episodes``, the env frames/s of an evaluation (``evaluate`` with a policy that holds
its last action, so the time is the env's and the renderer's, not a network's).

    python benchmarks/bench_collect.py --tasks metaworld/drawer-open-v3 metaworld/dial-turn-v3 \
        maniskill/PushCube-v1 --num-demos 20
    python benchmarks/bench_collect.py --tasks metaworld/drawer-open-v3 maniskill/PushCube-v1 --num-demos 10 \
        --obs proprio+pixels --image-size 64 --workers 1 --eval-episodes 4      # pixels

Run it alone: concurrent jobs on 2 vCPUs inflate timings 2-4x (``docs/protocol.md`` §Timing procedure).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import torch  # noqa: E402

from torchrl_frmd.data.collect import collect_demos  # noqa: E402
from torchrl_frmd.data.dataset import DemoDataset  # noqa: E402
from torchrl_frmd.evaluation import evaluate  # noqa: E402
from torchrl_frmd.keys import OBS_MODES  # noqa: E402
from torchrl_frmd.policy import ChunkPolicy  # noqa: E402


class HoldPolicy(ChunkPolicy):
    """Repeats the last commanded action over the chunk: a policy of (almost) no cost, for env frames/s."""

    horizon = 12

    def _generate(self, observation, pixels, init_pos, init_vel):
        return init_pos[:, None].expand(-1, self.horizon, -1)


def bench_eval(path: Path, task: str, episodes: int) -> float:
    """Env frames per second of an evaluation of :class:`HoldPolicy` in the dataset's observations."""
    ds = DemoDataset(path, batch_size=1, seed=0)
    info = ds.info
    policy = HoldPolicy(ds.normalizer, info.dt, use_state=info.use_state, use_pixels=info.use_pixels,
                        writes_params=False)
    policy.env_kwargs = info.env_kwargs
    res = evaluate(policy, task, episodes, progress=False, record=False, compute_metrics=False)
    return sum(res.lengths) / res.info["wall_s"]


def bench_sampling(path: Path, batch_size: int, iters: int) -> float:
    ds = DemoDataset(path, batch_size=batch_size, seed=0)
    for _ in range(10):
        ds.sample()
    t0 = time.perf_counter()
    for _ in range(iters):
        ds.sample()
    return batch_size * iters / (time.perf_counter() - t0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["metaworld/drawer-open-v3", "metaworld/dial-turn-v3",
                                                  "maniskill/PushCube-v1"])
    p.add_argument("--num-demos", type=int, default=20)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--obs", default="state", choices=OBS_MODES)
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--eval-episodes", type=int, default=0, help="also time an evaluation of this many episodes")
    p.add_argument("--machine", default=f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()})")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    rows = []
    try:
        for task in a.tasks:
            row = {"task": task}
            for w in a.workers:
                out = tmp / f"{task.replace('/', '_')}_w{w}"
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    collect_demos(task, a.num_demos, out, obs=a.obs, workers=w, progress=False,
                                  image_size=a.image_size)
                meta = json.loads((out / "metadata.json").read_text())
                wall = meta["collection"]["wall_s"]
                row[f"w{w}"] = a.num_demos / wall
                row[f"w{w}_fps"] = sum(meta["episode_lengths"]) / wall
                row[f"w{w}_ep"] = meta["collection"]["episode_s_sum"] / meta["seeds"]["attempts"]
                row["success"] = f"{meta['num_episodes']}/{meta['seeds']['attempts']}"
                row["len"] = sum(meta["episode_lengths"]) / len(meta["episode_lengths"])
                row["path"] = out
            row["windows_s"] = bench_sampling(row["path"], a.batch_size, a.iters)
            row["eval_fps"] = bench_eval(row["path"], task, a.eval_episodes) if a.eval_episodes else None
            rows.append(row)
            print(f"done {task}", file=sys.stderr)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}; machine: {a.machine}; "
          f"torch threads 1; load avg {os.getloadavg()[0]:.1f}; obs {a.obs}"
          + (f", {a.image_size} px" if "pixels" in a.obs else ""))
    print(f"command: python benchmarks/bench_collect.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print()
    wcols = " | ".join(f"demos/s {w}w (wall) | frames/s {w}w | s/episode {w}w (in worker)" for w in a.workers)
    print(f"| task | expert success | mean length | {wcols} | windows/s @ batch {a.batch_size} | "
          f"evaluation frames/s |")
    print("|" + "---|" * (5 + 3 * len(a.workers)))
    for r in rows:
        wvals = " | ".join(f"{r[f'w{w}']:.2f} | {r[f'w{w}_fps']:.0f} | {r[f'w{w}_ep']:.3f}" for w in a.workers)
        ev = "-" if r["eval_fps"] is None else f"{r['eval_fps']:.0f}"
        print(f"| {r['task']} | {r['success']} | {r['len']:.1f} | {wvals} | {r['windows_s']:,.0f} | {ev} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

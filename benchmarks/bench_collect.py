"""Demo collection and window sampling throughput (issue 3 benchmark).

Prints one markdown table: demos/s per task with 1 and 2 workers (wall clock of ``collect_demos``, including
env construction and worker start-up) and the mean time per episode inside a worker, and sampled windows/s from
``DemoDataset`` at batch 256 (target >= 20k windows/s so data never bounds training).

    python benchmarks/bench_collect.py --tasks metaworld/drawer-open-v3 metaworld/dial-turn-v3 \
        maniskill/PushCube-v1 --num-demos 20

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
    p.add_argument("--obs", default="state")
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
                    collect_demos(task, a.num_demos, out, obs=a.obs, workers=w, progress=False)
                meta = json.loads((out / "metadata.json").read_text())
                wall = meta["collection"]["wall_s"]
                row[f"w{w}"] = a.num_demos / wall
                row[f"w{w}_ep"] = meta["collection"]["episode_s_sum"] / meta["seeds"]["attempts"]
                row["success"] = f"{meta['num_episodes']}/{meta['seeds']['attempts']}"
                row["len"] = sum(meta["episode_lengths"]) / len(meta["episode_lengths"])
                row["path"] = out
            row["windows_s"] = bench_sampling(row["path"], a.batch_size, a.iters)
            rows.append(row)
            print(f"done {task}", file=sys.stderr)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}; machine: {a.machine}; "
          f"torch threads 1")
    print(f"command: python benchmarks/bench_collect.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print()
    wcols = " | ".join(f"demos/s {w}w (wall) | s/episode {w}w (in worker)" for w in a.workers)
    print(f"| task | expert success | mean length | {wcols} | windows/s @ batch {a.batch_size} |")
    print("|" + "---|" * (4 + 2 * len(a.workers)))
    for r in rows:
        wvals = " | ".join(f"{r[f'w{w}']:.2f} | {r[f'w{w}_ep']:.3f}" for w in a.workers)
        print(f"| {r['task']} | {r['success']} | {r['len']:.1f} | {wvals} | {r['windows_s']:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

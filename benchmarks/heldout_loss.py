"""A policy's training loss on its training demos and on held-out demos, checkpoint by checkpoint.

A diagnostic for the lever studies of ``docs/teacher.md`` (§Budget): when a teacher's validation success falls
after a peak while its training loss keeps falling, either it over-fits the demos (the loss on demos it never saw
rises again) or something else is wrong (both losses fall together). Policy quality is still judged by rollouts;
this only says which explanation the loss curves support.

Every checkpoint of the run (``checkpoints/*.pt``, EMA weights; an MPD teacher's or a Diffusion Policy's, each with
its own training loss) scores the same windows of the training dataset and of a held-out dataset of the same task
(collected with other seeds, e.g. ``frmd collect ... --seed-base 50000``; demo seeds stay below the evaluation
seeds), both normalised with the checkpoint's own statistics, at the same noise draws: a fixed seed gives each
window the same noise level (the teacher: sigma from FRMD Eq. 7's training distribution; Diffusion Policy: a DDPM
timestep) and the same eps for every checkpoint. The two losses are on different scales (x0 error against eps
error), so compare a run's columns with each other, not across methods.
Prints one markdown row per checkpoint: the mean loss on each set and their ratio::

    python benchmarks/heldout_loss.py RUNS/budget/teacher_bin-picking DATA/metaworld_bin-picking-v3 \\
        DATA/heldout_bin-picking-v3 [--windows 4096] [--seed 0]
"""

from __future__ import annotations

import argparse
import pathlib

import torch

from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionPolicyLoss
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.data import DemoDataset
from torchrl_frmd.losses import MPDLoss
from torchrl_frmd.teacher import MPDTeacher

#: checkpoint kind -> (policy class, the training loss of its network)
KINDS = {
    "teacher": (MPDTeacher, lambda policy: MPDLoss(policy.denoiser)),
    "dp": (DiffusionPolicy, lambda policy: DiffusionPolicyLoss(
        policy.model, num_train_timesteps=policy.schedule.num_train_timesteps)),
}


def _windows(data: str, policy, limit: int, seed: int):
    """At most ``limit`` windows of ``data`` (a seeded choice, the same for every checkpoint), normalised with
    the policy's statistics."""
    ds = DemoDataset(data, horizon=policy.horizon, frame_stack=policy.obs_frames, normalizer=policy.normalizer,
                     verify=False)
    windows = ds.windows()
    n = windows.shape[0]
    if n > limit:
        windows = windows[torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:limit]]
    return windows


@torch.no_grad()
def mean_loss(loss, windows, seed: int, batch: int = 512) -> float:
    """``loss``'s ``loss_diffusion`` (mean over windows) at fixed noise draws (eval mode)."""
    loss = loss.eval()
    torch.manual_seed(seed)
    total = 0.0
    for i in range(0, windows.shape[0], batch):
        part = windows[i:i + batch]
        total += float(loss(part.clone())["loss_diffusion"]) * part.shape[0]
    return total / windows.shape[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a teacher or Diffusion Policy run directory (frmd train teacher|dp --out)")
    p.add_argument("train_data", help="the dataset the run trained on")
    p.add_argument("heldout_data", help="a dataset of the same task with other seeds")
    p.add_argument("--windows", type=int, default=4096, help="windows per set (a seeded subset)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ckpts = sorted(pathlib.Path(args.run, "checkpoints").glob("*.pt"))
    if not ckpts:
        p.error(f"{args.run}/checkpoints holds no .pt file")
    print("| checkpoint | step | training demos | held-out demos | held-out / training |")
    print("|---|---|---|---|---|")
    for path in ckpts:
        ckpt = load_checkpoint(path)
        if ckpt.get("kind") not in KINDS:
            p.error(f"{path} holds a {ckpt.get('kind')!r} checkpoint; this script reads {' or '.join(KINDS)}")
        policy_cls, make_loss = KINDS[ckpt["kind"]]
        policy = policy_cls.from_checkpoint_dict(ckpt)
        loss = make_loss(policy)
        train = mean_loss(loss, _windows(args.train_data, policy, args.windows, args.seed), args.seed)
        held = mean_loss(loss, _windows(args.heldout_data, policy, args.windows, args.seed), args.seed)
        step = ckpt.get("step")
        print(f"| {path.name} | {step} | {train:.5f} | {held:.5f} | {held / train:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

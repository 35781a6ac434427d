"""FRMD the way a TorchRL user works: stock Trainer, stock collectors, stock wrappers, renamed keys.

    python examples/torchrl_user.py                  # reach-v3, small sizes (a recorded run: docs/frmd.md)
    python examples/torchrl_user.py --quick          # the smoke test's sizes (its numbers mean nothing)

Top to bottom:

1. expert demos of ``metaworld/reach-v3`` into a ``DemoDataset`` (a read-only TorchRL replay buffer of
   normalised windows);
2. a small MPD teacher trained by a stock ``torchrl.trainers.Trainer`` on that dataset (``MPDLoss``; the
   package's ``OfflineCollector`` / ``OfflineReplayBufferTrainer`` stand in for an environment collector);
3. the teacher in a ``ParallelEnv`` (``make_batched_env(..., parallel=True)``) driven by a TorchRL ``Collector``
   through ``MultiStepActorWrapper``: one sampler call per 12-action chunk;
4. renamed keys: an env whose observation is called ``"state"`` (a ``RenameTransform``) and a policy told so
   with ``set_keys``;
5. consistency distillation (FRMD Algorithm 1) in the same stock ``Trainer``, with the EMA target
   θ⁻ ← μθ⁻ + (1 − μ)θ as TorchRL's ``SoftUpdate`` stepped after every optimiser step;
6. the deployed ``FRMDActor`` (``loss.deployable_actor()``) evaluated against the 10-step teacher on held-out
   seeds.

For the project's own training engine (schedules, evaluation EMA, best.pt on validation rollouts, exact resume,
DDP) see ``examples/distill_metaworld.py`` and ``frmd train``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
from torchrl.collectors import Collector
from torchrl.envs import RenameTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiStepActorWrapper
from torchrl.objectives import SoftUpdate
from torchrl.trainers import TargetNetUpdaterHook, Trainer

from torchrl_frmd.data import DemoDataset, OfflineCollector, OfflineReplayBufferTrainer
from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.envs import make_batched_env
from torchrl_frmd.evaluation import evaluate, wilson_interval
from torchrl_frmd.losses import ConsistencyDistillationLoss, MPDLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.tasks import eval_seeds
from torchrl_frmd.teacher import MPDTeacher

TASK = "metaworld/reach-v3"


def stock_trainer(loss, steps: int, lr: float) -> Trainer:
    """A ``torchrl.trainers.Trainer`` that runs ``steps`` optimiser steps on a dataset registered to it."""
    return Trainer(collector=OfflineCollector(total_frames=steps), total_frames=steps, frame_skip=1,
                   optim_steps_per_batch=1, loss_module=loss, optimizer=torch.optim.AdamW(loss.parameters(), lr=lr),
                   clip_norm=1.0, progress_bar=False, log_interval=10**9)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default="runs/torchrl_user", help="folder for the demos (made if missing)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test")
    args = p.parse_args(argv)
    quick = args.quick
    demos, teacher_steps, cd_steps, episodes = (3, 10, 6, 2) if quick else (20, 1500, 400, 20)
    torch.manual_seed(0)
    torch.set_num_threads(1)

    # 1. demos -> DemoDataset -------------------------------------------------------------------------------
    data_dir = pathlib.Path(args.workdir) / f"demos_{demos}"
    if not data_dir.exists():
        collect_demos(TASK, demos, data_dir, progress=False)
    dataset = DemoDataset(data_dir, batch_size=8 if quick else 128)
    print(f"1. {dataset.num_episodes} demos of {TASK}, {len(dataset.windows())} windows")

    # 2. the MPD teacher, trained by a stock Trainer --------------------------------------------------------
    denoiser = MPDDenoiser(dataset.normalizer.obs_dim, dataset.normalizer.action_dim, dt=dataset.dt, backbone="encoder",
                           n_layers=2, d_model=64, n_heads=4, dropout_attn=0.0)
    mpd_loss = MPDLoss(denoiser)  # the denoiser's parameters are the loss's: training one trains the other
    trainer = stock_trainer(mpd_loss, teacher_steps, lr=3e-4)
    OfflineReplayBufferTrainer(dataset).register(trainer)  # a batch of demo windows before every optimiser step
    trainer.train()
    teacher = MPDTeacher(denoiser, dataset.normalizer, dataset.dt, num_steps=10).eval()
    print(f"2. teacher: {trainer._optim_count} optimiser steps in a torchrl Trainer")

    # 3. the teacher in a ParallelEnv, through a TorchRL Collector ------------------------------------------
    env = make_batched_env(TASK, 2, parallel=True, seed=eval_seeds(1)[0], max_steps=60 if quick else 150)
    collector = Collector(env, MultiStepActorWrapper(teacher, n_steps=12), frames_per_batch=24 if quick else 300,
                          total_frames=24 if quick else 300, exploration_type=ExplorationType.DETERMINISTIC)
    for batch in collector:  # batch: [2 envs, frames_per_batch / 2 steps]
        successes = int(batch["next", "success"].any(dim=1).sum())
        print(f"3. Collector on a ParallelEnv: batch {tuple(batch.batch_size)}, keys action_chunk "
              f"{tuple(batch['action_chunk'].shape)} and counter; {successes} of 2 envs reached the goal")
    collector.shutdown()

    # 4. renamed keys: the env calls its observation "state", the policy is told so -------------------------
    renamed_env = make_batched_env(TASK, 1, seed=eval_seeds(1)[0], max_steps=36).append_transform(
        RenameTransform(in_keys=["observation"], out_keys=["state"]))
    teacher.set_keys(observation="state")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = renamed_env.rollout(36, MultiStepActorWrapper(teacher, n_steps=12), break_when_any_done=False)
    print(f"4. renamed keys: policy in_keys {teacher.in_keys}; rollout {tuple(rollout.batch_size)} steps, "
          f"'state' {tuple(rollout['state'].shape)}")
    teacher.set_keys(observation=None)  # back to the default key
    renamed_env.close()

    # 5. consistency distillation in the same stock Trainer, with SoftUpdate as the EMA target --------------
    cd_loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=40, skip=2)
    target_updater = SoftUpdate(cd_loss, eps=0.95)  # mu of theta- <- mu theta- + (1 - mu) theta
    trainer = stock_trainer(cd_loss, cd_steps, lr=1e-4)
    OfflineReplayBufferTrainer(dataset).register(trainer)
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_updater))  # after every optimiser step
    trainer.train()
    actor = cd_loss.deployable_actor().eval()  # the FRMDActor that holds the weights just trained
    print(f"5. distillation: {trainer._optim_count} optimiser steps; deployable {type(actor).__name__}, "
          f"spec {actor.spec['action_chunk'].shape}")

    # 6. the deployed actor against the teacher, on held-out seeds ------------------------------------------
    print(f"6. {episodes} held-out episodes each (seeds from {eval_seeds(1)[0]}):")
    for name, policy in (("FRMD (1 step)", actor), ("MPD teacher (10 steps)", teacher)):
        result = evaluate(policy, TASK, episodes=episodes, max_steps=60 if quick else None, progress=False)
        wins = sum(bool(s) for s in result.success)
        lo, hi = wilson_interval(wins, episodes)
        print(f"   {name:<24} success {wins}/{episodes} (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    return 0


if __name__ == "__main__":  # ParallelEnv workers may re-import this file
    sys.exit(main())

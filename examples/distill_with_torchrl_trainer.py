"""Consistency distillation inside ``torchrl.trainers.Trainer`` (instead of the project's engine).

    python examples/distill_with_torchrl_trainer.py --teacher runs/distill_metaworld/teacher \
        --data runs/distill_metaworld/data --iterations 20
    python examples/distill_with_torchrl_trainer.py          # random tiny teacher + synthetic windows (wiring only)

TorchRL's ``Trainer`` is built around a collector: every iteration it takes a batch from the collector, then runs
``optim_steps_per_batch`` optimisation steps, each fed by its ``"process_optim_batch"`` hook. Offline
distillation has no environment data to collect, so the package provides the two stand-ins
(:mod:`torchrl_frmd.data.trainer`, ``docs/data.md`` §Trainer without a collector):

* ``OfflineCollector`` yields empty TensorDicts (their ``numel`` counts as frames, so ``total_frames`` sets the
  number of iterations);
* ``OfflineReplayBufferTrainer(dataset).register(trainer)`` samples a batch of demo windows from the
  ``DemoDataset`` (a read-only TorchRL replay buffer) at every optimiser step, and writes nothing;
* the EMA target θ⁻ ← μθ⁻ + (1 − μ)θ is a ``SoftUpdate`` stepped by ``TargetNetUpdaterHook`` registered at
  **"post_optim"**, i.e. after every optimiser step (``TargetNetUpdaterHook.register`` would use
  ``"post_steps"``, once per collector batch, and ``Trainer(target_net_updater=...)`` only serialises it).

The loss is built from an ``MPDTeacher``, so its student is an ``FRMDActor``: ``loss.deployable_actor()`` is the
policy to deploy, holding the weights the Trainer optimised.

The project's own engine (``torchrl_frmd.engine.Engine``, used by ``frmd distill``) runs the same loss and the same
``SoftUpdate`` in a plain offline loop -- the shape of TorchRL's offline examples -- and adds what long runs need:
warm-up + cosine schedule, an evaluation EMA of the weights, periodic rollouts that keep ``best.pt`` by success
(the CD loss does not track policy quality), exact resume and DDP.
"""

from __future__ import annotations

import argparse
import sys

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate
from torchrl.trainers import Trainer, TargetNetUpdaterHook
from torchrl.trainers.trainers import DefaultOptimizationStepper

from torchrl_frmd.data import DemoDataset, OfflineCollector, OfflineReplayBufferTrainer
from torchrl_frmd.losses import ConsistencyDistillationLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.teacher import MPDTeacher


def synthetic_windows(n: int, obs_dim: int, action_dim: int, horizon: int = 12, frames: int = 3):
    """A replay buffer of random normalised windows (only to show the wiring without a dataset)."""

    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, horizon)
    chunk = torch.sin(3 * t[None, :, None] + torch.rand(n, 1, action_dim, generator=g) * 6)  # (n, H, D) smooth
    td = TensorDict({"observation": torch.randn(n, frames, obs_dim, generator=g), "action_chunk": chunk,
                     "action_is_pad": torch.zeros(n, horizon, dtype=torch.bool),
                     ("mp", "init_pos"): chunk[:, 0], ("mp", "init_vel"): torch.zeros(n, action_dim)}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=32)
    rb.extend(td)
    return rb


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--teacher", default=None, help="teacher run dir / checkpoint (default: a random tiny teacher)")
    p.add_argument("--data", default=None, help="demo dataset directory (default: synthetic windows)")
    p.add_argument("--iterations", type=int, default=5, help="Trainer iterations (collector batches)")
    p.add_argument("--optim-steps", type=int, default=4, help="optimiser steps per iteration")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--mu", type=float, default=0.95, help="EMA rate of the target network")
    a = p.parse_args(argv)


    torch.manual_seed(0)
    if a.teacher is not None:
        teacher = MPDTeacher.from_checkpoint(a.teacher)
    else:
        teacher = MPDTeacher(MPDDenoiser(39, 4, dt=0.0125, n_layers=1, d_model=32, dropout_attn=0.0),
                             Normalizer.identity(39, 4), dt=0.0125)
    if a.data is not None:
        replay_buffer = DemoDataset(a.data, batch_size=a.batch_size)
    else:
        replay_buffer = synthetic_windows(512, teacher.denoiser.obs_dim, teacher.denoiser.action_dim)

    # the loss (Algorithm 1 of FRMD) and its EMA target, exactly as the engine builds them
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=40, skip=2)
    target_updater = SoftUpdate(loss, eps=a.mu)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=a.lr, weight_decay=1e-6)

    trainer = Trainer(collector=OfflineCollector(total_frames=a.iterations), total_frames=a.iterations,
                      frame_skip=1, optim_steps_per_batch=a.optim_steps, loss_module=loss, optimizer=optimizer,
                      optimization_stepper=DefaultOptimizationStepper(), clip_norm=1.0, progress_bar=False,
                      log_interval=10**9)
    OfflineReplayBufferTrainer(replay_buffer, batch_size=a.batch_size).register(trainer)
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_updater))  # EMA after every optimiser step

    online0 = loss.actor_network_params.data.clone()
    target0 = loss.target_actor_network_params.clone()
    losses = []
    loss.register_forward_hook(lambda module, inputs, out: losses.append(float(out["loss_consistency"].detach())))
    trainer.train()
    moved_online = max(float((v - online0.get(k)).abs().max()) for k, v in
                       loss.actor_network_params.data.items(True, True))
    moved_target = max(float((v - target0.get(k)).abs().max()) for k, v in
                       loss.target_actor_network_params.items(True, True))
    print(f"{trainer._optim_count} optimiser steps; loss_consistency first {losses[0]:.3e} last {losses[-1]:.3e}; "
          f"max |Δθ| {moved_online:.2e}, max |Δθ⁻| {moved_target:.2e} (the target trails the student, μ={a.mu})")

    # the policy to deploy: the FRMDActor whose weights the Trainer just optimised
    actor = loss.deployable_actor().eval()
    d = teacher.normalizer.action_dim
    obs = TensorDict({"observation": torch.zeros(1, 3, teacher.normalizer.obs_dim),
                      ("mp", "prev_action"): torch.zeros(1, 2, d), ("mp", "num_prev"): torch.zeros(1, 1)}, [1])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        chunk = actor(obs)["action_chunk"]
    shares = {id(p) for p in actor.parameters()} == {id(p) for p in loss.parameters()}
    print(f"deployable {type(actor).__name__}: action_chunk {tuple(chunk.shape)}, "
          f"holds the optimised weights: {shares}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

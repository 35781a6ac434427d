"""Consistency distillation inside ``torchrl.trainers.Trainer`` (instead of the project's engine).

    python examples/distill_with_torchrl_trainer.py --teacher runs/distill_metaworld/teacher \
        --data runs/distill_metaworld/data --iterations 20
    python examples/distill_with_torchrl_trainer.py          # random tiny teacher + synthetic windows (wiring only)

TorchRL's ``Trainer`` is built around a collector: every iteration it takes a batch from the collector, then runs
``optim_steps_per_batch`` optimisation steps, each fed by its ``"process_optim_batch"`` hook. Offline
distillation has no environment data to collect, so (``docs/data.md`` §Trainer without a collector):

* a **stand-in collector** yields empty TensorDicts (their ``numel`` counts as frames, so ``total_frames`` sets
  the number of iterations);
* a ``"process_optim_batch"`` hook replaces that empty batch by ``replay_buffer.sample()`` -- a batch of demo
  windows from ``DemoDataset``, which *is* a TorchRL replay buffer;
* the EMA target θ⁻ ← μθ⁻ + (1 − μ)θ is a ``SoftUpdate`` stepped by ``TargetNetUpdaterHook`` registered at
  **"post_optim"**, i.e. after every optimiser step (``TargetNetUpdaterHook.register`` would use
  ``"post_steps"``, once per collector batch, and ``Trainer(target_net_updater=...)`` only serialises it).

The project's own engine (``torchrl_frmd.engine.Engine``, used by ``frmd distill``) runs the same loss and the same
``SoftUpdate`` in a plain offline loop -- the shape of TorchRL's offline examples -- and adds what long runs need:
warm-up + cosine schedule, an evaluation EMA of the weights, periodic rollouts that keep ``best.pt`` by success
(the CD loss does not track policy quality), exact resume and DDP.
"""

from __future__ import annotations

import argparse
import sys


class OfflineCollector:
    """What ``Trainer`` needs from a collector when the data come from a replay buffer: empty batches."""

    init_random_frames = 0

    def __init__(self, frames_per_batch: int, total_frames: int):
        self.frames_per_batch, self.total_frames = frames_per_batch, total_frames

    def __iter__(self):
        from tensordict import TensorDict

        for _ in range(self.total_frames // self.frames_per_batch):
            yield TensorDict(batch_size=[self.frames_per_batch])

    def set_seed(self, seed, static_seed=False):
        return seed

    def shutdown(self):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass

    def update_policy_weights_(self, *args, **kwargs):
        pass


def synthetic_windows(n: int, obs_dim: int, action_dim: int, horizon: int = 12, frames: int = 3):
    """A replay buffer of random normalised windows (only to show the wiring without a dataset)."""
    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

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

    import torch
    from torchrl.objectives import SoftUpdate
    from torchrl.trainers import Trainer, TargetNetUpdaterHook
    from torchrl.trainers.trainers import DefaultOptimizationStepper

    from torchrl_frmd.losses import ConsistencyDistillationLoss
    from torchrl_frmd.networks import MPDDenoiser

    torch.manual_seed(0)
    if a.teacher is not None:
        from torchrl_frmd.checkpoint import load_checkpoint
        from torchrl_frmd.teacher import MPDTeacher

        teacher, _, _ = MPDTeacher.parts_from_checkpoint(load_checkpoint(a.teacher, expected_kind="teacher"))
    else:
        teacher = MPDDenoiser(39, 4, dt=0.0125, n_layers=1, d_model=32, dropout_attn=0.0)
    if a.data is not None:
        from torchrl_frmd.data.dataset import DemoDataset

        replay_buffer = DemoDataset(a.data, batch_size=a.batch_size)
    else:
        replay_buffer = synthetic_windows(512, teacher.obs_dim, teacher.action_dim)

    # the loss (Algorithm 1 of FRMD) and its EMA target, exactly as the engine builds them
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=40, skip=2)
    target_updater = SoftUpdate(loss, eps=a.mu)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=a.lr, weight_decay=1e-6)

    trainer = Trainer(collector=OfflineCollector(frames_per_batch=1, total_frames=a.iterations),
                      total_frames=a.iterations, frame_skip=1, optim_steps_per_batch=a.optim_steps,
                      loss_module=loss, optimizer=optimizer, optimization_stepper=DefaultOptimizationStepper(),
                      clip_norm=1.0, progress_bar=False, log_interval=10**9)
    trainer.register_op("process_optim_batch", lambda batch: replay_buffer.sample(a.batch_size))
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
    return 0


if __name__ == "__main__":
    sys.exit(main())

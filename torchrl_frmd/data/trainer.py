"""Training on a :class:`~torchrl_frmd.data.dataset.DemoDataset` with a stock ``torchrl.trainers.Trainer``.

TorchRL's ``Trainer`` always iterates a collector, writes each collected batch into a replay buffer
(``ReplayBufferTrainer.extend`` at ``"batch_process"``) and samples the buffer at every optimiser step
(``"process_optim_batch"``). Offline there is nothing to collect, and a ``DemoDataset`` is read-only, so
(``docs/data.md`` §Trainer without a collector):

* :class:`OfflineCollector` is the collector: it yields empty batches, whose ``numel`` counts as frames, so
  ``total_frames`` sets the number of iterations (with ``frames_per_batch=1``, one frame per iteration);
* :class:`OfflineReplayBufferTrainer` is the replay-buffer hook: it samples the dataset at every optimiser step and
  writes nothing; its checkpoint state is the sampler's (not the dataset's windows).

The EMA target of a distillation loss is stepped by
``trainer.register_op("post_optim", TargetNetUpdaterHook(updater))``, once per optimiser step
(``TargetNetUpdaterHook.register`` would step it once per collector batch)::

    trainer = Trainer(collector=OfflineCollector(total_frames=100), total_frames=100, frame_skip=1,
                      optim_steps_per_batch=10, loss_module=loss, optimizer=optimizer)
    OfflineReplayBufferTrainer(DemoDataset(path, batch_size=256)).register(trainer)
    trainer.register_op("post_optim", TargetNetUpdaterHook(SoftUpdate(loss, eps=0.95)))
    trainer.train()                                   # 100 iterations x 10 optimiser steps
"""

from __future__ import annotations

from typing import Any, Iterator

from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import ReplayBufferTrainer

__all__ = ["OfflineCollector", "OfflineReplayBufferTrainer"]


class OfflineCollector:
    """The collector ``torchrl.trainers.Trainer`` iterates when the data come from a replay buffer: empty batches.

    Keyword Args:
        total_frames: frames to "collect" in all (the ``Trainer``'s ``total_frames``).
        frames_per_batch: the ``numel`` of each empty batch. Defaults to 1 (one frame per iteration).

    It provides what the ``Trainer`` calls on a collector: iteration, ``init_random_frames`` (0), ``set_seed``,
    ``shutdown``, ``update_policy_weights_`` (no-ops) and ``state_dict``/``load_state_dict`` (the batches already
    yielded, so a resumed ``Trainer`` goes on where it stopped).

    Examples:
        >>> collector = OfflineCollector(total_frames=6, frames_per_batch=2)
        >>> [b.batch_size for b in collector], len(collector)
        ([torch.Size([2]), torch.Size([2]), torch.Size([2])], 3)
    """

    init_random_frames = 0

    def __init__(self, *, total_frames: int, frames_per_batch: int = 1):
        if frames_per_batch < 1 or total_frames < frames_per_batch:
            raise ValueError(f"need 1 <= frames_per_batch <= total_frames, got frames_per_batch={frames_per_batch}, "
                             f"total_frames={total_frames}")
        self.total_frames, self.frames_per_batch = int(total_frames), int(frames_per_batch)
        self.batches_yielded = 0

    def __len__(self) -> int:
        return self.total_frames // self.frames_per_batch

    def __iter__(self) -> Iterator[TensorDictBase]:
        while self.batches_yielded < len(self):
            self.batches_yielded += 1
            yield TensorDict(batch_size=[self.frames_per_batch])

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        return seed

    def shutdown(self) -> None:
        pass

    def update_policy_weights_(self, *args, **kwargs) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {"batches_yielded": self.batches_yielded}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.batches_yielded = int(state_dict["batches_yielded"])


class OfflineReplayBufferTrainer(ReplayBufferTrainer):
    """TorchRL's replay-buffer hook for a read-only dataset (a :class:`~torchrl_frmd.data.dataset.DemoDataset`, or
    any TorchRL ``BaseDatasetExperienceReplay``): samples at every optimiser step, never writes.

    :meth:`register` hooks :meth:`sample` at ``"process_optim_batch"``, but not ``extend`` at ``"batch_process"``:
    the collector's batches are empty frame counters (:class:`OfflineCollector`), and the dataset refuses writes.
    Nor the priority update (``"post_loss"``, deprecated in torchrl): demo windows are sampled uniformly. The
    checkpoint state is the sampler's (its RNG), not the dataset: the windows live on disk.

    Args:
        replay_buffer: the dataset.
        batch_size: windows per optimiser step; defaults to the dataset's ``batch_size``.
        device: where the sampled batches go (default: where the dataset keeps them).

    Examples:
        >>> import torch
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
        >>> _ = rb.extend(TensorDict({"x": torch.arange(10)}, [10]))
        >>> hook = OfflineReplayBufferTrainer(rb)
        >>> hook.sample(TensorDict(batch_size=[1])).batch_size
        torch.Size([4])
    """

    def __init__(self, replay_buffer, batch_size: int | None = None, device=None):
        super().__init__(replay_buffer, batch_size=batch_size, device=device)

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        """Nothing to write: offline, the collector's batches only count iterations."""
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {"sampler": self.replay_buffer.sampler.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.replay_buffer.sampler.load_state_dict(state_dict["sampler"])

    def register(self, trainer, name: str = "replay_buffer") -> None:
        trainer.register_op("process_optim_batch", self.sample)
        trainer.register_module(name, self)

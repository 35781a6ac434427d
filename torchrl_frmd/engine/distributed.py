"""Distributed data parallel set-up of the engine (``torchrun --nproc_per_node=P -m torchrl_frmd.cli ...``).

:func:`init_distributed` initialises ``torch.distributed`` when ``WORLD_SIZE > 1`` (NCCL on CUDA, gloo on CPU).
Each rank samples its own shard of the demos (``DemoDataset(rank=, world_size=)``); gradients are averaged
across ranks with one coalesced ``all_reduce`` per step (:func:`allreduce_grads`; what DDP does: TorchRL losses
call their networks functionally through ``to_module``, which DDP's forward hooks do not see, so the engine
reduces the gradients itself); parameters and buffers start from rank 0's copy (:func:`broadcast_from_rank0`);
only rank 0 logs, evaluates and writes checkpoints (which hold every rank's RNG state).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterable

import torch
import torch.distributed as dist

__all__ = ["DistContext", "init_distributed", "current_dist", "resolve_device", "broadcast_from_rank0",
           "allreduce_grads", "destroy_distributed", "broadcast_object", "all_gather_object"]


@dataclasses.dataclass
class DistContext:
    """Process-group facts of this process (``world_size == 1`` when not distributed)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` -> ``cuda:LOCAL_RANK`` when CUDA is available, else ``cpu``; ``"cuda"`` -> ``cuda:LOCAL_RANK``.

    Raises:
        ValueError: not a device name, or a CUDA device this machine does not have (one line, for the CLI).

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if device == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"--device {device!r} is not a torch device (use auto, cpu, cuda or cuda:N)") from e
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: this machine's torch has no CUDA device (torch "
                             f"{torch.__version__}, torch.cuda.is_available() is False); use --device cpu or auto")
        if device == "cuda":
            return torch.device(f"cuda:{local_rank}")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: there are {torch.cuda.device_count()} CUDA devices (cuda:0.."
                             f"cuda:{torch.cuda.device_count() - 1})")
    return dev


def init_distributed(device: str = "auto") -> DistContext:
    """Initialise ``torch.distributed`` from torchrun's env (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``).

    Does nothing when ``WORLD_SIZE`` is unset or 1. The backend is NCCL when the run uses CUDA, else gloo.
    Already-initialised process groups are reused.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = resolve_device(device, local_rank).type == "cuda"
    if use_cuda:
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), local_rank, dist.get_backend())


def destroy_distributed(ctx: DistContext) -> None:
    """Tear down the process group that :func:`init_distributed` created (no-op when not distributed)."""
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


def current_dist() -> DistContext:
    """The :class:`DistContext` of the already-initialised process group (a single process otherwise)."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                           dist.get_backend())
    return DistContext()


@torch.no_grad()
def broadcast_from_rank0(tensors: Iterable[torch.Tensor]) -> None:
    """Overwrite every tensor (parameters, targets, buffers) with rank 0's copy."""
    for t in tensors:
        dist.broadcast(t.data, src=0)


def allreduce_grads(params: list[torch.nn.Parameter], loss_value: torch.Tensor, world_size: int,
                    stop: bool = False) -> tuple[torch.Tensor, bool]:
    """Average the gradients of ``params`` (and the loss) across ranks in one coalesced all_reduce.

    Returns the mean loss over ranks (the loss of the combined batch) and whether any rank asked to ``stop``
    (Ctrl-C; the flag rides along, so it costs no extra collective per step).
    """
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flag = torch.tensor([1.0 if stop else 0.0], dtype=grads[0].dtype, device=grads[0].device)
    flat = torch.cat([g.reshape(-1) for g in grads] + [loss_value.reshape(1).to(grads[0].dtype), flag])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    stop_any = bool(flat[-1] > 0)
    flat = flat[:-1] / world_size
    offset = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n
    return flat[-1], stop_any


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every rank (``broadcast_object_list`` of one element)."""
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_gather_object(obj, world_size: int) -> list:
    """Every rank's ``obj``, in rank order."""
    out = [None] * world_size
    dist.all_gather_object(out, obj)
    return out

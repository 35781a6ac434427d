"""The finite screen of a policy call: one cheap check on the hot path, and the exact diagnosis behind it.

:class:`~torchrl_frmd.policy.ChunkPolicy` refuses what would make a NaN action (``docs/failure_modes.md``): a
missing key (:func:`require`), a NaN/inf input or chunk, a ``num_prev`` outside [0, 2]. The hot path runs
:func:`screen_values` -- one sum over the chunk and every input, and the range of the counts, also inside the compiled
graph -- and :func:`screen_passes`; only a failed screen pays for :func:`nonfinite_rows` and :func:`where`, which
name the bad batch elements. Pure torch; no TensorDict beyond the key lookup.

Examples:
    >>> import torch
    >>> obs, prev, count, chunk = torch.zeros(2, 3), torch.zeros(2, 2, 1), torch.full((2, 1), 2), torch.zeros(2, 4, 1)
    >>> total, lo, hi = screen_values(obs, prev, count, chunk)
    >>> screen_passes(total, lo, hi), screen_passes(total * float("nan"), lo, hi)
    (True, False)
    >>> where(nonfinite_rows(torch.tensor([[0.0], [float("inf")]])), torch.Size([2]))
    [1]
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = ["MissingKeyError", "require", "screen_values", "screen_passes", "nonfinite_rows", "where"]


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` quotes it)."""

    def __str__(self) -> str:
        return str(self.args[0])


def require(flat: TensorDictBase, key, expected: str) -> torch.Tensor:
    """``flat.get(key)``, or a ``KeyError`` naming the key and what the policy expects there."""
    value = flat.get(key, None)
    if value is None:
        have = ", ".join(sorted(repr(k) for k in flat.keys(include_nested=True, leaves_only=True))) or "no entries"
        raise MissingKeyError(f"the policy needs {key!r}: {expected}; the tensordict has {have}")
    return value


def screen_values(obs, prev, num_prev, chunk) -> tuple:
    """The screen's values ``(total, lo, hi)``: one sum over the chunk and every input, and the range of the counts.

    A NaN or inf anywhere makes the sum non-finite; the sum can also overflow on huge finite values, which only
    sends the call down the exact slow path (a false alarm, never a miss). Six ops: this runs inside the compiled
    graph too, which returns the three values beside the chunk (a graph cannot raise on data).
    """
    total = chunk.sum() + prev.sum()
    if obs is not None:
        total = total + obs.sum()
    if num_prev.numel() == 0:  # an empty batch (shapes are static in a graph)
        return total, total.new_zeros(()), total.new_zeros(())
    lo, hi = torch.aminmax(num_prev)
    return total, lo, hi


def screen_passes(total: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> bool:
    """Whether the values of :func:`screen_values` show a finite chunk and inputs, and counts in [0, 2] (NaN fails)."""
    return math.isfinite(total.item()) and lo.item() >= 0 and hi.item() <= 2


def nonfinite_rows(x: torch.Tensor | None) -> torch.Tensor | None:
    """(B,) True where batch row ``x[b]`` holds a NaN or inf (``None`` for an absent input)."""
    return None if x is None else ~torch.isfinite(x).reshape(x.shape[0], -1).all(1)


def where(mask: torch.Tensor, batch) -> list:
    """The batch elements where ``mask`` (flattened batch) is True, as indices of the caller's batch shape."""
    idx = mask.nonzero().squeeze(-1)
    if len(batch) <= 1:
        return idx.tolist()
    return [tuple(int(i) for i in t) for t in zip(*torch.unravel_index(idx, tuple(batch)))]

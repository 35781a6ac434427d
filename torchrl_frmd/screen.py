"""The finite screen of a policy call: one cheap check on the hot path, and the exact diagnosis behind it.

:class:`~torchrl_frmd.policy.ChunkPolicy` refuses what would make a NaN action (``docs/failure_modes.md``): a
missing key (:func:`require`), a NaN/inf input or chunk, a ``num_prev`` outside [0, 2]. The hot path runs
:func:`screen_values` -- one sum over the chunk and every input, and the range of the counts, also inside the compiled
graph -- and :func:`screen_passes`; only a failed screen pays for :func:`nonfinite_rows` and :func:`where`, which
name the bad batch elements. The losses read their batch through :func:`read_windows`, which refuses a missing key
and a NaN/inf window the same way. Pure torch; no TensorDict beyond the key lookup.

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

__all__ = ["MissingKeyError", "require", "screen_values", "screen_passes", "nonfinite_rows", "where", "WINDOW_ENTRIES",
           "read_windows"]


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



#: what each demo-window entry of a loss holds (``docs/design.md``), for the error of a missing key
WINDOW_ENTRIES = {"observation": "the normalised observation history (*B, m, S)",
                  "pixels": "the uint8 camera frames (*B, m, [C,] 3, h, w)",
                  "action_chunk": "the normalised expert chunk (*B, H, D)",
                  "action_is_pad": "the (*B, H) bool padding mask of the chunk",
                  "init_pos": "the normalised ProDMP initial position (*B, D)",
                  "init_vel": "the normalised ProDMP initial velocity (*B, D)"}


def read_windows(loss, tensordict: TensorDictBase, **wanted: bool | None) -> tuple[TensorDictBase, dict]:
    """A loss's batch of demo windows, flattened to one batch dim, and its inputs -- or an error naming what is wrong.

    Losses accept any leading batch dims ``*B`` (a ``[2, 8]`` batch is read as 16 windows). ``wanted`` maps an entry
    of :data:`WINDOW_ENTRIES` to ``True`` (required), ``None`` (read when present) or ``False`` (not read);
    ``action_chunk``, ``init_pos`` and ``init_vel`` default to required. Keys come from ``loss.tensor_keys``. No
    floating input may hold a NaN or inf: one non-finite window would make a ``nan`` loss without a word.

    Returns:
        ``(flat, values)``: the tensordict reshaped to ``[prod(*B)]`` (its masks, e.g. ``("collector","mask")``,
        flattened with it) and ``{name: tensor or None}``.

    Raises:
        MissingKeyError: a required key is absent (naming the key, the loss and the keys the batch has).
        ValueError: an input holds NaN/inf (naming the key, the loss and the batch elements), or the chunk or the
            initial conditions do not have the window shapes over the tensordict's batch dims.

    Examples:
        >>> from types import SimpleNamespace
        >>> from tensordict import TensorDict
        >>> loss = SimpleNamespace(tensor_keys=SimpleNamespace(action_chunk="a", observation="o"))
        >>> td = TensorDict({"a": torch.zeros(2, 8, 12, 3)}, [2, 8])
        >>> flat, v = read_windows(loss, td, init_pos=False, init_vel=False, observation=None)
        >>> flat.batch_size, v["action_chunk"].shape, v["observation"]
        (torch.Size([16]), torch.Size([16, 12, 3]), None)
        >>> td["a"][1, 2, 0, 0] = float("nan")
        >>> read_windows(loss, td, init_pos=False, init_vel=False)
        Traceback (most recent call last):
        ...
        ValueError: SimpleNamespace: 'a' holds NaN or inf values (batch elements [(1, 2)]), which would make a nan loss
    """
    wanted = {"action_chunk": True, "init_pos": True, "init_vel": True, **wanted}
    name, batch = type(loss).__name__, tensordict.batch_size
    flat = tensordict.reshape(-1)
    values, keys = {}, {n: getattr(loss.tensor_keys, n) for n, need in wanted.items() if need is not False}
    for n, key in keys.items():
        values[n] = flat.get(key, None)
        if values[n] is None and wanted[n]:
            have = ", ".join(sorted(repr(k) for k in flat.keys(include_nested=True, leaves_only=True)))
            hint = ("the batch has no entries: torchrl's Trainer hands the loss the collector's batch unless a "
                    "'process_optim_batch' hook samples the replay buffer (docs/data.md, Trainer without a collector)"
                    if not have else f"the batch has {have}")
            raise MissingKeyError(f"{name} needs {key!r}: {WINDOW_ENTRIES[n]}; {hint}")
    floats = {n: v for n, v in values.items() if v is not None and v.is_floating_point()}
    if floats and not math.isfinite(sum(v.sum() for v in floats.values()).item()):  # one sync; exact check below
        for n, value in floats.items():
            if not bool(torch.isfinite(value).all()):
                bad = where(nonfinite_rows(value), batch)
                more = f" and {len(bad) - 8} more" if len(bad) > 8 else ""
                raise ValueError(f"{name}: {keys[n]!r} holds NaN or inf values (batch elements {bad[:8]}{more}), "
                                 f"which would make a nan loss")
    chunk = values["action_chunk"]
    if chunk.ndim != 3:
        raise ValueError(f"{name}: {keys['action_chunk']!r} must be (*B, H, D) over the tensordict's batch dims "
                         f"{list(batch)}, got {tuple(tensordict.get(keys['action_chunk']).shape)}")
    for n in ("init_pos", "init_vel"):
        if values.get(n) is not None and values[n].shape != chunk.shape[:1] + chunk.shape[2:]:
            raise ValueError(f"{name}: {keys[n]!r} must be (*B, D) = {(*batch, chunk.shape[-1])}, got "
                             f"{tuple(tensordict.get(keys[n]).shape)}")
    return flat, values

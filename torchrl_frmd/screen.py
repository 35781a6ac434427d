"""The contract of a policy call, shared by every policy path: its entries (:data:`POLICY_KEYS`), the chunk's
space (:func:`chunk_spec`), and its checks -- one cheap screen on the hot path, and the exact diagnosis behind
it.

:class:`~torchrl_frmd.policy.ChunkPolicy` (the single module and its compiled graph) and the parts of its
composition (:class:`~torchrl_frmd.modules.PolicyInputs`, :class:`~torchrl_frmd.modules.ChunkOutput`) refuse the
same inputs with the same messages because they call these functions (``docs/failure_modes.md``):

* :func:`read_inputs`: a missing key or a wrong shape (width, frame count, ``num_prev`` shape), named;
* :func:`screen_values` / :func:`screen_passes`: one sum over the chunk and the previous actions, the range and
  integrality of the counts and the largest |normalised observation| -- also inside the compiled graph;
* only a failed screen pays for :func:`input_report` / :func:`chunk_report` (which name the key and the batch
  elements, :func:`refusal`), and an observation far outside the demo range for a :class:`FarObservationWarning`.

The losses read their batch through :func:`read_windows`, which refuses a missing key and a NaN/inf
window the same way. Pure torch; no TensorDict beyond the key lookup.

Examples:
    >>> import torch
    >>> obs_n, prev, count, chunk = torch.zeros(2, 3), torch.zeros(2, 2, 1), torch.full((2, 1), 2), torch.zeros(2, 4, 1)
    >>> values = screen_values(obs_n, prev, count, chunk)
    >>> screen_passes(values), screen_passes(screen_values(obs_n + 200.0, prev, count, chunk), far=100.0)
    ((True, False), (True, True))
    >>> screen_passes(screen_values(obs_n, prev * float("nan"), count, chunk))
    (False, False)
    >>> screen_passes(screen_values(obs_n, prev, torch.full((2, 1), 1.5), chunk))
    (False, False)
    >>> where(nonfinite_rows(torch.tensor([[0.0], [float("inf")]])), torch.Size([2]))
    [1]
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite

from torchrl_frmd import keys as K
from torchrl_frmd.normalize import Normalizer

__all__ = ["POLICY_KEYS", "FAR_OBSERVATION", "chunk_spec", "cached_chunk_space", "MissingKeyError", "require",
           "read_inputs", "screen_values", "screen_passes", "FarObservationWarning", "input_report", "chunk_report",
           "refusal", "nonfinite_rows", "where", "WINDOW_ENTRIES", "read_windows"]


#: the entries of a policy's tensordict, name -> default key (:meth:`ChunkPolicy.set_keys` renames them)
POLICY_KEYS = {"observation": K.OBSERVATION, "pixels": K.PIXELS, "prev_action": K.PREV_ACTION,
               "num_prev": K.NUM_PREV, "is_init": K.IS_INIT, "action_chunk": K.ACTION_CHUNK, "params": K.MP_PARAMS}
#: default far-observation threshold, in normalised units ((obs - loc) / scale: demo standard deviations, or the
#: normaliser's std floor): ordinary states lie within tens of them, a wrong unit or a glitch far beyond
FAR_OBSERVATION = 1000.0


def chunk_spec(key, horizon: int, normalizer: Normalizer) -> Composite:
    """The space of an env-scale chunk: ``Composite({key: Bounded((H, D))})`` bounded by the demo action range
    (``normalizer.action_min/max``), the bounds :meth:`~torchrl_frmd.policy.ChunkPolicy.forward` and
    :class:`~torchrl_frmd.modules.ChunkOutput` clip to (``Bounded``'s projection).

    Examples:
        >>> spec = chunk_spec("action_chunk", 12, Normalizer.identity(5, 2))
        >>> spec["action_chunk"].shape, spec["action_chunk"].space.high[0].tolist()
        (torch.Size([12, 2]), [1.0, 1.0])
        >>> leaf = spec["action_chunk"]
        >>> bool(leaf.is_in(torch.zeros(12, 2))), bool(leaf.is_in(torch.full((12, 2), 2.0)))
        (True, False)
    """
    lo, hi = normalizer.action_min.float(), normalizer.action_max.float()
    shape = (int(horizon), normalizer.action_dim)
    return Composite({key: Bounded(low=lo.expand(shape).clone(), high=hi.expand(shape).clone(), shape=shape,
                                   dtype=torch.float32, device=lo.device)})


def cached_chunk_space(owner: nn.Module, key, horizon: int, normalizer: Normalizer):
    """``(spec, low, high)``: :func:`chunk_spec` and its bounds, cached on ``owner`` and rebuilt only when the key,
    the horizon or the normaliser's bounds (other tensors after ``.to()``, or an in-place write such as
    ``load_state_dict``) change. On the hot path: a few identity checks."""
    c = owner.__dict__.get("_space")
    if c is not None and torch.compiler.is_compiling():  # built by the eager recording pass (fastpath)
        return c[6:]
    bufs = normalizer._buffers
    lo, hi = bufs["action_min"], bufs["action_max"]
    if (c is None or c[0] is not lo or c[1] is not hi or c[2] != lo._version or c[3] != hi._version
            or c[4] != key or c[5] != horizon):
        spec = chunk_spec(key, horizon, normalizer)
        space = spec[key].space
        c = (lo, hi, lo._version, hi._version, key, horizon, spec, space.low, space.high)
        object.__setattr__(owner, "_space", c)
    return c[6:]


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` quotes it).

    Examples:
        >>> from tensordict import TensorDict
        >>> try:
        ...     require(TensorDict({"a": torch.zeros(2)}, [2]), "observation", "(*B, m, S) states")
        ... except MissingKeyError as err:
        ...     str(err)
        "the policy needs 'observation': (*B, m, S) states; the tensordict has 'a'"
    """

    def __str__(self) -> str:
        return str(self.args[0])


def require(flat: TensorDictBase, key, expected: str) -> torch.Tensor:
    """``flat.get(key)``, or a ``KeyError`` naming the key and what the policy expects there."""
    value = flat.get(key, None)
    if value is None:
        have = ", ".join(sorted(repr(k) for k in flat.keys(include_nested=True, leaves_only=True))) or "no entries"
        raise MissingKeyError(f"the policy needs {key!r}: {expected}; the tensordict has {have}")
    return value


def read_inputs(td: TensorDictBase, keys: dict, *, obs_dim: int, action_dim: int, frames: int | None,
                use_state: bool, use_pixels: bool):
    """The raw policy inputs of ``td``, batch dims flattened to one: ``(observation (N, m, S) or None, pixels or None,
    prev_action (N, 2, D), num_prev, is_init or None, batch)``.

    The structural checks of every policy path (the single module and :class:`~torchrl_frmd.modules.PolicyInputs`):
    every key is present and every shape is the trained one -- a ``KeyError`` / ``ValueError`` naming the key, its
    shape and the expected one. ``keys`` maps the entry names (``observation``, ``pixels``, ``prev_action``,
    ``num_prev``, ``is_init``) to the tensordict keys; ``frames`` is the policy's observation history length m
    (``None``: any). A single frame ``(*B, S)`` is accepted only by a one-frame policy (it is not a history).
    """
    batch = td.batch_size
    nb = len(batch)

    def flat(t):
        return t if nb == 1 else t.reshape(-1, *t.shape[nb:])

    S, D = obs_dim, action_dim
    obs = pix = None
    if use_state:
        obs = td.get(keys["observation"], None)
        if obs is None:
            m = "m" if frames is None else frames
            require(td, keys["observation"], f"(*B, m, {S}) raw state observations (m = {m} frames: the env's "
                                             "CatFrames history)")
        rest = obs.shape[nb:]
        single = len(rest) == 1 and rest[0] == S and frames in (None, 1)
        if not single and (len(rest) != 2 or rest[1] != S or (frames is not None and rest[0] != frames)):
            m = "m" if frames is None else frames
            accepted = f"(*B, {m}, {S})" + (f" or (*B, {S})" if frames in (None, 1) else "")
            raise ValueError(f"{keys['observation']!r} has shape {tuple(obs.shape)} for batch {tuple(batch)}, "
                             f"expected {accepted}: the policy was trained on {m} frame(s) of {S} observation "
                             "features (build the env with torchrl_frmd.envs.make_env, whose CatFrames keeps them)")
        obs = flat(obs)
        if single:
            obs = obs.unsqueeze(1)  # (N, S) -> a single frame (N, 1, S)
    if use_pixels:
        pix = flat(require(td, keys["pixels"], "(*B, m, 3, h, w) uint8 images"))
    prev = td.get(keys["prev_action"], None)
    if prev is None:
        require(td, keys["prev_action"], f"(*B, 2, {D}) env-scale [a_(t-2), a_(t-1)]: build the env with "
                                         "torchrl_frmd.envs.make_env (its PreviousActions transform records the "
                                         "commanded actions)")
    if prev.shape[nb:] != (2, D):
        raise ValueError(f"{keys['prev_action']!r} has shape {tuple(prev.shape)} for batch {tuple(batch)}, expected "
                         f"(*B, 2, {D}): the last two commanded actions of the {D}-dim action space")
    prev = flat(prev)
    num_prev = require(td, keys["num_prev"], "(*B, 1) int64 count of valid previous actions in [0, 2]")
    if num_prev.numel() != prev.shape[0] or num_prev.is_complex() or num_prev.dtype == torch.bool:
        raise ValueError(f"{keys['num_prev']!r} has shape {tuple(num_prev.shape)} and dtype {num_prev.dtype}, "
                         f"expected (*B, 1) integer counts in [0, 2] for batch {tuple(batch)}")
    is_init = td.get(keys["is_init"], None)
    return obs, pix, prev, flat(num_prev), None if is_init is None else flat(is_init), batch


def screen_values(obs_n, prev, num_prev, chunk=None) -> tuple:
    """The screen's values ``(total, lo, hi, peak[, frac])``, 0-d tensors.

    ``total`` sums the chunk and the previous actions (a NaN or inf anywhere makes it non-finite; it can also
    overflow on huge finite values, which only sends the call down the exact slow path: a false alarm, never a
    miss); ``lo``/``hi`` are the range of the counts; ``peak`` is the largest |normalised observation| (NaN/inf for a
    non-finite one; compared with the far-observation threshold); ``frac``, only for floating-point counts, their
    largest distance to an integer. A handful of ops: this runs inside the compiled graph too, which returns the
    values beside the chunk (a graph cannot raise on data).
    """
    total = prev.sum() if chunk is None else chunk.sum() + prev.sum()
    if num_prev.numel() == 0:  # an empty batch (shapes are static in a graph)
        zero = total.new_zeros(())
        return total, zero, zero, zero
    peak = total.new_zeros(()) if obs_n is None else torch.linalg.vector_norm(obs_n, math.inf)
    lo, hi = torch.aminmax(num_prev)
    if not num_prev.is_floating_point():
        return total, lo, hi, peak
    return total, lo, hi, peak, (num_prev - num_prev.round()).abs().amax()


def screen_passes(values: tuple, far: float | None = None) -> tuple[bool, bool]:
    """``(ok, far_hit)`` of :func:`screen_values`: finite inputs and chunk with integer counts in [0, 2] (NaN
    fails), and whether an observation lies more than ``far`` normalised units out (``None``: never)."""
    peak = values[3].item()
    ok = (math.isfinite(values[0].item()) and math.isfinite(peak) and values[1].item() >= 0
          and values[2].item() <= 2 and (len(values) < 5 or values[4].item() == 0))
    return ok, far is not None and peak > far


class FarObservationWarning(UserWarning):
    """An observation lies far outside the demo range: the chunk is computed (and clipped), but is an
    extrapolation the policy was never trained for (a sensor glitch, wrong units, another task's env).

    Examples:
        >>> keys = {"observation": "observation", "prev_action": "prev", "num_prev": "count"}
        >>> obs_n = torch.zeros(3, 2, 4)
        >>> obs_n[1, 0, 2] = 5e3  # normalised units
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     _ = input_report(obs_n, obs_n, torch.zeros(3, 2, 1), torch.ones(3, 1), torch.Size([3]), keys, 1e3)
        >>> caught[0].category.__name__, "batch elements [1]" in str(caught[0].message)
        ('FarObservationWarning', True)
    """


def input_report(obs, obs_n, prev, num_prev, batch, keys: dict, far: float | None):
    """The exact diagnosis of the inputs, the same on every policy path: ``(bad rows (N,) or None, parts)``.

    In this order: a count that is not an integer in [0, 2] raises a ``ValueError`` (a bug upstream, never held);
    then the NaN/inf inputs are named with their batch elements (``parts``, for the caller to raise or hold);
    then a :class:`FarObservationWarning` names the finite observations more than ``far`` normalised units out.
    """
    count = num_prev.reshape(-1)
    bad_count = ~((count >= 0) & (count <= 2) & (count == count.round()))  # NaN counts included
    if bad_count.any():
        raise ValueError(f"{keys['num_prev']!r} must count the valid previous actions, an integer in [0, 2] "
                         f"(PreviousActions caps it at 2); got {count[bad_count].tolist()} at batch elements "
                         f"{where(bad_count, batch)}")
    bad = {keys["observation"]: nonfinite_rows(obs), keys["prev_action"]: nonfinite_rows(prev)}
    parts = [f"{key!r} is NaN or inf at batch elements {where(mask, batch)}"
             for key, mask in bad.items() if mask is not None and mask.any()]
    rows = bad[keys["prev_action"]] if obs is None else bad[keys["observation"]] | bad[keys["prev_action"]]
    if far is not None and obs_n is not None and obs_n.numel():
        peak = obs_n.abs().reshape(obs_n.shape[0], -1).amax(1)  # (N,)
        hit = (peak > far) & ~rows
        if hit.any():
            warnings.warn(f"{keys['observation']!r} is far outside the demo range at batch elements "
                          f"{where(hit, batch)}: up to {peak[hit].max().item():.3g} normalised units (the warning "
                          f"threshold is {far:g}; set the policy's far_observation=None to silence it); the chunk "
                          "is an extrapolation, clipped to the action bounds", FarObservationWarning, stacklevel=4)
    return (rows if rows.any() else None), parts


def chunk_report(chunk, obs, batch, known_bad=None, prev=None) -> tuple[torch.Tensor | None, list]:
    """``(rows, parts)`` naming the batch elements whose chunk is NaN/inf although their inputs were finite
    (``known_bad``: the rows already named as bad inputs), with the largest |observation| and, given ``prev``,
    the largest |previous action| of those rows, the larger named first: the input to look at. ``obs`` and ``prev``
    may keep the batch dims (``(*batch, ...)``) or have them flattened like ``chunk``."""
    rows = nonfinite_rows(chunk)
    if known_bad is not None:
        rows = rows & ~known_bad
    if not rows.any():
        return None, []
    sizes = [(t.reshape(rows.shape[0], -1)[rows].abs().max().item(), name)
             for t, name in ((obs, "observation"), (prev, "previous action")) if t is not None and t.numel()]
    big = ", ".join(f"its largest |{name}| is {v:.3g}" for v, name in sorted(sizes, key=lambda x: -x[0]))
    return rows, [f"the chunk it computed from finite inputs is NaN or inf at batch elements {where(rows, batch)} "
                  f"(an input far outside the training data{': ' + big if big else ''})"]


def refusal(parts: list) -> str:
    """The one message of a refused call, on every policy path."""
    return (f"the policy refuses to emit an action: {'; '.join(parts)}. Fix the input (a policy built with "
            "on_nonfinite='hold' holds the last commanded action instead)")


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

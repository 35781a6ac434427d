"""Normalisation of observations and actions, carried inside every policy checkpoint.

Actions are min-max scaled to [-1, 1] (MPD's ``normalize_symmetrically``); state observations are
standardised by their demo mean and a floored std (many Meta-World dims are constant). The same module
turns the env's previous commanded actions into the ProDMP initial conditions, so that online inputs
equal the dataset windows (``docs/prodmp.md`` §Initial conditions and decode times).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer", "init_conditions", "ACTION_RANGE_FLOOR"]

#: the smallest half-range an action dimension is scaled by (constant dims would divide by zero)
ACTION_RANGE_FLOOR = 1e-4


class Normalizer(nn.Module):
    """Fixed affine normaliser for state observations and actions.

    Args:
        obs_loc, obs_scale: (S,) tensors; ``norm_obs = (obs - obs_loc) / obs_scale``.
        action_min, action_max: (D,) tensors, the demo action range; actions are mapped to [-1, 1]. A dimension
            whose range is narrower than ``2 * ACTION_RANGE_FLOOR`` (a constant gripper command) is scaled by that
            floor around its midpoint instead, so its normalised value is 0, while the range itself -- what the
            policy's spec and clip use -- stays the demos' own (no action outside what the demos commanded).

    Examples:
        >>> import torch
        >>> obs, act = torch.randn(100, 5), torch.rand(100, 2) * 4 - 1
        >>> norm = Normalizer.from_data(obs, act)
        >>> a = norm.normalize_action(act)
        >>> bool(a.min() >= -1 - 1e-6 and a.max() <= 1 + 1e-6)
        True
        >>> torch.allclose(norm.unnormalize_action(a), act, atol=1e-5)
        True
    """

    def __init__(self, obs_loc: torch.Tensor, obs_scale: torch.Tensor, action_min: torch.Tensor,
                 action_max: torch.Tensor):
        super().__init__()
        stats = {"obs_loc": obs_loc, "obs_scale": obs_scale, "action_min": action_min, "action_max": action_max}
        bad = [name for name, t in stats.items() if not bool(torch.isfinite(t).all())]
        if bad:
            raise ValueError(f"the normaliser statistics {bad} hold NaN or inf values")
        if obs_loc.shape != obs_scale.shape or action_min.shape != action_max.shape:
            raise ValueError(f"obs_loc / obs_scale have shapes {tuple(obs_loc.shape)} / {tuple(obs_scale.shape)} and "
                             f"action_min / action_max {tuple(action_min.shape)} / {tuple(action_max.shape)}: each "
                             "pair must have one entry per dimension")
        if (obs_scale <= 0).any():
            raise ValueError("obs_scale must be strictly positive")
        if (action_max < action_min).any():
            raise ValueError("action_max must be >= action_min in every dimension")
        self.register_buffer("obs_loc", obs_loc.detach().float().clone())
        self.register_buffer("obs_scale", obs_scale.detach().float().clone())
        self.register_buffer("action_min", action_min.detach().float().clone())
        self.register_buffer("action_max", action_max.detach().float().clone())
        # the same maps as one fused multiply-add each (derived, not saved; refreshed on load_state_dict)
        for name in ("_obs_gain", "_obs_shift", "_act_gain", "_act_shift", "_unact_gain", "_unact_shift"):
            self.register_buffer(name, torch.empty(0), persistent=False)
        self._refresh_affine()
        self.register_load_state_dict_post_hook(_refresh_after_load)  # a module-level function: picklable

    @torch.no_grad()
    def _refresh_affine(self) -> None:
        """Recompute the gain/shift pairs from the saved statistics: ``y = x * gain + shift``."""
        mid = (self.action_max + self.action_min) / 2
        half = ((self.action_max - self.action_min) / 2).clamp_min(ACTION_RANGE_FLOOR)
        self._obs_gain = 1 / self.obs_scale
        self._obs_shift = -self.obs_loc / self.obs_scale
        self._act_gain = 1 / half
        self._act_shift = -mid / half
        self._unact_gain = half
        self._unact_shift = mid

    @classmethod
    def from_data(cls, observations: torch.Tensor, actions: torch.Tensor, *, std_floor: float = 1e-2) -> "Normalizer":
        """Statistics from flat ``observations`` (T, S) and ``actions`` (T, D): the observation mean and std, the
        action range.

        ``std_floor`` keeps constant observation dims from blowing up; constant action dims keep their one value
        as the range (scaled by :data:`ACTION_RANGE_FLOOR`, class docstring).

        Examples:
            >>> act = torch.stack([torch.linspace(-0.5, 0.5, 10), torch.full((10,), -1.0)], -1)
            >>> norm = Normalizer.from_data(torch.randn(10, 3), act)
            >>> norm.action_min.tolist(), norm.action_max.tolist(), norm.normalize_action(act)[0].tolist()
            ([-0.5, -1.0], [0.5, -1.0], [-1.0, 0.0])
        """
        if not torch.isfinite(observations).all() or not torch.isfinite(actions).all():
            raise ValueError("observations/actions contain NaN or inf")
        obs = observations.double().reshape(-1, observations.shape[-1])
        act = actions.double().reshape(-1, actions.shape[-1])
        loc, std = obs.mean(0), obs.std(0, unbiased=False).clamp_min(std_floor)
        return cls(loc, std, act.min(0).values, act.max(0).values)

    @classmethod
    def from_state_dict(cls, state) -> "Normalizer":
        """Rebuild from :meth:`state_dict` (a checkpoint's ``normalizer``) or the lists of ``metadata.json``.

        Examples:
            >>> norm = Normalizer.identity(3, 2)
            >>> Normalizer.from_state_dict(norm.state_dict()).obs_dim
            3
            >>> Normalizer.from_state_dict({"obs_loc": [0.0], "obs_scale": [2.0], "action_min": [-1.0],
            ...                             "action_max": [3.0]}).action_max.tolist()
            [3.0]
        """
        if isinstance(state, Normalizer):
            return state
        if state is None:
            raise ValueError("no normaliser state (the checkpoint or dataset has no 'normalizer' entry)")
        names = ("obs_loc", "obs_scale", "action_min", "action_max")
        missing = [n for n in names if n not in state]
        if missing:
            raise ValueError(f"the normaliser state lacks {missing}")
        return cls(*(torch.as_tensor(state[n]) for n in names))

    @classmethod
    def identity(cls, obs_dim: int, action_dim: int) -> "Normalizer":
        """A normaliser that changes nothing (obs) and maps [-1, 1] actions to themselves."""
        return cls(torch.zeros(obs_dim), torch.ones(obs_dim), -torch.ones(action_dim), torch.ones(action_dim))

    @property
    def obs_dim(self) -> int:
        return self.obs_loc.shape[-1]

    @property
    def action_dim(self) -> int:
        return self.action_min.shape[-1]

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """``(obs - obs_loc) / obs_scale``, as one fused multiply-add."""
        return torch.addcmul(self._obs_shift, obs, self._obs_gain)

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """``2 (a - a_min) / (a_max - a_min) - 1``, as one fused multiply-add."""
        return torch.addcmul(self._act_shift, action, self._act_gain)

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """``(a + 1) / 2 (a_max - a_min) + a_min``, as one fused multiply-add."""
        return torch.addcmul(self._unact_shift, action, self._unact_gain)

    def unnormalize_action_rate(self, rate: torch.Tensor) -> torch.Tensor:
        """A time derivative of normalised actions (e.g. ProDMP velocities) in env units: ``rate * (a_max - a_min) / 2``
        (the affine map's gain; its shift does not act on a derivative)."""
        return rate * self._unact_gain

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, action_dim={self.action_dim}"


def _refresh_after_load(module: Normalizer, incompatible_keys) -> None:
    module._refresh_affine()


def init_conditions(prev_action_norm: torch.Tensor, num_prev: torch.Tensor, dt: float):
    """ProDMP initial conditions from the previous commanded actions (MPD's convention).

    Args:
        prev_action_norm: (*B, 2, D) normalised ``[a_{t-2}, a_{t-1}]`` (entries beyond ``num_prev`` ignored).
        num_prev: (*B, 1) or (*B,) integer count of valid previous actions (0, 1 or 2+).
        dt: control period of the dataset/env.

    Returns:
        ``(init_pos, init_vel)``, each (*B, D): ``init_pos = a_{t-1}`` (0 at episode start) and
        ``init_vel = (a_{t-1} - a_{t-2}) / dt`` (0 unless two previous actions exist).

    Examples:
        >>> import torch
        >>> prev = torch.tensor([[[0.0, 0.0], [0.1, -0.2]]])
        >>> p, v = init_conditions(prev, torch.tensor([[2]]), dt=0.1)
        >>> torch.allclose(p, torch.tensor([[0.1, -0.2]])), torch.allclose(v, torch.tensor([[1.0, -2.0]]))
        (True, True)
        >>> p, v = init_conditions(prev, torch.tensor([[0]]), dt=0.1)
        >>> bool((p == 0).all() and (v == 0).all())
        True
    """
    shape = (*prev_action_norm.shape[:-2], 1)
    n = num_prev if num_prev.shape == shape else num_prev.reshape(shape)  # integer or float counts alike
    last, before = prev_action_norm[..., -1, :], prev_action_norm[..., -2, :]
    init_pos = last * (n >= 1)
    init_vel = (last - before) / dt * (n >= 2)
    return init_pos, init_vel

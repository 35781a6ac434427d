"""``PreviousActions``: the env-side memory of the last two commanded actions.

ProDMP chunks start from the previous commanded action and its finite-difference velocity
(``docs/design.md``, *Initial conditions*). Online, the env carries ``("mp","prev_action")`` (2, D) =
``[a_{t-2}, a_{t-1}]`` in env scale (zeros where absent) and ``("mp","num_prev")`` (1,) int64 = number of
valid previous actions capped at 2 (0 after a reset). Policies turn these into ``init_pos``/``init_vel``
with :func:`torchrl_frmd.normalize.init_conditions` after normalising, exactly as the dataset windows do.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import ObservationTransform, Transform

from torchrl_frmd import keys as K

__all__ = ["PreviousActions", "FrameStride"]


class PreviousActions(Transform):
    """Write ``[a_{t-2}, a_{t-1}]`` and the count of valid previous actions into every env tensordict.

    Args:
        action_key: the env's action entry.
        prev_key: output ``(*B, 2, D)`` entry, env scale.
        num_key: output ``(*B, 1)`` int64 entry, ``min(t, 2)`` at step t.

    Partial resets of batched parents (``"_reset"`` masks) only clear the reset sub-envs.

    Examples:
        >>> import torch
        >>> t = PreviousActions()
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.tensor([1.0, 2.0]),
        ...                  ("mp", "prev_action"): torch.zeros(2, 2),
        ...                  ("mp", "num_prev"): torch.zeros(1, dtype=torch.int64)}, [])
        >>> nxt = t._step(td, TensorDict({}, []))
        >>> nxt["mp", "prev_action"].tolist(), nxt["mp", "num_prev"].tolist()
        ([[0.0, 0.0], [1.0, 2.0]], [1])
    """

    def __init__(self, action_key="action", prev_key=K.PREV_ACTION, num_key=K.NUM_PREV):
        super().__init__(in_keys=[], out_keys=[prev_key, num_key])
        self.action_key = action_key
        self.prev_key = prev_key
        self.num_key = num_key

    def _action_shape_dtype(self):
        spec = self.parent.full_action_spec[self.action_key]
        return spec.shape[len(self.parent.batch_size):], spec.dtype

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        prev = tensordict.get(self.prev_key)  # (*B, 2, D)
        num = tensordict.get(self.num_key)  # (*B, 1)
        action = tensordict.get(self.action_key).to(prev.dtype)  # (*B, D)
        next_tensordict.set(self.prev_key, torch.stack([prev[..., 1, :], action], dim=-2))  # (*B, 2, D)
        next_tensordict.set(self.num_key, (num + 1).clamp_max(2))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        (d,), _ = self._action_shape_dtype()
        batch = tensordict_reset.batch_size
        zeros = torch.zeros(*batch, 2, d, device=tensordict_reset.device)  # (*B, 2, D)
        count = torch.zeros(*batch, 1, dtype=torch.int64, device=tensordict_reset.device)  # (*B, 1)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        old_prev = tensordict.get(self.prev_key, None) if tensordict is not None else None
        if reset is not None and old_prev is not None and reset.numel() > 0 and not reset.all():
            mask = reset.reshape(*batch, 1)
            zeros = torch.where(mask.unsqueeze(-1), zeros, old_prev)
            count = torch.where(mask, count, tensordict.get(self.num_key))
        tensordict_reset.set(self.prev_key, zeros)
        tensordict_reset.set(self.num_key, count)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        (d,), _ = self._action_shape_dtype()
        batch = observation_spec.shape
        observation_spec[self.prev_key] = Unbounded((*batch, 2, d), dtype=torch.float32,
                                                    device=observation_spec.device)
        observation_spec[self.num_key] = Unbounded((*batch, 1), dtype=torch.int64, device=observation_spec.device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # offline use is not meaningful
        return tensordict


class FrameStride(ObservationTransform):
    """Keep every ``stride``-th frame of a frame history, ending at the newest: ``(.., (m-1)*stride + 1, ..)`` frames
    along ``dim`` -> ``m`` frames ``stride`` steps apart.

    With ``CatFrames(N=(m-1)*stride + 1)`` before it, an env stepping ``stride`` times faster than the policy was
    trained at still shows the policy its training-rate history (``make_env(..., control_upsample=stride)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = FrameStride(5, dim=-2, in_keys=["observation"])
        >>> obs = torch.arange(11.0)[:, None].expand(11, 2)  # frames 0..10, the newest last
        >>> t(TensorDict({"observation": obs}, []))["observation"][:, 0].tolist()
        [0.0, 5.0, 10.0]
    """

    def __init__(self, stride: int, dim: int, in_keys, out_keys=None):
        super().__init__(in_keys=in_keys, out_keys=out_keys or in_keys)
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if dim >= 0:
            raise ValueError(f"dim must be negative (counted from the end, as CatFrames'), got {dim}")
        self.stride, self.dim = int(stride), int(dim)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[self.dim]
        if (n - 1) % self.stride:
            raise ValueError(f"FrameStride({self.stride}) needs (m-1)*{self.stride} + 1 frames, got {n}")
        idx = torch.arange(0, n, self.stride, device=obs.device)
        return obs.index_select(self.dim, idx)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            spec = observation_spec[key]
            shape = list(spec.shape)
            shape[self.dim] = (shape[self.dim] - 1) // self.stride + 1
            if isinstance(spec, Bounded):
                new = Bounded(self._apply_transform(spec.space.low), self._apply_transform(spec.space.high),
                              shape=torch.Size(shape), dtype=spec.dtype, device=spec.device)
            else:
                new = Unbounded(torch.Size(shape), dtype=spec.dtype, device=spec.device)
            observation_spec[key] = new
        return observation_spec

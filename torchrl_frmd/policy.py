"""Shared wiring of every chunk policy (MPD teacher, FRMD student, Diffusion Policy).

A :class:`ChunkPolicy` reads **raw** env keys, turns them into the normalised network inputs, asks its
subclass for a normalised chunk, and writes the env-scale ``"action_chunk"`` (B, H, D) that
``torchrl.modules.MultiStepActorWrapper`` executes with no glue::

    env td (raw)                      ChunkPolicy                                  env td
    observation (m, S)   --normalise-->  observation_n (m, S)  --\
    pixels (m, 3, h, w)  ------------------------------------------> _generate -> chunk_n (H, D)
    mp/prev_action (2,D) --normalise--> init_conditions -------/       |
    mp/num_prev (1)                                                     un-normalise, clip -> action_chunk

Initial noise and the exploration type: under ``DETERMINISTIC``/``MODE``/``MEAN`` the initial latent is
**zero** (the prior's mode, mapped through a deterministic ODE/consistency map), so evaluation is
repeatable without a seed; under ``RANDOM`` it is drawn from N(0, sigma_max^2 I), from ``generator`` when
one is set. Outside any context (``interaction_type() is None``) the policy uses
``default_interaction_type`` (``RANDOM`` by default: a policy called bare samples, like a diffusion model).
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type

from torchrl_frmd import keys as K
from torchrl_frmd.normalize import Normalizer, init_conditions

__all__ = ["ChunkPolicy", "initial_noise"]

_ZERO_NOISE_TYPES = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN,
                     InteractionType.MEDIAN)


def initial_noise(shape: Sequence[int], sigma_max: float, *, device=None, dtype=torch.float32,
                  generator: torch.Generator | None = None,
                  default: InteractionType = InteractionType.RANDOM) -> torch.Tensor:
    """The sampler's starting latent, gated on TorchRL's interaction type (see module docstring).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     bool((initial_noise((2, 12, 4), 10.0) == 0).all())
        True
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     float(initial_noise((4096,), 10.0).std()) > 9
        True
    """
    mode = interaction_type()
    mode = default if mode is None else mode
    if mode in _ZERO_NOISE_TYPES:
        return torch.zeros(shape, device=device, dtype=dtype)
    if generator is not None and generator.device != torch.device(device or "cpu"):
        noise = torch.randn(shape, generator=generator, dtype=dtype).to(device)
    else:
        noise = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    return noise * sigma_max


class ChunkPolicy(TensorDictModuleBase):
    """Base class: raw env tensordict in, env-scale ``"action_chunk"`` out.

    Subclasses implement :meth:`_generate` (normalised inputs -> normalised chunk) and may return the
    ProDMP parameters as a second output.

    Args:
        normalizer: the dataset's :class:`~torchrl_frmd.normalize.Normalizer`.
        dt: control period, used for the finite-difference initial velocity.
        use_pixels: read ``"pixels"`` as well as ``"observation"``.
        use_state: read ``"observation"``.
        clip: clip the emitted chunk to the demo action range (``normalizer.action_min/max``).
        default_interaction_type: what ``interaction_type() is None`` means for the initial noise.
    """

    def __init__(self, normalizer: Normalizer, dt: float, *, use_state: bool = True, use_pixels: bool = False,
                 clip: bool = True, default_interaction_type: InteractionType = InteractionType.RANDOM,
                 writes_params: bool = True):
        super().__init__()
        self.normalizer = normalizer
        self.dt = float(dt)
        self.use_state, self.use_pixels, self.clip = use_state, use_pixels, clip
        self.default_interaction_type = default_interaction_type
        self.generator: torch.Generator | None = None
        self.in_keys = ([K.OBSERVATION] if use_state else []) + ([K.PIXELS] if use_pixels else []) + [
            K.PREV_ACTION, K.NUM_PREV]
        self.out_keys = [K.ACTION_CHUNK] + ([K.MP_PARAMS] if writes_params else [])

    # -- hooks ---------------------------------------------------------------------------------------
    def _generate(self, observation, pixels, init_pos, init_vel):  # pragma: no cover - abstract
        """Return ``chunk_n`` (B, H, D) in normalised action space, or ``(chunk_n, params)``."""
        raise NotImplementedError

    def set_seed(self, seed: int) -> "ChunkPolicy":
        """Draw RANDOM-mode initial noise from a dedicated generator seeded with ``seed``."""
        self.generator = torch.Generator().manual_seed(int(seed))
        return self

    def noise(self, shape, sigma_max: float, like: torch.Tensor) -> torch.Tensor:
        return initial_noise(shape, sigma_max, device=like.device, dtype=like.dtype, generator=self.generator,
                             default=self.default_interaction_type)

    # -- wiring --------------------------------------------------------------------------------------
    def normalized_inputs(self, tensordict: TensorDictBase):
        """Normalised ``(observation, pixels, init_pos, init_vel)`` with batch dims flattened to one."""
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        obs = pix = None
        if self.use_state:
            obs = flat.get(K.OBSERVATION)
            if obs.shape[-1] != self.normalizer.obs_dim:
                raise ValueError(f"observation has {obs.shape[-1]} features, the policy was trained on "
                                 f"{self.normalizer.obs_dim}")
            if obs.ndim == 2:  # (B, S) -> a single frame
                obs = obs.unsqueeze(1)
            obs = self.normalizer.normalize_obs(obs.float())
        if self.use_pixels:
            pix = flat.get(K.PIXELS)
        ref = obs if obs is not None else pix.float()
        prev = flat.get(K.PREV_ACTION, None)
        if prev is None:
            raise KeyError(f"missing {K.PREV_ACTION!r}: build the env with torchrl_frmd.envs.make_env (its "
                           "PreviousActions transform records the commanded actions)")
        num_prev = flat.get(K.NUM_PREV)
        if K.IS_INIT in flat.keys():  # a fresh episode has no previous action, whatever the cache says
            num_prev = num_prev * (~flat.get(K.IS_INIT).reshape(num_prev.shape)).to(num_prev.dtype)
        init_pos, init_vel = init_conditions(self.normalizer.normalize_action(prev.to(ref.dtype)), num_prev, self.dt)
        return obs, pix, init_pos, init_vel, batch

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, pix, init_pos, init_vel, batch = self.normalized_inputs(tensordict)
        out = self._generate(obs, pix, init_pos, init_vel)
        chunk_n, params = out if isinstance(out, tuple) else (out, None)
        chunk = self.normalizer.unnormalize_action(chunk_n)
        if self.clip:
            chunk = torch.maximum(torch.minimum(chunk, self.normalizer.action_max), self.normalizer.action_min)
        tensordict.set(K.ACTION_CHUNK, chunk.reshape(*batch, *chunk.shape[1:]))
        if params is not None and K.MP_PARAMS in self.out_keys:
            tensordict.set(K.MP_PARAMS, params.reshape(*batch, *params.shape[1:]))
        return tensordict

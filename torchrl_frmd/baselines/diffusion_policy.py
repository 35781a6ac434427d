"""Diffusion Policy baseline (Chi et al., RSS 2023): a FiLM-conditioned 1-D temporal CNN U-Net over chunks.

The network predicts the DDPM noise ``eps`` of a normalised action chunk ``x_t`` (B, H, D) given the diffusion
step ``t`` and the encoded observation history. Its layout follows the paper's ``ConditionalUnet1D``::

    obs (B, m, S) --ObservationEncoder--> (B, m, E) --flatten--> (B, m*E) --\\
    t (B,) --sinusoidal(e)--Linear(e,4e)--Mish--Linear(4e,e)--------------> cond (B, e + m*E)
    x_t (B, H, D) -> (B, D, H)                                                 |  FiLM: (scale, bias) per block
      down: [Res(D,c1), Res(c1,c1), Down] [Res(c1,c2), Res(c2,c2), Down] [Res(c2,c3), Res(c3,c3)]
      mid:  Res(c3,c3) Res(c3,c3)
      up:   [Res(2*c3,c2), Res(c2,c2), Up] [Res(2*c2,c1), Res(c1,c1), Up]      (skip connections)
      out:  Conv1dBlock(c1,c1,k) Conv1d(c1,D,1) -> eps (B, H, D)

    Res(cin, cout) = Conv1d(k)-GroupNorm(8)-Mish -> FiLM(cond) -> Conv1d(k)-GroupNorm(8)-Mish, + 1x1 residual

with ``(c1, c2, c3) = (256, 512, 1024)`` and kernel 5 at the paper size (:data:`DP_SIZES`), H = 12 halved
twice (12 -> 6 -> 3). The observation encoder is the project's :class:`~torchrl_frmd.encoders.ObservationEncoder`
built exactly as the MPD teacher builds it, on the same dataset windows (m = 3 frames, H = 12 actions), so
the comparison with FRMD differs only in the action model.

Noise schedule and sampling (:class:`DDPMSchedule`): 100 training timesteps, ``squaredcos_cap_v2`` betas
(Nichol & Dhariwal 2021: ``abar(t) = cos^2(((t/T) + 0.008) / 1.008 * pi/2)``, ``beta_t = min(1 - abar(t+1)/abar(t),
0.999)``), epsilon prediction, predicted x0 clipped to [-1, 1] (actions are min-max normalised). Inference
is **DDIM with eta = 0 and 10 steps by default** (``sampler="ddim"``; timesteps 90, 80, ..., 0; the final step
uses abar = 1, i.e. returns the predicted x0), the setting the latency table reports; ``sampler="ddpm"``
runs the full 100-step ancestral chain (posterior variance ``beta~_t``). Under TorchRL's DETERMINISTIC
interaction type the initial latent is zero and DDPM injects no noise (as for every ChunkPolicy of the
project, see :mod:`torchrl_frmd.policy`); under RANDOM both sample.

Why TorchRL's ``DiffusionActor`` / ``DiffusionBCLoss`` (torchrl 0.14.1) are not reused, having read their
source (``torchrl/modules/tensordict_module/actors.py``, ``torchrl/objectives/diffusion_bc.py``):

* the score network is called on one concatenated vector ``[noisy_action, observation, t]`` -- fine for an
  MLP, but a FiLM U-Net needs the chunk (B, D, H) as a sequence and the condition separately;
* actions are flat (B, D): no chunk axis, so no temporal convolution and no ``action_is_pad`` mask key;
* the schedule is fixed to linear betas and sampling is the full DDPM chain only (no DDIM, no step count
  at inference independent of training), and the observation is read raw from ``"observation"`` (no
  normalisation or history window handling);
* ``DiffusionBCLoss`` reaches into ``actor_network.module.add_noise`` / ``.score_network`` of that specific
  module.

What is reused instead: the :class:`~torchrl.objectives.LossModule` machinery (``_AcceptedKeys``,
``set_keys``, ``convert_to_functional``, ``_reduce_loss``), the project's :class:`ChunkPolicy` wiring (raw env
keys in, env-scale ``"action_chunk"`` out, executed by ``MultiStepActorWrapper``), the shared encoder, the
training engine (``frmd train-dp`` -> :func:`torchrl_frmd.stages.dp.build`) and
``torchrl.modules.MLP``-free plain convs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from torchrl_frmd import keys as K
from torchrl_frmd.encoders import ObservationEncoder
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ZERO_NOISE_TYPES, ChunkPolicy
from torchrl_frmd.screen import FAR_OBSERVATION, read_windows

__all__ = ["DDPMSchedule", "squaredcos_cap_v2_betas", "ConditionalUnet1D", "DiffusionUnet", "DiffusionPolicy",
           "DiffusionPolicyLoss", "DP_SIZES", "dp_size_for"]

#: U-Net channel widths (down_dims) per size; "paper" is Chi et al.'s (256, 512, 1024)
DP_SIZES = {"micro": (16, 32, 64), "cpu-small": (64, 128, 256), "paper": (256, 512, 1024)}


# ---------------------------------------------------------------------------------------------------
# noise schedule and samplers (pure torch)
# ---------------------------------------------------------------------------------------------------
def squaredcos_cap_v2_betas(num_timesteps: int, max_beta: float = 0.999, s: float = 0.008) -> torch.Tensor:
    """Cosine schedule betas (Nichol & Dhariwal 2021, Eq. 17), (T,) float64.

    Examples:
        >>> b = squaredcos_cap_v2_betas(100)
        >>> b.shape, bool((b > 0).all() and (b <= 0.999).all()), bool((b[1:] >= b[:-1]).all())
        (torch.Size([100]), True, True)
    """
    if num_timesteps < 2:
        raise ValueError(f"num_timesteps must be >= 2, got {num_timesteps}")
    t = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
    abar = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2  # (T+1,)
    return (1 - abar[1:] / abar[:-1]).clamp(max=max_beta)


class DDPMSchedule(nn.Module):
    """DDPM forward process and DDIM / DDPM reverse samplers for epsilon prediction.

    Args:
        num_train_timesteps: T (100 in Diffusion Policy).
        clip_sample: clip the predicted x0 to ``[-clip_range, clip_range]`` at every reverse step.

    Examples:
        >>> sch = DDPMSchedule(100)
        >>> x0 = torch.ones(2, 12, 3) * 0.5
        >>> eps = torch.randn(2, 12, 3)
        >>> t = torch.tensor([0, 99])
        >>> xt = sch.add_noise(x0, eps, t)
        >>> # an oracle epsilon-predictor recovers x0 exactly with DDIM from any latent
        >>> def oracle(x, tt):
        ...     a = sch.abar[tt].view(-1, 1, 1)
        ...     return (x - a.sqrt() * x0) / (1 - a).sqrt()
        >>> out = sch.ddim_sample(oracle, torch.randn(2, 12, 3), num_steps=10)
        >>> torch.allclose(out, x0, atol=1e-5), sch.ddim_timesteps(10).tolist()[:3]
        (True, [90, 80, 70])
    """

    def __init__(self, num_train_timesteps: int = 100, *, clip_sample: bool = True, clip_range: float = 1.0):
        super().__init__()
        betas = squaredcos_cap_v2_betas(num_train_timesteps)
        abar = torch.cumprod(1 - betas, 0)
        self.register_buffer("betas", betas.float())
        self.register_buffer("abar", abar.float())
        self.num_train_timesteps = int(num_train_timesteps)
        self.clip_sample, self.clip_range = clip_sample, float(clip_range)

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`` (DDPM Eq. 4); ``t`` (B,) int."""
        a = self.abar[t].view(-1, *([1] * (x0.ndim - 1))).to(x0.dtype)  # (B, 1, 1)
        return a.sqrt() * x0 + (1 - a).sqrt() * eps

    def _x0(self, x: torch.Tensor, eps: torch.Tensor, abar_t: torch.Tensor) -> torch.Tensor:
        x0 = (x - (1 - abar_t).sqrt() * eps) / abar_t.sqrt()
        return x0.clamp(-self.clip_range, self.clip_range) if self.clip_sample else x0

    def ddim_timesteps(self, num_steps: int) -> torch.Tensor:
        """Descending DDIM timesteps ``(T // S) * [S-1, ..., 0]`` ("leading" spacing, as diffusers)."""
        return torch.tensor(self._ddim_steps(num_steps))

    def _ddim_steps(self, num_steps: int) -> list[int]:
        """:meth:`ddim_timesteps` as Python ints: the sampler loop reads these (no graph break under dynamo)."""
        if not 1 <= num_steps <= self.num_train_timesteps:
            raise ValueError(f"DDIM num_steps must be in [1, {self.num_train_timesteps}], got {num_steps}")
        stride = self.num_train_timesteps // num_steps
        return list(range((num_steps - 1) * stride, -1, -stride))

    def ddim_sample(self, eps_fn, x: torch.Tensor, num_steps: int = 10) -> torch.Tensor:
        """Deterministic DDIM (Song et al. 2021, Eq. 12 with eta = 0); ``eps_fn(x, t (B,)) -> eps``.

        ``x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps``, with abar_prev = 1 after the last step.
        """
        steps = self._ddim_steps(num_steps)  # validates num_steps
        stride = self.num_train_timesteps // num_steps
        for t in steps:
            tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            eps = eps_fn(x, tt)  # (B, H, D)
            a_t = self.abar[t].to(x.dtype)
            a_prev = self.abar[t - stride].to(x.dtype) if t - stride >= 0 else torch.ones((), dtype=x.dtype,
                                                                                           device=x.device)
            x0 = self._x0(x, eps, a_t)
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x

    def ddpm_sample(self, eps_fn, x: torch.Tensor, noise_fn=None) -> torch.Tensor:
        """Ancestral DDPM over all T steps (Ho et al. 2020, Eq. 6-7, posterior variance beta~_t).

        ``noise_fn(shape) -> z`` supplies the injected noise (``None``: no noise, the deterministic mode).
        """
        for t in range(self.num_train_timesteps - 1, -1, -1):
            tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            eps = eps_fn(x, tt)
            a_t, beta = self.abar[t].to(x.dtype), self.betas[t].to(x.dtype)
            a_prev = self.abar[t - 1].to(x.dtype) if t > 0 else torch.ones((), dtype=x.dtype, device=x.device)
            x0 = self._x0(x, eps, a_t)
            mean = (a_prev.sqrt() * beta / (1 - a_t)) * x0 + ((1 - beta).sqrt() * (1 - a_prev) / (1 - a_t)) * x
            if t > 0 and noise_fn is not None:
                var = beta * (1 - a_prev) / (1 - a_t)
                mean = mean + var.clamp_min(1e-20).sqrt() * noise_fn(x.shape)
            x = mean
        return x


# ---------------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------------
class _SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding size must be even, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:  # (B,) -> (B, dim)
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / (half - 1))
        arg = t.float()[:, None] * freqs[None]  # (B, half)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    """Conv1d(k, same padding) -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        if c_out % n_groups:
            raise ValueError(f"GroupNorm({n_groups}) needs channels divisible by it, got {c_out}")
        super().__init__(nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2), nn.GroupNorm(n_groups, c_out),
                         nn.Mish())


class _FiLMResBlock(nn.Module):
    """Two conv blocks with FiLM (per-channel scale and bias from ``cond``) in between, plus a residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block1 = _ConvBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = _ConvBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:  # x (B, C, H), cond (B, Cc)
        h = self.block1(x)  # (B, c_out, H)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, c_out, 1) each
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s conditional 1-D U-Net over a chunk (module docstring); plain tensors.

    Args:
        action_dim: D. cond_dim: size of the global condition (encoded observation history).
        down_dims: channel widths per level. kernel_size: temporal kernel. n_groups: GroupNorm groups.
        step_embed_dim: size of the diffusion-step embedding.

    Shapes:
        ``forward(x (B, H, D), t (B,), cond (B, cond_dim)) -> (B, H, D)``; H must be divisible by
        ``2 ** (len(down_dims) - 1)``.

    Examples:
        >>> net = ConditionalUnet1D(3, 10, down_dims=(16, 32, 64))
        >>> net(torch.randn(2, 12, 3), torch.tensor([0, 50]), torch.randn(2, 10)).shape
        torch.Size([2, 12, 3])
    """

    def __init__(self, action_dim: int, cond_dim: int, *, down_dims: Sequence[int] = (256, 512, 1024),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int | None = None):
        super().__init__()
        dims = [int(action_dim)] + [int(c) for c in down_dims]
        e = int(step_embed_dim or down_dims[0])
        self.step_emb = nn.Sequential(_SinusoidalEmbedding(e), nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        c = e + int(cond_dim)
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                _FiLMResBlock(ci, co, c, kernel_size, n_groups), _FiLMResBlock(co, co, c, kernel_size, n_groups),
                nn.Identity() if last else nn.Conv1d(co, co, 3, stride=2, padding=1)]))
        mid = dims[-1]
        self.mid = nn.ModuleList([_FiLMResBlock(mid, mid, c, kernel_size, n_groups),
                                  _FiLMResBlock(mid, mid, c, kernel_size, n_groups)])
        self.up = nn.ModuleList()
        for ci, co in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([
                _FiLMResBlock(2 * co, ci, c, kernel_size, n_groups), _FiLMResBlock(ci, ci, c, kernel_size, n_groups),
                nn.ConvTranspose1d(ci, ci, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(_ConvBlock(dims[1], dims[1], kernel_size, n_groups), nn.Conv1d(dims[1], dims[0], 1))
        self.levels = len(pairs)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.shape[1] % (2 ** (self.levels - 1)):
            raise ValueError(f"chunk length {x.shape[1]} must be divisible by {2 ** (self.levels - 1)} "
                             f"({self.levels} U-Net levels)")
        g = torch.cat([self.step_emb(t), cond], dim=-1)  # (B, e + cond_dim)
        h = x.transpose(1, 2)  # (B, D, H)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, g), g)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, g)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)  # (B, 2c, H')
            h = up(res2(res1(h, g), g))
        return self.final(h).transpose(1, 2)  # (B, H, D)


class DiffusionUnet(nn.Module):
    """Observation encoder + :class:`ConditionalUnet1D`: ``eps = net(x_t, t, observation, pixels)``.

    Args:
        obs_dim: state size S (``None`` for image-only). action_dim: D. horizon: H. obs_frames: m.
        image_shape: ``(3, h, w)`` for pixels. down_dims, kernel_size, n_groups, step_embed_dim: U-Net.
        encoder_kwargs: extra :class:`~torchrl_frmd.encoders.ObservationEncoder` options.

    Examples:
        >>> net = DiffusionUnet(5, 2, down_dims=(16, 32, 64))
        >>> net(torch.randn(4, 12, 2), torch.randint(0, 100, (4,)), torch.randn(4, 3, 5)).shape
        torch.Size([4, 12, 2])
        >>> DiffusionUnet.from_config(net.config).config == net.config
        True
    """

    def __init__(self, obs_dim: int | None, action_dim: int, *, horizon: int = 12, obs_frames: int = 3,
                 image_shape: Sequence[int] | None = None, down_dims: Sequence[int] = (256, 512, 1024),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int | None = None,
                 num_cameras: int = 1, image_feature_dim: int = 128, encoder_kwargs: dict | None = None):
        super().__init__()
        self.config = dict(obs_dim=obs_dim, action_dim=int(action_dim), horizon=int(horizon),
                           obs_frames=int(obs_frames), image_shape=None if image_shape is None else list(image_shape),
                           down_dims=[int(c) for c in down_dims], kernel_size=int(kernel_size),
                           n_groups=int(n_groups), step_embed_dim=step_embed_dim, num_cameras=int(num_cameras),
                           image_feature_dim=int(image_feature_dim), encoder_kwargs=dict(encoder_kwargs or {}))
        self.obs_dim, self.action_dim = obs_dim, int(action_dim)
        self.horizon, self.obs_frames = int(horizon), int(obs_frames)
        # the same encoder construction as the MPD teacher (networks.MPDDenoiser): fair comparison
        self.encoder = ObservationEncoder(obs_dim, image_shape, None, num_cameras=num_cameras,
                                          image_feature_dim=image_feature_dim, **(encoder_kwargs or {}))
        self.unet = ConditionalUnet1D(action_dim, self.encoder.out_dim * obs_frames, down_dims=down_dims,
                                      kernel_size=kernel_size, n_groups=n_groups, step_embed_dim=step_embed_dim)

    @classmethod
    def from_config(cls, config: dict) -> "DiffusionUnet":
        cfg = dict(config)
        obs_dim = cfg.pop("obs_dim")
        action_dim = cfg.pop("action_dim")
        return cls(obs_dim, action_dim, **cfg)

    @property
    def uses_state(self) -> bool:
        return self.encoder.uses_state

    @property
    def uses_pixels(self) -> bool:
        return self.encoder.uses_pixels

    def condition(self, observation: torch.Tensor | None, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """Encoded, flattened observation history (B, m * E)."""
        feats = self.encoder(observation, pixels)  # (B, m, E)
        if feats.shape[1] != self.obs_frames:
            raise ValueError(f"got {feats.shape[1]} observation frames, the network was built for {self.obs_frames}")
        return feats.flatten(1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, observation: torch.Tensor | None,
                pixels: torch.Tensor | None = None, cond: torch.Tensor | None = None) -> torch.Tensor:
        if cond is None:
            cond = self.condition(observation, pixels)
        return self.unet(x, t, cond)  # (B, H, D)


# ---------------------------------------------------------------------------------------------------
# policy
# ---------------------------------------------------------------------------------------------------
class DiffusionPolicy(ChunkPolicy):
    """Diffusion Policy as a :class:`~torchrl_frmd.policy.ChunkPolicy` (raw env keys -> ``"action_chunk"``).

    The observation condition is encoded once per call and reused by every denoising step; the ProDMP
    initial conditions are ignored (Diffusion Policy predicts raw actions).

    Args:
        model: a :class:`DiffusionUnet`. normalizer: the dataset's normaliser. dt: control period.

    Keyword Args:
        num_steps: DDIM steps (default 10; ignored by ``"ddpm"``, which runs all training timesteps).
        sampler: ``"ddim"`` (default, eta = 0) or ``"ddpm"``.
        num_train_timesteps: T of the training schedule. clip: clip chunks to the demo action range.
        on_nonfinite: ``"raise"`` (default) or ``"hold"`` the last commanded action on a NaN/inf input or chunk.
        far_observation: warn when an observation lies more than this many normalised units out of the demo
            range (default ``FAR_OBSERVATION``; ``None``: off; :class:`~torchrl_frmd.policy.ChunkPolicy`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_frmd.normalize import Normalizer
        >>> pol = DiffusionPolicy(DiffusionUnet(5, 2, down_dims=(16, 32, 64)), Normalizer.identity(5, 2), dt=0.1)
        >>> td = TensorDict({"observation": torch.randn(1, 3, 5), ("mp", "prev_action"): torch.zeros(1, 2, 2),
        ...                  ("mp", "num_prev"): torch.zeros(1, 1, dtype=torch.int64)}, [1])
        >>> pol(td)["action_chunk"].shape, pol.nfe, pol.spec["action_chunk"].shape
        (torch.Size([1, 12, 2]), 10, torch.Size([12, 2]))
    """

    def __init__(self, model: DiffusionUnet, normalizer: Normalizer, dt: float, *, num_steps: int = 10,
                 sampler: str = "ddim", num_train_timesteps: int = 100, clip: bool = True,
                 on_nonfinite: str = "raise", far_observation: float | None = FAR_OBSERVATION):
        super().__init__(normalizer, dt, use_state=model.uses_state, use_pixels=model.uses_pixels, clip=clip,
                         writes_params=False, on_nonfinite=on_nonfinite, far_observation=far_observation)
        if sampler not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
        self.model = model
        self.schedule = DDPMSchedule(num_train_timesteps)
        self.sampler, self.num_steps = sampler, int(num_steps)
        self.schedule.ddim_timesteps(self.num_steps)  # validates num_steps
        self.horizon, self.obs_frames = model.horizon, model.obs_frames

    @property
    def nfe(self) -> int:
        """Network evaluations per call: ``num_steps`` (DDIM) or all training timesteps (DDPM)."""
        return self.num_steps if self.sampler == "ddim" else self.schedule.num_train_timesteps

    def _generate(self, observation, pixels, init_pos, init_vel):
        cond = self.model.condition(observation, pixels)  # (B, m*E), once per call
        shape = (init_pos.shape[0], self.model.horizon, self.model.action_dim)
        x = self.noise(shape, 1.0, like=init_pos)  # (B, H, D): zeros under DETERMINISTIC

        def eps_fn(x_t, t):
            return self.model(x_t, t, None, cond=cond)

        if self.sampler == "ddim":
            return self.schedule.ddim_sample(eps_fn, x, self.num_steps)
        mode = interaction_type()
        mode = self.default_interaction_type if mode is None else mode
        stochastic = mode not in ZERO_NOISE_TYPES  # DETERMINISTIC/MODE/MEAN: no injected noise either
        noise_fn = (lambda s: self.noise(s, 1.0, like=x)) if stochastic else None
        return self.schedule.ddpm_sample(eps_fn, x, noise_fn)

    # -- persistence: ChunkPolicy.from_checkpoint / from_checkpoint_dict (the shared template) -----------
    checkpoint_kind = "dp"
    model_class = DiffusionUnet

    @classmethod
    def checkpoint_options(cls, ckpt: dict) -> dict:
        """The run's DDIM steps, sampler and training timesteps (``DPConfig``; defaults 10, ddim, 100)."""
        config = ckpt.get("config", {}) or {}
        return dict(num_steps=int(config.get("eval_num_steps", 10)), sampler=str(config.get("eval_sampler", "ddim")),
                    num_train_timesteps=int(config.get("num_train_timesteps", 100)))


# ---------------------------------------------------------------------------------------------------
# loss
# ---------------------------------------------------------------------------------------------------
class DiffusionPolicyLoss(LossModule):
    """DDPM epsilon-prediction loss of Diffusion Policy over normalised dataset chunks.

    ``t ~ U{0, ..., T-1}``, ``eps ~ N(0, I)`` (drawn explicitly: losses run under DETERMINISTIC exploration),
    ``x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps``, ``loss_diffusion = mean |eps_theta(x_t, t, obs) - eps|^2``.
    Any leading batch dims are accepted; a missing key or a NaN/inf input is refused naming the key
    (:func:`torchrl_frmd.screen.read_windows`).
    With ``mask_padding=True`` the padded steps (``action_is_pad``) are left out of the mean; the default
    keeps them, as Chi et al.'s and MPD's training do (their windows pad with the last action).

    Args:
        actor_network: a :class:`DiffusionUnet`.

    Keyword Args:
        num_train_timesteps: T. mask_padding: see above. reduction: ``"mean"`` | ``"sum"`` | ``"none"``.

    Attributes (tensor_keys, remap with :meth:`set_keys`):
        observation: normalised observation history (B, m, S). Defaults to ``"observation"``.
        pixels: uint8 images (B, m, [C,] 3, h, w). Defaults to ``"pixels"``.
        action_chunk: normalised target chunk (B, H, D). Defaults to ``"action_chunk"``.
        action_is_pad: (B, H) bool. Defaults to ``"action_is_pad"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> loss = DiffusionPolicyLoss(DiffusionUnet(5, 2, down_dims=(16, 32, 64)))
        >>> td = TensorDict({"observation": torch.randn(8, 3, 5), "action_chunk": torch.rand(8, 12, 2) * 2 - 1,
        ...                  "action_is_pad": torch.zeros(8, 12, dtype=torch.bool)}, [8])
        >>> out = loss(td)
        >>> out["loss_diffusion"].requires_grad, out["loss_diffusion"].shape
        (True, torch.Size([]))
    """

    @dataclass
    class _AcceptedKeys:
        observation: NestedKey = K.OBSERVATION
        pixels: NestedKey = K.PIXELS
        action_chunk: NestedKey = K.ACTION_CHUNK
        action_is_pad: NestedKey = K.ACTION_IS_PAD

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_diffusion", "t_mean", "eps_pred_std"]

    actor_network: DiffusionUnet
    actor_network_params: TensorDictBase
    target_actor_network_params: TensorDictBase

    def __init__(self, actor_network: DiffusionUnet, *, num_train_timesteps: int = 100, mask_padding: bool = False,
                 reduction: str = "mean"):
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        self.schedule = DDPMSchedule(num_train_timesteps)
        self.mask_padding, self.reduction = bool(mask_padding), reduction
        self.use_state, self.use_pixels = actor_network.uses_state, actor_network.uses_pixels

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = [self.tensor_keys.action_chunk, self.tensor_keys.action_is_pad]
        if self.use_state:
            keys.append(self.tensor_keys.observation)
        if self.use_pixels:
            keys.append(self.tensor_keys.pixels)
        return keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict, v = read_windows(self, tensordict, observation=self.use_state, pixels=self.use_pixels,
                                     action_is_pad=self.mask_padding, init_pos=False, init_vel=False)  # (*B) -> (B,)
        a0, obs, pix = v["action_chunk"], v.get("observation"), v.get("pixels")  # (B, H, D) normalised, ...
        B = a0.shape[0]
        t = torch.randint(0, self.schedule.num_train_timesteps, (B,), device=a0.device)  # (B,)
        eps = torch.randn_like(a0)  # (B, H, D)
        x_t = self.schedule.add_noise(a0, eps, t)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = self.actor_network(x_t, t, obs, pix)  # (B, H, D)
        err = (pred - eps).pow(2)  # (B, H, D)
        mask = None
        if self.mask_padding:
            pad = v["action_is_pad"]  # (B, H)
            mask = (~pad).unsqueeze(-1).expand_as(err)
        loss = self._reduce_loss(err, tensordict, mask=mask, reduction=self.reduction)
        return TensorDict({"loss_diffusion": loss, "t_mean": t.float().mean().detach(),
                           "eps_pred_std": pred.detach().std()}, batch_size=[])


# ---------------------------------------------------------------------------------------------------
# sizes
# ---------------------------------------------------------------------------------------------------
def dp_size_for(cfg) -> tuple[int, int, int]:
    """U-Net ``down_dims`` of a :class:`~torchrl_frmd.presets.DPConfig`.

    ``cfg.down_dims`` when the config has it; otherwise derived from the preset's transformer width so the
    presets keep their meaning: ``d_model >= 256`` -> paper (256, 512, 1024), ``>= 128`` -> cpu-small
    (64, 128, 256), smaller -> micro (16, 32, 64).
    """
    dims = getattr(cfg, "down_dims", None)
    if dims:
        return tuple(int(c) for c in dims)
    d = int(getattr(cfg, "d_model", 256))
    return DP_SIZES["paper"] if d >= 256 else DP_SIZES["cpu-small"] if d >= 128 else DP_SIZES["micro"]

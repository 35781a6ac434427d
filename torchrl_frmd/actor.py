"""FRMD's one-step student: the ``FRMDActor`` policy around the consistency model (Eq. 11 of FRMD).

:class:`~torchrl_frmd.networks.ConsistencyModel` (a network, so it lives beside the denoiser in
:mod:`torchrl_frmd.networks`) is re-exported here, where the student is used.

The student reuses the teacher's structure ``F_θ`` (encoder + ProDMP transformer + ProDMP decoder,
Eq. 6 of FRMD) and wraps it in the consistency parameterisation

    f_θ(τ, o, σ) = c_skip(σ)·τ + c_out(σ)·F_θ(τ, o, σ)                          (Eq. 11 of FRMD)

with the boundary scalings of :func:`torchrl_frmd.edm.consistency_scalings`, which measure noise from
``σ_min`` (t = σ − σ_min) so that ``f_θ(τ, σ_min) == τ`` holds *exactly*
(``docs/frmd.md`` §The boundary condition). Inference is one network evaluation at σ_max::

    τ_T ~ N(0, σ_max² I)  (fixed under DETERMINISTIC) ->  f_θ(τ_T, o, σ_max)  ->  action_chunk (B, H, D)

Chunk execution under :class:`torchrl.modules.MultiStepActorWrapper` (receding horizon, n_exec = H = 12)::

    env step   t    t+1   ...  t+11 | t+12  ...
    actor call  x                    |  x          (re-queried every 12 steps or when is_init)
    executed   a_0  a_1   ...  a_11  | a'_0  ...   (a'_0 starts at init_pos = a_11: ProDMP joins chunks)

The ProDMP initial conditions come from the env's ``("mp","prev_action")``/``("mp","num_prev")`` through the
:class:`~torchrl_frmd.policy.ChunkPolicy` base, which also zeroes them on ``is_init``.

Dimensions: B batch, H chunk length, D action DoF, N ProDMP basis functions (params are (B, D, N+1)).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn
from tensordict.nn import InteractionType, TensorDictSequential

from torchrl_frmd.modules import ConsistencyHead
from torchrl_frmd.sequential import policy_sequential
from torchrl_frmd.networks import ConsistencyModel, conditioned_denoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ChunkPolicy
from torchrl_frmd.screen import FAR_OBSERVATION

__all__ = ["ConsistencyModel", "FRMDActor", "multistep_sigmas"]


def multistep_sigmas(num_steps: int, sigma_min: float = 0.05, sigma_max: float = 10.0, rho: float = 7.0
                     ) -> list[float]:
    """Noise levels of multistep consistency sampling (Algorithm 1 of Song et al. 2023).

    ``num_steps`` levels, the first σ_max, the rest taken from a Karras grid of ``num_steps + 1`` points
    (so σ_min itself, where re-noising would be a no-op, is never used).

    Examples:
        >>> s = multistep_sigmas(2)
        >>> s[0], round(s[1], 2)
        (10.0, 1.15)
        >>> multistep_sigmas(1)
        [10.0]
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    i = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    grid = (sigma_max ** (1 / rho) + i * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
    out = grid[:num_steps].tolist()
    out[0] = float(sigma_max)
    return out


def _infer_horizon(denoiser: nn.Module) -> int | None:
    for obj in (denoiser, getattr(denoiser, "decoder", None)):
        if obj is None:
            continue
        for name in ("horizon", "num_steps", "H"):
            value = getattr(obj, name, None)
            if isinstance(value, int):
                return value
    cfg = getattr(denoiser, "config", None)
    if isinstance(cfg, dict):
        for name in ("horizon", "chunk_len", "H"):
            if isinstance(cfg.get(name), int):
                return cfg[name]
    return None


class FRMDActor(ChunkPolicy):
    """The distilled FRMD policy: raw env tensordict in, env-scale ``"action_chunk"`` (B, H, D) out.

    One consistency evaluation at σ_max per chunk (or ``num_steps`` ∈ {2, 3} with multistep consistency
    sampling: denoise, re-noise to the next level with std √(σ_i² − σ_min²), denoise again). The initial
    latent and the re-noising follow :func:`torchrl_frmd.policy.initial_noise` (the fixed latent
    :func:`~torchrl_frmd.policy.fixed_latent` under ``DETERMINISTIC``, also for each re-noising; Gaussian under
    ``RANDOM``).

    The emitted chunk is the ProDMP trajectory of the emitted ``("mp","params")``: at the last level the
    consistency function ``c_skip·x + c_out·D_θ`` (Eq. 11) is read as its ProDMP part ``D_θ``, since
    ``c_skip(σ_max) = 2.5e-7`` (β = 100) and the skip term would add only that fraction of the latent's white noise
    (< 1e-5 of the action range) to a trajectory that otherwise meets the initial conditions exactly and can be
    re-decoded at any rate (``upsample``, :mod:`torchrl_frmd.modules`).

    Args:
        consistency_model: the student :class:`ConsistencyModel` (normalised space).
        normalizer: the dataset's :class:`~torchrl_frmd.normalize.Normalizer`.
        dt: control period (for the initial velocity).

    Keyword Args:
        num_steps: consistency evaluations per chunk (1 = FRMD).
        sigma_max: the starting noise level; defaults to ``consistency_model.sigma_max``.
        sigmas: explicit multistep levels (descending, first = ``sigma_max``); overrides ``num_steps``.
        horizon: chunk length H; inferred from the denoiser when it exposes it.
        use_pixels: read ``"pixels"``; default: when the denoiser has an image encoder.
        use_state: read ``"observation"``; default: when the denoiser has a state encoder.
        clip: clip the chunk to the demo action range.
        default_interaction_type: what ``interaction_type() is None`` means for the initial noise.
        on_nonfinite: ``"raise"`` (default) or ``"hold"`` the last commanded action when an input or the chunk
            is NaN/inf (:class:`~torchrl_frmd.policy.ChunkPolicy`).
        upsample: emit ``upsample * H`` positions at ``dt / upsample`` for an env that steps that much faster
            (:meth:`~torchrl_frmd.policy.ChunkPolicy.set_upsample`).
        far_observation: warn when an observation lies more than this many normalised units out of the demo
            range (default ``FAR_OBSERVATION``; ``None``: off; :class:`~torchrl_frmd.policy.ChunkPolicy`).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_frmd.normalize import Normalizer
        >>> class Toy(nn.Module):
        ...     horizon = 12
        ...     def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        ...         return init_pos[:, None].expand(-1, 12, -1) + 0 * x, None
        >>> actor = FRMDActor(ConsistencyModel(Toy()), Normalizer.identity(5, 2), dt=0.1)
        >>> td = TensorDict({"observation": torch.zeros(3, 3, 5),
        ...                  ("mp", "prev_action"): torch.full((3, 2, 2), 0.5),
        ...                  ("mp", "num_prev"): torch.full((3, 1), 2)}, [3])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     chunk = actor(td)["action_chunk"]
        >>> chunk.shape, bool(torch.allclose(chunk, torch.full((3, 12, 2), 0.5), atol=1e-4))
        (torch.Size([3, 12, 2]), True)
    """

    def __init__(self, consistency_model: ConsistencyModel, normalizer: Normalizer, dt: float, *,
                 num_steps: int = 1, sigma_max: float | None = None, sigmas: Sequence[float] | None = None,
                 horizon: int | None = None, use_pixels: bool | None = None, use_state: bool | None = None,
                 clip: bool = True, default_interaction_type: InteractionType = InteractionType.RANDOM,
                 on_nonfinite: str = "raise", upsample: int = 1, far_observation: float | None = FAR_OBSERVATION):
        use_pixels = bool(getattr(consistency_model, "uses_pixels", False)) if use_pixels is None else bool(use_pixels)
        use_state = bool(getattr(consistency_model, "uses_state", True)) if use_state is None else bool(use_state)
        super().__init__(normalizer, dt, use_state=use_state, use_pixels=use_pixels, clip=clip,
                         default_interaction_type=default_interaction_type, on_nonfinite=on_nonfinite,
                         far_observation=far_observation)
        if not isinstance(consistency_model, ConsistencyModel):
            raise TypeError(f"consistency_model must be a ConsistencyModel, got {type(consistency_model).__name__}")
        self.consistency_model = consistency_model
        sigma_max = consistency_model.sigma_max if sigma_max is None else float(sigma_max)
        if sigmas is None:
            if not 1 <= num_steps <= 8:
                raise ValueError(f"num_steps must be in [1, 8], got {num_steps}")
            sigmas = multistep_sigmas(num_steps, consistency_model.sigma_min, sigma_max)
        sigmas = [float(s) for s in sigmas]
        if any(b >= a for a, b in zip(sigmas, sigmas[1:])) or sigmas[-1] <= consistency_model.sigma_min:
            raise ValueError(f"sigmas must be strictly decreasing and above sigma_min, got {sigmas}")
        self.sigmas = sigmas
        self.num_steps = len(sigmas)
        self.sigma_max = sigmas[0]
        self.horizon = horizon if horizon is not None else _infer_horizon(consistency_model.denoiser)
        if self.horizon is None:
            raise ValueError("cannot infer the chunk length from the denoiser; pass horizon=")
        self.obs_frames = getattr(consistency_model.denoiser, "obs_frames", None)
        self.set_upsample(upsample)

    def prodmp_decoder(self):
        """The denoiser's :class:`~torchrl_frmd.prodmp.ProDMPDecoder` (``None`` for a toy denoiser without one)."""
        return getattr(self.consistency_model.denoiser, "decoder", None)

    def sequential(self, *, velocities: bool = False) -> TensorDictSequential:
        """This actor as a ``TensorDictSequential`` of its parts, sharing its weights (:mod:`torchrl_frmd.modules`).

        ``PolicyInputs -> ObservationEncoderModule -> InitialLatent -> ConsistencyHead -> ProDMPDecoderModule ->
        ChunkOutput``: the same chunk as calling the actor (one-step FRMD; within float tolerance, tested), with
        every intermediate key in the tensordict (``velocities=True`` adds the chunk's velocities,
        ``("mp","chunk_velocity")`` in env units per second). Take it apart (``seq[1]`` is the encoder), swap a
        part, rebuild with ``TensorDictSequential(*parts)``. Only ``num_steps = 1``.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
            >>> from torchrl_frmd.networks import MPDDenoiser
            >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
            >>> actor = FRMDActor(ConsistencyModel(net), Normalizer.identity(5, 2), dt=0.1).eval()
            >>> seq = actor.sequential()
            >>> td = TensorDict({"observation": torch.randn(4, 3, 5), ("mp", "prev_action"): torch.zeros(4, 2, 2),
            ...                  ("mp", "num_prev"): torch.ones(4, 1)}, [4])
            >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
            ...     a, b = actor(td.clone())["action_chunk"], seq(td.clone())
            >>> bool(torch.allclose(a, b["action_chunk"], atol=1e-5)), b["mp", "embedding"].shape
            (True, torch.Size([4, 3, 5]))
        """
        if self.num_steps != 1:
            raise ValueError(f"sequential() composes the one-step actor; this one takes {self.num_steps} steps")
        net = self.consistency_model.denoiser
        if self.prodmp_decoder() is None or not hasattr(net, "encode"):
            raise ValueError("sequential() needs an MPDDenoiser-like network (encode, params_from_features, decoder)")
        return policy_sequential(self, ConsistencyHead(self.consistency_model), net.encoder, net.decoder,
                                 (self.horizon, self.normalizer.action_dim), self.sigma_max, velocities=velocities)

    @property
    def nfe(self) -> int:
        """Network evaluations per chunk (1 for FRMD)."""
        return self.num_steps

    # -- generation ---------------------------------------------------------------------------------
    def _generate(self, observation, pixels, init_pos, init_vel):
        b, d = init_pos.shape  # (B, D)
        denoise = conditioned_denoiser(self.consistency_model.denoiser, observation, pixels, init_pos, init_vel)
        x = self.noise((b, self.horizon, d), self.sigma_max, like=init_pos)  # (B, H, D), N(0, σ_max²) or fixed
        params = None
        last = len(self.sigmas) - 1
        for i, sigma in enumerate(self.sigmas):
            if i > 0:  # multistep: re-noise the estimate to level σ_i (Song et al. 2023, Algorithm 1)
                std = (sigma ** 2 - self.consistency_model.sigma_min ** 2) ** 0.5
                x = x + self.noise(x.shape, std, like=x)  # (B, H, D)
            s = torch.full((b, 1, 1), sigma, device=x.device, dtype=x.dtype)  # (B, 1, 1)
            x0, params = denoise(x, s)  # (B, H, D), (B, D, N+1); the observation is encoded once per chunk
            if i == last and params is not None:
                x = x0  # the chunk is the ProDMP trajectory of ("mp","params") (class docstring)
            else:
                c_skip, c_out = self.consistency_model.scalings(sigma)  # python floats (edm.consistency_scalings)
                x = x0 * c_out + x * c_skip  # f_θ = c_skip·x + c_out·D_θ (Eq. 11)
        return (x, params) if params is not None else x

    # -- deployment: compile() / eager() come from ChunkPolicy (the whole call as one graph) -------------
    def export(self, batch_size: int = 1, *, observation_shape: Sequence[int] | None = None,
               pixels_shape: Sequence[int] | None = None):
        """``torch.export`` the bare consistency network at a fixed batch size (for AOT deployment).

        Returns an ``ExportedProgram`` whose ``.module()`` maps
        ``(x, sigma, observation, init_pos, init_vel[, pixels]) -> (f, params)``.
        """
        d, h = self.normalizer.action_dim, self.horizon
        obs_shape = tuple(observation_shape) if observation_shape is not None else (3, self.normalizer.obs_dim)
        args = [torch.zeros(batch_size, h, d), torch.full((batch_size, 1, 1), self.sigma_max),
                torch.zeros(batch_size, *obs_shape) if self.use_state else None,
                torch.zeros(batch_size, d), torch.zeros(batch_size, d)]
        kwargs = {}
        if self.use_pixels:
            if pixels_shape is None:
                raise ValueError("pass pixels_shape=(m, 3, h, w) to export a pixel policy")
            kwargs["pixels"] = torch.zeros(batch_size, *pixels_shape, dtype=torch.uint8)
        return torch.export.export(self.consistency_model.eval(), tuple(args), kwargs)

    # -- persistence: ChunkPolicy.from_checkpoint / from_checkpoint_dict (the shared template) -----------
    checkpoint_kind = "frmd"
    model_class = ConsistencyModel

    @classmethod
    def checkpoint_options(cls, ckpt: dict) -> dict:
        """The run's sampling steps (``DistillConfig.eval_num_steps``), if recorded."""
        run_cfg = ckpt.get("config") or {}
        return {} if run_cfg.get("eval_num_steps") is None else {"num_steps": int(run_cfg["eval_num_steps"])}

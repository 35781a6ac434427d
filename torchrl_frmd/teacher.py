"""The MPD teacher policy: a multi-step probability-flow-ODE sampler over :class:`~torchrl_frmd.networks.MPDDenoiser`.

Inference (MPD's ``DiffusionAgent.predict``; FRMD Sec. III-D uses DPM-Solver with ~10 steps)::

    raw env td --ChunkPolicy--> obs_n (B, m, S), [pixels], y0, dy0 (B, D)        (normalised)
    x_0 ~ N(0, sigma_max^2 I) (B, H, D)      (a fixed draw under DETERMINISTIC, see below)
    sigmas = schedule(num_steps, sigma_min, sigma_max) + [0]                     (exponential | karras)
    x = edm.sample(D(., .| obs, y0, dy0), x_0, sigmas, sampler)                  (euler | heun | ddim | dpmpp_2m)
    -> action_chunk = unnormalise(x) (B, H, D) env scale, ("mp","params") (B, D, N+1)

Because the last sigma is 0, every sampler ends exactly on a denoiser output, i.e. on a ProDMP trajectory
that meets the initial conditions; the written params are those of that last call.

**What DETERMINISTIC means.** Following :func:`torchrl_frmd.policy.initial_noise`, the initial latent is
one fixed typical draw ``sigma_max * z*`` under ``DETERMINISTIC``/``MODE``/``MEAN``/``MEDIAN``
(:func:`~torchrl_frmd.policy.fixed_latent`, the same for every call and batch element) and N(0, sigma_max^2 I)
under ``RANDOM`` (from ``set_seed``'s generator if set). Not the zero latent (``set_deterministic_latent("zero")``,
what TorchRL's ``DiffusionActor`` does): zero is the prior's mode but not a typical point of it, and a
denoiser at sigma_max fed exactly zero returns the average of the demo modes (what that costs:
``docs/teacher.md`` §Initial latent). Use ``RANDOM`` with ``set_seed`` for reproducible *samples* of the
whole distribution.

Sampling always runs the denoiser in eval mode (no attention dropout) and without gradients. The observation
encoder runs once per chunk (its features do not depend on sigma); the tokens, backbone and head once per
denoiser call.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from tensordict.nn import InteractionType, TensorDictSequential

from torchrl_frmd import edm
from torchrl_frmd.modules import DenoisingSampler
from torchrl_frmd.sequential import policy_sequential
from torchrl_frmd.networks import MPDDenoiser, conditioned_denoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ChunkPolicy
from torchrl_frmd.restore import checkpoint_dt
from torchrl_frmd.screen import FAR_OBSERVATION

__all__ = ["MPDTeacher", "SCHEDULES"]

SCHEDULES = ("exponential", "karras")


@contextlib.contextmanager
def _eval_mode(module: torch.nn.Module):
    """Temporarily put ``module`` in eval mode (restoring its previous mode afterwards)."""
    was_training = module.training
    module.eval()
    try:
        yield module
    finally:
        module.train(was_training)


class MPDTeacher(ChunkPolicy):
    """MPD teacher policy: raw env tensordict in, env-scale ``"action_chunk"`` (B, H, D) out.

    Args:
        denoiser: the trained :class:`~torchrl_frmd.networks.MPDDenoiser` (use the EMA weights).
        normalizer: the dataset's :class:`~torchrl_frmd.normalize.Normalizer`.
        dt: control period; must equal the denoiser's ProDMP ``dt``.

    Keyword Args:
        num_steps: sampler steps (sigmas before the final 0). Defaults to 10 (paper: "~10").
        sampler: ``"dpmpp_2m"`` (default, FRMD's DPM-Solver), ``"euler"`` (MPD's default), ``"heun"``,
            ``"ddim"`` (equal to Euler for this parameterisation).
        schedule: ``"exponential"`` (MPD's default) or ``"karras"`` (rho = ``rho``).
        sigma_min, sigma_max: the noise range (MPD: 0.05, 10).
        rho: Karras schedule exponent.
        use_pixels, use_state: which observations to read; ``None`` follows the denoiser.
        clip: clip the chunk to the demo action range.
        default_interaction_type: what ``interaction_type() is None`` means for the initial noise.
        on_nonfinite: ``"raise"`` (default) or ``"hold"`` the last commanded action when an input or the chunk
            is NaN/inf (:class:`~torchrl_frmd.policy.ChunkPolicy`).
        upsample: emit ``upsample * H`` positions at ``dt / upsample`` (:meth:`ChunkPolicy.set_upsample`).
        far_observation: warn when an observation lies more than this many normalised units out of the demo
            range (default ``FAR_OBSERVATION``; ``None``: off; :class:`~torchrl_frmd.policy.ChunkPolicy`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
        >>> teacher = MPDTeacher(net, Normalizer.identity(5, 2), dt=0.1, num_steps=3)
        >>> td = TensorDict({"observation": torch.randn(4, 3, 5),
        ...                  ("mp", "prev_action"): torch.zeros(4, 2, 2), ("mp", "num_prev"): torch.zeros(4, 1)}, [4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     a = teacher(td.clone())["action_chunk"]
        ...     b = teacher(td.clone())["action_chunk"]
        >>> a.shape, bool((a == b).all())
        (torch.Size([4, 12, 2]), True)
        >>> teacher(td)["mp", "params"].shape
        torch.Size([4, 2, 13])
    """

    def __init__(self, denoiser: MPDDenoiser, normalizer: Normalizer, dt: float, *, num_steps: int = 10,
                 sampler: str = "dpmpp_2m", schedule: str = "exponential", sigma_min: float = 0.05,
                 sigma_max: float = 10.0, rho: float = 7.0, use_pixels: bool | None = None,
                 use_state: bool | None = None, clip: bool = True,
                 default_interaction_type: InteractionType = InteractionType.RANDOM, on_nonfinite: str = "raise",
                 upsample: int = 1, far_observation: float | None = FAR_OBSERVATION):
        use_state = getattr(denoiser, "uses_state", True) if use_state is None else bool(use_state)
        use_pixels = getattr(denoiser, "uses_pixels", False) if use_pixels is None else bool(use_pixels)
        super().__init__(normalizer, dt, use_state=use_state, use_pixels=use_pixels, clip=clip,
                         default_interaction_type=default_interaction_type, on_nonfinite=on_nonfinite,
                         far_observation=far_observation)
        if getattr(denoiser, "uses_pixels", use_pixels) != use_pixels:
            raise ValueError(f"use_pixels={use_pixels} but the denoiser "
                             f"{'reads' if denoiser.uses_pixels else 'has no'} image input")
        if getattr(denoiser, "uses_state", use_state) != use_state:
            raise ValueError(f"use_state={use_state} but the denoiser "
                             f"{'reads' if denoiser.uses_state else 'has no'} state input")
        if getattr(denoiser, "action_dim", normalizer.action_dim) != normalizer.action_dim:
            raise ValueError(f"the denoiser has {denoiser.action_dim} action dims, the normalizer "
                             f"{normalizer.action_dim}")
        if use_state and getattr(denoiser, "obs_dim", normalizer.obs_dim) != normalizer.obs_dim:
            raise ValueError(f"the denoiser reads {denoiser.obs_dim} observation features, the normalizer "
                             f"{normalizer.obs_dim}")
        if hasattr(denoiser, "dt") and abs(float(denoiser.dt) - float(dt)) > 1e-9:
            raise ValueError(f"dt={dt} differs from the denoiser's ProDMP dt={denoiser.dt}")
        self.denoiser = denoiser
        self.horizon, self.obs_frames = int(denoiser.horizon), getattr(denoiser, "obs_frames", None)
        self.configure(num_steps=num_steps, sampler=sampler, schedule=schedule, sigma_min=sigma_min,
                       sigma_max=sigma_max, rho=rho)
        self.set_upsample(upsample)

    def prodmp_decoder(self):
        """The denoiser's :class:`~torchrl_frmd.prodmp.ProDMPDecoder`."""
        return getattr(self.denoiser, "decoder", None)

    def sequential(self, *, velocities: bool = False) -> TensorDictSequential:
        """This teacher as a ``TensorDictSequential`` of its parts, sharing its weights (:mod:`torchrl_frmd.modules`):
        ``PolicyInputs -> ObservationEncoderModule -> InitialLatent -> DenoisingSampler -> ProDMPDecoderModule ->
        ChunkOutput``. The sampler step runs the whole sampler and writes the last denoiser call's parameters,
        which decode to the sampled chunk (exactly for ``dpmpp_2m``; to rounding for the ODE solvers). ``velocities``
        adds the chunk's velocities (``("mp","chunk_velocity")``, env units per second)."""
        net = self.denoiser
        if not hasattr(net, "params_from_features"):
            raise ValueError("sequential() needs an MPDDenoiser (encode, params_from_features, decoder)")
        head = DenoisingSampler(net, self.sigma_values(), self.sampler)
        return policy_sequential(self, head, net.encoder, net.decoder, (net.horizon, self.normalizer.action_dim),
                                 self.sigma_max, velocities=velocities)

    def configure(self, **options) -> "MPDTeacher":
        """Change sampler options in place (``num_steps``, ``sampler``, ``schedule``, ``sigma_min``,
        ``sigma_max``, ``rho``); validates them. Returns ``self``."""
        allowed = {"num_steps", "sampler", "schedule", "sigma_min", "sigma_max", "rho"}
        unknown = set(options) - allowed
        if unknown:
            raise ValueError(f"unknown sampler options {sorted(unknown)}; expected {sorted(allowed)}")
        for name, value in options.items():
            setattr(self, name, value)
        if self.sampler not in edm.SAMPLERS:
            raise ValueError(f"sampler must be one of {edm.SAMPLERS}, got {self.sampler!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if int(self.num_steps) < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        self.num_steps = int(self.num_steps)
        self.sigma_min, self.sigma_max = float(self.sigma_min), float(self.sigma_max)
        self.sigmas(device="cpu")  # validates the range
        return self

    def sigmas(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """The inference noise levels, ``num_steps + 1`` values ending in 0."""
        kw = dict(rho=self.rho) if self.schedule == "karras" else {}
        return edm.make_schedule(self.schedule, self.num_steps, self.sigma_min, self.sigma_max, device=device,
                                 dtype=dtype, **kw)

    def sigma_values(self) -> tuple[float, ...]:
        """:meth:`sigmas` as Python floats (float32-rounded), cached per sampler setting.

        The sampler loop reads these, so a ``torch.compile`` trace of the whole call sees constants instead of
        breaking its graph on ``float(tensor)``.
        """
        key = (self.schedule, self.num_steps, self.sigma_min, self.sigma_max, self.rho)
        cached = self._sigma_cache
        if cached is None or cached[0] != key:
            cached = (key, tuple(float(v) for v in self.sigmas(device="cpu")))
            object.__setattr__(self, "_sigma_cache", cached)
        return cached[1]

    _sigma_cache = None

    @property
    def nfe(self) -> int:
        """Denoiser evaluations per chunk."""
        return edm.nfe(self.sampler, self.num_steps)

    # -- generation ---------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, observation: torch.Tensor | None, pixels: torch.Tensor | None, init_pos: torch.Tensor,
               init_vel: torch.Tensor, *, noise: torch.Tensor | None = None):
        """Sample normalised chunks (B, H, D) and their ProDMP params (B, D, N+1) from normalised inputs.

        Args:
            observation: (B, m, S) normalised, or ``None``; pixels: (B, m, [C,] 3, h, w) uint8, or ``None``.
            init_pos, init_vel: (B, D) normalised initial conditions.
            noise: the initial latent x_T (B, H, D); default: :meth:`noise` (gated on the interaction type).
        """
        b, d = init_pos.shape  # (B, D)
        x = self.noise((b, self.denoiser.horizon, d), self.sigma_max, like=init_pos) if noise is None else noise
        last: dict[str, Any] = {}

        def denoise(x_t: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:  # sigma (B, 1, 1)
            traj, last["params"] = bound(x_t, sigma)
            return traj  # (B, H, D)

        with _eval_mode(self.denoiser):
            bound = conditioned_denoiser(self.denoiser, observation, pixels, init_pos, init_vel)  # encodes once
            chunk = edm.sample(denoise, x, self.sigma_values(), self.sampler)  # (B, H, D)
        return chunk, last["params"]

    def _generate(self, observation, pixels, init_pos, init_vel):
        return self.sample(observation, pixels, init_pos, init_vel)

    # -- deployment: compile() / eager() come from ChunkPolicy (the whole sampler loop as one graph) --------

    # -- persistence: ChunkPolicy.from_checkpoint / from_checkpoint_dict (the shared template) -----------
    checkpoint_kind = "teacher"
    model_class = MPDDenoiser

    @classmethod
    def checkpoint_options(cls, ckpt: dict) -> dict[str, Any]:
        """The run's evaluation sampler (``TeacherConfig.eval_sampler``/``eval_num_steps``), if recorded."""
        config = ckpt.get("config") or {}
        opts = {}
        if config.get("eval_sampler") is not None:
            opts["sampler"] = config["eval_sampler"]
        if config.get("eval_num_steps") is not None:
            opts["num_steps"] = int(config["eval_num_steps"])
        return opts

    @classmethod
    def parts_from_checkpoint(cls, ckpt: dict, *, use_ema: bool = True) -> tuple[MPDDenoiser, Normalizer, float]:
        """``(denoiser, normalizer, dt)`` of a teacher checkpoint payload (e.g. for distillation)."""
        return (cls.model_from_checkpoint(ckpt, use_ema=use_ema), Normalizer.from_state_dict(ckpt.get("normalizer")),
                checkpoint_dt(ckpt))

"""FRMD's one-step student: the consistency model (Eq. 11 of FRMD) and the ``FRMDActor`` policy.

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

import os
from typing import Sequence

import torch
from torch import nn
from tensordict.nn import InteractionType

from torchrl_frmd import edm
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ChunkPolicy

__all__ = ["ConsistencyModel", "FRMDActor", "build_distillation", "multistep_sigmas"]


class ConsistencyModel(nn.Module):
    """Consistency function ``f_θ = c_skip·x + c_out·D_θ`` around an MPD-style denoiser (Eq. 11 of FRMD).

    Args:
        denoiser: a module with the ``MPDDenoiser`` interface
            ``forward(x, sigma, observation, init_pos, init_vel, pixels=None) -> (x0_hat (B,H,D), params)``.
            ``params`` may be ``None`` for denoisers that have no ProDMP head (toy problems).
        sigma_min: the boundary noise level where ``f(x, σ_min) = x`` exactly (MPD's 0.05).
        sigma_max: the noise level of one-step inference (MPD's 10).
        beta: the scaling β of the boundary scalings; 100 confines a teacher-initialised student's start-up
            inconsistency ``c_skip + c_out − 1`` to σ < 0.06 (see ``edm.consistency_scalings``).
        gamma: the balance value γ_d (0.5).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> class Toy(nn.Module):
        ...     def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        ...         return torch.tanh(x) * 3, None
        >>> cm = ConsistencyModel(Toy())
        >>> x = torch.randn(4, 12, 2)
        >>> f, _ = cm(x, torch.full((4, 1, 1), 0.05), None, torch.zeros(4, 2), torch.zeros(4, 2))
        >>> bool(torch.equal(f, x))  # the boundary condition holds bit-exactly
        True
        >>> f, _ = cm(x, torch.full((4, 1, 1), 10.0), None, torch.zeros(4, 2), torch.zeros(4, 2))
        >>> f.shape, bool(torch.allclose(f, torch.tanh(x) * 3, atol=1e-2))  # c_out(σ_max) ≈ 1
        (torch.Size([4, 12, 2]), True)
    """

    def __init__(self, denoiser: nn.Module, sigma_min: float = 0.05, sigma_max: float = 10.0, beta: float = 100.0,
                 gamma: float = 0.5):
        super().__init__()
        if not 0 < sigma_min < sigma_max:
            raise ValueError(f"need 0 < sigma_min < sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}")
        if beta <= 0 or gamma <= 0:
            raise ValueError(f"beta and gamma must be positive, got beta={beta}, gamma={gamma}")
        self.denoiser = denoiser
        self.sigma_min, self.sigma_max = float(sigma_min), float(sigma_max)
        self.beta, self.gamma = float(beta), float(gamma)

    def scalings(self, sigma: torch.Tensor):
        """``(c_skip, c_out)`` at ``sigma``; exactly ``(1, 0)`` at σ_min."""
        return edm.consistency_scalings(sigma, sigma_min=self.sigma_min, beta=self.beta, gamma=self.gamma)

    def forward(self, x: torch.Tensor, sigma: torch.Tensor, observation: torch.Tensor | None,
                init_pos: torch.Tensor, init_vel: torch.Tensor, pixels: torch.Tensor | None = None):
        """``(f (B, H, D), params)``; ``sigma`` is (B, 1, 1) (or broadcastable to it)."""
        x0_hat, params = self.denoiser(x, sigma, observation, init_pos, init_vel, pixels=pixels)  # (B, H, D)
        c_skip, c_out = self.scalings(sigma)  # (B, 1, 1) each
        return c_skip * x + c_out * x0_hat, params

    @property
    def config(self) -> dict:
        """Constructor kwargs for :meth:`from_config`: the scalings plus the denoiser's own ``config``."""
        cfg = {"sigma_min": self.sigma_min, "sigma_max": self.sigma_max, "beta": self.beta, "gamma": self.gamma}
        denoiser_cfg = getattr(self.denoiser, "config", None)
        if denoiser_cfg is not None:
            cfg["denoiser"] = dict(denoiser_cfg)
        return cfg

    @classmethod
    def from_config(cls, config: dict) -> "ConsistencyModel":
        """Rebuild (untrained) from :attr:`config`; the denoiser is an ``MPDDenoiser``."""
        from torchrl_frmd.networks import MPDDenoiser

        config = dict(config)
        if "denoiser" not in config:
            raise ValueError("config has no 'denoiser' entry (the MPDDenoiser config)")
        return cls(MPDDenoiser.from_config(config.pop("denoiser")), **config)

    def optim_groups(self, weight_decay: float = 1e-3, **kwargs) -> list[dict]:
        """The denoiser's AdamW groups (MPD's decay / no-decay split) when it defines them."""
        if hasattr(self.denoiser, "optim_groups"):
            return self.denoiser.optim_groups(weight_decay, **kwargs)
        return [{"params": [p for p in self.parameters() if p.requires_grad], "weight_decay": weight_decay}]

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config.items() if k != "denoiser")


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

    Args:
        consistency_model: the student :class:`ConsistencyModel` (normalised space).
        normalizer: the dataset's :class:`~torchrl_frmd.normalize.Normalizer`.
        dt: control period (for the initial velocity).

    Keyword Args:
        num_steps: consistency evaluations per chunk (1 = FRMD).
        sigma_max: the starting noise level; defaults to ``consistency_model.sigma_max``.
        sigmas: explicit multistep levels (descending, first = ``sigma_max``); overrides ``num_steps``.
        horizon: chunk length H; inferred from the denoiser when it exposes it.
        use_pixels: read ``"pixels"`` (the denoiser must have an image encoder).
        use_state: read ``"observation"``.
        clip: clip the chunk to the demo action range.
        default_interaction_type: what ``interaction_type() is None`` means for the initial noise.
        on_nonfinite: ``"raise"`` (default) or ``"hold"`` the last commanded action when an input or the chunk
            is NaN/inf (:class:`~torchrl_frmd.policy.ChunkPolicy`).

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
                 horizon: int | None = None, use_pixels: bool = False, use_state: bool = True, clip: bool = True,
                 default_interaction_type: InteractionType = InteractionType.RANDOM, on_nonfinite: str = "raise"):
        super().__init__(normalizer, dt, use_state=use_state, use_pixels=use_pixels, clip=clip,
                         default_interaction_type=default_interaction_type, on_nonfinite=on_nonfinite)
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

    @property
    def nfe(self) -> int:
        """Network evaluations per chunk (1 for FRMD)."""
        return self.num_steps

    # -- generation ---------------------------------------------------------------------------------
    def _scalings(self, sigma: float) -> tuple[float, float]:
        """``(c_skip, c_out)`` at a fixed python-float level: the same formula as ``edm.consistency_scalings``,
        evaluated in python so that a policy call spends no tensor ops on it (latency)."""
        cm = self.consistency_model
        t = max(sigma - cm.sigma_min, 0.0)
        bt2 = (cm.beta * t) ** 2
        return 1.0 / (bt2 / cm.gamma ** 2 + 1.0), cm.beta * t / (bt2 + cm.gamma ** 2) ** 0.5

    def _generate(self, observation, pixels, init_pos, init_vel):
        b, d = init_pos.shape  # (B, D)
        net = self.consistency_model.denoiser
        x = self.noise((b, self.horizon, d), self.sigma_max, like=init_pos)  # (B, H, D), N(0, σ_max²) or 0
        params = None
        for i, sigma in enumerate(self.sigmas):
            if i > 0:  # multistep: re-noise the estimate to level σ_i (Song et al. 2023, Algorithm 1)
                std = (sigma ** 2 - self.consistency_model.sigma_min ** 2) ** 0.5
                x = x + self.noise(x.shape, std, like=x)  # (B, H, D)
            s = torch.full((b, 1, 1), sigma, device=x.device, dtype=x.dtype)  # (B, 1, 1)
            x0, params = net(x, s, observation, init_pos, init_vel, pixels)  # (B, H, D), (B, D, N+1)
            c_skip, c_out = self._scalings(sigma)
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

    # -- persistence --------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, use_ema: bool = True, **kwargs) -> "FRMDActor":
        """Rebuild the student policy from a ``kind="student"`` checkpoint (file or run directory).

        ``kwargs`` override the actor's options (``num_steps``, ``clip``, ...). The EMA weights are used
        when present and ``use_ema`` is set.
        """
        from torchrl_frmd.checkpoint import load_checkpoint

        ckpt = load_checkpoint(path, expected_kind="student")  # run dir -> best.pt (else last.pt)
        return cls.from_checkpoint_dict(ckpt, use_ema=use_ema, **kwargs)

    @classmethod
    def from_checkpoint_dict(cls, ckpt: dict, *, use_ema: bool = True, **kwargs) -> "FRMDActor":
        """Like :meth:`from_checkpoint` on an already-loaded checkpoint payload (``torchrl_frmd.checkpoint``)."""
        if ckpt.get("model_config") is None:
            raise ValueError("the checkpoint has no 'model_config': it was not written for a ConsistencyModel")
        cm = ConsistencyModel.from_config(ckpt["model_config"])
        state = ckpt.get("ema") if use_ema and ckpt.get("ema") is not None else ckpt["model"]
        cm.load_state_dict(state)
        meta = ckpt.get("metadata") or {}
        if "dt" not in meta:
            raise ValueError("the checkpoint's metadata has no 'dt' (control period)")
        opts = dict(use_pixels=_uses_pixels(meta))
        run_cfg = ckpt.get("config") or {}
        if run_cfg.get("eval_num_steps") is not None:  # DistillConfig.eval_num_steps: the run's sampling steps
            opts["num_steps"] = int(run_cfg["eval_num_steps"])
        opts.update(kwargs)
        actor = cls(cm, _normalizer_from_state(ckpt["normalizer"]), float(meta["dt"]), **opts)
        return actor.eval()


def _uses_pixels(meta: dict) -> bool:
    mode = str(meta.get("obs_mode", meta.get("observation_mode", "state")))
    return bool(meta.get("use_pixels", "pixel" in mode or "rgb" in mode))


def _normalizer_from_state(state) -> Normalizer:
    if isinstance(state, Normalizer):
        return state
    return Normalizer(state["obs_loc"], state["obs_scale"], state["action_min"], state["action_max"])


def build_distillation(teacher_ckpt, dataset, cfg):
    """The distillation stage's builder for the training engine (``torchrl_frmd.train`` builder protocol).

    Args:
        teacher_ckpt: a ``kind="teacher"`` checkpoint payload (``torchrl_frmd.checkpoint.load_checkpoint``), or
            a path to one / to a teacher run directory.
        dataset: the demo ``DemoDataset`` the teacher was trained on (``.normalizer``, ``.metadata``).
        cfg: a :class:`torchrl_frmd.presets.DistillConfig`.

    Returns:
        ``TrainingSetup(loss_module, model, target_updater, checkpoint_extra, policy_factory)``: the
        :class:`~torchrl_frmd.losses.ConsistencyDistillationLoss`, the student :class:`ConsistencyModel`
        (initialised from the teacher's weights, EMA'd and exported by the engine), the
        ``SoftUpdate(loss, eps=cfg.target_ema)`` target updater (the engine steps it after every optimiser
        step), ``{"teacher": path, "teacher_step": ...}``, and ``model -> FRMDActor``.

    Raises:
        ValueError: the dataset does not fit the teacher (dims, dt, horizon, frame stack, normalisation).
    """
    from torchrl.objectives import SoftUpdate

    from torchrl_frmd.checkpoint import load_checkpoint
    from torchrl_frmd.losses import ConsistencyDistillationLoss
    from torchrl_frmd.networks import MPDDenoiser
    from torchrl_frmd.teacher import MPDTeacher
    from torchrl_frmd.train import TrainingSetup

    if not isinstance(teacher_ckpt, dict):
        teacher_ckpt = load_checkpoint(teacher_ckpt, expected_kind="teacher")
    if teacher_ckpt.get("kind") != "teacher":
        raise ValueError(f"expected a teacher checkpoint, got kind={teacher_ckpt.get('kind')!r}")
    teacher, t_norm, t_dt = MPDTeacher.parts_from_checkpoint(teacher_ckpt, use_ema=cfg.teacher_ema)
    meta = dict(getattr(dataset, "metadata", {}) or {})
    _check_dataset_fits_teacher(teacher, t_norm, t_dt, dataset, meta)
    t_cfg = teacher_ckpt.get("config") or {}
    sigma_min, sigma_max = float(t_cfg.get("sigma_min", 0.05)), float(t_cfg.get("sigma_max", 10.0))

    # Student = a copy of the teacher's weights (FRMD §III-D); only its dropout may differ (the target
    # branch shares its masks, see the loss), so it is rebuilt from the config with that rate.
    student_cfg = {**teacher.config, "dropout_attn": float(cfg.student_dropout)}
    student_net = MPDDenoiser.from_config(student_cfg)
    student_net.load_state_dict(teacher.state_dict())
    student = ConsistencyModel(student_net, sigma_min=sigma_min, sigma_max=sigma_max, beta=cfg.boundary_beta,
                               gamma=cfg.boundary_gamma).train()
    loss = ConsistencyDistillationLoss(
        student, teacher, num_scales=cfg.num_scales, schedule=getattr(cfg, "schedule", "karras"), skip=cfg.skip,
        solver=cfg.teacher_solver, teacher_steps=getattr(cfg, "teacher_steps", "one"), metric=cfg.metric,
        weighting=cfg.weighting, use_pixels=bool(teacher.uses_pixels))
    # μ = 0 (iCT-style "target = student") is tau = 1; SoftUpdate warns for eps < 0.5, so pass tau there.
    updater = SoftUpdate(loss, eps=cfg.target_ema) if cfg.target_ema >= 0.5 else SoftUpdate(loss, tau=1 - cfg.target_ema)
    normalizer, use_pixels = dataset.normalizer, bool(teacher.uses_pixels)

    def policy_factory(model: nn.Module) -> FRMDActor:
        return FRMDActor(model, normalizer, t_dt, num_steps=cfg.eval_num_steps, use_pixels=use_pixels,
                         use_state=bool(teacher.uses_state))

    extra = {"teacher": str(teacher_ckpt.get("path", "")), "teacher_step": int(teacher_ckpt.get("step", 0) or 0),
             "teacher_ema": bool(cfg.teacher_ema)}
    return TrainingSetup(loss, student, updater, extra, policy_factory)


def _check_dataset_fits_teacher(teacher, t_norm: Normalizer, t_dt: float, dataset, meta: dict) -> None:
    checks = [("obs_dim", teacher.obs_dim, meta.get("obs_dim")), ("action_dim", teacher.action_dim,
              meta.get("action_dim")), ("frame_stack", teacher.obs_frames, meta.get("frame_stack")),
              ("horizon", teacher.horizon, getattr(dataset, "horizon", None) or meta.get("horizon"))]
    for name, want, got in checks:
        if got is not None and want is not None and int(got) != int(want):
            raise ValueError(f"the dataset's {name}={got} does not match the teacher's {name}={want}")
    if meta.get("dt") is not None and abs(float(meta["dt"]) - t_dt) > 1e-9:
        raise ValueError(f"the dataset's dt={meta['dt']} does not match the teacher's dt={t_dt}")
    d_norm = dataset.normalizer
    for name in ("obs_loc", "obs_scale", "action_min", "action_max"):
        a, b = getattr(d_norm, name), getattr(t_norm, name)
        if a.shape != b.shape or not torch.allclose(a.float(), b.float(), rtol=1e-5, atol=1e-6):
            raise ValueError(f"the dataset's normaliser ({name}) differs from the teacher's: distil on the demo "
                             "dataset the teacher was trained on")

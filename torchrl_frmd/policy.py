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
one **fixed typical draw** ``sigma_max * z*`` (:func:`fixed_latent`: a unit normal drawn once from seed 0, the
same for every call and batch element), so evaluation is repeatable without a seed; under ``RANDOM`` it is
drawn from N(0, sigma_max^2 I), from ``generator`` when one is set. Outside any context
(``interaction_type() is None``) the policy uses ``default_interaction_type`` (``RANDOM`` by default: a policy
called bare samples, like a diffusion model). ``deterministic_latent="zero"`` restores the old zero latent
(the prior's mode), which is *not* a typical point of the prior: a chunk of 48 unit normals has norm ~7, and a
denoiser at sigma_max fed exactly zero returns the average of the demo modes. On PushCube the zero latent gave the
10-step teacher 65 % against 85 % from the fixed latent, and its 1-step output 0 % against 52.5 % (``docs/teacher.md``).

Deployment fast path (:meth:`ChunkPolicy.compile`): the *whole* tensor path from the raw inputs to the
clipped env-scale chunk -- normalisation, init conditions, every network evaluation and sampler update,
un-normalisation -- is traced (``"jit"``) or compiled (``torch.compile`` backends) as one graph, for every
policy alike (FRMD, the MPD teacher and Diffusion Policy), so a latency comparison never compiles only one
side. Random draws stay outside the graph: the graph takes unit-variance latents as inputs (the fixed
latent under ``DETERMINISTIC``), drawn eagerly by :func:`initial_noise`, so exploration types and :meth:`set_seed`
behave exactly as in eager mode. What stays eager is the TensorDict wiring (a few ``get``/``set``).

Input and output checks (never a NaN action): a missing key or a wrong width raises a ``KeyError`` /
``ValueError`` naming the key and the expected shape; a NaN or inf in ``"observation"`` or
``("mp","prev_action")``, a ``("mp","num_prev")`` outside [0, 2], or a non-finite chunk (e.g. from a finite but
absurd observation such as 1e30) raises a ``ValueError`` naming the key and the batch elements. With
``on_nonfinite="hold"`` (deployment) the affected elements instead repeat their last commanded action
``prev_action[..., -1, :]`` over the chunk, with a :class:`NonFiniteActionWarning`. The check is one cheap
screen per call (one sum over every input and the chunk, and the range of the counts) -- inside the compiled
graph too, which returns the screen's values beside the chunk, since a data-dependent ``raise`` cannot live in a
traced graph -- and only a failed screen pays for the per-element diagnosis (``docs/benchmarks.md``: its cost).
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Sequence

import torch
from torch import nn
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type

from torchrl_frmd import keys as K
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.normalize import Normalizer, init_conditions
from torchrl_frmd.prodmp import check_factor
from torchrl_frmd.screen import nonfinite_rows, require, screen_passes, screen_values, where

__all__ = ["ChunkPolicy", "initial_noise", "fixed_latent", "DETERMINISTIC_LATENTS", "NonFiniteActionWarning",
           "ON_NONFINITE", "ZERO_NOISE_TYPES", "trace_frozen", "present_inputs", "checkpoint_weights",
           "checkpoint_dt", "normalize_inputs"]

#: what a policy does when an input or its output chunk is not finite: raise a ValueError, or hold the last
#: commanded action (with a NonFiniteActionWarning)
ON_NONFINITE = ("raise", "hold")


class NonFiniteActionWarning(RuntimeWarning):
    """A policy held the last commanded action because an input or its chunk was NaN or inf."""

#: interaction types under which every sampler is deterministic (the fixed initial latent, no injected noise)
ZERO_NOISE_TYPES = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN,
                     InteractionType.MEDIAN)
#: what the initial latent is under DETERMINISTIC/MODE/MEAN/MEDIAN (module docstring)
DETERMINISTIC_LATENTS = ("fixed", "zero")
_FIXED_LATENT_SEED = 0


def fixed_latent(shape: Sequence[int], *, device=None, dtype=torch.float32) -> torch.Tensor:
    """The deterministic unit latent: ``z* ~ N(0, I)`` of the per-sample shape ``shape[1:]``, drawn on the CPU from
    a generator seeded with 0 (the same on every machine and device), repeated over the batch ``shape[0]``.

    Examples:
        >>> import torch
        >>> z = fixed_latent((3, 12, 4))
        >>> torch.equal(z[0], z[2]), torch.equal(z, fixed_latent((3, 12, 4))), 4 < float(z[0].norm()) < 10
        (True, True, True)
    """
    shape = tuple(int(n) for n in shape)
    g = torch.Generator().manual_seed(_FIXED_LATENT_SEED)
    z = torch.randn(shape[1:], generator=g, dtype=dtype)
    return z.expand(shape).contiguous().to(device)


def initial_noise(shape: Sequence[int], sigma_max: float, *, device=None, dtype=torch.float32,
                  generator: torch.Generator | None = None,
                  default: InteractionType = InteractionType.RANDOM, deterministic: str = "fixed") -> torch.Tensor:
    """The sampler's starting latent, gated on TorchRL's interaction type (see module docstring).

    ``deterministic``: the latent under ``DETERMINISTIC``/``MODE``/``MEAN``/``MEDIAN``, ``"fixed"``
    (``sigma_max`` times :func:`fixed_latent`) or ``"zero"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     torch.equal(initial_noise((2, 12, 4), 10.0), 10.0 * fixed_latent((2, 12, 4)))
        True
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     bool((initial_noise((2, 12, 4), 10.0, deterministic="zero") == 0).all())
        True
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     float(initial_noise((4096,), 10.0).std()) > 9
        True
    """
    mode = interaction_type()
    mode = default if mode is None else mode
    if mode in ZERO_NOISE_TYPES:
        if deterministic == "zero":
            return torch.zeros(shape, device=device, dtype=dtype)
        return fixed_latent(shape, device=device, dtype=dtype) * sigma_max
    if generator is not None and generator.device != torch.device(device or "cpu"):
        noise = torch.randn(shape, generator=generator, dtype=dtype).to(device)
    else:
        noise = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    return noise * sigma_max


def normalize_inputs(normalizer: Normalizer, prev_dt: float, obs: torch.Tensor | None, prev: torch.Tensor,
                     num_prev: torch.Tensor, is_init: torch.Tensor | None = None):
    """Raw ``observation``, ``[a_(t-2), a_(t-1)]``, their count and ``is_init`` -> normalised
    ``(observation or None, init_pos, init_vel)``: the one place every policy path (the single module and
    :class:`~torchrl_frmd.modules.PolicyInputs`) turns env keys into network inputs (pure tensor code).

    ``prev_dt`` is the time between the two previous actions. Every op runs once per call, also inside the
    compiled graph, so no-op casts and reshapes are skipped.
    """
    if is_init is not None:  # a fresh episode has no previous action, whatever the cache says
        num_prev = torch.where(_like(is_init, num_prev), 0, num_prev)
    if obs is not None:
        obs = normalizer.normalize_obs(obs if obs.dtype == torch.float32 else obs.float())
    prev = prev if prev.dtype == torch.float32 else prev.float()  # the network runs in float32
    init_pos, init_vel = init_conditions(normalizer.normalize_action(prev), num_prev, prev_dt)
    return obs, init_pos, init_vel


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
        on_nonfinite: ``"raise"`` (default) a ``ValueError`` for a NaN/inf input or chunk, or ``"hold"``: repeat
            the last commanded action for the affected batch elements and warn (module docstring).

    Attributes:
        deterministic_latent: the initial latent under ``DETERMINISTIC``: ``"fixed"`` (default, a typical draw,
            :func:`fixed_latent`) or ``"zero"`` (the prior's mode; the behaviour before 2026-12-15). Set it with
            :meth:`set_deterministic_latent`.
        check_finite: screen every call's inputs and chunk (default True). Turning it off exists only to measure
            what the screen costs (``benchmarks/bench_latency.py --check-cost``); a policy without it can emit NaN.
    """

    deterministic_latent: str = "fixed"
    check_finite: bool = True

    def __init__(self, normalizer: Normalizer, dt: float, *, use_state: bool = True, use_pixels: bool = False,
                 clip: bool = True, default_interaction_type: InteractionType = InteractionType.RANDOM,
                 writes_params: bool = True, on_nonfinite: str = "raise"):
        super().__init__()
        self.on_nonfinite = on_nonfinite
        self.upsample = 1
        self.normalizer = normalizer
        self.dt = float(dt)
        self.use_state, self.use_pixels, self.clip = use_state, use_pixels, clip
        self.default_interaction_type = default_interaction_type
        self.generator: torch.Generator | None = None
        self.in_keys = ([K.OBSERVATION] if use_state else []) + ([K.PIXELS] if use_pixels else []) + [
            K.PREV_ACTION, K.NUM_PREV]
        self.out_keys = [K.ACTION_CHUNK] + ([K.MP_PARAMS] if writes_params else [])

    @property
    def on_nonfinite(self) -> str:
        """``"raise"`` or ``"hold"``: what a NaN/inf input or chunk leads to (read outside any compiled graph)."""
        return self._on_nonfinite

    @on_nonfinite.setter
    def on_nonfinite(self, value: str) -> None:
        if value not in ON_NONFINITE:
            raise ValueError(f"on_nonfinite must be one of {ON_NONFINITE}, got {value!r}")
        self._on_nonfinite = value

    # -- hooks ---------------------------------------------------------------------------------------
    def _generate(self, observation, pixels, init_pos, init_vel):  # pragma: no cover - abstract
        """Return ``chunk_n`` (B, H, D) in normalised action space, or ``(chunk_n, params)``."""
        raise NotImplementedError

    def set_deterministic_latent(self, kind: str) -> "ChunkPolicy":
        """``"fixed"`` or ``"zero"``: the initial latent under ``DETERMINISTIC`` (class docstring)."""
        if kind not in DETERMINISTIC_LATENTS:
            raise ValueError(f"deterministic_latent must be one of {DETERMINISTIC_LATENTS}, got {kind!r}")
        self.deterministic_latent = kind
        return self

    def prodmp_decoder(self):
        """The :class:`~torchrl_frmd.prodmp.ProDMPDecoder` the chunks are decoded with, or ``None`` (a policy that
        emits samples, not ProDMP parameters)."""
        return None

    def set_upsample(self, factor: int) -> "ChunkPolicy":
        """Emit the chunk at ``dt / factor``: ``factor * H`` positions from the same ProDMP parameters.

        Every ``factor``-th position is the chunk emitted at ``factor = 1``, bit for bit; the ones in between are
        the same ProDMP trajectory at the finer times (:meth:`~torchrl_frmd.prodmp.ProDMPDecoder.decode_upsampled`).
        The policy then expects its env to step ``factor`` times faster: ``("mp","prev_action")`` holds actions
        ``dt / factor`` apart (the initial velocity uses that spacing) and the observation history stays at the
        training rate (``make_env(..., control_upsample=factor)``, ``docs/design.md`` §Control-rate upsampling).
        A policy without a ProDMP decoder (Diffusion Policy) emits samples at one fixed rate and refuses.
        """
        factor = check_factor(factor)
        if factor > 1 and self.prodmp_decoder() is None:
            raise ValueError(f"{type(self).__name__} emits samples at one fixed rate (no ProDMP parameters), so it "
                             "cannot be upsampled; only ProDMP policies (MPDTeacher, FRMDActor) can")
        self.upsample = factor
        return self

    def set_seed(self, seed: int) -> "ChunkPolicy":
        """Draw RANDOM-mode initial noise from a dedicated generator seeded with ``seed``."""
        self.generator = torch.Generator().manual_seed(int(seed))
        return self

    def noise(self, shape, sigma_max: float, like: torch.Tensor) -> torch.Tensor:
        """Every random draw of a call goes through here: ``sigma_max`` times a unit latent of ``shape``."""
        feed = self._latent_feed
        if feed is not None:  # inside the whole-call graph (see compile()): the latents are graph inputs
            return feed.take(shape) * sigma_max
        return initial_noise(shape, sigma_max, device=like.device, dtype=like.dtype, generator=self.generator,
                             default=self.default_interaction_type, deterministic=self.deterministic_latent)

    # -- wiring --------------------------------------------------------------------------------------
    def raw_inputs(self, tensordict: TensorDictBase):
        """Raw ``(observation (B, m, S), pixels, prev_action (B, 2, D), num_prev (B, 1), is_init (B, 1) or None,
        batch)``, batch dims flattened to one.

        Validates what needs no arithmetic: every key is present, and every width is the trained one (a
        ``KeyError`` / ``ValueError`` naming the key and the expected shape). Values are screened later.
        """
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        S, D = self.normalizer.obs_dim, self.normalizer.action_dim
        obs = pix = None
        if self.use_state:
            obs = require(flat, K.OBSERVATION, f"(*B, m, {S}) raw state observations (the env's CatFrames "
                                                "history)")
            if obs.ndim not in (2, 3) or obs.shape[-1] != S:
                raise ValueError(f"{K.OBSERVATION!r} has shape {tuple(obs.shape)} (batch dims flattened), expected "
                                 f"(B, m, {S}) or (B, {S}): the policy was trained on {S} observation features")
            if obs.ndim == 2:  # (B, S) -> a single frame
                obs = obs.unsqueeze(1)
        if self.use_pixels:
            pix = require(flat, K.PIXELS, "(*B, m, 3, h, w) uint8 images")
        prev = require(flat, K.PREV_ACTION, f"(*B, 2, {D}) env-scale [a_(t-2), a_(t-1)]: build the env with "
                                             "torchrl_frmd.envs.make_env (its PreviousActions transform records "
                                             "the commanded actions)")
        if prev.ndim != 3 or prev.shape[1:] != (2, D):
            raise ValueError(f"{K.PREV_ACTION!r} has shape {tuple(prev.shape)} (batch dims flattened), expected "
                             f"(B, 2, {D}): the last two commanded actions of the {D}-dim action space")
        num_prev = require(flat, K.NUM_PREV, "(*B, 1) int64 count of valid previous actions in [0, 2]")
        if num_prev.numel() != prev.shape[0] or num_prev.is_complex() or num_prev.dtype == torch.bool:
            raise ValueError(f"{K.NUM_PREV!r} has shape {tuple(num_prev.shape)} and dtype {num_prev.dtype}, expected "
                             f"({prev.shape[0]}, 1) integer counts in [0, 2]")
        return obs, pix, prev, num_prev, flat.get(K.IS_INIT, None), batch

    def _normalize(self, obs, pix, prev, num_prev, is_init=None):
        """Raw tensors -> normalised ``(observation, pixels, init_pos, init_vel)`` (:func:`normalize_inputs`)."""
        # with upsample = k the env steps k times faster, so the two previous actions are dt / k apart
        obs, init_pos, init_vel = normalize_inputs(self.normalizer, self.dt / self.upsample, obs, prev, num_prev,
                                                   is_init)
        return obs, pix, init_pos, init_vel

    def normalized_inputs(self, tensordict: TensorDictBase):
        """Normalised ``(observation, pixels, init_pos, init_vel, batch)`` with batch dims flattened to one."""
        obs, pix, prev, num_prev, is_init, batch = self.raw_inputs(tensordict)
        return (*self._normalize(obs, pix, prev, num_prev, is_init), batch)

    def chunk_from_raw(self, obs, pix, prev, num_prev, is_init=None):
        """The whole tensor path: raw inputs -> (env-scale, clipped chunk (B, H, D), ProDMP params or None).

        This is what :meth:`compile` turns into one graph; random draws come from :meth:`noise`.
        """
        obs_n, pix, init_pos, init_vel = self._normalize(obs, pix, prev, num_prev, is_init)
        out = self._generate(obs_n, pix, init_pos, init_vel)
        chunk_n, params = out if isinstance(out, tuple) else (out, None)
        if self.upsample > 1:  # (B, k*H, D): the same ProDMP trajectory at dt / k (set_upsample)
            chunk_n, _ = self.prodmp_decoder().decode_upsampled(params, init_pos, init_vel, self.upsample,
                                                                velocities=False)
        chunk = self.normalizer.unnormalize_action(chunk_n)
        if self.clip:
            chunk = torch.clamp(chunk, self.normalizer.action_min, self.normalizer.action_max)
        return chunk, params

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, pix, prev, num_prev, is_init, batch = self.raw_inputs(tensordict)
        fast = self._fast
        if fast is not None:
            chunk, params, screen = fast(self, obs, pix, prev, num_prev, is_init)  # screen: None when not checked
        else:
            chunk, params = self.chunk_from_raw(obs, pix, prev, num_prev, is_init)
            screen = screen_values(obs, prev, num_prev, chunk) if self.check_finite else None
        ok = screen is None or screen_passes(*screen)
        if not ok:  # something is NaN/inf or out of range: name it, then raise or hold
            chunk = self._refuse_or_hold(obs, prev, num_prev, is_init, chunk, batch)
        if len(batch) != 1:  # the batch dims were flattened to one
            chunk = chunk.reshape(*batch, *chunk.shape[1:])
            params = None if params is None else params.reshape(*batch, *params.shape[1:])
        tensordict.set(K.ACTION_CHUNK, chunk)
        if params is not None and K.MP_PARAMS in self.out_keys:
            tensordict.set(K.MP_PARAMS, params)
        return tensordict

    def _refuse_or_hold(self, obs, prev, num_prev, is_init, chunk, batch) -> torch.Tensor:
        """The slow path of a failed screen: find the bad batch elements exactly, then raise or hold."""
        n = prev.shape[0]
        count = num_prev.reshape(n)
        bad_count = ~((count >= 0) & (count <= 2))  # NaN counts included
        if bad_count.any():  # a bug upstream, not a sensor glitch: never held
            raise ValueError(f"{K.NUM_PREV!r} must count the valid previous actions, an integer in [0, 2] "
                             f"(PreviousActions caps it at 2); got {count[bad_count].tolist()} at batch elements "
                             f"{where(bad_count, batch)}")
        bad = {K.OBSERVATION: nonfinite_rows(obs), K.PREV_ACTION: nonfinite_rows(prev)}
        bad_in = bad[K.PREV_ACTION] if obs is None else bad[K.OBSERVATION] | bad[K.PREV_ACTION]
        bad_out = nonfinite_rows(chunk) & ~bad_in
        rows = bad_in | bad_out
        if not rows.any():  # the screen's sum overflowed on huge but finite values: nothing is wrong
            return chunk
        parts = [f"{key!r} is NaN or inf at batch elements {where(mask, batch)}"
                 for key, mask in bad.items() if mask is not None and mask.any()]
        if bad_out.any():
            big = "" if obs is None else f": its largest |observation| is {obs[bad_out].abs().max().item():.3g}"
            parts.append(f"the chunk it computed from finite inputs is NaN or inf at batch elements "
                         f"{where(bad_out, batch)} (an input far outside the training data{big})")
        what = "; ".join(parts)
        if self.on_nonfinite == "raise":
            raise ValueError(f"{type(self).__name__} refuses to emit an action: {what}. Fix the input, or build the "
                             "policy with on_nonfinite='hold' to hold the last commanded action instead")
        held = prev[:, -1]  # (B, D) env scale: the last commanded action
        fresh = count < 1 if is_init is None else (count < 1) | is_init.reshape(n).bool()
        cannot = rows & (fresh | nonfinite_rows(held))
        if cannot.any():
            raise ValueError(f"{type(self).__name__} cannot hold: {what}, and batch elements {where(cannot, batch)} "
                             "have no finite previous action (episode start) to hold")
        warnings.warn(f"{what}; holding the last commanded action for batch elements {where(rows, batch)} "
                      "(on_nonfinite='hold')", NonFiniteActionWarning, stacklevel=3)
        chunk = chunk.clone()
        chunk[rows] = held[rows].to(chunk.dtype).unsqueeze(1).expand(-1, chunk.shape[1], -1)
        return chunk

    # -- persistence: the one checkpoint template of every policy -----------------------------------------
    #: the checkpoint ``kind`` the class loads (``from_checkpoint`` refuses other kinds)
    checkpoint_kind: str | None = None
    #: the network class rebuilt from the checkpoint's ``model_config`` (``model_class.from_config``)
    model_class: type | None = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, *, use_ema: bool = True, **overrides) -> "ChunkPolicy":
        """Rebuild the policy from a checkpoint file or a run directory (``best.pt``, else ``last.pt``).

        ``overrides`` replace constructor options (``num_steps``, ``sampler``, ``clip``...; ``None`` values are
        ignored); by default the run's evaluation settings (:meth:`checkpoint_options`) are used. ``use_ema``
        picks the EMA weights (the ones to deploy) when the checkpoint has them. Raises
        :class:`~torchrl_frmd.checkpoint.CheckpointError` on a missing, corrupt or other-kind file.
        """
        return cls.from_checkpoint_dict(load_checkpoint(path, expected_kind=cls.checkpoint_kind), use_ema=use_ema,
                                        **overrides)

    @classmethod
    def from_checkpoint_dict(cls, ckpt: dict, *, use_ema: bool = True, **overrides) -> "ChunkPolicy":
        """Like :meth:`from_checkpoint` on an already-loaded payload (:func:`torchrl_frmd.checkpoint.load_checkpoint`).

        The template: the network from ``model_config`` (:meth:`model_from_checkpoint`), the normaliser
        (``Normalizer.from_state_dict``), the control period (:func:`checkpoint_dt`), then
        ``cls(network, normaliser, dt, **options)`` in eval mode.
        """
        model = cls.model_from_checkpoint(ckpt, use_ema=use_ema)
        normalizer = Normalizer.from_state_dict(ckpt.get("normalizer"))
        options = {**cls.checkpoint_options(ckpt), **{k: v for k, v in overrides.items() if v is not None}}
        return cls(model, normalizer, checkpoint_dt(ckpt), **options).eval()

    @classmethod
    def model_from_checkpoint(cls, ckpt: dict, *, use_ema: bool = True) -> nn.Module:
        """The network of a checkpoint: ``model_class.from_config(model_config)`` with its EMA (or raw) weights."""
        config = ckpt.get("model_config") or (ckpt.get("config") or {}).get("model")
        if not isinstance(config, dict) or cls.model_class is None:
            raise ValueError(f"the checkpoint has no 'model_config': it was not written for a {cls.__name__}")
        model = cls.model_class.from_config(config)
        try:
            model.load_state_dict(checkpoint_weights(ckpt, use_ema=use_ema))
        except RuntimeError as e:
            raise ValueError(f"the checkpoint's weights do not fit its model_config: {e}") from e
        return model.eval()

    @classmethod
    def checkpoint_options(cls, ckpt: dict) -> dict[str, Any]:
        """Constructor options recorded by the training run (e.g. its evaluation sampler); none by default."""
        return {}

    # -- deployment fast path ------------------------------------------------------------------------
    _fast = None  # the compiled whole call (_CompiledCall), or None (eager); never a submodule/state_dict entry
    _latent_feed = None  # set only while the compiled graph runs or is traced

    def compile(self, backend: str | None = None, **compile_kwargs) -> "ChunkPolicy":
        """Compile the whole tensor path of a call (in place; returns ``self``); see the module docstring.

        Args:
            backend: ``"jit"`` (``torch.jit.trace`` + ``torch.jit.freeze``) or any ``torch.compile`` backend
                (``"inductor"``, ``"aot_eager"``, ...). ``None`` (default) picks ``"jit"`` for a policy on the CPU
                -- seconds to build, and faster than inductor there (``docs/benchmarks.md``: FRMD 1.58 vs 2.08 ms,
                inductor compiling for minutes) -- and ``"inductor"`` on an accelerator. The graph is built lazily
                at the first call's input shapes (and exploration type) and rebuilt when they change.
            **compile_kwargs: forwarded to ``torch.compile`` (``dynamic`` defaults to False).

        The graph bakes in the current weights, sampler settings and eval mode: call :meth:`eager` (or
        ``compile`` again) after changing any of them. The compiled graph is kept out of the submodules,
        so ``state_dict()`` is unchanged.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
            >>> from torchrl_frmd.networks import MPDDenoiser
            >>> from torchrl_frmd.teacher import MPDTeacher
            >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
            >>> teacher = MPDTeacher(net, Normalizer.identity(5, 2), dt=0.1, num_steps=3).eval()
            >>> td = TensorDict({"observation": torch.randn(4, 3, 5), ("mp", "prev_action"): torch.zeros(4, 2, 2),
            ...                  ("mp", "num_prev"): torch.zeros(4, 1)}, [4])
            >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
            ...     ref = teacher(td.clone())["action_chunk"]
            ...     fast = teacher.compile(backend="jit")(td.clone())["action_chunk"]
            >>> bool(torch.allclose(fast, ref, atol=1e-5)), teacher.eager()._fast is None
            (True, True)
        """
        self.eval()
        if backend is None:
            param = next(iter(self.parameters()), None)
            backend = "jit" if param is None or param.device.type == "cpu" else "inductor"
        object.__setattr__(self, "_fast", _CompiledCall(backend, compile_kwargs))
        return self

    def eager(self) -> "ChunkPolicy":
        """Drop the compiled graph (back to eager); returns ``self``."""
        object.__setattr__(self, "_fast", None)
        return self


class _LatentFeed:
    """Hands out the graph's latent inputs in order (or, when recording, zeros of the requested shapes)."""

    def __init__(self, latents=None, device=None):
        self.latents, self.device, self.shapes, self.i = latents, device, [], 0

    def take(self, shape) -> torch.Tensor:
        shape = tuple(int(n) for n in shape)
        if self.latents is None:  # recording pass: remember the shape, return a placeholder
            self.shapes.append(shape)
            return torch.zeros(shape, device=self.device)
        z = self.latents[self.i]
        if tuple(z.shape) != shape:
            raise RuntimeError(f"latent {self.i} has shape {tuple(z.shape)}, the graph asks for {shape}")
        self.i += 1
        return z


class _WholeCall(nn.Module):
    """``chunk_from_raw`` with positional tensor inputs and the latents as explicit inputs (traceable).

    Returns ``(chunk, total, lo, hi, params)``, leaving out the screen's values
    (:func:`~torchrl_frmd.screen.screen_values`) when the policy's ``check_finite`` is off and ``params`` when
    the policy has none: a graph cannot raise on data, so the values come out and the caller raises or holds.
    """

    def __init__(self, policy: ChunkPolicy, layout: tuple[bool, bool, bool], check: bool):
        super().__init__()
        self.policy = policy  # a submodule here (the tracer needs the weights as parameters); this wrapper
        # itself lives outside the policy's module tree (ChunkPolicy._fast), so state_dict() is unchanged
        self.layout, self.check = layout, check

    def forward(self, *flat):
        it = iter(flat)
        obs = next(it) if self.layout[0] else None
        pix = next(it) if self.layout[1] else None
        prev, num_prev = next(it), next(it)
        is_init = next(it) if self.layout[2] else None
        latents = list(it)
        policy = self.policy
        object.__setattr__(policy, "_latent_feed", _LatentFeed(latents))
        try:
            chunk, params = policy.chunk_from_raw(obs, pix, prev, num_prev, is_init)
        finally:
            object.__setattr__(policy, "_latent_feed", None)
        out = (chunk, *screen_values(obs, prev, num_prev, chunk)) if self.check else (chunk,)
        return out + ((params,) if params is not None else ())


class _CompiledCall:
    """One compiled graph of :class:`_WholeCall` per input-shape signature, plus its latent shapes."""

    def __init__(self, backend: str, compile_kwargs: dict):
        self.backend, self.compile_kwargs = backend, dict(compile_kwargs)
        self._cache: dict = {}

    def _build(self, policy: ChunkPolicy, obs, pix, prev, num_prev, is_init, check: bool):
        feed = _LatentFeed(device=prev.device)  # recording pass: which random draws does one call make?
        object.__setattr__(policy, "_latent_feed", feed)
        try:
            with torch.no_grad():
                policy.chunk_from_raw(obs, pix, prev, num_prev, is_init)
        finally:
            object.__setattr__(policy, "_latent_feed", None)
        shapes = feed.shapes
        module = _WholeCall(policy, (obs is not None, pix is not None, is_init is not None), check).eval()
        example = present_inputs(obs, pix, prev, num_prev, is_init) + tuple(torch.zeros(s, device=prev.device)
                                                                      for s in shapes)
        if self.backend == "jit":
            fn = trace_frozen(module, example)
        else:
            kw = {"dynamic": False, **self.compile_kwargs}
            fn = torch.compile(module, backend=self.backend, **kw)
        return fn, shapes

    def __call__(self, policy: ChunkPolicy, obs, pix, prev, num_prev, is_init=None):
        """``(chunk, params or None, the screen's values or None)`` of one call."""
        mode = interaction_type()
        zero = (policy.default_interaction_type if mode is None else mode) in ZERO_NOISE_TYPES
        check = bool(policy.check_finite)
        # the number of draws may depend on the exploration type (e.g. DDPM injects noise only when random);
        # the key is built from shapes/dtypes directly: this runs on every call, so it stays a few microseconds
        key = (None if obs is None else (obs.shape, obs.dtype), None if pix is None else (pix.shape, pix.dtype),
               prev.shape, prev.dtype, prev.device, num_prev.shape, num_prev.dtype,
               None if is_init is None else is_init.shape, zero, zero and policy.deterministic_latent, check,
               policy.upsample)
        entry = self._cache.get(key)
        if entry is None:
            fn, shapes = self._build(policy, obs, pix, prev, num_prev, is_init, check)
            fixed = tuple(initial_noise(s, 1.0, device=prev.device, default=policy.default_interaction_type,
                                        deterministic=policy.deterministic_latent)
                          for s in shapes) if zero else None  # reused: the graph never writes into its inputs
            entry = self._cache[key] = (fn, shapes, fixed)
        fn, shapes, latents = entry
        if latents is None:
            latents = tuple(initial_noise(s, 1.0, device=prev.device, generator=policy.generator,
                                          default=policy.default_interaction_type,
                                          deterministic=policy.deterministic_latent) for s in shapes)
        out = fn(*present_inputs(obs, pix, prev, num_prev, is_init), *latents)
        screen = tuple(out[1:4]) if check else None  # (total, lo, hi)
        rest = out[4:] if check else out[1:]
        return out[0], (rest[0] if rest else None), screen


def trace_frozen(module: nn.Module, example: tuple):
    """``torch.jit.freeze(torch.jit.trace(module, example))`` without autograd. The tracer's warnings are
    silenced: python-float constants and shape checks are baked in, and callers re-trace per input signature."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(module, example, check_trace=False))


def _like(t: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``t`` reshaped to ``ref``'s shape, without a reshape op when it already has it."""
    return t if t.shape == ref.shape else t.reshape(ref.shape)


def present_inputs(*tensors) -> tuple:
    """The given inputs in order, without the absent (``None``) ones: the positional layout of the graph."""
    return tuple(t for t in tensors if t is not None)


def checkpoint_weights(ckpt: dict, *, use_ema: bool = True) -> dict:
    """The state dict to deploy from a checkpoint payload: ``ema`` when present and ``use_ema``, else ``model``."""
    state = ckpt.get("ema") if use_ema and ckpt.get("ema") is not None else ckpt.get("model")
    if state is None:
        raise ValueError("the checkpoint has neither 'ema' nor 'model' weights")
    return state


def checkpoint_dt(ckpt: dict) -> float:
    """The control period of a checkpoint: ``metadata["dt"]``, else the run config's or the model config's."""
    meta, config = ckpt.get("metadata") or {}, ckpt.get("config") or {}
    dt = meta.get("dt", config.get("dt", (ckpt.get("model_config") or {}).get("dt")))
    if dt is None:
        raise ValueError("the checkpoint records no control period 'dt' (metadata, config or model_config)")
    return float(dt)

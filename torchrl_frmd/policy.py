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
called bare samples, like a diffusion model). ``deterministic_latent="zero"`` gives the zero latent
(the prior's mode), which is *not* a typical point of the prior: a denoiser at sigma_max fed exactly zero returns
the average of the demo modes (``docs/teacher.md``).

Deployment fast path (:meth:`ChunkPolicy.compile`): the *whole* tensor path from the raw inputs to the
clipped env-scale chunk -- normalisation, init conditions, every network evaluation and sampler update,
un-normalisation -- is traced (``"jit"``) or compiled (``torch.compile`` backends) as one graph, for every
policy alike (FRMD, the MPD teacher and Diffusion Policy), so a latency comparison never compiles only one
side. Random draws stay outside the graph: the graph takes unit-variance latents as inputs (the fixed
latent under ``DETERMINISTIC``), drawn eagerly by :func:`initial_noise`, so exploration types and :meth:`set_seed`
behave exactly as in eager mode. What stays eager is the TensorDict wiring (a few ``get``/``set``).

Keys, spec and checks. ``in_keys`` / ``out_keys`` are the truth: :meth:`ChunkPolicy.set_keys` renames the entries
(as ``LossModule.set_keys`` does) and the policy reads and writes the renamed keys. ``in_keys`` ends with
``"is_init"``, InitTracker's flag (every env of :func:`torchrl_frmd.envs.make_env` has one), which marks an episode
start whatever ``num_prev`` says; it is listed because it is read, and optional as the recurrent states of
TorchRL's ``LSTMModule`` are: without it ``num_prev`` alone decides. :attr:`ChunkPolicy.spec` is a
``Composite`` holding the chunk key, ``Bounded`` (k·H, D) by the demo action range; clipping projects onto it.
Every input check lives in :mod:`torchrl_frmd.screen`, shared with the parts of :mod:`torchrl_frmd.modules`, so
the single module, its compiled graph and its ``sequential()`` refuse the same inputs with the same messages: a
missing key or a wrong shape names the key and the expected shape; a NaN/inf input, a ``num_prev`` that is not
an integer in [0, 2], or a non-finite chunk (e.g. from a finite but absurd observation such as 1e30) raises a
``ValueError`` naming the key and the batch elements; an observation more than ``far_observation`` normalised
units out of the demo range warns (:class:`~torchrl_frmd.screen.FarObservationWarning`). With
``on_nonfinite="hold"`` (deployment) the non-finite elements instead repeat their last commanded action
``prev_action[..., -1, :]`` over the chunk, with a :class:`NonFiniteActionWarning`. The hot path pays one cheap
screen per call (:func:`~torchrl_frmd.screen.screen_values`, inside the compiled graph too, which returns the
screen's values beside the chunk, since a data-dependent ``raise`` cannot live in a traced graph); only a failed
screen pays for the per-element diagnosis (``docs/benchmarks.md``: its cost).
"""

from __future__ import annotations

import warnings
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, dispatch
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import unravel_key_list
from torchrl.data import Composite

from torchrl_frmd.fastpath import CompiledCall
from torchrl_frmd.normalize import Normalizer, init_conditions
from torchrl_frmd.prodmp import check_factor
from torchrl_frmd.restore import RestoreTemplate
from torchrl_frmd.screen import (FAR_OBSERVATION, POLICY_KEYS, cached_chunk_space, chunk_report, input_report,
                                 nonfinite_rows, read_inputs, refusal, screen_passes, screen_values, where)

__all__ = ["ChunkPolicy", "initial_noise", "fixed_latent", "DETERMINISTIC_LATENTS", "NonFiniteActionWarning",
           "ON_NONFINITE", "ZERO_NOISE_TYPES",
           "normalize_inputs", "episode_starts", "hold_first_target"]


#: what a policy does when an input or its output chunk is not finite: raise a ValueError, or hold the last
#: commanded action (with a NonFiniteActionWarning)
ON_NONFINITE = ("raise", "hold")


class NonFiniteActionWarning(RuntimeWarning):
    """A policy held the last commanded action because an input or its chunk was NaN or inf.

    Examples:
        >>> import warnings
        >>> from tensordict import TensorDict
        >>> from torchrl_frmd.networks import MPDDenoiser
        >>> from torchrl_frmd.teacher import MPDTeacher
        >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
        >>> t = MPDTeacher(net, Normalizer.identity(5, 2), dt=0.1, num_steps=2, on_nonfinite="hold").eval()
        >>> td = TensorDict({"observation": torch.full((2, 3, 5), float("nan")),
        ...                  ("mp", "prev_action"): torch.full((2, 2, 2), 0.25),
        ...                  ("mp", "num_prev"): torch.full((2, 1), 2)}, [2])
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     chunk = t(td)["action_chunk"]
        >>> caught[0].category.__name__, chunk.unique().tolist()
        ('NonFiniteActionWarning', [0.25])
    """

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


def episode_starts(num_prev: torch.Tensor, is_init: torch.Tensor | None = None) -> torch.Tensor:
    """Where an episode starts (same shape as ``num_prev``): no previous action, or InitTracker's ``is_init`` (a
    reset, whatever the count says), the rule :func:`normalize_inputs` applies to the initial conditions."""
    return num_prev < 1 if is_init is None else (num_prev < 1) | is_init.bool()


def hold_first_target(positions: torch.Tensor, k: int, num_prev: torch.Tensor, is_init: torch.Tensor | None = None,
                      velocities: torch.Tensor | None = None):
    """An upsampled chunk (*B, k*H, D) whose first ``k - 1`` positions hold the first training-rate one where an
    episode starts (``num_prev < 1`` or ``is_init``; ``num_prev``, ``is_init`` (*B, 1)); ``(positions,
    velocities)``, the velocities (if given) zero there.

    At an episode start no action has been commanded, so the ProDMP trajectory starts from MPD's convention
    ``init_pos = 0`` (the middle of the demo range), not from the arm. At the training rate only the chunk's
    samples at ``dt, 2 dt, ...`` are executed and the controller holds the first from the start; upsampled, the
    ``k - 1`` samples before it would sweep from the convention toward it, so they hold it as well
    (``docs/results.md`` §Control-rate upsampling). Every other position is unchanged.
    """
    if k == 1:
        return positions, velocities
    start = episode_starts(num_prev, is_init).reshape(*positions.shape[:-2], 1, 1)
    head = positions[..., k - 1:k, :].expand(*positions.shape[:-2], k - 1, positions.shape[-1])
    positions = torch.cat([torch.where(start, head, positions[..., :k - 1, :]), positions[..., k - 1:, :]], dim=-2)
    if velocities is not None:
        velocities = torch.cat([torch.where(start, 0.0, velocities[..., :k - 1, :]), velocities[..., k - 1:, :]],
                               dim=-2)
    return positions, velocities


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


class SelectableOutputs:
    """``select_out_keys`` / ``reset_out_keys`` of a module whose entries have names (``self._keys``: name -> key),
    as ``TensorDictModuleBase``'s do, but kept as entry names so that a later ``set_keys`` rename keeps the
    selection, and applied by the module itself when it writes (tensordict's own hook skips the filter whenever an
    optional input, ``is_init``, is absent). The module provides ``_output_names()`` and ``_refresh_keys()``, which
    reads the selection from ``self.__dict__["_selected"]`` (``None``: every output)."""

    def select_out_keys(self, *keys):
        """Write only ``keys`` of the outputs (e.g. ``"action_chunk"`` without the ProDMP ``params``); a key the
        module does not write is a ``ValueError``. Undone by :meth:`reset_out_keys`. Returns ``self``."""
        keys, names = unravel_key_list(list(keys)), self._output_names()
        written = [self._keys[n] for n in names]
        if unknown := [k for k in keys if k not in written]:
            raise ValueError(f"cannot select {unknown}: {type(self).__name__} writes {written}")
        self.__dict__["_selected"] = [n for n in names if self._keys[n] in keys]
        self._refresh_keys()
        return self

    def reset_out_keys(self):
        """Write every output again (undoes :meth:`select_out_keys`). Returns ``self``."""
        self.__dict__["_selected"] = None
        self._refresh_keys()
        return self


class ChunkPolicy(RestoreTemplate, SelectableOutputs, TensorDictModuleBase):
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
        far_observation: warn (:class:`~torchrl_frmd.screen.FarObservationWarning`) when an observation lies more
            than this many normalised units out (default :data:`~torchrl_frmd.screen.FAR_OBSERVATION`); ``None``
            turns it off.

    Examples:
        A policy is its :meth:`_generate` (normalised inputs -> normalised chunk); the base does the rest:

        >>> from tensordict import TensorDict
        >>> class Hold(ChunkPolicy):  # repeats the last action: init_pos over the whole chunk
        ...     horizon = 4
        ...     def _generate(self, observation, pixels, init_pos, init_vel):
        ...         return init_pos[:, None].expand(-1, self.horizon, -1)
        >>> pol = Hold(Normalizer.identity(5, 2), dt=0.1, writes_params=False).set_keys(action_chunk="plan")
        >>> td = TensorDict({"observation": torch.zeros(1, 1, 5), ("mp", "prev_action"): torch.full((1, 2, 2), 0.5),
        ...                  ("mp", "num_prev"): torch.full((1, 1), 2)}, [1])
        >>> pol(td)["plan"][0].tolist(), pol.in_keys[0], pol.spec["plan"].shape
        ([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]], 'observation', torch.Size([4, 2]))

    Attributes:
        deterministic_latent: the initial latent under ``DETERMINISTIC``: ``"fixed"`` (default, a typical draw,
            :func:`fixed_latent`) or ``"zero"`` (the prior's mode). Set it with
            :meth:`set_deterministic_latent`.
        obs_frames: the observation history length m the network was built for (``None``: any); a ``(*B, S)``
            observation is a single frame, accepted only when m = 1.
        env_kwargs, task: the :func:`torchrl_frmd.envs.make_env` arguments of the observations and controller the
            policy was trained on (``obs``, ``image_size``, ``camera``, ``control_mode``) and its demos' task id; set
            when it is loaded from a checkpoint, ``None`` otherwise. :func:`torchrl_frmd.evaluation.evaluate` builds
            its env from them, refuses other cameras and sizes, and warns on another task (of the same dims).
        check_finite: screen every call's inputs and chunk (default True). Turning it off exists to measure what
            the screen costs (``benchmarks/bench_latency.py --check-cost``) and for ``torch.vmap`` over the policy's
            parameters (an ensemble: the screen is a data-dependent branch, which vmap cannot trace); a policy
            without it can emit NaN, so such a caller checks the chunks itself before any reaches an env.
    """

    deterministic_latent: str = "fixed"
    check_finite: bool = True
    env_kwargs: dict | None = None
    task: str | None = None
    obs_frames: int | None = None
    horizon: int | None = None  # H; subclasses set it (the spec needs it; the clip reads the chunk's own length)

    def __init__(self, normalizer: Normalizer, dt: float, *, use_state: bool = True, use_pixels: bool = False,
                 clip: bool = True, default_interaction_type: InteractionType = InteractionType.RANDOM,
                 writes_params: bool = True, on_nonfinite: str = "raise",
                 far_observation: float | None = FAR_OBSERVATION):
        super().__init__()
        self.on_nonfinite = on_nonfinite
        self.far_observation = None if far_observation is None else float(far_observation)
        self.upsample = 1
        self.normalizer = normalizer
        self.dt = float(dt)
        self.use_state, self.use_pixels, self.clip = use_state, use_pixels, clip
        self.default_interaction_type = default_interaction_type
        self.generator: torch.Generator | None = None
        self.writes_params = writes_params
        self._keys = dict(POLICY_KEYS)
        self._refresh_keys()

    def _names(self) -> tuple[list, list]:
        """The entry names behind ``in_keys`` and ``out_keys``, in order."""
        return ((["observation"] if self.use_state else []) + (["pixels"] if self.use_pixels else []) + [
            "prev_action", "num_prev", "is_init"], ["action_chunk"] + (["params"] if self.writes_params else []))

    def _refresh_keys(self) -> None:
        ins, outs = self._names()
        selected = self.__dict__.get("_selected")  # entry names kept by select_out_keys (None: all)
        self._in_keys = unravel_key_list([self._keys[n] for n in ins])
        self._out_keys = unravel_key_list([self._keys[n] for n in outs])
        self._out_keys_apparent = unravel_key_list([self._keys[n] for n in outs if selected is None or n in selected])

    def _output_names(self) -> list:
        return self._names()[1]

    @property
    def in_keys(self):
        """The keys read (renamed by :meth:`set_keys`; assigning a list of the same length renames in order)."""
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value) -> None:
        self._assign_keys(value, 0)

    @property
    def out_keys(self):
        """The keys written (renamed by :meth:`set_keys`; assigning a list of the same length renames in order)."""
        return self._out_keys_apparent

    @out_keys.setter
    def out_keys(self, value) -> None:
        self._assign_keys(value, 1)

    def _assign_keys(self, value, which: int) -> None:
        names, value = self._names()[which], unravel_key_list(list(value))
        if len(value) != len(names):
            raise ValueError(f"{type(self).__name__} {('reads', 'writes')[which]} {len(names)} entries {names}, got "
                             f"{len(value)} keys {value}; rename entries with set_keys")
        self.set_keys(**dict(zip(names, value)))

    def set_keys(self, **keys) -> "ChunkPolicy":
        """Rename entries (``observation``, ``pixels``, ``prev_action``, ``num_prev``, ``is_init``, ``action_chunk``,
        ``params``) as ``LossModule.set_keys`` does: ``None`` restores the default, an unknown name raises a
        ``ValueError``; ``in_keys``, ``out_keys``, :attr:`spec` and :meth:`sequential` follow. Returns ``self``.

        Examples:
            >>> import torch
            >>> from torchrl_frmd.networks import MPDDenoiser
            >>> from torchrl_frmd.teacher import MPDTeacher
            >>> t = MPDTeacher(MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32), Normalizer.identity(5, 2), dt=0.1)
            >>> t.set_keys(observation="obs", action_chunk="my_chunk").in_keys[0], t.out_keys[0]
            ('obs', 'my_chunk')
            >>> list(t.spec.keys()), t.set_keys(observation=None).in_keys[0]
            (['my_chunk'], 'observation')
        """
        unknown = set(keys) - set(POLICY_KEYS)
        if unknown:
            raise ValueError(f"{type(self).__name__} has no entries {sorted(unknown)}; its entries are "
                             f"{sorted(POLICY_KEYS)}")
        self._keys.update({n: POLICY_KEYS[n] if v is None else v for n, v in keys.items()})
        self._refresh_keys()
        return self

    def key(self, name: str):
        """The key of the entry ``name`` (:meth:`set_keys`)."""
        return self._keys[name]

    @property
    def spec(self) -> Composite:
        """``Composite({action_chunk key: Bounded((k·H, D))})`` by the demo action range
        (:func:`~torchrl_frmd.screen.chunk_spec`), the space the emitted chunk is projected onto when ``clip`` is on."""
        if self.horizon is None:
            raise ValueError(f"{type(self).__name__} sets no horizon (the chunk length H): set policy.horizon")
        return self._chunk_space(self.upsample * int(self.horizon))[0]

    def _chunk_space(self, steps: int):
        """``(spec, low, high)`` of :func:`~torchrl_frmd.screen.cached_chunk_space` for a chunk of ``steps``."""
        return cached_chunk_space(self, self._keys["action_chunk"], steps, self.normalizer)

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
        the same ProDMP trajectory at the finer times (:meth:`~torchrl_frmd.prodmp.ProDMPDecoder.decode_upsampled`),
        except the ``factor - 1`` before the first one of an episode, which hold it (:func:`hold_first_target`).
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

    def deterministic_now(self) -> bool:
        """Whether the current interaction type draws no noise (:data:`ZERO_NOISE_TYPES`; no context means
        ``default_interaction_type``)."""
        mode = interaction_type()
        return (self.default_interaction_type if mode is None else mode) in ZERO_NOISE_TYPES

    def unit_latents(self, shapes, device, *, seeded: bool = True) -> tuple:
        """Unit latents of ``shapes``, drawn as :func:`initial_noise` draws them now (from :meth:`set_seed`'s
        generator when ``seeded``): the random inputs of the compiled graph."""
        gen = self.generator if seeded else None
        return tuple(initial_noise(s, 1.0, device=device, generator=gen, default=self.default_interaction_type,
                                   deterministic=self.deterministic_latent) for s in shapes)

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
        batch)``, batch dims flattened to one, read from the policy's keys.

        Validates what needs no arithmetic (:func:`~torchrl_frmd.screen.read_inputs`, the check every path shares):
        every key is present, and every shape is the trained one. Values are screened later.
        """
        return read_inputs(tensordict, self._keys, obs_dim=self.normalizer.obs_dim,
                           action_dim=self.normalizer.action_dim, frames=self.obs_frames, use_state=self.use_state,
                           use_pixels=self.use_pixels)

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
        """The whole tensor path: raw inputs -> (env-scale chunk (B, H, D) projected onto :attr:`spec`, ProDMP params
        or None, the normalised observation or None).

        This is what :meth:`compile` turns into one graph; random draws come from :meth:`noise`.
        """
        obs_n, pix, init_pos, init_vel = self._normalize(obs, pix, prev, num_prev, is_init)
        out = self._generate(obs_n, pix, init_pos, init_vel)
        chunk_n, params = out if isinstance(out, tuple) else (out, None)
        if self.upsample > 1:  # (B, k*H, D): the same ProDMP trajectory at dt / k (set_upsample)
            chunk_n, _ = self.prodmp_decoder().decode_upsampled(params, init_pos, init_vel, self.upsample,
                                                                velocities=False)
            chunk_n, _ = hold_first_target(chunk_n, self.upsample, num_prev, is_init)
        chunk = self.normalizer.unnormalize_action(chunk_n)
        if self.clip:  # Bounded.project of the spec (a clamp to the demo range)
            _, low, high = self._chunk_space(chunk.shape[-2])
            chunk = torch.clamp(chunk, low, high)
        return chunk, params, obs_n

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, pix, prev, num_prev, is_init, batch = self.raw_inputs(tensordict)
        fast = self._fast
        if fast is not None:
            chunk, params, obs_n, screen = fast(self, obs, pix, prev, num_prev, is_init)  # screen: None if unchecked
        else:
            chunk, params, obs_n = self.chunk_from_raw(obs, pix, prev, num_prev, is_init)
            screen = screen_values(obs_n, prev, num_prev, chunk) if self.check_finite else None
        if screen is not None:
            ok, far = screen_passes(screen, self.far_observation)
            if not ok or far:  # something is NaN/inf, out of range or far out: name it, then warn, raise or hold
                chunk = self._refuse_or_hold(obs, obs_n, prev, num_prev, is_init, chunk, batch)
        if len(batch) != 1:  # the batch dims were flattened to one
            chunk = chunk.reshape(*batch, *chunk.shape[1:])
            params = None if params is None else params.reshape(*batch, *params.shape[1:])
        written = self.out_keys
        if self._keys["action_chunk"] in written:
            tensordict.set(self._keys["action_chunk"], chunk)
        if params is not None and self._keys["params"] in written:  # out_keys hold params only if writes_params
            tensordict.set(self._keys["params"], params)
        return tensordict

    def _refuse_or_hold(self, obs, obs_n, prev, num_prev, is_init, chunk, batch) -> torch.Tensor:
        """The slow path of a failed screen: the shared diagnosis (:func:`~torchrl_frmd.screen.input_report`, then
        :func:`~torchrl_frmd.screen.chunk_report`), then raise (:func:`~torchrl_frmd.screen.refusal`) or hold."""
        bad_in, parts = input_report(obs, obs_n, prev, num_prev, batch, self._keys, self.far_observation)
        hold = self.on_nonfinite == "hold"
        if parts and not hold:  # the inputs are named first, as PolicyInputs does before any chunk exists
            raise ValueError(refusal(parts))
        bad_out, out_parts = chunk_report(chunk, obs, batch, bad_in, prev)
        parts = parts + out_parts
        if not parts:  # far but finite, or the screen's sum overflowed on huge finite values
            return chunk
        if not hold:
            raise ValueError(refusal(parts))
        rows = bad_out if bad_in is None else (bad_in if bad_out is None else bad_in | bad_out)
        what = "; ".join(parts)
        n = prev.shape[0]
        held = prev[:, -1]  # (B, D) env scale: the last commanded action
        count = num_prev.reshape(n)
        fresh = count < 1 if is_init is None else (count < 1) | is_init.reshape(n).bool()
        cannot = rows & (fresh | nonfinite_rows(held))
        if cannot.any():
            raise ValueError(f"{type(self).__name__} cannot hold: {what}, and batch elements {where(cannot, batch)} "
                             "have no finite previous action (episode start) to hold")
        warnings.warn(f"{what}; holding the last commanded action for batch elements {where(rows, batch)} "
                      "(on_nonfinite='hold')", NonFiniteActionWarning, stacklevel=3)
        chunk = chunk.clone()
        chunk[rows] = held[rows].to(chunk.dtype).unsqueeze(1).expand(-1, chunk.shape[1], -1)
        if self.clip:  # the held action is an input: projected onto the spec like every emitted chunk
            _, low, high = self._chunk_space(chunk.shape[-2])
            chunk = torch.clamp(chunk, low, high)
        return chunk

    # -- deployment fast path ------------------------------------------------------------------------
    _fast = None  # the compiled whole call (fastpath.CompiledCall), or None (eager); never a submodule/state_dict entry
    _latent_feed = None  # set only while the compiled graph runs or is traced

    def compile(self, backend: str | None = None, **compile_kwargs) -> "ChunkPolicy":
        """Compile the whole tensor path of a call (in place; returns ``self``); see the module docstring.

        Args:
            backend: ``"jit"`` (``torch.jit.trace`` + ``torch.jit.freeze``) or any ``torch.compile`` backend
                (``"inductor"``, ``"aot_eager"``, ...). ``None`` (default) picks ``"jit"`` for a policy on the CPU
                -- seconds to build, and faster than inductor there (``docs/benchmarks.md``) -- and ``"inductor"``
                on an accelerator. The graph is built lazily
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
        object.__setattr__(self, "_fast", CompiledCall(backend, compile_kwargs))
        return self

    def eager(self) -> "ChunkPolicy":
        """Drop the compiled graph (back to eager); returns ``self``."""
        object.__setattr__(self, "_fast", None)
        return self


def _like(t: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``t`` reshaped to ``ref``'s shape, without a reshape op when it already has it."""
    return t if t.shape == ref.shape else t.reshape(ref.shape)

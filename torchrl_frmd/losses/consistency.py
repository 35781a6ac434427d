"""Consistency distillation of an MPD teacher into the one-step student (Algorithm 1 of FRMD), a TorchRL
``LossModule``, with its grid and distance."""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from torch import nn
from torchrl.objectives import LossModule

from torchrl_frmd import edm
from torchrl_frmd.actor import FRMDActor
from torchrl_frmd.losses.windows import WindowKeys
from torchrl_frmd.networks import ConsistencyModel
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ChunkPolicy
from torchrl_frmd.screen import POLICY_KEYS, read_windows
from torchrl_frmd.teacher import MPDTeacher


def check_same_deployment(student: FRMDActor | None, teacher: MPDTeacher) -> None:
    """Refuse a student policy whose control period or normaliser differs from the teacher's (same demo data)."""
    if student is None:
        return
    ours, theirs = student.normalizer.state_dict(), teacher.normalizer.state_dict()
    differ = [k for k in theirs if k not in ours or ours[k].shape != theirs[k].shape
              or not torch.allclose(ours[k].double(), theirs[k].double())]
    differ += ["dt"] if abs(student.dt - teacher.dt) > 1e-9 else []
    if differ:
        raise ValueError(f"the student FRMDActor and the MPDTeacher must share the demo data's normaliser and dt; "
                         f"they differ in {differ}")


def consistency_grid(num_scales: int, sigma_min: float, sigma_max: float, *, schedule: str = "karras",
                     rho: float = 7.0) -> torch.Tensor:
    """The CD discretisation t_1 < … < t_N on [σ_min, σ_max], **ascending** (FRMD's Algorithm 1 indexing).

    Built from :func:`torchrl_frmd.edm.karras_schedule` / :func:`~torchrl_frmd.edm.exponential_schedule`
    (which run σ_max → σ_min and append a final 0); the trailing 0 is dropped and the order reversed.

    Examples:
        >>> g = consistency_grid(40, 0.05, 10.0)
        >>> g.shape, round(float(g[0]), 6), round(float(g[-1]), 6), bool((g[1:] > g[:-1]).all())
        (torch.Size([40]), 0.05, 10.0, True)
    """
    if num_scales < 2:
        raise ValueError(f"num_scales must be >= 2, got {num_scales}")
    if schedule == "karras":
        desc = edm.karras_schedule(num_scales, sigma_min, sigma_max, rho=rho)
    elif schedule == "exponential":
        desc = edm.exponential_schedule(num_scales, sigma_min, sigma_max)
    else:
        raise ValueError(f"schedule must be 'karras' or 'exponential', got {schedule!r}")
    grid = torch.as_tensor(desc, dtype=torch.float64)[:num_scales].flip(0).float()  # (N,) ascending
    grid[0], grid[-1] = sigma_min, sigma_max  # pin the end points (float round-off of the schedule)
    return grid


def pseudo_huber_distance(diff: torch.Tensor, c: float) -> torch.Tensor:
    """iCT's pseudo-Huber metric over the whole sample: √(‖x − y‖² + c²) − c, one value per batch row.

    Examples:
        >>> import torch
        >>> d = pseudo_huber_distance(torch.tensor([[3.0, 4.0], [0.0, 0.0]]), c=1.0)
        >>> [round(v, 4) for v in d.tolist()]
        [4.099, 0.0]
    """
    sq = diff.pow(2).flatten(1).sum(-1)  # (B,)
    return torch.sqrt(sq + c * c) - c


@contextlib.contextmanager
def _eval_mode(module: nn.Module):
    """Run ``module`` in eval mode (no dropout), restoring its previous mode on exit."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


class ConsistencyDistillationLoss(LossModule):
    """Consistency distillation of an MPD teacher into a one-step student (Algorithm 1 of FRMD).

    Per batch of normalised dataset windows (o, τ⁰):

    1. The online level t_{n+k} and the target level t_n per sample, on the ascending grid t_1 = σ_min < … <
       t_N = σ_max (1-based as in the paper; stored 0-based, so ``σ_n = grid[n − 1]``). ``levels="all"``
       (default): the online index j ~ U{2, …, N} and n = max(j − k, 1), so every level above σ_min is trained
       as an online input, and the k − 1 levels next to σ_min take their target at σ_min. ``levels="eq12"``: n ~
       U{1, …, N − k} and j = n + k, Eq. 12 as written, which leaves t_2 … t_k untrained while they serve as
       targets (for n = 2 … k): whatever the student does there is copied upwards through the targets
       (docs/frmd.md §The untrained levels). At n = 1 the target sits at σ_min, where f(x, σ_min) = x exactly,
       so the target is the teacher estimate itself.
    2. τ^{n+k} = τ⁰ + t_{n+k}·ε, ε ~ N(0, I) (drawn here: losses run under DETERMINISTIC exploration).
    3. Teacher estimate τ̂ⁿ (Eq. 10 of FRMD) under ``no_grad`` with the teacher in eval mode:
       ``teacher_steps="one"`` (the paper as written): one solver update from t_{n+k} to t_n;
       ``"k"``: one update per grid interval, t_{n+k} → t_{n+k−1} → … → t_n.
    4. L = λ(t_n, t_{n+k})·d(f_θ(τ^{n+k}, o, t_{n+k}), f_θ⁻(τ̂ⁿ, o, t_n))  (Eq. 12); the online branch keeps
       its graph, the target branch (EMA params θ⁻) runs under ``no_grad``.

    The EMA θ⁻ ← μθ⁻ + (1 − μ)θ (Eq. 13) is **not** done here: build ``SoftUpdate(loss, eps=μ)`` once and
    step it after every optimiser step.

    Args:
        actor_network: the student: an :class:`~torchrl_frmd.actor.FRMDActor` (the policy you deploy; the loss
            trains its consistency model in place) or a bare :class:`~torchrl_frmd.networks.ConsistencyModel`.
            Its σ_min/σ_max span the grid. :meth:`from_teacher` builds it from a deep copy of the teacher.
        teacher_network: the frozen teacher: an :class:`~torchrl_frmd.teacher.MPDTeacher` (its denoiser is used) or
            a denoiser ``(x, sigma, observation, init_pos, init_vel, pixels) -> (x0_hat, params)`` such as
            :class:`~torchrl_frmd.networks.MPDDenoiser`. Its parameters are stored as buffers (no gradient, no EMA).

    Keyword Args:
        num_scales: N, the number of grid points (default 40).
        schedule: ``"karras"`` (ρ = ``rho``) or ``"exponential"``.
        rho: Karras ρ (7).
        skip: k, the skipping interval (2).
        levels: ``"all"`` (every level above σ_min trained online) or ``"eq12"`` (n ~ U{1..N−k}); see step 1.
        solver: teacher ODE update: ``"euler"`` (= DDIM for this VE parameterisation), ``"heun"``, ``"ddim"``,
            or a callable ``solver(denoiser, x, sigma, sigma_next) -> x_next`` (e.g. an exact ODE map in tests).
        teacher_steps: ``"one"`` or ``"k"`` (see step 3).
        metric: d: ``"l2"`` (mean squared error over the chunk) or ``"pseudo_huber"``
            (√(‖·‖² + c²) − c over the whole sample, c = 0.00054·√(H·D)).
        weighting: λ: ``"uniform"`` or ``"ict"`` (1/(t_{n+k} − t_n)).
        share_dropout_rng: give the online and target evaluations the same dropout masks (see ``forward``).
        mask_padding: exclude padded chunk steps (``action_is_pad``) from d. Off by default: the student
            emits the whole chunk at deployment, and padded windows are valid teacher ODE trajectories.
        use_pixels: also read ``"pixels"`` (default: when the student reads images; else when the tensordict has
            them).
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over the batch (``"none"`` keeps its leading batch dims).

    Any leading batch dims ``*B`` are accepted (``[2, 8]`` windows are 16 samples). A missing key (an empty batch
    included) or a NaN/inf input is refused with an error that names the key and the loss.

    :meth:`deployable_actor` returns the :class:`~torchrl_frmd.actor.FRMDActor` that holds the weights this loss
    trains (the online student θ, live) or a snapshot of the EMA target θ⁻ -- the counterpart of TorchRL's
    :meth:`~torchrl.objectives.LossModule.get_stateful_net` for the deployable policy.

    Attributes:
        tensor_keys.observation: normalised observation frames (*B, m, S); default ``"observation"``.
        tensor_keys.pixels: camera frames (*B, m, 3, h, w) uint8; default ``"pixels"``.
        tensor_keys.action_chunk: normalised expert chunk τ⁰ (*B, H, D); default ``"action_chunk"``.
        tensor_keys.action_is_pad: (*B, H) bool; default ``"action_is_pad"``.
        tensor_keys.init_pos: ProDMP y₀ (*B, D); default ``("mp", "init_pos")``.
        tensor_keys.init_vel: ProDMP ẏ₀ (*B, D); default ``("mp", "init_vel")``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> class Toy(nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.lin = nn.Linear(2, 2)
        ...     def forward(self, x, sigma, observation, init_pos, init_vel, pixels=None):
        ...         return self.lin(x) / (1 + sigma), None
        >>> loss = ConsistencyDistillationLoss.from_teacher(Toy(), num_scales=10)
        >>> ema = SoftUpdate(loss, eps=0.95)
        >>> td = TensorDict({"observation": torch.zeros(8, 3, 1), "action_chunk": torch.randn(8, 12, 2),
        ...                  ("mp", "init_pos"): torch.zeros(8, 2), ("mp", "init_vel"): torch.zeros(8, 2)}, [8])
        >>> out = loss(td)
        >>> out["loss_consistency"].shape, out["loss_consistency"].requires_grad, out["sigma_n"].requires_grad
        (torch.Size([]), True, False)
        >>> out["loss_consistency"].backward()
        >>> [n for n, p in loss.named_parameters()]  # only the student is trainable
        ['actor_network_params.denoiser.lin.weight', 'actor_network_params.denoiser.lin.bias']
    """

    @dataclass
    class _AcceptedKeys(WindowKeys):
        """Tensordict keys read by the loss (see the class ``Attributes``)."""

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: nn.Module
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    teacher_network: nn.Module
    teacher_network_params: TensorDictParams
    target_teacher_network_params: TensorDictParams

    out_keys = ["loss_consistency", "sigma_n", "sigma_nk", "cd_weight", "consistency_distance", "target_norm",
                "teacher_step_norm", "student_x0_mse"]

    def __init__(self, actor_network: nn.Module, teacher_network: nn.Module, *, num_scales: int = 40,
                 schedule: str = "karras", rho: float = 7.0, skip: int = 2, levels: str = "all",
                 solver: str | Callable = "euler", teacher_steps: str = "one", metric: str = "l2",
                 weighting: str = "uniform", share_dropout_rng: bool = True, mask_padding: bool = False,
                 use_pixels: bool | None = None, reduction: str = "mean"):
        super().__init__()
        # the deployable policy, if given: kept out of the module tree (its weights are the student's, below)
        self.__dict__["_policy"] = actor_network if isinstance(actor_network, FRMDActor) else None
        actor_network = actor_network.consistency_model if self._policy is not None else actor_network
        if not isinstance(actor_network, ConsistencyModel):
            raise TypeError(f"actor_network (the student) must be an FRMDActor or a ConsistencyModel, got "
                            f"{type(actor_network).__name__}")
        if isinstance(teacher_network, MPDTeacher):
            check_same_deployment(self._policy, teacher_network)
            teacher_network = teacher_network.denoiser
        elif isinstance(teacher_network, (ChunkPolicy, ConsistencyModel)):
            raise TypeError(f"teacher_network must be an MPDTeacher or its denoiser (an MPDDenoiser), got "
                            f"{type(teacher_network).__name__}")
        if not 1 <= skip < num_scales:
            raise ValueError(f"skip k must satisfy 1 <= k < num_scales={num_scales}, got {skip}")
        if levels not in ("all", "eq12"):
            raise ValueError(f"levels must be 'all' or 'eq12', got {levels!r}")
        if teacher_steps not in ("one", "k"):
            raise ValueError(f"teacher_steps must be 'one' or 'k', got {teacher_steps!r}")
        if metric not in ("l2", "pseudo_huber"):
            raise ValueError(f"metric must be 'l2' or 'pseudo_huber', got {metric!r}")
        if weighting not in ("uniform", "ict"):
            raise ValueError(f"weighting must be 'uniform' or 'ict', got {weighting!r}")
        if not callable(solver) and solver not in ("euler", "heun", "ddim"):
            raise ValueError(f"solver must be 'euler', 'heun', 'ddim' or a callable, got {solver!r}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        shared = {id(p) for p in actor_network.parameters()} & {id(p) for p in teacher_network.parameters()}
        if shared:
            raise ValueError("the student and the teacher share parameters: pass a deep copy of the teacher as "
                             "the student (ConsistencyDistillationLoss.from_teacher does this)")
        self.num_scales, self.skip, self.levels = int(num_scales), int(skip), levels
        self.solver, self.teacher_steps = solver, teacher_steps
        self.metric, self.weighting, self.reduction = metric, weighting, reduction
        self.share_dropout_rng, self.mask_padding = share_dropout_rng, mask_padding
        self.use_state = actor_network.uses_state
        self.use_pixels = (True if actor_network.uses_pixels else None) if use_pixels is None else bool(use_pixels)
        self.register_buffer("sigmas", consistency_grid(num_scales, actor_network.sigma_min,
                                                        actor_network.sigma_max, schedule=schedule, rho=rho))
        # Student: online params (trainable) + target params θ⁻ (cloned buffers, moved only by SoftUpdate).
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        # Teacher: frozen. Its params become buffers (docs/data.md §Frozen teacher and target parameters): they
        # follow .to(device) and the state_dict, but are not in parameters() (no optimiser, no gradient) and
        # not EMA'd.
        self.convert_to_functional(teacher_network, "teacher_network", create_target_params=False)
        self.teacher_network_params = TensorDictParams(self.teacher_network_params.data, no_convert=True)
        self.teacher_network.eval()

    @classmethod
    def from_teacher(cls, teacher_network: nn.Module, *, sigma_min: float | None = None,
                     sigma_max: float | None = None, beta: float = 100.0, gamma: float = 0.5,
                     **kwargs) -> "ConsistencyDistillationLoss":
        """Student (and hence target) initialised from a deep copy of the teacher's weights (FRMD §III-D).

        From an :class:`~torchrl_frmd.teacher.MPDTeacher` the student is an :class:`~torchrl_frmd.actor.FRMDActor`
        with the teacher's normaliser, ``dt``, noise range and deployment settings (keys renamed by ``set_keys``,
        ``clip``, ``on_nonfinite``, ``far_observation``, the default interaction type, the deterministic latent and
        ``env_kwargs``), so :meth:`deployable_actor` needs no arguments and behaves as the teacher it replaces;
        from a bare denoiser it is a :class:`~torchrl_frmd.networks.ConsistencyModel`. ``sigma_min``/``sigma_max``
        default to the teacher's range (0.05, 10 for a bare denoiser).
        """
        policy = teacher_network if isinstance(teacher_network, MPDTeacher) else None
        net = policy.denoiser if policy is not None else teacher_network
        sigma_min = (policy.sigma_min if policy is not None else 0.05) if sigma_min is None else sigma_min
        sigma_max = (policy.sigma_max if policy is not None else 10.0) if sigma_max is None else sigma_max
        student = ConsistencyModel(copy.deepcopy(net), sigma_min=sigma_min, sigma_max=sigma_max, beta=beta,
                                   gamma=gamma).train()
        if policy is not None:
            student = FRMDActor(student, policy.normalizer, policy.dt, use_state=policy.use_state,
                                use_pixels=policy.use_pixels, clip=policy.clip, on_nonfinite=policy.on_nonfinite,
                                far_observation=policy.far_observation,
                                default_interaction_type=policy.default_interaction_type)
            student.set_keys(**{name: policy.key(name) for name in POLICY_KEYS})
            student.set_deterministic_latent(policy.deterministic_latent)
            student.env_kwargs = None if policy.env_kwargs is None else dict(policy.env_kwargs)
        return cls(student, net, **kwargs)

    def deployable_actor(self, normalizer: Normalizer | None = None, dt: float | None = None, *,
                         target: bool = False, **actor_kwargs) -> FRMDActor:
        """The :class:`~torchrl_frmd.actor.FRMDActor` holding this loss's student weights, ready to deploy.

        ``target=False`` (default): the online student θ, live -- its parameters *are* ``loss.parameters()`` (the
        ones the optimiser steps), re-bound here after a ``.to(device)`` or ``load_state_dict`` of the loss. Built
        from an ``FRMDActor``, the loss returns that very actor; built from a ``ConsistencyModel``, a new
        ``FRMDActor(student, normalizer, dt, **actor_kwargs)`` around it (``dt`` defaults to the denoiser's ProDMP
        ``dt``; a ``ValueError`` says what is missing). ``target=True``: a detached copy in eval mode holding the
        EMA target θ⁻ (Eq. 13), e.g. for evaluation. The live actor shares the student's train/eval mode: call
        ``.eval()`` to evaluate it without dropout and ``loss.train()`` before training on.

        Examples:
            >>> from torchrl_frmd.networks import MPDDenoiser
            >>> from torchrl_frmd.normalize import Normalizer
            >>> from torchrl_frmd.teacher import MPDTeacher
            >>> teacher = MPDTeacher(MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32), Normalizer.identity(5, 2), 0.1)
            >>> loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10)
            >>> actor = loss.deployable_actor()
            >>> {id(p) for p in actor.parameters()} == {id(p) for p in loss.parameters()}  # what the optimiser steps
            True
            >>> type(loss.deployable_actor(target=True)).__name__
            'FRMDActor'
        """
        net, policy = self.actor_network, self._policy
        if policy is None or normalizer is not None or dt is not None or actor_kwargs:
            normalizer = policy.normalizer if normalizer is None and policy is not None else normalizer
            dt = (policy.dt if policy is not None else getattr(net.denoiser, "dt", None)) if dt is None else dt
            if normalizer is None or dt is None:
                missing = " and ".join(n for n, v in (("normalizer= (the demo dataset's Normalizer)", normalizer),
                                                      ("dt= (the control period)", dt)) if v is None)
                raise ValueError(f"this loss was built from a ConsistencyModel: pass {missing}, or build the loss "
                                 f"from an FRMDActor")
            policy = FRMDActor(net, normalizer, float(dt), **actor_kwargs)
        params = self.actor_network_params
        if target:
            policy = copy.deepcopy(policy).eval().requires_grad_(False)
            TensorDict.from_module(policy.consistency_model).data.update_(self.target_actor_network_params.data)
        else:
            params.to_module(net, preserve_module_state=False)  # permanent: the module holds the loss's parameters
        device = next(iter(params.values(True, True))).device
        return policy.to(device)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator in an offline distillation loss

    @property
    def in_keys(self):
        keys = [self.tensor_keys.action_chunk, self.tensor_keys.init_pos, self.tensor_keys.init_vel]
        if self.use_state:
            keys.append(self.tensor_keys.observation)
        if self.use_pixels:
            keys.append(self.tensor_keys.pixels)
        if self.mask_padding:
            keys.append(self.tensor_keys.action_is_pad)
        return keys

    def train(self, mode: bool = True):
        """Train/eval the student (dropout) with the loss; the teacher always stays in eval mode."""
        super().train(mode)
        self.actor_network.train(mode)
        self.teacher_network.eval()
        return self

    # -- pieces of Algorithm 1 ----------------------------------------------------------------------
    def levels_of(self, b: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``(n, j)`` (B,) each: 1-based target and online grid indices (step 1 of the class docstring)."""
        if self.levels == "eq12":
            n = torch.randint(1, self.num_scales - self.skip + 1, (b,), device=device)  # n ~ U{1..N-k}
            return n, n + self.skip
        j = torch.randint(2, self.num_scales + 1, (b,), device=device)  # j ~ U{2..N}
        return (j - self.skip).clamp_min(1), j

    def teacher_estimate(self, x_nk: torch.Tensor, n: torch.Tensor, cond: tuple,
                         j: torch.Tensor | None = None) -> torch.Tensor:
        """τ̂ⁿ from τ^{n+k} (Eq. 10 of FRMD); ``n`` and the online index ``j`` (default n + k) are 1-based grid
        indices (B,). No gradient."""
        obs, pixels, init_pos, init_vel = cond
        j = n + self.skip if j is None else j

        def denoiser(x, sigma):  # the edm.py convention: (B, H, D), (B, 1, 1) -> x0_hat (B, H, D)
            return self.teacher_network(x, sigma, obs, init_pos, init_vel, pixels=pixels)[0]

        def step(x, i_from, i_to):  # one update between 0-based grid indices (B,) -> (B,)
            s_from = self.sigmas[i_from].view(-1, 1, 1).to(x.dtype)  # (B, 1, 1)
            s_to = self.sigmas[i_to].view(-1, 1, 1).to(x.dtype)  # (B, 1, 1)
            if callable(self.solver):
                return self.solver(denoiser, x, s_from, s_to)
            return edm.ode_step(denoiser, x, s_from, s_to, solver=self.solver)

        i_n = n - 1  # 0-based index of t_n
        with torch.no_grad(), _eval_mode(self.teacher_network), \
                self.teacher_network_params.to_module(self.teacher_network, preserve_module_state=False):
            # preserve_module_state=False: writing buffers into a module that holds Parameters would otherwise
            # turn them into Parameter(requires_grad=True) (docs/data.md §Frozen teacher and target parameters).
            i_j = j - 1  # 0-based index of t_{n+k}
            if self.teacher_steps == "one":
                return step(x_nk, i_j, i_n)
            x, i = x_nk, i_j
            for _ in range(self.skip):  # one update per interval; a sample already at t_n stays there
                i_next = torch.maximum(i - 1, i_n)
                x = torch.where((i > i_n).view(-1, 1, 1), step(x, i, i_next), x)
                i = i_next
            return x

    def distance(self, online: torch.Tensor, target: torch.Tensor, pad: torch.Tensor | None = None):
        """d(online, target) per sample (B,): mean squared error or whole-sample pseudo-Huber."""
        diff = online - target  # (B, H, D)
        if pad is not None:
            valid = (~pad.bool()).unsqueeze(-1).to(diff.dtype)  # (B, H, 1)
            diff = diff * valid
            count = (valid.sum((1, 2)) * diff.shape[-1]).clamp_min(1)  # (B,)
        else:
            count = diff[0].numel()
        if self.metric == "l2":
            return diff.pow(2).sum((1, 2)) / count
        c = 0.00054 * (diff[0].numel() ** 0.5)
        return pseudo_huber_distance(diff, c)

    def weight(self, sigma_n: torch.Tensor, sigma_nk: torch.Tensor) -> torch.Tensor:
        """λ (B,): 1 (uniform) or iCT's 1/(t_{n+k} − t_n)."""
        if self.weighting == "uniform":
            return torch.ones_like(sigma_n)
        return 1.0 / (sigma_nk - sigma_n)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One Monte-Carlo estimate of L_CD (Eq. 12 of FRMD) on a batch of dataset windows (any leading dims)."""
        batch = tensordict.batch_size
        tensordict, v = read_windows(self, tensordict, observation=self.use_state, pixels=self.use_pixels,
                                     action_is_pad=self.mask_padding)  # flattened to (B,)
        x0, obs, pixels = v["action_chunk"], v.get("observation"), v.get("pixels")  # x0: (B, H, D)
        init_pos, init_vel = v["init_pos"], v["init_vel"]  # (B, D) each
        b, device = x0.shape[0], x0.device
        cond = (obs, pixels, init_pos, init_vel)
        n, j = self.levels_of(b, device)  # (B,) each: target and online grid indices (1-based)
        sigma_n = self.sigmas[n - 1].to(x0.dtype)  # (B,) t_n
        sigma_nk = self.sigmas[j - 1].to(x0.dtype)  # (B,) t_{n+k}
        x_nk = x0 + sigma_nk.view(b, 1, 1) * torch.randn_like(x0)  # (B, H, D) τ^{n+k}
        x_n = self.teacher_estimate(x_nk, n, cond, j)  # (B, H, D) τ̂ⁿ, no graph

        # Dropout-mask sharing: the online call runs inside fork_rng, which restores the RNG state on exit,
        # so the target call below replays the same random stream and draws the *same* dropout masks.
        # Different masks would put mask noise into the consistency target (a gap that does not vanish at
        # convergence); this is what openai/consistency_models does (docs/frmd.md §Dropout masks).
        rng_devices = [device] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=rng_devices, enabled=self.share_dropout_rng):
            with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                online, _ = self.actor_network(x_nk, sigma_nk.view(b, 1, 1), obs, init_pos, init_vel,
                                               pixels=pixels)  # (B, H, D), keeps its graph
        with torch.no_grad(), self.target_actor_network_params.to_module(self.actor_network,
                                                                          preserve_module_state=False):
            target, _ = self.actor_network(x_n, sigma_n.view(b, 1, 1), obs, init_pos, init_vel,
                                           pixels=pixels)  # (B, H, D), θ⁻, no graph

        pad = v.get("action_is_pad") if self.mask_padding else None  # (B, H)
        dist = self.distance(online, target, pad)  # (B,)
        weight = self.weight(sigma_n, sigma_nk)  # (B,)
        loss = self._reduce_loss(weight * dist, tensordict, reduction=self.reduction)
        if self.reduction == "none":
            loss = loss.reshape(batch)  # (*B,)
        with torch.no_grad():
            out = {
                "loss_consistency": loss,
                "sigma_n": sigma_n.mean(),
                "sigma_nk": sigma_nk.mean(),
                "cd_weight": weight.mean(),
                "consistency_distance": dist.detach().mean(),
                "target_norm": target.flatten(1).norm(dim=-1).mean(),
                "teacher_step_norm": (x_n - x_nk).flatten(1).norm(dim=-1).mean(),
                "student_x0_mse": (online.detach() - x0).pow(2).mean(),
            }
        return TensorDict(out, batch_size=[])

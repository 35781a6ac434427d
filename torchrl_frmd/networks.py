"""The MPD denoiser: noisy action chunk + observations + initial conditions -> ProDMP trajectory.

MPD (Scheikl et al. 2024) preconditions its denoiser with ``c_skip = 0, c_out = 1`` (FRMD Eq. 6,
``docs/prodmp.md`` §Preconditioning and loss), so the denoised chunk *is* a ProDMP trajectory::

    D(x; sigma) = ProDMP( E(c_in * x, c_noise, obs, y0, dy0), y0, dy0 ),   c_in = 1/sqrt(sigma^2 + sigma_d^2),
                                                                          c_noise = ln(sigma) / 4

and always meets the initial conditions ``(y0, dy0)``. The network ``E`` (tokens: ``docs/prodmp.md`` §Denoiser tokens):

    x (B, H, D) --c_in, Linear(D, d)----------------------------> action tokens (B, H, d) + pos. emb.
    c_noise (B,) --sinusoidal(d), Linear(d, 4d), Mish, Linear--> sigma token    (B, 1, d) \
    [y0, dy0 * init_vel_scale] (B, 2D) --Linear(2D, d)---------> init token     (B, 1, d)  } memory + pos. emb.
    ObservationEncoder(obs, pixels) (B, m, E) --Linear(E, d)---> obs tokens     (B, m, d) /  -> MLP(d, 4d, d)
    backbone: 6 x TransformerDecoderLayer(causal self-attention over actions, cross-attention to memory)
    last action token -> LayerNorm -> Linear(d, D(N+1), bias=False) -> params (B, D, N+1) -> ProDMPDecoder

The init token is an addition to MPD, whose env appends the last action and its velocity to the
observation instead: with a relative goal the network outputs ``g = target - y0`` and so must see ``y0``
(``docs/calibration.md`` §Trap 5). ``dy0`` is a finite difference that reaches ~160 in normalised units per second at
``dt = 0.0125``; it enters as ``dy0 * dt`` (the last per-step change), which is O(0.01-1).

Backbones. ``"transformer"`` is MPD's (6 layers, 4 heads, 256 wide, attention dropout 0.3 -- FRMD Table II):
the causal decoder above, read out at the last action token. ``"transformer_light"`` (Transformer*: 4 layers,
128 wide) is the same at Table II's small size, and ``"mlp"`` flattens all tokens into an MLP. ``"encoder"``
mixes the same tokens differently: one stack of full self-attention over ``[memory, actions]`` (every token
sees every other; no cross-attention, no causal mask), read out at the sigma token, which has then attended to
the whole noisy chunk and every condition. ``"encoder_pool"`` reads out the mean of all tokens instead. At the
cpu-small budget the encoder learns several times faster than MPD's decoder (``docs/teacher.md``), so it is
that preset's default; MPD's decoder stays the ``paper`` preset's. All backbones share the tokens, the head
and the decoder; only the mixing of tokens differs.

Dimensions: B batch, H horizon (12), D action DoF, N basis functions, m observation frames, d width.
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Sequence

import torch
from torch import nn

from torchrl_frmd import edm
from torchrl_frmd.encoders import ObservationEncoder
from torchrl_frmd.prodmp import ProDMPDecoder

__all__ = ["MPDDenoiser", "ConsistencyModel", "SigmaEmbedding", "BACKBONE_PRESETS", "as_batch_sigma",
           "conditioned_denoiser"]

#: default (n_layers, d_model, n_heads) per backbone; explicit arguments override them.
BACKBONE_PRESETS = {
    "transformer": dict(n_layers=6, d_model=256, n_heads=4),
    "transformer_light": dict(n_layers=4, d_model=128, n_heads=4),
    "mlp": dict(n_layers=3, d_model=256, n_heads=4),  # n_layers = hidden layers of the MLP
    "encoder": dict(n_layers=4, d_model=128, n_heads=4),
    "encoder_pool": dict(n_layers=4, d_model=128, n_heads=4),
}
_BACKBONE_ALIASES = {"light": "transformer_light"}


def as_batch_sigma(sigma: torch.Tensor | float, batch: int, like: torch.Tensor) -> torch.Tensor:
    """Any accepted noise level -> shape (B,): a scalar, (B,), (B, 1) or (B, 1, 1).

    Shape (B, 1, 1) is the one that broadcasts against (B, H, D); a (B,) sigma must never touch a
    (B, H, D) tensor directly (``docs/prodmp.md`` §Sigma shape). Everything inside the denoiser works on (B,).

    Examples:
        >>> import torch
        >>> x = torch.zeros(5, 12, 3)
        >>> as_batch_sigma(2.0, 5, x).shape, as_batch_sigma(torch.ones(5, 1, 1), 5, x).shape
        (torch.Size([5]), torch.Size([5]))
    """
    s = torch.as_tensor(sigma, device=like.device, dtype=like.dtype)
    if s.numel() == 1:
        return s.reshape(1).expand(batch)
    s = s.reshape(-1) if s.ndim > 1 and all(n == 1 for n in s.shape[1:]) else s
    if s.ndim != 1 or s.shape[0] != batch:
        raise ValueError(f"sigma must be a scalar or have shape (B,), (B, 1) or (B, 1, 1) with B={batch}, "
                         f"got {tuple(torch.as_tensor(sigma).shape)}")
    return s


class SigmaEmbedding(nn.Module):
    """Noise-level token: sinusoidal features of ``c_noise`` then Linear(d, 4d), Mish, Linear(4d, d).

    Frequencies ``exp(-ln(1e4) * k / (d/2 - 1))``, k = 0..d/2-1, features ``[sin, cos]`` (MPD / Diffusion
    Policy's ``SinusoidalPosEmb``).

    Examples:
        >>> import torch
        >>> SigmaEmbedding(16)(torch.randn(3)).shape
        torch.Size([3, 16])
    """

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"SigmaEmbedding needs an even dim >= 4, got {dim}")
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(1e4) * torch.arange(half) / (half - 1)), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, c_noise: torch.Tensor) -> torch.Tensor:
        angles = c_noise[:, None] * self.freqs.to(c_noise.dtype)  # (B, d/2)
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))  # (B, d)


class _CausalTransformer(nn.Module):
    """Action tokens attend causally to themselves and fully to the memory; returns the last token."""

    def __init__(self, d_model: int, n_heads: int, n_layers: int, dropout: float, horizon: int, n_memory: int):
        super().__init__()
        self.memory_mlp = nn.Sequential(nn.Linear(d_model, 4 * d_model), nn.Mish(), nn.Linear(4 * d_model, d_model))
        layer = nn.TransformerDecoderLayer(d_model, n_heads, dim_feedforward=4 * d_model, dropout=dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.layers = nn.TransformerDecoder(layer, n_layers)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(horizon), persistent=False)

    def forward(self, actions: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        memory = self.memory_mlp(memory)  # (B, M, d), MPD's "encoder" with n_cond_layers = 0
        mask = self.causal_mask.to(actions.dtype)
        out = self.layers(actions, memory, tgt_mask=mask, tgt_is_causal=True)  # (B, H, d)
        return out[:, -1]  # (B, d): only the last token has seen the whole noisy chunk


class _FullAttentionEncoder(nn.Module):
    """All tokens ``[memory, actions]`` attend to all; returns the sigma token (memory token 0) or the mean."""

    def __init__(self, d_model: int, n_heads: int, n_layers: int, dropout: float, horizon: int, n_memory: int,
                 readout: str = "sigma"):
        super().__init__()
        if readout not in ("sigma", "mean"):
            raise ValueError(f"readout must be 'sigma' or 'mean', got {readout!r}")
        self.readout = readout
        self.memory_mlp = nn.Sequential(nn.Linear(d_model, 4 * d_model), nn.Mish(), nn.Linear(4 * d_model, d_model))
        layer = nn.TransformerEncoderLayer(d_model, n_heads, dim_feedforward=4 * d_model, dropout=dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.layers = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)

    def forward(self, actions: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        tokens = torch.cat([self.memory_mlp(memory), actions], dim=1)  # (B, M + H, d)
        out = self.layers(tokens)
        return out[:, 0] if self.readout == "sigma" else out.mean(dim=1)  # (B, d)


class _MLPMixer(nn.Module):
    """FRMD Table II's MLP backbone: all tokens flattened, then an MLP."""

    def __init__(self, d_model: int, n_layers: int, dropout: float, horizon: int, n_memory: int):
        super().__init__()
        layers, width = [], (horizon + n_memory) * d_model
        for i in range(n_layers):
            layers += [nn.Linear(width if i == 0 else d_model * 4, d_model * 4), nn.Mish(), nn.Dropout(dropout)]
        layers += [nn.Linear(d_model * 4 if n_layers else width, d_model)]
        self.net = nn.Sequential(*layers)

    def forward(self, actions: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([memory, actions], dim=1).flatten(1))  # (B, d)


class MPDDenoiser(nn.Module):
    """MPD's ProDMP denoiser ``D(x, sigma | obs, y0, dy0)`` (module docstring; FRMD Eq. 6).

    Args:
        obs_dim: state size S, or ``None`` for image-only observations.
        action_dim: D.

    Keyword Args:
        horizon: H, chunk length. Defaults to 12.
        obs_frames: m, observation frames. Defaults to 3.
        dt: control period (ProDMP time axis and the ``dy0`` scale). Required.
        backbone: ``"transformer"`` (MPD's causal decoder) | ``"transformer_light"`` (alias ``"light"``) |
            ``"mlp"`` | ``"encoder"`` (full attention, sigma-token read-out) | ``"encoder_pool"`` (mean read-out).
        n_layers, d_model, n_heads: backbone size; ``None`` takes :data:`BACKBONE_PRESETS` of the backbone
            (transformer: 6, 256, 4 -- the paper's).
        dropout_attn: dropout inside the transformer layers (MPD/FRMD: 0.3); the MLP's dropout.
        dropout_emb: dropout on the token embeddings (MPD: 0).
        num_basis: N. Defaults to 12 (an exact fit of 12 samples; fewer basis functions miss expert kinks).
        alpha, alpha_phase, basis_bandwidth_factor, relative_goal: ProDMP constants (MPD's agent preset).
        auto_scale_basis: scale each basis column by ``1/max Phi`` so unit-size outputs make unit-size
            motions. Defaults to True: without it the head must emit weights in the hundreds (max Phi_w is
            ~1e-3) and its loss levels off much higher (``docs/calibration.md`` §Trap 3); MPD's default is False.
        image_shape: ``(3, h, w)`` to read pixels (ResNet18GN per camera), else ``None``.
        num_cameras, image_feature_dim: image encoder options (one ResNet per camera, 128-d each).
        encoder_kwargs: extra :class:`~torchrl_frmd.encoders.ObservationEncoder` arguments (e.g.
            ``state_mlp=True``, ``base_width=...``).
        sigma_data: EDM's sigma_d in ``c_in``. Defaults to 0.5.
        init_vel_scale: factor on ``dy0`` in the init token; ``None`` means ``dt``.
        init_token: show the network the initial conditions (the init token). ``False`` feeds the token zeros:
            the network then cannot see the previous action, and only the decoder's boundary terms (Eq. 1) tie
            the chunk to it, so the observation alone must decide where the chunk goes. A network that sees
            ``y0`` can learn to continue the previous action instead of reading the observation (copying; on
            bin-picking the cpu-long teacher does, ``docs/teacher.md`` §Copying the previous action). Needs an
            absolute goal (``relative_goal=False``): a relative goal is an offset from ``y0``, which the network
            would have to see (``docs/calibration.md`` §Trap 5).

    Returns (forward):
        ``(traj, params)``: the denoised chunk (B, H, D) and its ProDMP parameters (B, D, N+1).

    Examples:
        >>> import torch
        >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
        >>> x, obs = torch.randn(4, 12, 2), torch.randn(4, 3, 5)
        >>> y0, dy0 = torch.randn(4, 2), torch.randn(4, 2)
        >>> traj, params = net(x, torch.full((4,), 1.3), obs, y0, dy0)
        >>> traj.shape, params.shape
        (torch.Size([4, 12, 2]), torch.Size([4, 2, 13]))
        >>> p0, _ = net.decoder.decode_at(torch.zeros(1), params, y0, dy0)  # always meets y(0) = y0
        >>> torch.allclose(p0[:, 0], y0, atol=1e-5)
        True
        >>> net2 = MPDDenoiser.from_config(net.config)
        >>> _ = net2.load_state_dict(net.state_dict())
    """

    def __init__(self, obs_dim: int | None, action_dim: int, *, horizon: int = 12, obs_frames: int = 3,
                 dt: float, backbone: str = "transformer", n_layers: int | None = None,
                 d_model: int | None = None, n_heads: int | None = None, dropout_attn: float = 0.3,
                 dropout_emb: float = 0.0, num_basis: int = 12, alpha: float = 25.0, alpha_phase: float = 2.0,
                 basis_bandwidth_factor: float = 3.0, relative_goal: bool = True, auto_scale_basis: bool = True,
                 image_shape: Sequence[int] | None = None, num_cameras: int = 1, image_feature_dim: int = 128,
                 encoder_kwargs: dict | None = None, sigma_data: float = 0.5, init_vel_scale: float | None = None,
                 init_token: bool = True):
        super().__init__()
        if not init_token and relative_goal:
            raise ValueError("init_token=False needs relative_goal=False: a relative goal is an offset from y0, "
                             "which the network must then see (docs/calibration.md, Trap 5)")
        backbone = _BACKBONE_ALIASES.get(backbone, backbone)
        if backbone not in BACKBONE_PRESETS:
            raise ValueError(f"backbone must be one of {sorted(BACKBONE_PRESETS)}, got {backbone!r}")
        preset = BACKBONE_PRESETS[backbone]
        n_layers = preset["n_layers"] if n_layers is None else int(n_layers)
        d_model = preset["d_model"] if d_model is None else int(d_model)
        n_heads = preset["n_heads"] if n_heads is None else int(n_heads)
        if backbone != "mlp" and d_model % n_heads:
            raise ValueError(f"d_model={d_model} must be divisible by n_heads={n_heads}")
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        image_shape = None if image_shape is None else tuple(int(s) for s in image_shape)
        self._config = dict(
            obs_dim=obs_dim, action_dim=int(action_dim), horizon=int(horizon), obs_frames=int(obs_frames),
            dt=float(dt), backbone=backbone, n_layers=n_layers, d_model=d_model, n_heads=n_heads,
            dropout_attn=float(dropout_attn), dropout_emb=float(dropout_emb), num_basis=int(num_basis),
            alpha=float(alpha), alpha_phase=float(alpha_phase), basis_bandwidth_factor=float(basis_bandwidth_factor),
            relative_goal=bool(relative_goal), auto_scale_basis=bool(auto_scale_basis),
            image_shape=None if image_shape is None else list(image_shape), num_cameras=int(num_cameras),
            image_feature_dim=int(image_feature_dim), encoder_kwargs=dict(encoder_kwargs or {}),
            sigma_data=float(sigma_data), init_vel_scale=init_vel_scale, init_token=bool(init_token))
        self.init_token = bool(init_token)
        self.obs_dim, self.action_dim = obs_dim, int(action_dim)
        self.horizon, self.obs_frames = int(horizon), int(obs_frames)
        self.image_shape, self.sigma_data, self.dt = image_shape, float(sigma_data), float(dt)
        self.init_vel_scale = float(dt if init_vel_scale is None else init_vel_scale)
        d, D, H, m = d_model, self.action_dim, self.horizon, self.obs_frames

        # -- observation encoder (its own optimiser group; not re-initialised) ----------------------
        self.encoder = ObservationEncoder(obs_dim, image_shape, None, num_cameras=num_cameras,
                                          image_feature_dim=image_feature_dim, **(encoder_kwargs or {}))
        # -- tokens --------------------------------------------------------------------------------
        self.action_emb = nn.Linear(D, d)
        self.sigma_emb = SigmaEmbedding(d)
        self.init_emb = nn.Linear(2 * D, d)
        self.obs_emb = nn.Linear(self.encoder.out_dim, d)
        n_memory = 2 + m
        self.action_pos = nn.Parameter(torch.zeros(1, H, d))
        self.memory_pos = nn.Parameter(torch.zeros(1, n_memory, d))
        self.drop = nn.Dropout(dropout_emb)
        # -- backbone ------------------------------------------------------------------------------
        if backbone == "mlp":
            self.backbone = _MLPMixer(d, n_layers, dropout_attn, H, n_memory)
        elif backbone.startswith("encoder"):
            self.backbone = _FullAttentionEncoder(d, n_heads, n_layers, dropout_attn, H, n_memory,
                                                  readout="mean" if backbone == "encoder_pool" else "sigma")
        else:
            self.backbone = _CausalTransformer(d, n_heads, n_layers, dropout_attn, H, n_memory)
        # -- head + decoder (shared by all backbones) ---------------------------------------------
        self.head_norm = nn.LayerNorm(d)
        self.decoder = ProDMPDecoder(D, num_basis, dt=dt, traj_steps=H, alpha=alpha, alpha_phase=alpha_phase,
                                     basis_bandwidth_factor=basis_bandwidth_factor, relative_goal=relative_goal,
                                     auto_scale_basis=auto_scale_basis)
        self.head = nn.Linear(d, self.decoder.num_params, bias=False)
        self._init_weights()

    # -- construction helpers -------------------------------------------------------------------------
    def _init_weights(self) -> None:
        """MPD/minGPT init: Linear and attention in-projections N(0, 0.02), zero biases, LayerNorm (1, 0),
        position embeddings N(0, 0.02). The observation encoder keeps PyTorch's default init."""
        for name, mod in self.named_modules():
            if name.startswith("encoder"):
                continue
            if isinstance(mod, nn.Linear):
                nn.init.normal_(mod.weight, 0.0, 0.02)
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)
            elif isinstance(mod, nn.MultiheadAttention):
                nn.init.normal_(mod.in_proj_weight, 0.0, 0.02)
                nn.init.zeros_(mod.in_proj_bias)
            elif isinstance(mod, nn.LayerNorm):
                nn.init.ones_(mod.weight)
                nn.init.zeros_(mod.bias)
        nn.init.normal_(self.action_pos, 0.0, 0.02)
        nn.init.normal_(self.memory_pos, 0.0, 0.02)

    @property
    def config(self) -> dict[str, Any]:
        """Constructor arguments (plain Python types) to rebuild the model: ``MPDDenoiser.from_config(cfg)``."""
        cfg = dict(self._config)
        cfg["encoder_kwargs"] = dict(cfg["encoder_kwargs"])
        return cfg

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "MPDDenoiser":
        cfg = dict(config)
        unknown = set(cfg) - (set(inspect.signature(cls.__init__).parameters) - {"self"})
        if unknown:
            raise ValueError(f"unknown MPDDenoiser config entries: {sorted(unknown)}")
        return cls(cfg.pop("obs_dim"), cfg.pop("action_dim"), **cfg)

    @property
    def uses_state(self) -> bool:
        return self.obs_dim is not None

    @property
    def uses_pixels(self) -> bool:
        return self.image_shape is not None

    @property
    def num_basis(self) -> int:
        return self.decoder.num_basis

    def optim_groups(self, weight_decay: float = 1e-3, encoder_weight_decay: float | None = 1e-6) -> list[dict]:
        """AdamW parameter groups as MPD (``CausalTransformer.get_optim_groups``; ``docs/prodmp.md`` §Optimiser
        groups).

        Weight decay on Linear / attention / conv weights; none on biases, norms and position embeddings;
        the observation encoder in its own group with ``encoder_weight_decay`` (``None``: same rule as the
        rest). Every parameter lands in exactly one group.

        Examples:
            >>> net = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
            >>> groups = net.optim_groups(1e-3)
            >>> sum(len(g["params"]) for g in groups) == len(list(net.parameters()))
            True
        """
        decay, no_decay, enc_decay, enc_no_decay = [], [], [], []
        for mod_name, mod in self.named_modules():
            for p_name, p in mod.named_parameters(recurse=False):
                is_weight = p_name.endswith("weight") and isinstance(
                    mod, (nn.Linear, nn.MultiheadAttention, nn.Conv2d))
                in_encoder = mod_name.startswith("encoder")
                if in_encoder and encoder_weight_decay is not None:
                    (enc_decay if is_weight else enc_no_decay).append(p)
                else:
                    (decay if is_weight else no_decay).append(p)
        groups = [dict(params=decay, weight_decay=weight_decay), dict(params=no_decay, weight_decay=0.0)]
        if enc_decay or enc_no_decay:
            groups += [dict(params=enc_decay, weight_decay=encoder_weight_decay),
                       dict(params=enc_no_decay, weight_decay=0.0)]
        return [g for g in groups if g["params"]]

    # -- forward: encode (once per observation) -> params_from_features (per noise level) -> decoder -----
    def encode(self, observation: torch.Tensor | None, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """Per-frame observation features (B, m, E) from the normalised ``observation`` (B, m, S) and/or raw
        ``pixels``. They do not depend on the noise level, so a sampler computes them once per chunk."""
        feats = self.encoder(observation, pixels)  # (B, m, E)
        if feats.shape[1] != self.obs_frames:
            raise ValueError(f"expected {self.obs_frames} observation frames, got {tuple(feats.shape[:2])}")
        return feats

    def params_from_features(self, x: torch.Tensor, sigma: torch.Tensor | float, features: torch.Tensor,
                             init_pos: torch.Tensor, init_vel: torch.Tensor) -> torch.Tensor:
        """ProDMP parameters (B, D, N+1) of the denoised chunk: the tokens, the backbone and the head.

        ``x`` (B, H, D) is the noisy chunk at ``sigma``, ``features`` (B, m, E) comes from :meth:`encode`, and
        ``init_pos``/``init_vel`` (B, D) are the normalised initial conditions. ``decoder(params, init_pos,
        init_vel)`` is the denoised chunk (:meth:`forward`).
        """
        b = x.shape[0]
        if x.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(f"x must be (B, {self.horizon}, {self.action_dim}), got {tuple(x.shape)}")
        if init_pos.shape != (b, self.action_dim) or init_vel.shape != (b, self.action_dim):
            raise ValueError(f"init_pos/init_vel must be ({b}, {self.action_dim}), got {tuple(init_pos.shape)} "
                             f"and {tuple(init_vel.shape)}")
        if features.shape[:2] != (b, self.obs_frames):
            raise ValueError(f"expected {self.obs_frames} observation frames for batch {b}, "
                             f"got {tuple(features.shape[:2])}")
        sigma = as_batch_sigma(sigma, b, x)  # (B,)
        _, _, c_in, c_noise = edm.trajectory_scalings(sigma, self.sigma_data)  # each (B,)
        init = torch.cat([init_pos, init_vel * self.init_vel_scale], dim=-1)  # (B, 2D)
        if not self.init_token:  # the slot stays (one layout for every variant); its input carries nothing
            init = torch.zeros_like(init)
        memory = torch.cat([self.sigma_emb(c_noise.reshape(b))[:, None], self.init_emb(init)[:, None],
                            self.obs_emb(features)], dim=1)  # (B, 2 + m, d)
        memory = self.drop(memory + self.memory_pos)
        actions = self.drop(self.action_emb(c_in.reshape(b, 1, 1) * x) + self.action_pos)  # (B, H, d)
        h = self.head_norm(self.backbone(actions, memory))  # (B, d)
        return self.head(h).reshape(b, self.action_dim, self.num_basis + 1)  # (B, D, N+1)

    def forward(self, x: torch.Tensor, sigma: torch.Tensor | float, observation: torch.Tensor | None,
                init_pos: torch.Tensor, init_vel: torch.Tensor, pixels: torch.Tensor | None = None):
        """Denoise ``x`` (B, H, D) at noise level ``sigma`` -> ``(traj (B, H, D), params (B, D, N+1))``.

        All inputs are in normalised space: ``observation`` (B, m, S), ``init_pos``/``init_vel`` (B, D);
        ``pixels`` (B, m, [C,] 3, h, w) uint8 raw. The same as :meth:`encode`, :meth:`params_from_features`
        and ``decoder`` in turn (the three parts :mod:`torchrl_frmd.modules` wraps as TensorDictModules).
        """
        params = self.params_from_features(x, sigma, self.encode(observation, pixels), init_pos, init_vel)
        return self.decoder(params, init_pos, init_vel), params  # (B, H, D), (B, D, N+1)


def conditioned_denoiser(net: nn.Module, observation: torch.Tensor | None, pixels: torch.Tensor | None,
                         init_pos: torch.Tensor, init_vel: torch.Tensor):
    """``(x, sigma) -> (traj, params)`` with the observation and initial conditions bound, for a sampler's loop.

    For an :class:`MPDDenoiser` the observation is encoded once here (:meth:`MPDDenoiser.encode`; it does not
    depend on sigma) and each call runs only ``params_from_features`` and the decoder; any other module with the
    denoiser call ``net(x, sigma, observation, init_pos, init_vel, pixels)`` is called whole.
    """
    if not hasattr(net, "params_from_features"):
        return lambda x, sigma: net(x, sigma, observation, init_pos, init_vel, pixels)
    features = net.encode(observation, pixels)  # (B, m, E)

    def denoise(x: torch.Tensor, sigma) -> tuple[torch.Tensor, torch.Tensor]:
        params = net.params_from_features(x, sigma, features, init_pos, init_vel)  # (B, D, N+1)
        return net.decoder(params, init_pos, init_vel), params  # (B, H, D)

    return denoise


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
        config = dict(config)
        if "denoiser" not in config:
            raise ValueError("config has no 'denoiser' entry (the MPDDenoiser config)")
        return cls(MPDDenoiser.from_config(config.pop("denoiser")), **config)

    @property
    def uses_state(self) -> bool:
        """Whether the denoiser reads ``"observation"`` (``True`` for denoisers that do not say)."""
        return bool(getattr(self.denoiser, "uses_state", True))

    @property
    def uses_pixels(self) -> bool:
        """Whether the denoiser reads ``"pixels"`` (``False`` for denoisers that do not say)."""
        return bool(getattr(self.denoiser, "uses_pixels", False))

    def optim_groups(self, weight_decay: float = 1e-3, **kwargs) -> list[dict]:
        """The denoiser's AdamW groups (MPD's decay / no-decay split) when it defines them."""
        if hasattr(self.denoiser, "optim_groups"):
            return self.denoiser.optim_groups(weight_decay, **kwargs)
        return [{"params": [p for p in self.parameters() if p.requires_grad], "weight_decay": weight_decay}]

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config.items() if k != "denoiser")

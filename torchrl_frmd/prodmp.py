"""ProDMP decoder: ProDMP parameters + initial position/velocity -> smooth action chunk.

Probabilistic Dynamic Movement Primitives (Li et al., 2023) write the solution of a critically damped DMP

    y'' = alpha * (beta * (g - y) - y') + f(s),   beta = alpha / 4,   f(s) = x(s) * sum_i phi_i(x(s)) w_i     (1)

in closed form (FRMD Eq. 1-2): ``y = c1*y1 + c2*y2 + Phi^T [w; g]``, where ``y1, y2`` solve the homogeneous
ODE and ``c1, c2`` are fixed by the initial conditions. With the initial time at 0 (MPD's convention; see
``docs/prodmp.md`` §Closed form at initial time 0), ``s = t / tau`` and ``e = exp(-alpha*s/2)``:

    y(t)   = y0 + s*e*tau*dy0 + (1 - (1 + alpha*s/2)*e) * g~ + Phi_w(s)^T w~                              (2)
    dy(t)  = (1 - alpha*s/2)*e*dy0 + (alpha^2*s/(4*tau))*e * g~ + Phi'_w(s)^T w~ / tau                     (3)

with ``g~ = goal_scale*g`` (an offset from ``y0`` when ``relative_goal``), ``w~`` the scaled weights and

    Phi_w(s)  = e * int_0^s (s - u) e^{alpha*u/2} x(u) phi(u) du,                                          (4)
    Phi'_w(s) = -alpha/2 * Phi_w(s) + e * int_0^s e^{alpha*u/2} x(u) phi(u) du.                            (5)

Only ``Phi_w`` and ``Phi'_w`` need quadrature; they are computed once, in float64, at the output times
``dt, 2dt, ..., H*dt`` (MPD decodes *after* the initial time, so the first output is the next action) and
stored as buffers. Decoding is then one einsum plus rank-1 terms: no Python loop over batch or DoF, no host
sync, and it traces as one graph under ``torch.compile``.

Dimensions: B batch (any number of leading dims), H = ``traj_steps``, D = ``num_dof``, N = ``num_basis``.
Parameters are laid out per DoF as ``[w_1..w_N, g]``: shape (*B, D, N+1), or flat (*B, D*(N+1)).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

__all__ = ["ProDMPDecoder", "integrate_dmp", "check_factor"]

_PRECOMPUTE_LENGTH = 6.0  # s-range of the quadrature grid, as MP_PyTorch (used for auto-scaling)


def _rbf_centres_and_widths(num_basis: int, tau: float, alpha_phase: float, bandwidth: float,
                            num_outside: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Phase-space centres ``c_i`` and widths ``h_i`` of the normalised RBF basis (float64)."""
    if num_basis == 1:
        return (torch.tensor([math.exp(-alpha_phase * 0.5)], dtype=torch.float64),
                torch.tensor([bandwidth], dtype=torch.float64))
    step = tau / (num_basis - 2 * num_outside - 1)
    times = torch.linspace(-num_outside * step, tau + num_outside * step, num_basis, dtype=torch.float64)
    times = torch.cat([times, times[-1:] + step])  # one extra centre to size the last width
    centres = torch.exp(-alpha_phase * times / tau)
    gaps = centres[1:] - centres[:-1]
    if num_basis == 2:
        gaps[-1] = gaps[-1] * 2
    return centres[:-1], bandwidth / gaps ** 2


class ProDMPDecoder(nn.Module):
    """Decode ProDMP parameters into a position (and velocity) chunk, batched and differentiable.

    Args:
        num_dof: D, number of action dimensions.
        num_basis: N, RBF weights per DoF (a goal is added to each DoF). Defaults to 12.
        dt: control period; outputs are at ``dt, 2dt, ..., traj_steps*dt``. Defaults to 0.0125
            (Meta-World's 80 Hz).
        traj_steps: H, chunk length. Defaults to 12.
        tau: DMP time constant; defaults to ``dt * traj_steps``.
        alpha: DMP gain (beta = alpha/4, critically damped). Defaults to 25.0.
        alpha_phase: phase decay, ``x(s) = exp(-alpha_phase*s)``. Defaults to 2.0.
        basis_bandwidth_factor: b in ``h_i = b / (c_{i+1} - c_i)^2``. Defaults to 3.0.
        num_basis_outside: centres placed outside [0, tau]. Defaults to 0.
        relative_goal: the goal parameter is an offset from ``init_pos``. Defaults to True.
        auto_scale_basis: scale each column by ``1 / max_s Phi(s)`` over s in [0, 6] so that unit-size
            parameters give unit-size motions (well-conditioned for learning, ``docs/prodmp.md`` §Weight
            magnitudes and auto-scaling). Defaults to False (MPD's default).
        weights_scale: scalar or (N,) extra scale on the weights. Defaults to 1.0.
        goal_scale: extra scale on the goal. Defaults to 1.0.
        precompute_dt: quadrature step (seconds) of the basis integrals (MPD: 0.01). It is rounded down so
            that every output time falls on a grid point. It sets the grid :meth:`decode_at` interpolates on.
        quadrature_step: trapezoid step, in units of s = t/tau, of the basis integrals. Defaults to 2e-4.
        dtype: dtype the (float64-computed) buffers are stored in. Defaults to ``torch.get_default_dtype()``.

    Examples:
        >>> import torch
        >>> dec = ProDMPDecoder(num_dof=4, num_basis=12, dt=0.0125)
        >>> params = torch.randn(8, 4, 13)
        >>> y0, dy0 = torch.randn(8, 4), torch.randn(8, 4)
        >>> pos = dec(params, y0, dy0)
        >>> pos.shape
        torch.Size([8, 12, 4])
        >>> pos, vel = dec.decode(params.flatten(-2), y0, dy0)   # flat layout works too
        >>> vel.shape
        torch.Size([8, 12, 4])
        >>> p0, v0 = dec.decode_at(torch.zeros(1), params, y0, dy0)  # the boundary conditions at t = 0
        >>> torch.allclose(p0[:, 0], y0, atol=1e-6), torch.allclose(v0[:, 0], dy0, atol=1e-5)
        (True, True)
    """

    def __init__(self, num_dof: int, num_basis: int = 12, dt: float = 0.0125, traj_steps: int = 12,
                 tau: float | None = None, alpha: float = 25.0, alpha_phase: float = 2.0,
                 basis_bandwidth_factor: float = 3.0, num_basis_outside: int = 0, relative_goal: bool = True,
                 auto_scale_basis: bool = False, weights_scale: float | Sequence[float] = 1.0,
                 goal_scale: float = 1.0, precompute_dt: float = 0.01,
                 quadrature_step: float = 2e-4, dtype: torch.dtype | None = None):
        super().__init__()
        self._args = dict(num_dof=num_dof, num_basis=num_basis, dt=dt, traj_steps=traj_steps, tau=tau, alpha=alpha,
                          alpha_phase=alpha_phase, basis_bandwidth_factor=basis_bandwidth_factor,
                          num_basis_outside=num_basis_outside, relative_goal=relative_goal,
                          auto_scale_basis=auto_scale_basis, weights_scale=weights_scale, goal_scale=goal_scale,
                          precompute_dt=precompute_dt, quadrature_step=quadrature_step, dtype=dtype)
        if num_dof < 1 or num_basis < 1 or traj_steps < 1:
            raise ValueError(f"num_dof, num_basis and traj_steps must be >= 1, got {num_dof}, {num_basis}, "
                             f"{traj_steps}")
        if dt <= 0 or precompute_dt <= 0 or quadrature_step <= 0:
            raise ValueError(f"dt, precompute_dt and quadrature_step must be > 0, got {dt}, {precompute_dt}, "
                             f"{quadrature_step}")
        tau = dt * traj_steps if tau is None else float(tau)
        if tau <= 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        self.num_dof, self.num_basis, self.traj_steps = int(num_dof), int(num_basis), int(traj_steps)
        self.dt, self.tau, self.alpha = float(dt), tau, float(alpha)
        self.alpha_phase, self.basis_bandwidth_factor = float(alpha_phase), float(basis_bandwidth_factor)
        self.num_basis_outside, self.relative_goal = int(num_basis_outside), bool(relative_goal)
        self.auto_scale_basis, self.goal_scale = bool(auto_scale_basis), float(goal_scale)

        # Stored grid in s with a step that divides the output step dt/tau (so outputs are grid points).
        # The integrals (4)-(5) run on a finer trapezoid grid (``quadrature_step`` in s, default 2e-4) and
        # are subsampled onto it: MPD's plain 0.01 s trapezoid is too coarse when tau is as short as Meta-World's
        # 0.15 s (docs/prodmp.md, the quadrature row; the RK4 comparison is tested).
        out_step = dt / tau
        sub = max(1, math.ceil(out_step / (precompute_dt / tau) - 1e-9))
        ds = out_step / sub
        refine = max(1, math.ceil(ds / quadrature_step - 1e-9))
        length = max(_PRECOMPUTE_LENGTH, traj_steps * out_step)
        n_grid = int(math.ceil(length / ds - 1e-9)) + 1
        s_fine = torch.arange((n_grid - 1) * refine + 1, dtype=torch.float64) * (ds / refine)
        s = s_fine[::refine]
        self.precompute_dt = ds * tau

        centres, widths = _rbf_centres_and_widths(self.num_basis, tau, self.alpha_phase,
                                                  self.basis_bandwidth_factor, self.num_basis_outside)
        x = torch.exp(-self.alpha_phase * s_fine)                                  # phase (G,)
        psi = torch.exp(-0.5 * widths * (x[:, None] - centres) ** 2)               # (G, N)
        phi = psi / (psi.sum(-1, keepdim=True) + 1e-15) if self.num_basis > 1 else psi
        forcing = torch.exp(self.alpha * s_fine / 2)[:, None] * x[:, None] * phi   # e^{as/2} x phi  (G, N)
        p2 = _cumulative_trapezoid(forcing, ds / refine)[::refine]                 # int e^{au/2} x phi
        p1 = _cumulative_trapezoid(s_fine[:, None] * forcing, ds / refine)[::refine]  # int u e^{au/2} x phi
        e = torch.exp(-self.alpha * s / 2)[:, None]
        phi_w = e * (s[:, None] * p2 - p1)                                         # Eq. (4)  (G, N)
        dphi_w = -self.alpha / 2 * phi_w + e * p2                                  # Eq. (5)  (G, N)
        phi_g = 1 - (1 + self.alpha * s / 2) * torch.exp(-self.alpha * s / 2)      # goal column (G,)
        # Phi_w solves (1) with zero initial conditions, so its second derivative is known in closed form;
        # decode_at uses it for cubic Hermite interpolation of positions *and* velocities.
        ddphi_w = -self.alpha * dphi_w - self.alpha ** 2 / 4 * phi_w + (x[:, None] * phi)[::refine]

        w_scale = torch.as_tensor(weights_scale, dtype=torch.float64).expand(self.num_basis).clone()
        g_scale = torch.tensor(self.goal_scale, dtype=torch.float64)
        if self.auto_scale_basis:
            w_scale = w_scale / phi_w.abs().amax(0).clamp_min(1e-300)
            g_scale = g_scale / phi_g.abs().max()

        # Output times t_k = k*dt, k = 1..H  -> grid indices k*sub.
        idx = torch.arange(1, traj_steps + 1) * sub
        s_out = s[idx]
        e_out = torch.exp(-self.alpha * s_out / 2)
        dtype = dtype or torch.get_default_dtype()
        reg = lambda name, t: self.register_buffer(name, t.to(dtype), persistent=False)  # noqa: E731
        reg("times", s_out * tau)                                  # (H,) seconds after the initial time
        reg("pos_w", phi_w[idx] * w_scale)                         # (H, N) scaled weight basis
        reg("vel_w", dphi_w[idx] * w_scale / tau)                  # (H, N) d/dt of it
        reg("pos_g", phi_g[idx] * g_scale)                         # (H,)
        reg("vel_g", self.alpha ** 2 * s_out / (4 * tau) * e_out * g_scale)
        reg("pos_v0", s_out * e_out * tau)                         # (H,) coefficient of dy0
        reg("vel_v0", (1 - self.alpha * s_out / 2) * e_out)
        reg("pos_y0", (1 + self.alpha * s_out / 2) * e_out)        # xi_1, used when the goal is absolute
        reg("vel_y0", -(self.alpha ** 2) * s_out / (4 * tau) * e_out)
        # Grids (in units of s) for decode_at: value, first and second derivative of the weight basis.
        reg("grid_s", s)
        reg("grid_pos_w", phi_w * w_scale)
        reg("grid_dpos_w", dphi_w * w_scale)
        reg("grid_ddpos_w", ddphi_w * w_scale)
        reg("weight_scale", w_scale)
        reg("goal_scale_total", g_scale)

    @property
    def num_params(self) -> int:
        """Parameters per sample, ``D * (N + 1)``."""
        return self.num_dof * (self.num_basis + 1)

    def extra_repr(self) -> str:
        return (f"num_dof={self.num_dof}, num_basis={self.num_basis}, traj_steps={self.traj_steps}, dt={self.dt}, "
                f"tau={self.tau:.4g}, alpha={self.alpha}, relative_goal={self.relative_goal}, "
                f"auto_scale_basis={self.auto_scale_basis}")

    # -- helpers -------------------------------------------------------------------------------------
    def _split(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``params`` (*B, D, N+1) or (*B, D*(N+1)) -> weights (*B, D, N), goal (*B, D)."""
        d, n1 = self.num_dof, self.num_basis + 1
        if params.ndim >= 2 and params.shape[-2:] == (d, n1):
            structured = params
        elif params.shape[-1] == d * n1:
            structured = params.unflatten(-1, (d, n1))
        else:
            raise ValueError(f"params must have shape (*B, {d}, {n1}) or (*B, {d * n1}), got {tuple(params.shape)}")
        return structured[..., :-1], structured[..., -1]

    def _check_init(self, init_pos: torch.Tensor, init_vel: torch.Tensor) -> None:
        if init_pos.shape[-1] != self.num_dof or init_vel.shape[-1] != self.num_dof:
            raise ValueError(f"init_pos/init_vel must end in num_dof={self.num_dof}, got "
                             f"{tuple(init_pos.shape)} and {tuple(init_vel.shape)}")

    @staticmethod
    def _combine(w, g, y0, dy0, basis_w, c_g, c_v0, c_y0):
        """``basis_w @ w + c_g*g + c_v0*dy0 + c_y0*y0`` (the y0 term is skipped when ``c_y0`` is None).

        With a relative goal the y0 coefficient is ``xi_1 + Phi_g = 1`` for positions and
        ``dxi_1 + dPhi_g = 0`` for velocities (``docs/prodmp.md`` §Closed form at initial time 0); callers
        pass 1.0 / None.
        """
        out = torch.einsum("hn,...dn->...hd", basis_w, w)            # (*B, H, D)
        out = out + c_g[:, None] * g.unsqueeze(-2) + c_v0[:, None] * dy0.unsqueeze(-2)
        if c_y0 is None:
            return out
        if isinstance(c_y0, float):
            return out + c_y0 * y0.unsqueeze(-2)
        return out + c_y0[:, None] * y0.unsqueeze(-2)

    # -- decoding ------------------------------------------------------------------------------------
    def forward(self, params: torch.Tensor, init_pos: torch.Tensor, init_vel: torch.Tensor) -> torch.Tensor:
        """Positions (*B, H, D) at ``dt..H*dt`` (Eq. 2)."""
        self._check_init(init_pos, init_vel)
        w, g = self._split(params)
        if self.relative_goal:
            return self._combine(w, g, init_pos, init_vel, self.pos_w, self.pos_g, self.pos_v0, 1.0)
        return self._combine(w, g, init_pos, init_vel, self.pos_w, self.pos_g, self.pos_v0, self.pos_y0)

    def decode(self, params: torch.Tensor, init_pos: torch.Tensor, init_vel: torch.Tensor):
        """Positions and velocities, each (*B, H, D) (Eqs. 2-3)."""
        pos = self(params, init_pos, init_vel)
        w, g = self._split(params)
        if self.relative_goal:
            vel = self._combine(w, g, init_pos, init_vel, self.vel_w, self.vel_g, self.vel_v0, None)
        else:
            vel = self._combine(w, g, init_pos, init_vel, self.vel_w, self.vel_g, self.vel_v0, self.vel_y0)
        return pos, vel

    def decode_at(self, times: torch.Tensor, params: torch.Tensor, init_pos: torch.Tensor,
                  init_vel: torch.Tensor):
        """Positions and velocities (*B, T, D) at arbitrary ``times`` (T,) in seconds after the initial time.

        The weight basis is interpolated on the quadrature grid with cubic Hermite splines built from its
        exact first and second derivatives (times beyond s = 6 are clipped); the initial-condition and goal
        terms are exact. Use it to re-decode a chunk at a finer ``dt``.
        """
        self._check_init(init_pos, init_vel)
        w, g = self._split(params)
        s = (times.to(self.grid_s) / self.tau).clamp(0, float(self.grid_s[-1]))
        step = self.grid_s[1] - self.grid_s[0]
        lo = (s / step).floor().long().clamp(0, self.grid_s.numel() - 2)
        u = ((s - self.grid_s[lo]) / step)[:, None]
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        hermite = lambda f, df: (h00 * f[lo] + h10 * step * df[lo] + h01 * f[lo + 1]  # noqa: E731
                                 + h11 * step * df[lo + 1])
        basis_pos = hermite(self.grid_pos_w, self.grid_dpos_w)
        basis_vel = hermite(self.grid_dpos_w, self.grid_ddpos_w) / self.tau
        e = torch.exp(-self.alpha * s / 2)
        g_total = self.goal_scale_total
        pos_g = (1 - (1 + self.alpha * s / 2) * e) * g_total
        vel_g = self.alpha ** 2 * s / (4 * self.tau) * e * g_total
        pos_v0, vel_v0 = s * e * self.tau, (1 - self.alpha * s / 2) * e
        if self.relative_goal:
            pos = self._combine(w, g, init_pos, init_vel, basis_pos, pos_g, pos_v0, 1.0)
            vel = self._combine(w, g, init_pos, init_vel, basis_vel, vel_g, vel_v0, None)
        else:
            pos_y0, vel_y0 = (1 + self.alpha * s / 2) * e, -(self.alpha ** 2) * s / (4 * self.tau) * e
            pos = self._combine(w, g, init_pos, init_vel, basis_pos, pos_g, pos_v0, pos_y0)
            vel = self._combine(w, g, init_pos, init_vel, basis_vel, vel_g, vel_v0, vel_y0)
        return pos, vel

    def upsampled(self, factor: int) -> "ProDMPDecoder":
        """The same primitive decoded ``factor`` times as often: ``dt / factor``, ``factor * H`` output times over
        the same ``tau`` (so the same parameters give the same motion, seen at a finer rate).

        Examples:
            >>> dec = ProDMPDecoder(num_dof=2, dt=0.05)
            >>> fine = dec.upsampled(5)
            >>> fine.traj_steps, round(fine.dt, 4), fine.tau == dec.tau
            (60, 0.01, True)
        """
        factor = check_factor(factor)
        if factor == 1:
            return self
        args = dict(self._args, dt=self.dt / factor, traj_steps=self.traj_steps * factor, tau=self.tau)
        return ProDMPDecoder(**args).to(self.pos_w.device)

    def decode_upsampled(self, params: torch.Tensor, init_pos: torch.Tensor, init_vel: torch.Tensor,
                         factor: int, *, velocities: bool = True):
        """Positions and velocities (*B, factor*H, D) at ``dt/factor, 2 dt/factor, ..., H dt`` (velocities ``None``
        with ``velocities=False``, which skips computing them).

        Every ``factor``-th sample (the times ``dt, 2dt, ...``) *is* :meth:`decode`'s output, bit for bit; the
        samples in between come from the same closed form (Eqs. 2-3) at the finer times (:meth:`upsampled`,
        within ~1e-6 of the exact DMP like :meth:`decode`). A controller running ``factor`` times faster than the
        policy executes the chunk without interpolation.

        Examples:
            >>> import torch
            >>> dec = ProDMPDecoder(num_dof=3, dt=0.05)
            >>> p, y0, dy0 = torch.randn(4, 3, 13), torch.randn(4, 3), torch.randn(4, 3)
            >>> pos, vel = dec.decode_upsampled(p, y0, dy0, 5)
            >>> coarse, _ = dec.decode(p, y0, dy0)
            >>> pos.shape, bool(torch.equal(pos[:, 4::5], coarse))
            (torch.Size([4, 60, 3]), True)
        """
        factor = check_factor(factor)
        decode = (lambda dec: dec.decode(params, init_pos, init_vel)) if velocities else (  # noqa: E731
            lambda dec: (dec(params, init_pos, init_vel), None))
        pos, vel = decode(self)  # (*B, H, D) each
        if factor == 1:
            return pos, vel
        fpos, fvel = decode(self._fine_decoder(factor, pos))  # (*B, k*H, D)

        def interleave(f, c):  # (*B, k*H, D) with every k-th sample replaced by the coarse one
            f = f.unflatten(-2, (self.traj_steps, factor))  # (*B, H, k, D)
            return torch.cat([f[..., :-1, :], c.unsqueeze(-2)], dim=-2).flatten(-3, -2)

        return interleave(fpos, pos), (interleave(fvel, vel) if velocities else None)

    def _fine_decoder(self, factor: int, like: torch.Tensor) -> "ProDMPDecoder":
        """:meth:`upsampled` decoders, cached per (factor, device, dtype) outside the module tree (so they are
        not part of ``state_dict`` and cost nothing until used)."""
        cache = self.__dict__.setdefault("_fine_cache", {})
        key = (factor, like.device, like.dtype)
        if key not in cache:
            cache[key] = self.upsampled(factor).to(device=like.device, dtype=like.dtype)
        return cache[key]

    def basis_matrix(self) -> torch.Tensor:
        """(H, N+1) position basis ``[Phi_w * scale, Phi_g * scale]`` at the output times."""
        return torch.cat([self.pos_w, self.pos_g[:, None]], dim=-1)

    def fit(self, positions: torch.Tensor, init_pos: torch.Tensor, init_vel: torch.Tensor,
            reg: float = 1e-9) -> torch.Tensor:
        """Ridge least squares from a chunk (*B, H, D) back to parameters (*B, D, N+1).

        Solves ``min_theta |A theta - (y - y_free)|^2 + reg |theta|^2`` per DoF, where ``A`` is
        :meth:`basis_matrix` and ``y_free`` the trajectory with zero parameters (the initial-condition terms).
        The solve runs in float64.
        """
        self._check_init(init_pos, init_vel)
        if positions.shape[-2:] != (self.traj_steps, self.num_dof):
            raise ValueError(f"positions must be (*B, {self.traj_steps}, {self.num_dof}), got {tuple(positions.shape)}")
        zeros = positions.new_zeros(*positions.shape[:-2], self.num_dof, self.num_basis + 1)
        residual = (positions - self(zeros, init_pos, init_vel)).double()       # (*B, H, D)
        a = self.basis_matrix().double()                                        # (H, N+1)
        gram = a.T @ a + reg * torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
        rhs = torch.einsum("hn,...hd->...dn", a, residual)                      # (*B, D, N+1)
        sol = torch.linalg.solve(gram, rhs.unsqueeze(-1)).squeeze(-1)
        return sol.to(positions.dtype)


def check_factor(factor) -> int:
    """An upsampling factor as an ``int`` (a ``ValueError`` unless it is an integer >= 1; ``True`` is refused)."""
    if isinstance(factor, bool) or int(factor) != factor or int(factor) < 1:
        raise ValueError(f"the upsampling factor must be an integer >= 1, got {factor!r}")
    return int(factor)


def _cumulative_trapezoid(f: torch.Tensor, dx: float) -> torch.Tensor:
    """Cumulative trapezoid integral along dim 0, starting at 0."""
    areas = (f[1:] + f[:-1]) * (dx / 2)
    return torch.cat([torch.zeros_like(f[:1]), areas.cumsum(0)], dim=0)


def integrate_dmp(decoder: ProDMPDecoder, params: torch.Tensor, init_pos: torch.Tensor, init_vel: torch.Tensor,
                  substeps: int = 2000) -> torch.Tensor:
    """Reference solution of the DMP ODE (1) by classical RK4, at the decoder's output times (float64).

    Slow and loop-based on purpose: it is the ground truth the closed form is tested against. The forcing
    term uses the exact (unnormalised-time) RBF basis, so the comparison also checks the quadrature.
    """
    w, g = decoder._split(params.double())
    w = w * decoder.weight_scale.double()
    g = g * decoder.goal_scale_total.double()
    y0, dy0 = init_pos.double(), init_vel.double()
    goal = y0 + g if decoder.relative_goal else g
    centres, widths = _rbf_centres_and_widths(decoder.num_basis, decoder.tau, decoder.alpha_phase,
                                              decoder.basis_bandwidth_factor, decoder.num_basis_outside)
    a, b = decoder.alpha, decoder.alpha / 4

    def accel(s, y, yp):  # y'' in scaled time s
        x = math.exp(-decoder.alpha_phase * s)
        psi = torch.exp(-0.5 * widths * (x - centres) ** 2)
        phi = psi / (psi.sum() + 1e-15) if decoder.num_basis > 1 else psi
        forcing = x * (w * phi).sum(-1)
        return a * (b * (goal - y) - yp) + forcing

    s_end = decoder.traj_steps * decoder.dt / decoder.tau
    h = s_end / (decoder.traj_steps * substeps)
    y, yp = y0.clone(), dy0 * decoder.tau
    out, s = [], 0.0
    for k in range(decoder.traj_steps * substeps):
        k1y, k1v = yp, accel(s, y, yp)
        k2y, k2v = yp + h / 2 * k1v, accel(s + h / 2, y + h / 2 * k1y, yp + h / 2 * k1v)
        k3y, k3v = yp + h / 2 * k2v, accel(s + h / 2, y + h / 2 * k2y, yp + h / 2 * k2v)
        k4y, k4v = yp + h * k3v, accel(s + h, y + h * k3y, yp + h * k3v)
        y = y + h / 6 * (k1y + 2 * k2y + 2 * k3y + k4y)
        yp = yp + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        s += h
        if (k + 1) % substeps == 0:
            out.append(y)
    return torch.stack(out, dim=-2)


def cli_demo(argv: list[str] | None = None) -> int:
    """``frmd demo-prodmp``: decode random chunks and print the boundary-condition errors."""
    import argparse

    parser = argparse.ArgumentParser(prog="frmd demo-prodmp", description=cli_demo.__doc__)
    parser.add_argument("--num-dof", type=int, default=4, help="action dimensions D")
    parser.add_argument("--num-basis", type=int, default=12, help="basis functions N per DoF")
    parser.add_argument("--dt", type=float, default=0.0125, help="control period in seconds")
    parser.add_argument("--batch", type=int, default=256, help="chunks to decode")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    dec = ProDMPDecoder(args.num_dof, args.num_basis, args.dt, auto_scale_basis=True).double()
    params = torch.randn(args.batch, args.num_dof, args.num_basis + 1, dtype=torch.float64)
    y0 = torch.randn(args.batch, args.num_dof, dtype=torch.float64)
    dy0 = torch.randn(args.batch, args.num_dof, dtype=torch.float64)
    pos, vel = dec.decode(params, y0, dy0)
    p0, v0 = dec.decode_at(torch.zeros(1, dtype=torch.float64), params, y0, dy0)
    ref = integrate_dmp(dec, params[:4], y0[:4], dy0[:4], substeps=200)
    print(f"decoded {args.batch} chunks of shape {tuple(pos.shape[1:])} (H, D); dt={args.dt}, tau={dec.tau:.4g}s")
    print(f"max |pos(0) - init_pos| = {float((p0[:, 0] - y0).abs().max()):.2e}")
    print(f"max |vel(0) - init_vel| = {float((v0[:, 0] - dy0).abs().max()):.2e}")
    print(f"max |closed form - RK4 ODE integration| (4 chunks) = {float((pos[:4] - ref).abs().max()):.2e}")
    refit = dec.fit(pos, y0, dy0)
    print(f"fit -> decode round trip, max error = {float((dec(refit, y0, dy0) - pos).abs().max()):.2e}")
    return 0

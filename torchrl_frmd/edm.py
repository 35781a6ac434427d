"""EDM / consistency toolkit: noise schedules, training-sigma distributions, scalings and ODE samplers.

Small pure functions, each citing where it comes from. Conventions (variance-exploding, as EDM and MPD):
a noisy sample is ``x = x0 + sigma * eps``; a *denoiser* is a callable ``denoiser(x, sigma) -> x0_hat`` with
``x`` of shape (B, H, D) and ``sigma`` of shape (B, 1, 1) — per-sample sigmas are always given that shape
(MPD's Heun/DPM++ samplers broadcast a (B,) sigma against the last dim; ``docs/prodmp.md`` §Sigma shape).

References: Karras et al. 2022 (EDM), Song et al. 2023 (Consistency Models), Lu et al. 2022 (DPM-Solver,
DPM-Solver++), Scheikl et al. 2024 (MPD), FRMD (Eq. 11).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

__all__ = [
    "Denoiser", "exponential_schedule", "karras_schedule", "make_schedule", "sample_log_logistic",
    "sample_log_normal", "trajectory_scalings", "karras_scalings", "consistency_scalings", "ode_step",
    "k_step_estimate", "sample", "SAMPLERS", "nfe",
]

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

SAMPLERS = ("euler", "ddim", "heun", "dpmpp_2m")


# ---------------------------------------------------------------------------------------------------
# sigma schedules (inference / distillation grids)
# ---------------------------------------------------------------------------------------------------
def exponential_schedule(n: int, sigma_min: float = 0.05, sigma_max: float = 10.0, *, device=None,
                         dtype=torch.float32) -> torch.Tensor:
    """Log-linear schedule ``exp(linspace(ln sigma_max, ln sigma_min, n))`` followed by 0 (MPD's default).

    Examples:
        >>> s = exponential_schedule(10)
        >>> s.shape, float(s[0]), float(s[-2]), float(s[-1])
        (torch.Size([11]), 10.0, 0.05000000074505806, 0.0)
    """
    _check_range(n, sigma_min, sigma_max)
    sig = torch.exp(torch.linspace(math.log(sigma_max), math.log(sigma_min), n, dtype=torch.float64))
    if n == 1:
        sig = torch.tensor([sigma_max], dtype=torch.float64)
    return torch.cat([sig, sig.new_zeros(1)]).to(device=device, dtype=dtype)


def karras_schedule(n: int, sigma_min: float = 0.05, sigma_max: float = 10.0, rho: float = 7.0, *,
                    device=None, dtype=torch.float32) -> torch.Tensor:
    """Karras et al. 2022, Eq. 5: ``(s_max^(1/rho) + i/(n-1) (s_min^(1/rho) - s_max^(1/rho)))^rho``, then 0.

    Examples:
        >>> s = karras_schedule(40)
        >>> s.shape, round(float(s[0]), 4), round(float(s[-2]), 4), float(s[-1])
        (torch.Size([41]), 10.0, 0.05, 0.0)
        >>> bool((s[1:] < s[:-1]).all())
        True
    """
    _check_range(n, sigma_min, sigma_max)
    ramp = torch.linspace(0, 1, n, dtype=torch.float64) if n > 1 else torch.zeros(1, dtype=torch.float64)
    lo, hi = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    sig = (hi + ramp * (lo - hi)) ** rho
    return torch.cat([sig, sig.new_zeros(1)]).to(device=device, dtype=dtype)


def make_schedule(name: str, n: int, sigma_min: float = 0.05, sigma_max: float = 10.0, **kw) -> torch.Tensor:
    """``"exponential"`` or ``"karras"`` schedule by name."""
    if name == "exponential":
        return exponential_schedule(n, sigma_min, sigma_max, **kw)
    if name == "karras":
        return karras_schedule(n, sigma_min, sigma_max, **kw)
    raise ValueError(f"unknown schedule {name!r}; expected 'exponential' or 'karras'")


def _check_range(n: int, sigma_min: float, sigma_max: float) -> None:
    if n < 1:
        raise ValueError(f"a schedule needs n >= 1 steps, got {n}")
    if not 0 < sigma_min <= sigma_max:
        raise ValueError(f"need 0 < sigma_min <= sigma_max, got {sigma_min}, {sigma_max}")


# ---------------------------------------------------------------------------------------------------
# training-sigma distributions
# ---------------------------------------------------------------------------------------------------
def sample_log_logistic(shape, loc: float = 0.5, scale: float = 0.5, sigma_min: float = 0.05,
                        sigma_max: float = 10.0, *, generator: torch.Generator | None = None, device=None,
                        dtype=torch.float32) -> torch.Tensor:
    """MPD's truncated log-logistic sigma distribution (``RandLogLogistic``) by inverse-CDF sampling.

    ``F(sigma) = sigmoid((ln sigma - loc)/scale)``; draw ``u ~ U(F(sigma_min), F(sigma_max))`` and return
    ``exp(loc + scale * logit(u))``. Drawn in float64, cast to ``dtype``.

    Examples:
        >>> s = sample_log_logistic((20000,), generator=torch.Generator().manual_seed(0))
        >>> bool(s.min() >= 0.05 and s.max() <= 10.0), round(float(s.median().log()), 1)
        (True, 0.5)
    """
    f = lambda v: torch.sigmoid(torch.tensor((math.log(v) - loc) / scale, dtype=torch.float64))  # noqa: E731
    lo, hi = f(sigma_min), f(sigma_max)
    u = torch.rand(shape, generator=generator, dtype=torch.float64, device="cpu" if generator is not None else device)
    u = lo + (hi - lo) * u
    sig = torch.exp(loc + scale * torch.logit(u)).clamp(sigma_min, sigma_max)
    return sig.to(device=device, dtype=dtype)


def sample_log_normal(shape, mean: float = -1.2, std: float = 1.2, sigma_min: float | None = None,
                      sigma_max: float | None = None, *, generator: torch.Generator | None = None, device=None,
                      dtype=torch.float32) -> torch.Tensor:
    """EDM's log-normal training distribution ``ln sigma ~ N(mean, std^2)`` (Karras et al. 2022, Table 1),
    optionally clamped to ``[sigma_min, sigma_max]``."""
    z = torch.randn(shape, generator=generator, dtype=torch.float64, device="cpu" if generator is not None else device)
    sig = torch.exp(mean + std * z)
    if sigma_min is not None or sigma_max is not None:
        sig = sig.clamp(sigma_min, sigma_max)
    return sig.to(device=device, dtype=dtype)


# ---------------------------------------------------------------------------------------------------
# preconditioning / boundary scalings
# ---------------------------------------------------------------------------------------------------
def trajectory_scalings(sigma: torch.Tensor, sigma_data: float = 0.5):
    """MPD's ``TrajectoryKarrasScaling``: ``c_skip = 0, c_out = 1, c_in = 1/sqrt(sigma^2 + sigma_d^2),
    c_noise = ln(sigma)/4`` — the network output *is* the (ProDMP) trajectory, with no skip path.

    Returns:
        ``(c_skip, c_out, c_in, c_noise)``, each shaped like ``sigma``.
    """
    c_in = (sigma ** 2 + sigma_data ** 2).rsqrt()
    return torch.zeros_like(sigma), torch.ones_like(sigma), c_in, sigma.log() / 4


def karras_scalings(sigma: torch.Tensor, sigma_data: float = 0.5):
    """EDM preconditioning (Karras et al. 2022, Table 1): ``c_skip = s_d^2/(s^2+s_d^2)``,
    ``c_out = s s_d / sqrt(s^2+s_d^2)``, ``c_in = 1/sqrt(s^2+s_d^2)``, ``c_noise = ln(s)/4``."""
    denom = sigma ** 2 + sigma_data ** 2
    return sigma_data ** 2 / denom, sigma * sigma_data * denom.rsqrt(), denom.rsqrt(), sigma.log() / 4


def consistency_scalings(sigma: torch.Tensor | float, sigma_min: float = 0.05, beta: float = 100.0,
                         gamma: float = 0.5):
    """FRMD's boundary scalings (Eq. 11): ``c_skip = g^2/(b^2 t^2 + g^2)``, ``c_out = b t/sqrt(b^2 t^2 + g^2)``.

    ``sigma`` is a tensor (the loss: per-sample levels) or a python float (a policy's fixed sampling levels:
    the scalings are then python floats, computed in double precision, and a policy call spends no tensor op
    on them). This is the only implementation of Eq. 11 in the package.

    The time is shifted, ``t = max(sigma - sigma_min, 0)``, so ``c_skip(sigma_min) = 1`` and
    ``c_out(sigma_min) = 0`` hold *exactly* (the consistency boundary condition ``f(x, sigma_min) = x``;
    Song et al. 2023, Eq. 3). A student initialised from a ``c_skip = 0`` (x0-predicting) teacher ``D`` starts
    as ``f = c_skip x + c_out D ~ (c_skip + c_out) x0`` near the boundary, i.e. off by ``c_skip + c_out - 1``
    (up to 0.25, near ``beta t = 0.7 gamma``). ``beta`` sets how much of the sigma range that bump covers: with the
    default ``beta`` = 100 only the first interval of the default CD grid (Karras, N = 40, [0.05, 10]) has a gap
    above 0.05; with LCM's ``beta`` = 10 seven grid levels (sigma < 0.2) do. What that start does to a distilled
    student: ``docs/frmd.md`` §Choosing β and ``docs/calibration.md`` §Trap 1.

    Examples:
        >>> import torch
        >>> c_skip, c_out = consistency_scalings(torch.tensor([0.05, 1.0, 10.0]))
        >>> float(c_skip[0]), float(c_out[0])
        (1.0, 0.0)
        >>> bool((c_skip[1:] < 0.01).all() and (c_out[1:] > 0.99).all())
        True
        >>> consistency_scalings(0.05)
        (1.0, 0.0)
    """
    # c_skip as 1 / (b^2 t^2 / g^2 + 1): exactly 1 at t = 0 for every gamma (g^2 / (0 + g^2) mixes a python
    # double with its float32 rounding and gives 0.99999994 for e.g. gamma = 1.3)
    if isinstance(sigma, torch.Tensor):
        t = (sigma - sigma_min).clamp_min(0)
        bt2 = (beta * t) ** 2
        return 1.0 / (bt2 / gamma ** 2 + 1.0), beta * t * (bt2 + gamma ** 2).rsqrt()
    t = max(float(sigma) - sigma_min, 0.0)
    bt2 = (beta * t) ** 2
    return 1.0 / (bt2 / gamma ** 2 + 1.0), beta * t / (bt2 + gamma ** 2) ** 0.5


# ---------------------------------------------------------------------------------------------------
# ODE solvers over a denoiser (probability-flow ODE dx/dsigma = (x - D(x, sigma)) / sigma)
# ---------------------------------------------------------------------------------------------------
def _as_sigma(sigma, x: torch.Tensor) -> torch.Tensor:
    """Broadcast a scalar, (B,) or (B, 1, 1) sigma to (B, 1, 1) (per-sample, never against the last dim)."""
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    if sigma.ndim == 0:
        sigma = sigma.expand(x.shape[0])
    return sigma.reshape(x.shape[0], *([1] * (x.ndim - 1)))


def ode_step(denoiser: Denoiser, x: torch.Tensor, sigma, sigma_next, solver: str = "euler") -> torch.Tensor:
    """One deterministic step of the probability-flow ODE from ``sigma`` to ``sigma_next`` (per sample).

    * ``"euler"``: ``x + (s' - s) (x - D(x, s)) / s`` (Karras et al. 2022, Alg. 2 without the correction).
    * ``"ddim"``: DPM-Solver-1, ``(s'/s) x + (1 - s'/s) D(x, s)``; algebraically equal to Euler for this
      parameterisation (``docs/prodmp.md`` §Samplers), kept as its own name for parity with the literature.
    * ``"heun"``: Karras et al. 2022, Alg. 2 (2nd order); plain Euler where ``sigma_next == 0``.

    ``sigma``/``sigma_next`` may be scalars, (B,) or (B, 1, 1). This is also FRMD's teacher "k-step estimate"
    (Eq. 10) when ``sigma = t_{n+k}`` and ``sigma_next = t_n``.

    Examples:
        >>> import torch
        >>> den = lambda x, s: torch.zeros_like(x)            # data = {0}: the ODE is x(s) = x * s / s0
        >>> x = torch.ones(3, 12, 2)
        >>> out = ode_step(den, x, torch.tensor([2.0, 4.0, 8.0]), torch.tensor([1.0, 1.0, 1.0]))
        >>> out[:, 0, 0].tolist()
        [0.5, 0.25, 0.125]
    """
    s, s_next = _as_sigma(sigma, x), _as_sigma(sigma_next, x)
    x0 = denoiser(x, s)
    if solver in ("euler", "ddim"):
        ratio = s_next / s
        return ratio * x + (1 - ratio) * x0
    if solver == "heun":
        d = (x - x0) / s
        x_pred = x + (s_next - s) * d
        positive = s_next > 0
        s_safe = torch.where(positive, s_next, torch.ones_like(s_next))
        d_next = (x_pred - denoiser(x_pred, s_safe)) / s_safe
        return torch.where(positive, x + (s_next - s) * (d + d_next) / 2, x_pred)
    raise ValueError(f"unknown solver {solver!r}; expected one of 'euler', 'ddim', 'heun'")


k_step_estimate = ode_step  # FRMD Algorithm 1, line 5: the teacher's estimate of tau^n from tau^{n+k}


def nfe(method: str, num_steps: int) -> int:
    """Denoiser evaluations of :func:`sample` with ``num_steps`` sigmas (ending in 0)."""
    if method == "heun":
        return 2 * num_steps - 1
    if method in ("euler", "ddim", "dpmpp_2m"):
        return num_steps
    raise ValueError(f"unknown sampler {method!r}; expected one of {SAMPLERS}")


def sample(denoiser: Denoiser, x: torch.Tensor, sigmas: torch.Tensor | Sequence[float],
           method: str = "euler") -> torch.Tensor:
    """Integrate the probability-flow ODE along ``sigmas`` (decreasing, ending in 0; a tensor or floats) from ``x``.

    Methods: ``"euler"``/``"ddim"`` (1st order, 1 NFE per step), ``"heun"`` (Karras et al. 2022, Alg. 2;
    2n-1 NFE), ``"dpmpp_2m"`` (DPM-Solver++(2M), Lu et al. 2022b, Alg. 2, in the sigma parameterisation:
    with ``h_i = ln s_i - ln s_{i+1}`` and ``r = h_{i-1}/h_i``, ``D' = (1 + 1/(2r)) D_i - 1/(2r) D_{i-1}``,
    then the DDIM update with ``D'``; first and last steps are DDIM). When the last sigma is 0 every method
    ends exactly on a denoiser output — for MPD, a ProDMP trajectory.

    Examples:
        >>> import torch
        >>> mu = torch.tensor(3.0)
        >>> den = lambda x, s: mu + (x - mu) * 0.25 / (0.25 + s ** 2)   # exact denoiser of N(3, 0.5^2)
        >>> x = mu + (0.25 + 100.0) ** 0.5 * torch.randn(20000, 1, 1, generator=torch.Generator().manual_seed(0))
        >>> y = sample(den, x, karras_schedule(10), "dpmpp_2m")
        >>> round(float(y.mean()), 1), round(float(y.std()), 1)
        (3.0, 0.5)
    """
    if method not in SAMPLERS:
        raise ValueError(f"unknown sampler {method!r}; expected one of {SAMPLERS}")
    sig = [float(v) for v in sigmas]
    if len(sig) < 2 or any(b >= a for a, b in zip(sig[:-1], sig[1:])):
        raise ValueError("sigmas must have >= 2 entries and decrease strictly (end with 0)")
    full = lambda v: x.new_full((x.shape[0],) + (1,) * (x.ndim - 1), v)  # noqa: E731
    if method in ("euler", "ddim", "heun"):
        for s, s_next in zip(sig[:-1], sig[1:]):
            solver = "heun" if method == "heun" and s_next > 0 else "euler"  # Alg. 2: Euler on the last step
            x = ode_step(denoiser, x, full(s), full(s_next), solver)
        return x
    prev_x0, prev_h = None, None
    for s, s_next in zip(sig[:-1], sig[1:]):
        x0 = denoiser(x, full(s))
        if s_next == 0:
            x = x0
            break
        h = math.log(s) - math.log(s_next)
        if prev_x0 is None:
            d = x0
        else:
            r = prev_h / h
            d = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * prev_x0
        x = (s_next / s) * x + (1 - s_next / s) * d
        prev_x0, prev_h = x0, h
    return x

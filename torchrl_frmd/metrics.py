"""Motion-smoothness metrics of an end-effector path (``docs/protocol.md`` §Smoothness).

The FRMD paper (Sec. IV) counts "non-smooth transitions" ``N = #{i : k_i > k_max}`` with ``k_max = 1`` along
the end-effector path, but gives no units, sampling or masking. This module makes every convention
explicit. A path is a (T, 3) tensor p_0 ... p_{T-1} in **metres**, one sample after every control step.

Three-point (Menger) curvature, for every interior point with a = p_i - p_{i-1}, b = p_{i+1} - p_i::

    k_i = 1 / R_i = 4 Area(p_{i-1}, p_i, p_{i+1}) / (|a| |b| |a + b|) = 2 |a x b| / (|a| |b| |a + b|)

the curvature of the circle through the three points (exactly 1/r on a circle, 0 on a line). Its unit is
1/length, so the threshold k_max = 1 means R < 1 m in metres but R < 1 cm in centimetres. Two counts:

========================= ===================================================================== =========
name                      recipe                                                                use
========================= ===================================================================== =========
nonsmooth_count_literal   raw control-rate samples, metres, points with |a| or |b| < 0.1 mm      paper
                          masked (a parked gripper), k_max = 1 m^-1                              reading
nonsmooth_count_robust    resample at constant arc length ds = 5 mm, lengths in centimetres,     primary
                          k_max = 1 cm^-1 (a turn of > 29 deg between consecutive 5 mm chords)
========================= ===================================================================== =========

The literal count saturates on scripted experts (most of their points exceed 1 m^-1); the robust one is
monotone in jitter and flags chunk-boundary jumps (``docs/protocol.md`` §Calibration on expert paths).
Companion scale-free metrics: :func:`ldlj` (log dimensionless jerk, recommended) and :func:`sparc` (spectral
arc length, secondary).
All functions are pure torch on a single path, except :func:`episode_means`, the mean of one metric over a
group of episodes (all, successful, failed) that every table of these metrics reports.
"""

from __future__ import annotations

import math

import torch

__all__ = ["menger_curvature", "finite_difference_curvature", "nonsmooth_count_literal", "nonsmooth_count_robust",
           "nonsmooth_points_robust",
           "resample_arclength", "path_length", "ldlj", "sparc", "speed_profile", "LITERAL_MIN_STEP",
           "ROBUST_SPACING", "episode_means"]

#: literal count: chords shorter than this (metres) make k_i undefined (0.1 mm, docs/protocol.md §Curvature count)
LITERAL_MIN_STEP = 1e-4
#: robust count: arc-length resampling step (metres)
ROBUST_SPACING = 0.005


def _as_path(path: torch.Tensor) -> torch.Tensor:
    path = torch.as_tensor(path)
    if path.ndim != 2 or path.shape[-1] not in (2, 3):
        raise ValueError(f"a path must be a (T, 2) or (T, 3) tensor, got shape {tuple(path.shape)}")
    if not torch.isfinite(path).all():
        raise ValueError("path contains NaN or inf")
    path = path if path.is_floating_point() else path.double()
    if path.shape[-1] == 2:
        path = torch.cat([path, torch.zeros_like(path[:, :1])], -1)
    return path


def path_length(path: torch.Tensor) -> torch.Tensor:
    """Polyline length ``sum_i |p_{i+1} - p_i|`` (same unit as ``path``).

    Examples:
        >>> import torch
        >>> float(path_length(torch.tensor([[0., 0, 0], [3, 4, 0], [3, 4, 1]])))
        6.0
    """
    path = _as_path(path)
    return (path[1:] - path[:-1]).norm(dim=-1).sum()


def menger_curvature(path: torch.Tensor, min_step: float = 0.0) -> torch.Tensor:
    """Three-point curvature ``k_i = 2|a x b| / (|a||b||a+b|)`` at every interior point
    (``docs/protocol.md`` §Curvature count).

    Args:
        path: (T, 3) (or (T, 2)) positions.
        min_step: points whose incoming or outgoing chord is shorter than this get ``NaN`` (undefined,
            never counted). Coincident points always give ``NaN``.

    Returns:
        (T - 2,) curvatures in 1/(unit of ``path``).

    Examples:
        >>> import math, torch
        >>> th = torch.linspace(0, 2 * math.pi, 50, dtype=torch.float64)
        >>> circle = 0.5 * torch.stack([th.cos(), th.sin(), 0 * th], -1)   # r = 0.5 m
        >>> k = menger_curvature(circle)
        >>> k.shape, torch.allclose(k, torch.full_like(k, 2.0))
        (torch.Size([48]), True)
    """
    path = _as_path(path)
    a = path[1:-1] - path[:-2]  # (T-2, 3)
    b = path[2:] - path[1:-1]  # (T-2, 3)
    na, nb, nab = a.norm(dim=-1), b.norm(dim=-1), (a + b).norm(dim=-1)
    cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
    denom = na * nb * nab
    valid = (na >= max(min_step, 0.0)) & (nb >= max(min_step, 0.0)) & (denom > 0)
    k = 2 * cross / torch.where(valid, denom, torch.ones_like(denom))
    return torch.where(valid, k, torch.full_like(k, float("nan")))


def finite_difference_curvature(path: torch.Tensor, dt: float = 1.0, min_step: float = 0.0) -> torch.Tensor:
    """Curvature ``|r' x r''| / |r'|^3`` from central differences at every interior point.

    ``r' = (p_{i+1} - p_{i-1}) / 2dt``, ``r'' = (p_{i+1} - 2p_i + p_{i-1}) / dt^2``; ``dt`` cancels. On a
    circle sampled every h radians this gives ``2 / (r (1 + cos h))``, i.e. 1/r to O(h^2). ``min_step``
    masks like :func:`menger_curvature`.

    Examples:
        >>> import math, torch
        >>> th = torch.linspace(0, 2 * math.pi, 400, dtype=torch.float64)
        >>> k = finite_difference_curvature(2.0 * torch.stack([th.cos(), th.sin(), 0 * th], -1))
        >>> torch.allclose(k, torch.full_like(k, 0.5), rtol=1e-3)
        True
    """
    path = _as_path(path)
    d1 = (path[2:] - path[:-2]) / (2 * dt)  # (T-2, 3)
    d2 = (path[2:] - 2 * path[1:-1] + path[:-2]) / dt ** 2  # (T-2, 3)
    speed = d1.norm(dim=-1)
    na, nb = (path[1:-1] - path[:-2]).norm(dim=-1), (path[2:] - path[1:-1]).norm(dim=-1)
    valid = (na >= max(min_step, 0.0)) & (nb >= max(min_step, 0.0)) & (speed > 0)
    k = torch.linalg.cross(d1, d2, dim=-1).norm(dim=-1) / torch.where(valid, speed, torch.ones_like(speed)) ** 3
    return torch.where(valid, k, torch.full_like(k, float("nan")))


def nonsmooth_count_literal(path: torch.Tensor, k_max: float = 1.0, min_step: float = LITERAL_MIN_STEP) -> int:
    """The paper's count read literally: ``#{k_i > k_max}`` on raw samples in **metres** (k_max in 1/m).

    Points with a chord shorter than ``min_step`` (0.1 mm) are undefined and not counted, so a parked
    gripper's micro-jitter does not count. Saturates on real robot paths -- report for comparability only.

    Examples:
        >>> import torch
        >>> corner = torch.tensor([[0., 0, 0], [.01, 0, 0], [.02, 0, 0], [.02, .01, 0], [.02, .02, 0]])
        >>> nonsmooth_count_literal(corner)
        1
    """
    k = menger_curvature(path, min_step=min_step)
    return int((k > k_max).sum())  # NaN > x is False


def resample_arclength(path: torch.Tensor, spacing: float) -> torch.Tensor:
    """Points at arc lengths 0, ds, 2ds, ... <= L along the polyline ``path`` (linear interpolation).

    Examples:
        >>> import torch
        >>> q = resample_arclength(torch.tensor([[0., 0, 0], [1, 0, 0], [1, 1, 0]]), 0.5)
        >>> q.tolist()
        [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [1.0, 1.0, 0.0]]
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    path = _as_path(path)
    seg = (path[1:] - path[:-1]).norm(dim=-1)  # (T-1,)
    if seg.numel() == 0:
        return path.clone()
    cum = torch.cat([seg.new_zeros(1), seg.cumsum(0)])  # (T,)
    total = float(cum[-1])
    n = int(math.floor(total / spacing + 1e-9)) + 1
    s = torch.arange(n, dtype=path.dtype) * spacing  # (n,)
    i = (torch.searchsorted(cum, s, right=True) - 1).clamp(0, seg.numel() - 1)  # segment index
    frac = ((s - cum[i]) / seg[i].clamp_min(torch.finfo(path.dtype).tiny)).clamp(0, 1)
    return path[i] + frac[:, None] * (path[i + 1] - path[i])  # (n, 3)


def nonsmooth_count_robust(path: torch.Tensor, spacing: float = ROBUST_SPACING, k_max: float = 1.0,
                           unit_scale: float = 100.0) -> int:
    """Recommended count: resample at ``spacing`` metres of arc length, curvature in **1/cm**, ``> k_max``.

    ``unit_scale`` converts metres into the curvature's length unit (100: centimetres). Independent of
    the speed profile and the control rate; a parked gripper contributes no points.

    Examples:
        >>> import math, torch
        >>> th = torch.linspace(0, 2 * math.pi, 200, dtype=torch.float64)
        >>> ring = lambda r: r * torch.stack([th.cos(), th.sin(), 0 * th], -1)
        >>> nonsmooth_count_robust(ring(0.02)), nonsmooth_count_robust(ring(0.004))   # 2 cm, 4 mm circles
        (0, 4)
    """
    q = resample_arclength(path, spacing) * unit_scale
    if q.shape[0] < 3:
        return 0
    k = menger_curvature(q, min_step=0.0)
    return int((k > k_max).sum())


def nonsmooth_points_robust(path: torch.Tensor, spacing: float = ROBUST_SPACING, k_max: float = 1.0,
                            unit_scale: float = 100.0) -> torch.Tensor:
    """The resampled points (K, 3), in metres, that :func:`nonsmooth_count_robust` counts (for plots).

    Examples:
        >>> import torch
        >>> corner = torch.tensor([[0., 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]], dtype=torch.float64)
        >>> pts = nonsmooth_points_robust(corner)
        >>> pts.shape, torch.allclose(pts, torch.tensor([[0.1, 0.0, 0.0]], dtype=torch.float64))
        (torch.Size([1, 3]), True)
    """
    q = resample_arclength(path, spacing)  # (n, 3) metres
    if q.shape[0] < 3:
        return q[:0]
    k = menger_curvature(q * unit_scale, min_step=0.0)  # (n-2,)
    return q[1:-1][k > k_max]


def speed_profile(path: torch.Tensor, dt: float) -> torch.Tensor:
    """End-effector speed |dp/dt| (T,) by second-order central differences (one-sided at the ends)."""
    path = _as_path(path)
    if path.shape[0] < 3:
        raise ValueError("a speed profile needs at least 3 samples")
    vel = torch.gradient(path, spacing=float(dt), dim=0, edge_order=2)[0]  # (T, 3)
    return vel.norm(dim=-1)


def ldlj(path: torch.Tensor, dt: float) -> torch.Tensor:
    """Log dimensionless jerk, speed-based form (Hogan & Sternad 2009; Balasubramanian et al. 2015).

    ``LDLJ = -ln( (T_d^3 / v_peak^2) * integral |d^2 v / dt^2|^2 dt )`` with v the speed profile and T_d the
    duration. Invariant to amplitude and duration; higher (closer to 0) is smoother. A minimum-jerk reach
    has the analytic value -ln(720 / 1.875^2) = -5.322. Derivatives are second-order central differences,
    the integral is the trapezoid rule.

    Examples:
        >>> import torch
        >>> tau = torch.linspace(0, 1, 201, dtype=torch.float64)
        >>> x = 10 * tau**3 - 15 * tau**4 + 6 * tau**5                     # minimum-jerk reach, 1 m, 1 s
        >>> path = torch.stack([x, 0 * x, 0 * x], -1)
        >>> abs(float(ldlj(path, dt=1 / 200)) + 5.322) < 0.05
        True
    """
    v = speed_profile(path, dt)  # (T,)
    if v.shape[0] < 5:
        raise ValueError("LDLJ needs at least 5 samples")
    a = torch.gradient(v, spacing=float(dt), edge_order=2)[0]
    j = torch.gradient(a, spacing=float(dt), edge_order=2)[0]
    duration = (v.shape[0] - 1) * dt
    vpeak = v.max()
    if vpeak <= 0:
        return torch.tensor(float("nan"), dtype=v.dtype)
    integral = torch.trapezoid(j ** 2, dx=float(dt))
    return -torch.log(duration ** 3 / vpeak ** 2 * integral)


def sparc(path: torch.Tensor, dt: float, *, fc: float = 10.0, amp_threshold: float = 0.05,
          pad_level: int = 4) -> torch.Tensor:
    """Spectral arc length of the speed profile (Balasubramanian et al. 2015), a secondary metric.

    The speed is zero-padded to ``2^(ceil(log2 T) + pad_level)`` samples, its magnitude spectrum is
    normalised by its DC value, cut at ``fc`` Hz and then adaptively at the last frequency above
    ``amp_threshold``; SPARC is minus the arc length of that curve with the frequency axis normalised to
    [0, 1]. Higher (closer to 0) is smoother; a minimum-jerk reach scores about -1.4. Use on filtered or
    decoded paths only (noisy raw positions make it non-monotone, ``docs/protocol.md`` §Jerk metrics); at 20 Hz
    control the 10 Hz cut-off is at Nyquist.

    Examples:
        >>> import torch
        >>> tau = torch.linspace(0, 1, 201, dtype=torch.float64)
        >>> x = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        >>> s = float(sparc(torch.stack([x, 0 * x, 0 * x], -1), dt=1 / 200))
        >>> -1.5 < s < -1.35
        True
    """
    v = speed_profile(path, dt)  # (T,)
    nfft = 2 ** (int(math.ceil(math.log2(v.shape[0]))) + pad_level)
    mag = torch.fft.rfft(v, n=nfft).abs()  # (nfft/2 + 1,)
    if mag.max() <= 0:
        return torch.tensor(float("nan"), dtype=v.dtype)
    mag = mag / mag.max()
    freq = torch.fft.rfftfreq(nfft, d=float(dt)).to(v.dtype)
    keep = freq <= fc
    f, m = freq[keep], mag[keep]
    above = (m >= amp_threshold).nonzero().flatten()
    f, m = f[int(above[0]): int(above[-1]) + 1], m[int(above[0]): int(above[-1]) + 1]
    if f.numel() < 2:
        return torch.tensor(0.0, dtype=v.dtype)
    df = torch.diff(f) / (f[-1] - f[0])
    return -torch.sqrt(df ** 2 + torch.diff(m) ** 2).sum()


def episode_means(values, success) -> dict:
    """Mean of a per-episode metric over all, successful and failed episodes, with how many each is over.

    ``values[i]`` is episode i's value (``None`` or NaN where undefined, e.g. the LDLJ of a path under 5
    samples: left out of every mean) and ``success[i]`` its any-step success. Returns
    ``{"all" | "success" | "failure": {"mean": float | None, "n": int}}``, ``mean`` ``None`` when ``n == 0``.
    Episodes of several evaluations (e.g. one per training seed) are pooled by concatenating their lists, so
    every episode weighs the same.

    Examples:
        >>> episode_means([1, 7, None, 4], [True, False, True, True])
        {'all': {'mean': 4.0, 'n': 3}, 'success': {'mean': 2.5, 'n': 2}, 'failure': {'mean': 7.0, 'n': 1}}
    """
    values, success = list(values), list(success)
    if len(values) != len(success):
        raise ValueError(f"episode_means: {len(values)} values for {len(success)} episodes")
    groups: dict = {"all": [], "success": [], "failure": []}
    for x, ok in zip(values, success):
        if x is None or not math.isfinite(float(x)):
            continue
        groups["all"].append(float(x))
        groups["success" if ok else "failure"].append(float(x))
    return {tag: {"mean": math.fsum(v) / len(v) if v else None, "n": len(v)} for tag, v in groups.items()}

"""Sanity checks of the smoothness metrics (``docs/protocol.md`` §Sanity checks)."""

import math

import pytest
import torch

from torchrl_frmd import metrics as M


def circle(r, n=400, turns=1.0, dtype=torch.float64):
    th = torch.linspace(0, 2 * math.pi * turns, n, dtype=dtype)
    return torch.stack([r * th.cos(), r * th.sin(), torch.zeros_like(th)], -1)


def rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az))
    rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return rz @ ry @ rx


def min_jerk(n=201, dist=0.3, duration=1.0):
    tau = torch.linspace(0, 1, n, dtype=torch.float64)
    x = dist * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)
    return torch.stack([x, 0.5 * x, 0 * x], -1), duration / (n - 1)


def test_straight_line_is_zero_for_both_estimators_and_counts():
    t = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None]
    line = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64) * t + torch.tensor([0.5, 0.0, 1.0],
                                                                                 dtype=torch.float64)
    assert torch.allclose(M.menger_curvature(line), torch.zeros(48, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(M.finite_difference_curvature(line), torch.zeros(48, dtype=torch.float64), atol=1e-7)
    assert M.nonsmooth_count_literal(line) == 0
    assert M.nonsmooth_count_robust(line) == 0


@pytest.mark.parametrize("r", [0.05, 0.5, 2.0])
def test_circle_gives_inverse_radius(r):
    p = circle(r)
    k = M.menger_curvature(p)
    assert torch.allclose(k, torch.full_like(k, 1 / r), rtol=1e-10)  # exact for Menger
    kfd = M.finite_difference_curvature(p, dt=0.01)
    assert torch.allclose(kfd, torch.full_like(kfd, 1 / r), rtol=1e-3)  # O(h^2), h = 2 pi / 399


def test_tilted_circle_is_rotation_invariant():
    p = circle(0.3) @ rotation(0.4, -1.1, 2.0).T + torch.tensor([0.2, 0.1, -0.5], dtype=torch.float64)
    assert torch.allclose(M.menger_curvature(p), torch.full((398,), 1 / 0.3, dtype=torch.float64), rtol=1e-9)
    kfd = M.finite_difference_curvature(p)
    assert torch.allclose(kfd, torch.full_like(kfd, 1 / 0.3), rtol=1e-3)


def test_helix_curvature():
    R, c = 0.2, 0.05
    t = torch.linspace(0, 4 * math.pi, 2000, dtype=torch.float64)
    p = torch.stack([R * t.cos(), R * t.sin(), c * t], -1)
    expected = R / (R ** 2 + c ** 2)
    for k in (M.menger_curvature(p), M.finite_difference_curvature(p)):
        assert torch.allclose(k, torch.full_like(k, expected), rtol=1e-3)


def test_unit_scaling():
    torch.manual_seed(0)
    p = torch.cumsum(torch.randn(40, 3, dtype=torch.float64) * 0.01, 0)
    assert torch.allclose(M.menger_curvature(100 * p), M.menger_curvature(p) / 100, rtol=1e-9)
    # a 50 cm circle: 2 m^-1 > 1 in metres, 0.02 cm^-1 < 1 in centimetres
    big = circle(0.5, n=100)
    assert M.nonsmooth_count_literal(big) == 98
    assert M.nonsmooth_count_literal(big * 100, min_step=1e-2) == 0


def test_single_corner_counts_once():
    leg1 = torch.stack([torch.linspace(0, 0.1, 11, dtype=torch.float64), torch.zeros(11, dtype=torch.float64),
                        torch.zeros(11, dtype=torch.float64)], -1)
    leg2 = torch.stack([torch.full((10,), 0.1, dtype=torch.float64),
                        torch.linspace(0.01, 0.1, 10, dtype=torch.float64), torch.zeros(10, dtype=torch.float64)], -1)
    corner = torch.cat([leg1, leg2])
    assert M.nonsmooth_count_literal(corner) == 1
    assert M.nonsmooth_count_robust(corner) == 1  # the corner lies exactly on the 5 mm grid (s = 10 cm)


def test_parked_gripper_jitter_is_masked():
    g = torch.Generator().manual_seed(1)
    parked = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64) + 1e-6 * torch.randn(100, 3, generator=g,
                                                                                     dtype=torch.float64)
    unmasked = M.menger_curvature(parked, min_step=0.0)
    assert (unmasked > 1.0).float().mean() > 0.5  # without the mask, micro-jitter counts almost everywhere
    assert torch.isnan(M.menger_curvature(parked, min_step=M.LITERAL_MIN_STEP)).all()
    assert M.nonsmooth_count_literal(parked) == 0
    assert M.nonsmooth_count_robust(parked) == 0  # < 5 mm of arc: nothing to resample


def test_robust_small_and_large_circles():
    assert M.nonsmooth_count_robust(circle(0.02)) == 0  # R = 2 cm: 0.5 cm^-1
    small = circle(0.004, turns=3.0)  # R = 4 mm: 2.5 cm^-1 at every resampled point
    n_points = M.resample_arclength(small, M.ROBUST_SPACING).shape[0]
    assert n_points > 10
    assert M.nonsmooth_count_robust(small) == n_points - 2


def _expert_like_path(n=120):
    """A smooth 3-D reach-and-turn path, ~3 mm per step (like a MetaWorld expert)."""
    t = torch.linspace(0, 1, n, dtype=torch.float64)
    return torch.stack([0.3 * t, 0.1 * torch.sin(math.pi * t), 0.05 * t ** 2], -1)


def test_robust_count_monotone_in_jitter_and_chunk_jumps_raise_it():
    path = _expert_like_path()
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(path.shape, generator=g, dtype=torch.float64)
    counts = [M.nonsmooth_count_robust(path + s * noise) for s in (0.0, 0.0005, 0.002, 0.005)]
    assert counts[0] == 0
    assert all(a <= b for a, b in zip(counts, counts[1:])), counts
    assert counts[-1] > counts[1]
    jumps = torch.randn(path.shape[0] // 12 + 1, 3, generator=g, dtype=torch.float64) * 0.005
    chunked = path + jumps.repeat_interleave(12, 0)[: path.shape[0]]
    assert M.nonsmooth_count_robust(chunked) > M.nonsmooth_count_robust(path) + 3


def test_literal_count_saturates_on_sampled_paths():
    # documented behaviour (docs/protocol.md §Calibration on expert paths): a 3 mm-per-step smooth path
    # already exceeds 1 m^-1 at its bends
    path = _expert_like_path()
    assert M.nonsmooth_count_literal(path) > 0.3 * (path.shape[0] - 2)


def test_ldlj_minimum_jerk_matches_analytic():
    analytic = -math.log(720 / 1.875 ** 2)  # -5.322
    p, dt = min_jerk(201)
    # finite differences on 201 samples bias LDLJ by about -0.025 (-5.347); 0.05 is twice that
    assert abs(float(M.ldlj(p, dt)) - analytic) < 0.05
    p, dt = min_jerk(51)
    assert abs(float(M.ldlj(p, dt)) - analytic) < 0.1  # 51 samples: -5.381


def test_ldlj_and_sparc_rank_smooth_above_tremor_and_are_scale_invariant():
    p, dt = min_jerk(201)
    t = torch.arange(201, dtype=torch.float64) * dt
    tremor = p.clone()
    tremor[:, 1] += 0.003 * torch.sin(2 * math.pi * 8 * t)  # 8 Hz, 3 mm tremor
    assert float(M.ldlj(p, dt)) > float(M.ldlj(tremor, dt)) + 1.0
    assert float(M.sparc(p, dt)) > float(M.sparc(tremor, dt))
    assert math.isclose(float(M.ldlj(5 * p, dt)), float(M.ldlj(p, dt)), rel_tol=1e-9)  # amplitude
    p2, dt2 = min_jerk(201, duration=3.0)
    assert math.isclose(float(M.ldlj(p2, dt2)), float(M.ldlj(p, dt)), rel_tol=1e-9)  # duration
    assert math.isclose(float(M.sparc(5 * p, dt)), float(M.sparc(p, dt)), rel_tol=1e-9)
    assert -1.5 < float(M.sparc(p, dt)) < -1.35  # literature: about -1.4


def test_bad_paths_raise():
    with pytest.raises(ValueError, match="shape"):
        M.menger_curvature(torch.zeros(10))
    with pytest.raises(ValueError, match="NaN"):
        M.nonsmooth_count_robust(torch.full((5, 3), float("nan")))
    with pytest.raises(ValueError, match="spacing"):
        M.resample_arclength(torch.zeros(5, 3), 0.0)

"""EDM toolkit: schedules, sigma distributions, scalings and samplers against closed-form Gaussian flows."""

import math

import pytest
import torch

from torchrl_frmd import edm

SIGMA_MIN, SIGMA_MAX = 0.05, 10.0


@pytest.mark.parametrize("name", ["exponential", "karras"])
@pytest.mark.parametrize("n", [1, 2, 10, 40])
def test_schedule_endpoints_and_monotonicity(name, n):
    s = edm.make_schedule(name, n, SIGMA_MIN, SIGMA_MAX, dtype=torch.float64)
    assert s.shape == (n + 1,)
    assert s[0].item() == pytest.approx(SIGMA_MAX) and s[-1].item() == 0.0
    if n > 1:
        assert s[-2].item() == pytest.approx(SIGMA_MIN)
    assert (s[1:] < s[:-1]).all()


def test_log_step_sizes():
    k, e = edm.karras_schedule(10, dtype=torch.float64), edm.exponential_schedule(10, dtype=torch.float64)
    assert torch.allclose(e[:-1].log().diff(), e[:-1].log().diff()[:1].expand(9))  # log-linear: equal steps
    # rho = 7: d ln(sigma)/di = rho*b/(a + i*b) grows in magnitude as sigma falls
    assert (k[:-1].log().diff().abs().diff() > 0).all()


def test_bad_schedule_arguments():
    with pytest.raises(ValueError):
        edm.karras_schedule(0)
    with pytest.raises(ValueError):
        edm.exponential_schedule(5, sigma_min=1.0, sigma_max=0.5)
    with pytest.raises(ValueError, match="unknown schedule"):
        edm.make_schedule("cosine", 5)


def test_log_logistic_matches_its_truncated_cdf():
    gen = torch.Generator().manual_seed(0)
    s = edm.sample_log_logistic((200_000,), generator=gen, dtype=torch.float64)
    assert s.min() >= SIGMA_MIN and s.max() <= SIGMA_MAX
    cdf = lambda v: 1 / (1 + math.exp(-(math.log(v) - 0.5) / 0.5))  # noqa: E731
    lo, hi = cdf(SIGMA_MIN), cdf(SIGMA_MAX)
    for q in [0.1, 0.5, 1.65, 4.0]:
        expected = (cdf(q) - lo) / (hi - lo)
        assert (s <= q).double().mean().item() == pytest.approx(expected, abs=5e-3)


def test_log_normal_moments_and_clamp():
    gen = torch.Generator().manual_seed(1)
    s = edm.sample_log_normal((100_000,), generator=gen, dtype=torch.float64)
    assert s.log().mean().item() == pytest.approx(-1.2, abs=0.02)
    assert s.log().std().item() == pytest.approx(1.2, abs=0.02)
    clamped = edm.sample_log_normal((1000,), sigma_min=0.1, sigma_max=1.0, generator=gen)
    assert clamped.min() >= 0.1 and clamped.max() <= 1.0


def test_trajectory_scalings_are_mpds():
    sigma = torch.tensor([0.05, 1.0, 10.0], dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = edm.trajectory_scalings(sigma)
    assert (c_skip == 0).all() and (c_out == 1).all()
    torch.testing.assert_close(c_in, 1 / (sigma ** 2 + 0.25).sqrt())
    torch.testing.assert_close(c_noise, sigma.log() / 4)


def test_karras_scalings_preserve_unit_variance():
    sigma = torch.logspace(-2, 1, 20, dtype=torch.float64)
    c_skip, c_out, c_in, _ = edm.karras_scalings(sigma, sigma_data=0.5)
    # defining identities (Karras et al. 2022, Table 1): unit-variance input and c_out^2 = sd^2 (1 - c_skip)
    torch.testing.assert_close(c_in ** 2 * (sigma ** 2 + 0.25), torch.ones_like(sigma))
    torch.testing.assert_close(c_out ** 2, 0.25 * (1 - c_skip))
    torch.testing.assert_close(c_skip, 0.25 / (sigma ** 2 + 0.25))
    torch.testing.assert_close(c_out, sigma * 0.5 / (sigma ** 2 + 0.25).sqrt())


@pytest.mark.parametrize("beta,gamma", [(10.0, 0.5), (1.0, 0.5), (3.0, 1.0)])
def test_consistency_boundary_scalings(beta, gamma):
    c_skip, c_out = edm.consistency_scalings(torch.tensor([SIGMA_MIN]), SIGMA_MIN, beta, gamma)
    assert c_skip.item() == 1.0 and c_out.item() == 0.0  # exact, not approximate
    sigma = torch.linspace(SIGMA_MIN, SIGMA_MAX, 200, dtype=torch.float64)
    c_skip, c_out = edm.consistency_scalings(sigma, SIGMA_MIN, beta, gamma)
    assert (c_skip.diff() < 0).all() and (c_out.diff() > 0).all()
    torch.testing.assert_close(c_skip + c_out ** 2, torch.ones_like(sigma))  # gamma^2 + (beta t)^2 over the same
    assert (c_out <= 1).all()


def test_larger_beta_brings_c_out_closer_to_one():
    sigma = torch.tensor([0.2, 1.0, 5.0])
    _, c1 = edm.consistency_scalings(sigma, beta=1.0)
    _, c10 = edm.consistency_scalings(sigma, beta=10.0)
    assert (c10 > c1).all() and (c10[1:] > 0.99).all() and c1[1] < 0.9


# -- samplers against the exact flow of a Gaussian data distribution ----------------------------------
MU = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
STD = torch.tensor([0.3, 0.6, 1.0], dtype=torch.float64)  # diagonal data covariance, different per dim


def gaussian_denoiser(x, sigma):
    """E[x0 | x] for x0 ~ N(MU, diag STD^2), x = x0 + sigma eps (closed form)."""
    var = STD ** 2
    return MU + (x - MU) * var / (var + sigma ** 2)


def exact_flow(x, sigma_from, sigma_to=0.0):
    """Exact probability-flow ODE map for that Gaussian: x(s) = MU + sqrt(var+s^2)/sqrt(var+s0^2) (x - MU)."""
    var = STD ** 2
    return MU + (x - MU) * ((var + sigma_to ** 2) / (var + sigma_from ** 2)).sqrt()


def _prior_samples(n=4000, seed=0):
    gen = torch.Generator().manual_seed(seed)
    eps = torch.randn(n, 12, 3, generator=gen, dtype=torch.float64)
    return MU + (STD ** 2 + SIGMA_MAX ** 2).sqrt() * eps  # the exact marginal at sigma_max


# relative std tolerance at 20 Karras steps: 1st-order solvers shrink the spread by ~7 %, 2nd-order ~1 %
STD_TOL = {"euler": 0.10, "ddim": 0.10, "heun": 0.025, "dpmpp_2m": 0.025}


@pytest.mark.parametrize("method", edm.SAMPLERS)
def test_sampler_gives_right_mean_and_covariance(method):
    """20 Karras steps: mean within 0.03, std within STD_TOL per dim (4000 x 12 samples: Monte-Carlo error
    of the std ~0.3 %, the rest is discretisation)."""
    x = _prior_samples()
    out = edm.sample(gaussian_denoiser, x, edm.karras_schedule(20, dtype=torch.float64), method)
    flat = out.reshape(-1, 3)
    assert (flat.mean(0) - MU).abs().max() < 0.03
    assert ((flat.std(0) - STD).abs() / STD).max() < STD_TOL[method]
    cov = torch.cov(flat.T)
    off_diag = cov - torch.diag(torch.diag(cov))
    assert off_diag.abs().max() < 0.02


@pytest.mark.parametrize("steps", [5, 10])
def test_higher_order_solvers_beat_euler(steps):
    x = _prior_samples(500)
    target = exact_flow(x, SIGMA_MAX)
    sig = edm.karras_schedule(steps, dtype=torch.float64)
    err = {m: (edm.sample(gaussian_denoiser, x, sig, m) - target).abs().mean().item() for m in edm.SAMPLERS}
    assert err["ddim"] == pytest.approx(err["euler"], rel=1e-9)  # algebraically identical here
    assert err["dpmpp_2m"] < 0.5 * err["euler"]
    if steps == 10:
        assert err["heun"] < 0.5 * err["euler"]


def test_ode_step_matches_exact_flow_over_small_interval_and_broadcasts_per_sample():
    """Per-sample sigmas (B, 1, 1) with B not in {1, D}; Heun is 2nd order on a short interval."""
    x = _prior_samples(7)[:, :, :]                      # B=7, H=12, D=3
    s_from = torch.tensor([0.3, 0.5, 1.0, 2.0, 4.0, 6.0, 9.0], dtype=torch.float64)
    s_to = s_from * 0.9
    x = exact_flow(x, SIGMA_MAX, s_from.reshape(7, 1, 1))  # points on the true ODE trajectories
    target = exact_flow(x, s_from.reshape(7, 1, 1), s_to.reshape(7, 1, 1))
    heun = edm.ode_step(gaussian_denoiser, x, s_from, s_to, "heun")
    euler = edm.ode_step(gaussian_denoiser, x, s_from.reshape(7, 1, 1), s_to.reshape(7, 1, 1), "euler")
    assert (heun - target).abs().max() < 1e-3
    assert (heun - target).abs().mean() < (euler - target).abs().mean() / 5
    for i in range(7):  # each sample is stepped with its own sigma, not broadcast against the last dim
        alone = edm.ode_step(gaussian_denoiser, x[i:i + 1], s_from[i], s_to[i], "euler")
        torch.testing.assert_close(alone[0], euler[i])


def test_heun_to_zero_is_euler_and_samples_end_on_denoiser_output():
    x = _prior_samples(3)
    s = torch.full((3,), 0.7, dtype=torch.float64)
    torch.testing.assert_close(edm.ode_step(gaussian_denoiser, x, s, torch.zeros(3, dtype=torch.float64), "heun"),
                               gaussian_denoiser(x, s.reshape(3, 1, 1)))


def test_nfe_counts_denoiser_calls():
    calls = {"n": 0}

    def counting(x, sigma):
        calls["n"] += 1
        return gaussian_denoiser(x, sigma)

    x = _prior_samples(2)
    for method in edm.SAMPLERS:
        calls["n"] = 0
        edm.sample(counting, x, edm.exponential_schedule(10, dtype=torch.float64), method)
        assert calls["n"] == edm.nfe(method, 10), method


def test_sample_rejects_bad_inputs():
    x = _prior_samples(2)
    with pytest.raises(ValueError, match="unknown sampler"):
        edm.sample(gaussian_denoiser, x, edm.karras_schedule(3), "ddpm")
    with pytest.raises(ValueError, match="decrease"):
        edm.sample(gaussian_denoiser, x, torch.tensor([1.0, 2.0, 0.0]), "euler")
    with pytest.raises(ValueError, match="unknown solver"):
        edm.ode_step(gaussian_denoiser, x, 1.0, 0.5, "rk45")


def test_default_beta_confines_the_start_up_inconsistency_to_the_lowest_grid_interval():
    """A student copied from an x0-predicting teacher D starts as f = c_skip x + c_out D ~ (c_skip + c_out) x0
    near the boundary. On the default CD grid (Karras, N = 40, [0.05, 10]) the default beta keeps the gap
    |c_skip + c_out - 1| above 0.05 at one grid level at most (LCM's beta = 10: seven levels, up to 0.25)."""
    grid = edm.karras_schedule(40, 0.05, 10.0)[:-1]  # 40 levels, descending, without the trailing 0
    gap = lambda **kw: (sum(edm.consistency_scalings(grid, **kw)) - 1).abs()  # noqa: E731
    assert int((gap() > 0.05).sum()) <= 1 and float(gap().max()) < 0.1
    assert int((gap(beta=10.0) > 0.05).sum()) >= 6 and float(gap(beta=10.0).max()) > 0.2
    assert float(gap()[-1]) == 0.0  # sigma_min: c_skip = 1, c_out = 0 exactly

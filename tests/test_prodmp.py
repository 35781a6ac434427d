"""ProDMP decoder: boundary conditions, ODE agreement, linearity, fitting, gradients, layouts, compile."""


import pytest
import torch

from torchrl_frmd.prodmp import ProDMPDecoder, integrate_dmp

PRESETS = {
    # name: constructor kwargs
    "metaworld": dict(num_dof=4, num_basis=12, dt=0.0125),
    "metaworld_autoscale": dict(num_dof=4, num_basis=12, dt=0.0125, auto_scale_basis=True),
    "maniskill": dict(num_dof=8, num_basis=12, dt=0.05),
    "surgical": dict(num_dof=3, num_basis=3, dt=0.1, alpha=10.0, alpha_phase=1.0, basis_bandwidth_factor=9.0),
    "absolute_goal": dict(num_dof=2, num_basis=6, dt=0.02, relative_goal=False),
    "outside_basis": dict(num_dof=2, num_basis=8, dt=0.02, num_basis_outside=1, weights_scale=2.0, goal_scale=0.5),
}


def _random_inputs(dec, batch=(5,), seed=0, weight_scale=None):
    gen = torch.Generator().manual_seed(seed)
    params = torch.randn(*batch, dec.num_dof, dec.num_basis + 1, generator=gen, dtype=torch.float64)
    if weight_scale is None:  # raw weights are in the hundreds (docs/prodmp.md §Weight magnitudes and auto-scaling)
        weight_scale = 1.0 if dec.auto_scale_basis else 300.0
    params[..., :-1] *= weight_scale
    y0 = torch.randn(*batch, dec.num_dof, generator=gen, dtype=torch.float64)
    dy0 = torch.randn(*batch, dec.num_dof, generator=gen, dtype=torch.float64)
    return params, y0, dy0


@pytest.fixture(params=list(PRESETS))
def dec(request):
    return ProDMPDecoder(**PRESETS[request.param], dtype=torch.float64)


def test_boundary_conditions_at_t0(dec):
    params, y0, dy0 = _random_inputs(dec)
    pos, vel = dec.decode_at(torch.zeros(1, dtype=torch.float64), params, y0, dy0)
    torch.testing.assert_close(pos[:, 0], y0, atol=1e-5, rtol=0)
    torch.testing.assert_close(vel[:, 0], dy0, atol=1e-5, rtol=0)


def test_extrapolation_to_t0_from_small_times(dec):
    """Positions just after t=0 approach y0 with slope dy0 (independent of the analytic t=0 evaluation)."""
    params, y0, dy0 = _random_inputs(dec)
    h = 1e-4 * dec.tau
    pos, _ = dec.decode_at(torch.tensor([h, 2 * h, 3 * h], dtype=torch.float64), params, y0, dy0)
    f1, f2, f3 = pos.unbind(1)
    extrapolated = 3 * f1 - 3 * f2 + f3                    # quadratic through t = h, 2h, 3h, evaluated at 0
    slope = (-5 * f1 + 8 * f2 - 3 * f3) / (2 * h)          # and its derivative at 0 (error O(h^2 y'''))
    torch.testing.assert_close(extrapolated, y0, atol=1e-6, rtol=0)
    # decode_at Hermite-interpolates the weight basis inside the first grid cell; with auto-scaled weights
    # (effective raw weights ~1e3) that leaves up to ~0.4 % of slope error here: bound 1 %.
    torch.testing.assert_close(slope, dy0, atol=1e-2 * (1 + dy0.abs().max().item()), rtol=0)


def test_closed_form_matches_ode_integration(dec):
    """Eq. (2) against an RK4 integration of the DMP ODE (1) with the same weights (200 RK4 substeps per output step).

    Measured max error ~4e-6 (trapezoid quadrature of the basis at step 2e-4 dominates); bound 2e-5 on
    trajectories of amplitude ~1-5.
    """
    params, y0, dy0 = _random_inputs(dec, batch=(2,))
    closed = dec(params, y0, dy0)
    reference = integrate_dmp(dec, params, y0, dy0, substeps=200)
    assert closed.abs().max() > 0.5  # a non-trivial motion
    assert (closed - reference).abs().max() < 2e-5


def test_velocity_is_derivative_of_position(dec):
    params, y0, dy0 = _random_inputs(dec, batch=(3,))
    h = 1e-6
    _, vel = dec.decode(params, y0, dy0)
    plus, _ = dec.decode_at(dec.times.double() + h, params, y0, dy0)
    minus, _ = dec.decode_at(dec.times.double() - h, params, y0, dy0)
    fd = (plus - minus) / (2 * h)
    # decode_at interpolates the weight basis linearly on the grid, so the central difference across a grid
    # point averages two slopes: allow the grid's curvature error (a few 1e-3 of the speed scale).
    scale = vel.abs().max()
    assert ((fd - vel).abs().max() / scale) < 2e-2


def test_decode_at_output_times_equals_forward(dec):
    params, y0, dy0 = _random_inputs(dec)
    pos, vel = dec.decode(params, y0, dy0)
    pos2, vel2 = dec.decode_at(dec.times.double(), params, y0, dy0)
    torch.testing.assert_close(pos, pos2, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(vel, vel2, atol=1e-8, rtol=1e-8)


def test_linear_in_parameters_and_affine_in_initial_conditions(dec):
    p1, y1, v1 = _random_inputs(dec, seed=1)
    p2, y2, v2 = _random_inputs(dec, seed=2)
    a, b = 0.7, -1.3
    lhs = dec(a * p1 + b * p2, a * y1 + b * y2, a * v1 + b * v2)
    rhs = a * dec(p1, y1, v1) + b * dec(p2, y2, v2)
    torch.testing.assert_close(lhs, rhs, atol=1e-9, rtol=1e-9)
    zero = torch.zeros_like(y1)
    torch.testing.assert_close(dec(p1, zero, zero) + dec(torch.zeros_like(p1), y1, v1), dec(p1, y1, v1))


def test_goal_is_reached_without_weights():
    dec = ProDMPDecoder(num_dof=2, num_basis=5, dt=0.1, traj_steps=60, tau=1.0, dtype=torch.float64)
    params = torch.zeros(1, 2, 6, dtype=torch.float64)
    params[..., -1] = torch.tensor([0.5, -2.0])
    y0 = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    pos = dec(params, y0, torch.zeros_like(y0))
    torch.testing.assert_close(pos[0, -1], y0[0] + params[0, :, -1], atol=1e-6, rtol=0)  # relative goal


def test_fit_reproduces_minimum_jerk_reach():
    """A minimum-jerk reach starting at rest is a smooth curve: 12 basis + goal fit its 12 samples exactly
    (full rank, only the boundary conditions constrain), and 6 basis functions still fit it to 0.5 %."""
    dt, steps = 0.0125, 12
    t = torch.arange(1, steps + 1, dtype=torch.float64) * dt
    T = steps * dt
    u = t / T
    y0 = torch.tensor([[0.2, -0.1, 0.0]], dtype=torch.float64)
    yf = torch.tensor([[0.6, 0.3, -0.5]], dtype=torch.float64)
    reach = y0[:, None] + (yf - y0)[:, None] * (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5)[None, :, None]
    for num_basis, tol in [(12, 1e-6), (6, 2.5e-3)]:  # 2.5e-3 = 0.5 % of the 0.5 reach amplitude
        dec = ProDMPDecoder(num_dof=3, num_basis=num_basis, dt=dt, auto_scale_basis=True, dtype=torch.float64)
        params = dec.fit(reach, y0, torch.zeros_like(y0))
        assert params.shape == (1, 3, num_basis + 1)
        err = (dec(params, y0, torch.zeros_like(y0)) - reach).abs().max()
        assert err < tol, (num_basis, float(err))


def test_fit_of_decoded_chunk_round_trips(dec):
    params, y0, dy0 = _random_inputs(dec)
    pos = dec(params, y0, dy0)
    refit = dec.fit(pos, y0, dy0, reg=1e-14)
    # Unscaled bases have columns ~1e-3 (docs/prodmp.md §Weight magnitudes and auto-scaling), so the ridge
    # term still biases the solution slightly: 1e-4 relative (auto-scaled presets reach ~1e-9).
    assert (dec(refit, y0, dy0) - pos).abs().max() < 1e-4 * (1 + pos.abs().max())


def test_gradients_reach_params_and_initial_conditions():
    dec = ProDMPDecoder(num_dof=4, num_basis=12, dt=0.0125, auto_scale_basis=True)
    params = torch.randn(6, 4, 13, requires_grad=True)
    y0 = torch.randn(6, 4, requires_grad=True)
    dy0 = torch.randn(6, 4, requires_grad=True)
    pos, vel = dec.decode(params, y0, dy0)
    (pos.square().sum() + vel.square().sum()).backward()
    for t in (params, y0, dy0):
        assert t.grad is not None and t.grad.abs().sum() > 0
    assert not any(b.requires_grad for b in dec.buffers())


def test_layouts_and_batch_dims():
    dec = ProDMPDecoder(num_dof=3, num_basis=4, dt=0.05)
    params = torch.randn(2, 5, 3, 5)
    y0, dy0 = torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    pos = dec(params, y0, dy0)
    assert pos.shape == (2, 5, 12, 3)
    torch.testing.assert_close(dec(params.flatten(-2), y0, dy0), pos)
    torch.testing.assert_close(dec(params[1, 2], y0[1, 2], dy0[1, 2]), pos[1, 2])
    assert dec.num_params == 15


@pytest.mark.parametrize("bad", [(4, 3, 6), (4, 14)])
def test_bad_param_shape_raises(bad):
    dec = ProDMPDecoder(num_dof=3, num_basis=4, dt=0.05)
    with pytest.raises(ValueError, match="params must have shape"):
        dec(torch.randn(*bad), torch.zeros(4, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="num_dof"):
        dec(torch.randn(4, 3, 5), torch.zeros(4, 2), torch.zeros(4, 2))


def test_bad_constructor_args_raise():
    with pytest.raises(ValueError):
        ProDMPDecoder(num_dof=0)
    with pytest.raises(ValueError):
        ProDMPDecoder(num_dof=2, dt=-1.0)


def test_auto_scale_factors_match_mp_pytorch_magnitudes():
    """Parity with MP_PyTorch's auto-scale factors (docs/prodmp.md §Weight magnitudes and auto-scaling, dt=0.1,
    T=12, tau=1.2), which used a 0.01 s trapezoid; our finer quadrature agrees to within 1.5 %."""
    dec = ProDMPDecoder(num_dof=1, num_basis=12, dt=0.1, auto_scale_basis=True, dtype=torch.float64)
    expected = torch.tensor([772, 538, 647, 776, 931, 1116, 1339, 1606, 1927, 2312, 2763, 1720], dtype=torch.float64)
    assert ((dec.weight_scale - expected).abs() / expected).max() < 0.015
    surgical = ProDMPDecoder(num_dof=1, num_basis=3, dt=0.1, alpha=10.0, alpha_phase=1.0,
                             basis_bandwidth_factor=9.0, auto_scale_basis=True, dtype=torch.float64)
    expected = torch.tensor([61.7, 60.7, 92.5], dtype=torch.float64)
    assert ((surgical.weight_scale - expected).abs() / expected).max() < 0.015
    # goal column at the output times: 0.28, 0.62, 0.82, 0.92, 0.97, 0.99 (docs/prodmp.md, same section)
    torch.testing.assert_close(dec.pos_g[:6], torch.tensor([0.28, 0.62, 0.82, 0.92, 0.97, 0.99], dtype=torch.float64),
                               atol=6e-3, rtol=0)


def test_dtype_and_device_moves():
    dec = ProDMPDecoder(num_dof=2, num_basis=4, dt=0.05)
    assert dec.pos_w.dtype == torch.float32
    assert dec.double().pos_w.dtype == torch.float64


def test_compiles_without_graph_breaks():
    """The decoder traces as one graph (no host syncs, no Python loops over data) under torch.compile."""
    dec = ProDMPDecoder(num_dof=4, num_basis=12, dt=0.0125, auto_scale_basis=True)
    params, y0, dy0 = torch.randn(3, 4, 13), torch.randn(3, 4), torch.randn(3, 4)
    compiled = torch.compile(dec.decode, backend="eager", fullgraph=True)
    pos, vel = compiled(params, y0, dy0)
    ref_pos, ref_vel = dec.decode(params, y0, dy0)
    torch.testing.assert_close(pos, ref_pos)
    torch.testing.assert_close(vel, ref_vel)

"""Normalizer: the fused multiply-add maps equal the closed forms, and loading statistics refreshes them."""

import pickle

import pytest
import torch

from torchrl_frmd.normalize import Normalizer, init_conditions


def _norm(seed: int) -> Normalizer:
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(200, 7, generator=g) * 3 + 1, torch.rand(200, 3, generator=g) * 4 - 1
    return Normalizer.from_data(obs, act)


def test_fused_maps_equal_the_closed_forms():
    norm = _norm(0)
    g = torch.Generator().manual_seed(1)
    obs, act = torch.randn(5, 3, 7, generator=g), torch.rand(5, 12, 3, generator=g) * 4 - 1
    lo, hi = norm.action_min, norm.action_max
    torch.testing.assert_close(norm.normalize_obs(obs), (obs - norm.obs_loc) / norm.obs_scale, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(norm.normalize_action(act), 2 * (act - lo) / (hi - lo) - 1, atol=1e-6, rtol=1e-6)
    a = torch.rand(5, 12, 3, generator=g) * 2 - 1
    torch.testing.assert_close(norm.unnormalize_action(a), (a + 1) / 2 * (hi - lo) + lo, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(norm.unnormalize_action(norm.normalize_action(act)), act, atol=1e-5, rtol=1e-5)


def test_state_dict_holds_only_the_statistics_and_loading_refreshes_the_maps():
    a, b = _norm(0), _norm(5)
    assert set(a.state_dict()) == {"obs_loc", "obs_scale", "action_min", "action_max"}  # checkpoints unchanged
    x = torch.randn(4, 3)
    assert not torch.allclose(a.normalize_action(x), b.normalize_action(x))
    a.load_state_dict(b.state_dict())
    for fn in ("normalize_action", "unnormalize_action"):
        torch.testing.assert_close(getattr(a, fn)(x), getattr(b, fn)(x), atol=0, rtol=0)
    o = torch.randn(4, 7)
    torch.testing.assert_close(a.normalize_obs(o), b.normalize_obs(o), atol=0, rtol=0)


def test_a_constant_action_dim_keeps_its_value_as_the_range_and_normalises_to_zero():
    # MetaWorld's drawer-open demos command the gripper at -1 throughout: the range (and so the policy's spec and
    # clip) must not widen past what the env accepts (-1.0001 is outside MetaWorld's [-1, 1] action space)
    act = torch.stack([torch.linspace(-0.5, 0.5, 50), torch.full((50,), -1.0)], -1)
    norm = Normalizer.from_data(torch.randn(50, 4), act)
    assert norm.action_min.tolist() == [-0.5, -1.0] and norm.action_max.tolist() == [0.5, -1.0]
    torch.testing.assert_close(norm.normalize_action(act)[:, 1], torch.zeros(50))
    assert torch.isfinite(norm.normalize_action(act)).all()
    wide = torch.tensor([[0.2, 1.0], [0.2, -1.0]])  # a normalised output anywhere in [-1, 1] stays near the constant
    assert (norm.unnormalize_action(wide)[:, 1] + 1).abs().max() <= 1e-4 + 1e-7
    with pytest.raises(ValueError, match="action_max must be >= action_min"):
        Normalizer(torch.zeros(2), torch.ones(2), torch.ones(1), torch.zeros(1))


def test_init_conditions_accept_integer_and_float_counts():
    prev = torch.tensor([[[0.0, 0.0], [0.1, -0.2]], [[0.3, 0.3], [0.5, 0.1]], [[1.0, 1.0], [2.0, 2.0]]])
    for counts in (torch.tensor([[2], [1], [0]]), torch.tensor([2.0, 1.0, 0.0])):
        pos, vel = init_conditions(prev, counts, dt=0.1)
        torch.testing.assert_close(pos, torch.tensor([[0.1, -0.2], [0.5, 0.1], [0.0, 0.0]]))
        torch.testing.assert_close(vel, torch.tensor([[1.0, -2.0], [0.0, 0.0], [0.0, 0.0]]))


def test_normalizer_and_policies_pickle():
    """Multi-process collectors and spawn workers pickle the policy: no lambdas in the module's hooks."""
    from torchrl_frmd.actor import ConsistencyModel, FRMDActor
    from torchrl_frmd.networks import MPDDenoiser

    norm = _norm(0)
    clone = pickle.loads(pickle.dumps(norm))
    x = torch.randn(4, 3)
    torch.testing.assert_close(clone.normalize_action(x), norm.normalize_action(x), atol=0, rtol=0)
    clone.load_state_dict(_norm(5).state_dict())  # the hook survives the round trip
    torch.testing.assert_close(clone.normalize_action(x), _norm(5).normalize_action(x), atol=0, rtol=0)
    actor = FRMDActor(ConsistencyModel(MPDDenoiser(7, 3, dt=0.1, n_layers=1, d_model=16, n_heads=2)), norm, 0.1)
    pickle.loads(pickle.dumps(actor))

"""What every loss does with its batch, as a TorchRL user feeds it: any leading batch dims, a missing key named,
a NaN/inf window refused (``torchrl_frmd.screen.read_windows``), for the three losses of the package."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicyLoss, DiffusionUnet
from torchrl_frmd.losses import ConsistencyDistillationLoss, MPDLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.screen import MissingKeyError

S, D, H = 5, 2, 12


def _denoiser():
    return MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2, dropout_attn=0.0)


def _mpd():
    return MPDLoss(_denoiser())


def _cd():
    loss = ConsistencyDistillationLoss.from_teacher(_denoiser(), num_scales=10)
    SoftUpdate(loss, eps=0.95)
    return loss


def _dp():
    return DiffusionPolicyLoss(DiffusionUnet(S, D, down_dims=(16, 32, 64)))


LOSSES = {"MPDLoss": (_mpd, "loss_diffusion"), "ConsistencyDistillationLoss": (_cd, "loss_consistency"),
          "DiffusionPolicyLoss": (_dp, "loss_diffusion")}


def _batch(b=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(b, H, dtype=torch.bool)
    pad[0, 8:] = True
    return TensorDict({"observation": torch.randn(b, 3, S, generator=g),
                       "action_chunk": torch.rand(b, H, D, generator=g) * 2 - 1, "action_is_pad": pad,
                       ("mp", "init_pos"): torch.rand(b, D, generator=g) * 0.1,
                       ("mp", "init_vel"): torch.randn(b, D, generator=g) * 0.1}, [b])


@pytest.fixture(params=sorted(LOSSES))
def loss_and_key(request):
    torch.manual_seed(0)
    make, key = LOSSES[request.param]
    return request.param, make().eval(), key


def test_any_leading_batch_dims_give_the_flat_batch_loss(loss_and_key):
    name, loss, key = loss_and_key
    flat = _batch(16)
    torch.manual_seed(1)
    want = loss(flat)[key]
    torch.manual_seed(1)
    got = loss(flat.reshape(2, 8))[key]  # the same windows, the same draws: the same loss
    torch.testing.assert_close(got, want)
    with pytest.raises(ValueError, match=rf"{name}: 'action_chunk' must be \(\*B, H, D\)"):
        loss(TensorDict({**flat.to_dict(), "action_chunk": flat["action_chunk"].flatten(1)}, [16]))


@pytest.mark.parametrize("missing", ["action_chunk", "observation"])
def test_a_missing_key_is_named_with_the_loss(loss_and_key, missing):
    name, loss, _ = loss_and_key
    td = _batch(4)
    del td[missing]
    with pytest.raises(KeyError) as err:
        loss(td)
    msg = str(err.value)
    assert isinstance(err.value, MissingKeyError) and msg.startswith(f"{name} needs '{missing}'"), msg
    assert "'action_is_pad'" in msg  # and what the batch has


def test_a_missing_initial_condition_is_named(loss_and_key):
    name, loss, _ = loss_and_key
    if name == "DiffusionPolicyLoss":
        pytest.skip("Diffusion Policy reads no ProDMP initial conditions")
    td = _batch(4)
    del td["mp", "init_vel"]
    with pytest.raises(KeyError, match=rf"{name} needs \('mp', 'init_vel'\)"):
        loss(td)


def test_an_empty_trainer_batch_says_what_to_register(loss_and_key):
    """What ``torchrl.trainers.Trainer`` hands the loss when no hook samples the replay buffer."""
    name, loss, _ = loss_and_key
    with pytest.raises(KeyError, match=rf"{name} needs 'action_chunk'.*no entries.*'process_optim_batch' hook"):
        loss(TensorDict(batch_size=[1]))


@pytest.mark.parametrize("key,where", [("action_chunk", "all"), ("observation", (1, 2))])
def test_non_finite_inputs_are_refused_with_the_batch_elements(loss_and_key, key, where):
    name, loss, _ = loss_and_key
    td = _batch(16).reshape(2, 8)
    if where == "all":
        td[key] = torch.full_like(td[key], float("nan"))
        expect = r"\[\(0, 0\), \(0, 1\).* and 8 more\)"
    else:
        td[key][where][0, 0] = float("inf")
        expect = r"\[\(1, 2\)\]\)"
    with pytest.raises(ValueError, match=rf"{name}: '{key}' holds NaN or inf values \(batch elements {expect}"):
        loss(td)

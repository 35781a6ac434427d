"""The policies' TensorDict contract: renamable keys, the chunk spec, and one set of input checks on every path.

What must hold: ``in_keys`` / ``out_keys`` are the truth (``set_keys`` and assignment rename what the policy reads
and writes, and ``sequential()`` follows, also after a part is renamed); every policy and the ProDMP decoder
module carry a ``Composite`` spec that the chunk is projected onto; and the single module (eager and compiled)
and its composition (``sequential()``) refuse the same bad inputs with the same messages, warn on an observation
far outside the demo range and never emit a non-finite action.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiStepActorWrapper

from torchrl_frmd import keys as K
from torchrl_frmd.actor import ConsistencyModel, FRMDActor
from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionUnet
from torchrl_frmd.modules import ProDMPDecoderModule
from torchrl_frmd.sequential import PolicySequential
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.prodmp import ProDMPDecoder
from torchrl_frmd.screen import FarObservationWarning
from torchrl_frmd.teacher import MPDTeacher

S, D, H, DT = 5, 2, 12, 0.1


def _normalizer():
    g = torch.Generator().manual_seed(1)
    return Normalizer(torch.randn(S, generator=g), torch.rand(S, generator=g) + 0.5, -torch.full((D,), 2.0),
                      torch.full((D,), 3.0))


def _policy(kind: str, **kw):
    torch.manual_seed(0)
    if kind == "dp":
        return DiffusionPolicy(DiffusionUnet(S, D, down_dims=(16, 32, 64)), _normalizer(), dt=DT, num_steps=2,
                               **kw).eval()
    net = MPDDenoiser(S, D, dt=DT, n_layers=1, d_model=16, n_heads=2, dropout_attn=0.0)
    if kind == "teacher":
        return MPDTeacher(net, _normalizer(), dt=DT, num_steps=2, **kw).eval()
    return FRMDActor(ConsistencyModel(net), _normalizer(), DT, **kw).eval()


def _td(b=4):
    g = torch.Generator().manual_seed(0)
    return TensorDict({"observation": torch.randn(b, 3, S, generator=g),
                       ("mp", "prev_action"): torch.rand(b, 2, D, generator=g) * 0.2,
                       ("mp", "num_prev"): torch.full((b, 1), 2)}, [b])


def _call(path, td):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return path(td)


# ------------------------------------------------------------------------------------------------ keys
@pytest.mark.parametrize("kind", ["frmd", "teacher", "dp"])
def test_set_keys_renames_what_the_policy_reads_and_writes(kind):
    pol = _policy(kind)
    ref = _call(pol, _td())["action_chunk"]
    assert pol.set_keys(observation="obs", prev_action=("hist", "prev"), num_prev="count",
                        action_chunk="my_chunk") is pol
    assert pol.in_keys == ["obs", ("hist", "prev"), "count", "is_init"] and pol.out_keys[0] == "my_chunk"
    td = _td().rename_key_("observation", "obs").rename_key_(("mp", "prev_action"), ("hist", "prev"))
    td.rename_key_(("mp", "num_prev"), "count")
    out = _call(pol, td)
    assert "action_chunk" not in out.keys() and torch.equal(out["my_chunk"], ref)
    with pytest.raises(KeyError, match="'obs'"):
        pol(_td())  # the old key is no longer read
    with pytest.raises(ValueError, match="no entries"):
        pol.set_keys(obs="x")
    assert pol.set_keys(observation=None).in_keys[0] == "observation"  # None restores the default


@pytest.mark.parametrize("kind", ["frmd", "teacher", "dp"])
def test_in_keys_name_everything_the_policy_reads(kind):
    # an episode start flagged by InitTracker's is_init overrides a stale num_prev: selecting in_keys keeps it
    pol = _policy(kind)
    td = _td()
    td["is_init"] = torch.ones(4, 1, dtype=torch.bool)
    full = _call(pol, td.clone())["action_chunk"]
    assert "is_init" in pol.in_keys
    torch.testing.assert_close(_call(pol, td.select(*pol.in_keys))["action_chunk"], full)
    if kind != "dp":  # the same through the parts
        torch.testing.assert_close(_call(pol.sequential(), td.select(*pol.sequential().in_keys))["action_chunk"],
                                   full, atol=1e-5, rtol=1e-5)
    fresh = _td()
    fresh["mp", "num_prev"].zero_()  # what is_init says, told by num_prev instead
    torch.testing.assert_close(_call(pol, fresh)["action_chunk"], full)


def test_assigning_in_keys_renames_the_entries_in_order():
    actor = _policy("frmd")
    actor.in_keys = ["obs", K.PREV_ACTION, K.NUM_PREV, "is_init"]
    assert actor.key("observation") == "obs"
    out = _call(actor, _td().rename_key_("observation", "obs"))
    assert out["action_chunk"].shape == (4, H, D)
    actor.out_keys = ["chunk", K.MP_PARAMS]
    assert "chunk" in _call(actor, _td().rename_key_("observation", "obs")).keys()
    with pytest.raises(ValueError, match="reads 4 entries"):
        actor.in_keys = ["obs"]


@pytest.mark.parametrize("kind", ["frmd", "teacher"])
def test_the_sequential_follows_renamed_parts_and_the_policy_keys(kind):
    pol = _policy(kind)
    seq = pol.sequential()
    assert isinstance(seq, PolicySequential)
    seq[-1].set_keys(action_chunk="my_chunk")
    assert "my_chunk" in seq.out_keys and "action_chunk" not in seq.out_keys
    td = _td()
    td["is_init"] = torch.ones(4, 1, dtype=torch.bool)
    wrapper = MultiStepActorWrapper(seq, n_steps=H, action_keys=["action"])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = wrapper(td.clone())
    torch.testing.assert_close(out["action"], out["my_chunk"][:, 0])
    # the policy's own renames reach the parts of its sequential; set_keys on the sequential renames them all
    pol.set_keys(observation="obs", action_chunk="chunk")
    seq2 = pol.sequential()
    assert seq2.in_keys[0] == "obs" and "chunk" in seq2.out_keys and seq2[-1].key("observation") == "obs"
    seq2.set_keys(observation="o2", params=("mp", "w"))
    assert seq2.in_keys[0] == "o2" and ("mp", "w") in seq2.out_keys and seq2[4].in_keys[0] == ("mp", "w")
    out = _call(seq2, _td().rename_key_("observation", "o2"))
    torch.testing.assert_close(out["chunk"], _call(pol, _td().rename_key_("observation", "obs"))["chunk"],
                               atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------------ spec
@pytest.mark.parametrize("kind", ["frmd", "teacher", "dp"])
def test_every_policy_has_a_bounded_chunk_spec_that_clipping_projects_onto(kind):
    pol = _policy(kind)
    spec = pol.spec
    assert isinstance(spec, Composite) and list(spec.keys()) == ["action_chunk"]
    leaf = spec["action_chunk"]
    assert isinstance(leaf, Bounded) and leaf.shape == (H, D)
    norm = pol.normalizer
    assert torch.equal(leaf.space.low, norm.action_min.expand(H, D)) and torch.equal(leaf.space.high,
                                                                                     norm.action_max.expand(H, D))
    td = _td()
    td["observation"] = td["observation"] * 50  # far outside the data: an extrapolating chunk, projected
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FarObservationWarning)
        chunk = _call(pol, td)["action_chunk"]
    assert bool(leaf.is_in(chunk)) and spec.is_in(TensorDict({"action_chunk": chunk[0]}, []))
    unclipped = _policy(kind, clip=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FarObservationWarning)
        raw = _call(unclipped, td)["action_chunk"]
    torch.testing.assert_close(chunk, leaf.project(raw))
    assert pol.set_keys(action_chunk="c").spec["c"].shape == (H, D)


def test_the_spec_follows_upsampling_and_the_decoder_module_has_one():
    actor = _policy("frmd", upsample=3)
    assert actor.spec["action_chunk"].shape == (3 * H, D)
    seq = actor.sequential()
    assert seq.spec["action_chunk"].shape == (3 * H, D)
    torch.testing.assert_close(seq.spec["action_chunk"].space.high, actor.spec["action_chunk"].space.high)
    dec = seq[4]
    assert isinstance(dec, ProDMPDecoderModule) and isinstance(dec.spec["mp", "positions"], Bounded)
    assert dec.spec["mp", "positions"].shape == (3 * H, D)  # normalised units: the demo range is [-1, 1]
    assert float(dec.spec["mp", "positions"].space.high.max()) == 1.0
    plain = ProDMPDecoderModule(ProDMPDecoder(D, dt=DT), velocities=True).set_keys(positions="p")
    assert set(plain.spec.keys(True, True)) == {"p", ("mp", "velocities")} and plain.spec["p"].shape == (H, D)


# --------------------------------------------------------------------------- one set of checks, every path
def _bad(case):
    td = _td()
    if case == "missing_obs":
        del td["observation"]
    elif case == "obs_width":
        td["observation"] = torch.zeros(4, 3, S + 1)
    elif case == "single_frame":
        td["observation"] = torch.zeros(4, S)
    elif case == "frames":
        td["observation"] = torch.zeros(4, 2, S)
    elif case == "prev_width":
        td["mp", "prev_action"] = torch.zeros(4, 2, D + 1)
    elif case == "missing_count":
        del td["mp", "num_prev"]
    elif case == "count_7":
        td["mp", "num_prev"][2] = 7
    elif case == "count_neg":
        td["mp", "num_prev"][1] = -1
    elif case == "count_half":
        td["mp", "num_prev"] = torch.full((4, 1), 1.0)
        td["mp", "num_prev"][3] = 1.5
    elif case == "nan_obs":
        td["observation"][1, 2, 0] = float("nan")
    elif case == "inf_obs":
        td["observation"][3, 0, 4] = float("-inf")
    elif case == "nan_prev":
        td["mp", "prev_action"][2, 0, 1] = float("nan")
    return td


CASES = ["missing_obs", "obs_width", "single_frame", "frames", "prev_width", "missing_count", "count_7",
         "count_neg", "count_half", "nan_obs", "inf_obs", "nan_prev"]


def _refusal(path, td):
    with pytest.raises((KeyError, ValueError)) as err:
        _call(path, td)
    return type(err.value), str(err.value)


@pytest.fixture(scope="module", params=["frmd", "teacher"])
def paths(request):
    """The single module eager, the same compiled, and the composed sequential of one policy."""
    eager = _policy(request.param)
    compiled = _policy(request.param).compile("jit")
    return {"single": eager, "compiled": compiled, "composed": eager.sequential()}


@pytest.mark.parametrize("case", CASES)
def test_composed_and_single_paths_refuse_the_same_inputs_with_the_same_messages(paths, case):
    got = {name: _refusal(path, _bad(case)) for name, path in paths.items()}
    assert got["composed"] == got["single"] == got["compiled"], got
    kind, msg = got["single"]
    expect = {"missing_obs": "'observation'", "obs_width": "(*B, 3, 5)", "single_frame": "(4, 5)",
              "frames": "(4, 2, 5)", "prev_width": "(*B, 2, 2)", "missing_count": "'num_prev'",
              "count_7": "[7] at batch elements [2]", "count_neg": "[-1] at batch elements [1]",
              "count_half": "[1.5] at batch elements [3]",
              "nan_obs": "'observation' is NaN or inf at batch elements [1]",
              "inf_obs": "'observation' is NaN or inf at batch elements [3]",
              "nan_prev": "'prev_action') is NaN or inf at batch elements [2]"}[case]
    assert expect in msg


def test_a_single_frame_is_refused_by_a_history_policy_and_accepted_by_a_one_frame_one():
    """The message lists exactly the shapes the policy accepts: ``(*B, S)`` only for a policy trained on one frame."""
    _, msg = _refusal(_policy("frmd"), _bad("single_frame"))
    assert "expected (*B, 3, 5):" in msg and "or (*B, 5)" not in msg
    torch.manual_seed(0)
    net = MPDDenoiser(S, D, dt=DT, obs_frames=1, n_layers=1, d_model=16, n_heads=2)
    one = FRMDActor(ConsistencyModel(net), _normalizer(), DT).eval()
    td = _td()
    frames = _call(one, td.set("observation", td["observation"][:, -1:]).clone())["action_chunk"]
    flat = _call(one, td.set("observation", td["observation"][:, -1]))["action_chunk"]
    assert torch.equal(frames, flat)
    torch.testing.assert_close(_call(one.sequential(), td.clone())["action_chunk"], flat, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("value", [1e6, 1e15])
@pytest.mark.parametrize("path", ["single", "compiled", "composed"])
def test_an_observation_far_outside_the_demo_range_warns_and_never_gives_a_nonfinite_action(paths, path, value):
    td = _td()
    td["observation"][2, 1, 3] = value
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        try:
            chunk = _call(paths[path], td)["action_chunk"]
        except ValueError as err:  # a chunk that came out NaN is refused, naming the element
            assert "batch elements [2]" in str(err)
        else:
            assert torch.isfinite(chunk).all()
    far = [w for w in rec if issubclass(w.category, FarObservationWarning)]
    assert len(far) == 1 and "batch elements [2]" in str(far[0].message)
    assert "'observation'" in str(far[0].message) and "far_observation=None" in str(far[0].message)


@pytest.mark.parametrize("path", ["single", "composed"])
def test_the_far_observation_threshold_is_configurable_and_can_be_turned_off(path):
    td = _td()
    td["observation"][0, 0, 0] = 1e6
    for far, warns in [(None, False), (1e9, False), (1e3, True), (10.0, True)]:
        pol = _policy("frmd", far_observation=far)
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            _call(pol if path == "single" else pol.sequential(), td.clone())
        assert any(issubclass(w.category, FarObservationWarning) for w in rec) == warns, far
    with warnings.catch_warnings(record=True) as rec:  # ordinary inputs never warn at the default threshold
        warnings.simplefilter("always")
        _call(_policy("frmd"), _td())
    assert not any(issubclass(w.category, FarObservationWarning) for w in rec)


def test_a_nonfinite_chunk_gets_the_same_message_on_both_paths():
    actor = _policy("frmd", far_observation=None)
    with torch.no_grad():
        for p in actor.consistency_model.denoiser.head.parameters():
            p.fill_(float("nan"))  # any finite input now gives a NaN chunk
    got = {name: _refusal(path, _td()) for name, path in [("single", actor), ("composed", actor.sequential())]}
    assert got["single"] == got["composed"]
    assert "the chunk it computed from finite inputs is NaN or inf at batch elements [0, 1, 2, 3]" in got["single"][1]


@pytest.mark.parametrize("module", ["policy", "modules", "actor", "teacher", "baselines.diffusion_policy", "screen"])
def test_every_public_policy_class_has_a_runnable_example(module):
    """``docs/api.md`` shows each public class's ``Examples:`` (``docs/make_api.py``); the doctests run them."""
    import importlib
    import inspect

    mod = importlib.import_module(f"torchrl_frmd.{module}")
    classes = [n for n in mod.__all__ if inspect.isclass(getattr(mod, n))]
    assert classes and [n for n in classes if "\n    Examples:\n" not in (getattr(mod, n).__doc__ or "")] == []


def test_the_sequential_selects_out_keys_like_a_tensordict_sequential():
    seq = _policy("frmd").sequential().select_out_keys("action_chunk")
    assert seq.out_keys == ["action_chunk"]
    out = _call(seq, _td())
    assert "action_chunk" in out.keys() and ("mp", "embedding") not in out.keys(True)
    assert ("mp", "embedding") in seq.reset_out_keys().out_keys

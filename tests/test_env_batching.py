"""``MultiStepActorWrapper(policy, n_steps=12)`` over every env batching a TorchRL user reaches for (issue 19).

Settings: a single unbatched ``make_env`` (a TorchRL limitation, pinned with its work-around), ``SerialEnv``,
``ParallelEnv``, ``Collector``, ``MultiSyncCollector`` and ``MultiAsyncCollector``; MetaWorld reach-v3 with tiny
randomly initialised policies. The two sub-envs have episodes of 10 and 16 steps, so their resets fall at
different steps: each test checks that a chunk is planned every 12 steps, that every episode starts a new
chunk, and (where the policy runs in this process) that a reset re-plans that sub-env only.
"""

from __future__ import annotations

import doctest
import functools
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import pytest  # noqa: E402
import torch  # noqa: E402
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402
from torchrl.modules import MultiStepActorWrapper  # noqa: E402

from torchrl_frmd.actor import ConsistencyModel, FRMDActor  # noqa: E402
from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy, DiffusionUnet  # noqa: E402
from torchrl_frmd.envs import batched_env, make_batched_env, make_env  # noqa: E402
from torchrl_frmd.networks import MPDDenoiser  # noqa: E402
from torchrl_frmd.normalize import Normalizer  # noqa: E402
from torchrl_frmd.teacher import MPDTeacher  # noqa: E402

TASK, S, D, H, DT = "metaworld/reach-v3", 39, 4, 12, 0.0125
EPISODE = (10, 16)  # episode lengths of sub-env 0 and 1
STEPS = 24
DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"


def _policy(kind: str = "frmd"):
    torch.manual_seed(0)
    norm = Normalizer.identity(S, D)
    if kind == "dp":
        return DiffusionPolicy(DiffusionUnet(S, D, down_dims=(16, 32, 64)), norm, dt=DT, num_steps=2).eval()
    net = MPDDenoiser(S, D, dt=DT, n_layers=1, d_model=16, n_heads=2)
    if kind == "teacher":
        return MPDTeacher(net, norm, dt=DT, num_steps=2).eval()
    return FRMDActor(ConsistencyModel(net), norm, dt=DT).eval()


def _env_fns():
    """Two reach-v3 factories with episodes of ``EPISODE`` steps (distinct seeds)."""
    return [functools.partial(make_env, TASK, seed=i, max_steps=n, terminate_on_success=False)
            for i, n in enumerate(EPISODE)]


def _expected_counter(n: int, steps: int = STEPS) -> list[int]:
    """What ``"counter"`` reads at each step of a sub-env with ``n``-step episodes: 1 starts a chunk."""
    return [(t % n) % H + 1 for t in range(steps)]


def _record_calls(policy):
    """The (step_count of each sub-env the call planned for) of every policy call."""
    calls = []
    policy.register_forward_pre_hook(lambda module, args: calls.append(args[0]["step_count"].flatten().tolist()))
    return calls


def _check_rollout(td):
    """``td`` (2, T): counter, chunk reuse and the executed action of a wrapped rollout."""
    T = td.shape[1]
    for i, n in enumerate(EPISODE):
        assert td["step_count"][i, :, 0].tolist() == [t % n for t in range(T)]
        assert td["counter"][i, :, 0].tolist() == _expected_counter(n, T)
    assert td["action_chunk"].shape == (2, T, H, D) and td["action"].shape == (2, T, D)
    idx = (td["counter"].long() - 1)[..., None].expand(-1, -1, 1, D)  # (2, T, 1, D)
    assert torch.equal(td["action"], td["action_chunk"].gather(2, idx).squeeze(2))  # action = chunk[counter - 1]
    kept = td["counter"][:, 1:, 0] > 1  # (2, T-1): no new chunk at these steps
    assert torch.equal(td["action_chunk"][:, 1:][kept], td["action_chunk"][:, :-1][kept])
    assert bool(td["action"].isfinite().all())


# the policy calls of a 24-step rollout: both sub-envs at step 0; sub-env 0 alone at its resets (steps 10, 20);
# sub-env 1 alone at step 12 (its chunk is used up) and at its reset (step 16)
EXPECTED_CALLS = [[0, 0], [0], [12], [0], [0]]


@pytest.fixture(scope="module")
def parallel_env():
    env = batched_env(_env_fns(), parallel=True)
    yield env
    if not env.is_closed:
        env.close()


# --------------------------------------------------------------------------------------------- unbatched
def test_unbatched_env_needs_a_batch_dim_and_make_batched_env_of_one_gives_it():
    """TorchRL 0.14.1: on a batch-[] env the wrapper's re-planning mask is 0-dim and indexing with it adds a
    dim, so its cache gets the wrong rank (``docs/design.md`` §Env batching reproduces it without this
    project). Pinned, so the work-around can go when TorchRL fixes it; the work-around itself must replan."""
    policy = MultiStepActorWrapper(_policy(), n_steps=H)
    with torch.no_grad():
        env = make_env(TASK, max_steps=EPISODE[0], terminate_on_success=False)
        with pytest.raises(RuntimeError, match=r"doesn't match the n_steps argument \(12\).*\[1, 12, 4\]"):
            env.rollout(2, policy, break_when_any_done=False)
        env.close()
        env = make_batched_env(TASK, 1, max_steps=EPISODE[0], terminate_on_success=False)
        td = env.rollout(STEPS, policy, break_when_any_done=False)
        env.close()
    assert td.shape == (1, STEPS) and td["counter"][0, :, 0].tolist() == _expected_counter(EPISODE[0])


# --------------------------------------------------------------------------------------------- batched envs
@pytest.mark.parametrize("kind", ["frmd", "teacher", "dp"])
def test_serial_env_replans_every_12_steps_and_each_sub_env_at_its_own_reset(kind):
    actor = _policy(kind)
    calls = _record_calls(actor)
    env = batched_env(_env_fns())
    try:
        with torch.no_grad():
            td = env.rollout(STEPS, MultiStepActorWrapper(actor, n_steps=H), break_when_any_done=False)
    finally:
        env.close()
    _check_rollout(td)
    assert calls == EXPECTED_CALLS


@pytest.mark.parametrize("kind", ["frmd", "teacher", "dp"])
def test_parallel_env_replans_every_12_steps_and_each_sub_env_at_its_own_reset(parallel_env, kind):
    """A ParallelEnv with shared buffers drops the wrapper's cache between steps ("partial is_init signal");
    ``torchrl_frmd.envs.batched_env`` builds it without them."""
    actor = _policy(kind)
    calls = _record_calls(actor)
    with torch.no_grad():
        td = parallel_env.rollout(STEPS, MultiStepActorWrapper(actor, n_steps=H), break_when_any_done=False)
    _check_rollout(td)
    assert calls == EXPECTED_CALLS


def test_make_batched_env_parallel_keeps_the_chunk_cache():
    env = make_batched_env(TASK, 2, parallel=True, max_steps=5)  # built, not started: no worker process yet
    assert isinstance(env, ParallelEnv) and not env._use_buffers  # the setting that carries the cache


# --------------------------------------------------------------------------------------------- collectors
def test_collector_on_a_parallel_env(parallel_env):
    actor = _policy()
    collector = Collector(parallel_env, MultiStepActorWrapper(actor, n_steps=H), frames_per_batch=2 * STEPS,
                          total_frames=2 * STEPS)
    calls = _record_calls(actor)  # after the Collector's probing call at construction
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown(close_env=False)
    assert batch.shape == (2, STEPS)
    _check_rollout(batch)
    assert calls == EXPECTED_CALLS


@pytest.mark.parametrize("cls", [MultiSyncCollector, MultiAsyncCollector], ids=lambda c: c.__name__)
def test_multi_process_collectors(cls):
    """One worker process stepping both sub-envs (two workers with disjoint seeds:
    ``examples/collector_rollout.py --num-collectors 2``, tested); the data shows the re-planning."""
    collector = cls([functools.partial(batched_env, _env_fns())], MultiStepActorWrapper(_policy(), n_steps=H),
                    frames_per_batch=2 * STEPS, total_frames=2 * STEPS)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 1
    _check_rollout(batches[0].reshape(2, STEPS))


# --------------------------------------------------------------------------------------------- docs
@pytest.mark.parametrize("doc", ["design.md", "data.md"])
def test_docs_env_examples_run(doc, tmp_path, monkeypatch):
    """The ``>>>`` examples of the env sections run as written (the upsampling one finds its tiny checkpoint
    at ``runs/frmd_PushCube`` below the working directory)."""
    text = (DOCS / doc).read_text()
    if doc == "design.md":  # §Control-rate upsampling runs a ManiSkill env
        pytest.importorskip("mani_skill")
        _write_pushcube_student(tmp_path / "runs" / "frmd_PushCube" / "checkpoints" / "best.pt")
    monkeypatch.chdir(tmp_path)
    parser = doctest.DocTestParser()
    test = parser.get_doctest(text, {}, doc, str(DOCS / doc), 0)
    assert test.examples, f"docs/{doc} has no runnable examples"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    assert runner.failures == 0, f"docs/{doc}: {runner.failures} of {len(test.examples)} examples failed"


def _write_pushcube_student(path: pathlib.Path) -> None:
    """A randomly initialised one-step student for maniskill/PushCube-v1 (what the upsampling example loads)."""
    from torchrl_frmd.checkpoint import save_checkpoint
    from torchrl_frmd.tasks import get_task

    spec = get_task("maniskill/PushCube-v1")
    torch.manual_seed(0)
    obs_dim = 35  # PushCube's state observation
    cm = ConsistencyModel(MPDDenoiser(obs_dim, spec.action_dim, dt=spec.dt, n_layers=1, d_model=16, n_heads=2))
    norm = Normalizer.identity(obs_dim, spec.action_dim)
    path.parent.mkdir(parents=True)
    save_checkpoint(path, {"kind": "frmd", "step": 1, "config": {"eval_num_steps": 1}, "model_config": cm.config,
                           "model": cm.state_dict(), "ema": cm.state_dict(), "normalizer": norm.state_dict(),
                           "metadata": {"dt": spec.dt}})

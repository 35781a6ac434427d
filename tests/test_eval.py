"""Evaluation harness: rollouts, seeds, records, JSON and the bad-input errors."""

import json
import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from torchrl_frmd.engine.history import EvalHistory, read_eval_history
from torchrl_frmd.evaluation import EvalResult, evaluate, wilson_interval
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.policy import ChunkPolicy
from torchrl_frmd.report import write_json


class ToyReach(EnvBase):
    """3-D point mass (obs = [pos, goal]); velocity actions x 5 cm; success within 2 cm of the goal.

    Seeding follows ``make_env``: the k-th reset plays episode ``seed + k * seed_stride``.
    """

    def __init__(self, seed=0, seed_stride=1, max_steps=60, m=3):
        super().__init__(batch_size=torch.Size([]))
        self.m, self.max_steps, self.next_seed, self.stride = m, max_steps, seed, seed_stride
        self.observation_spec = Composite(
            observation=Unbounded((m, 6)), ee_pos=Unbounded((3,)), success=Unbounded((1,), dtype=torch.bool),
            episode_seed=Unbounded((1,), dtype=torch.int64),
            mp=Composite(prev_action=Unbounded((2, 3)), num_prev=Unbounded((1,), dtype=torch.int64)))
        self.action_spec = Bounded(-1, 1, (3,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite({k: Categorical(2, (1,), dtype=torch.bool)
                                         for k in ("done", "terminated", "truncated")})

    def _set_seed(self, seed):
        if seed is not None:
            self.next_seed = int(seed)

    def _reset(self, td=None, **kw):
        self.seed_now, self.next_seed = self.next_seed, self.next_seed + self.stride
        g = torch.Generator().manual_seed(self.seed_now)
        self.pos, self.goal = torch.rand(3, generator=g) * 0.2, torch.rand(3, generator=g) * 0.2 + 0.3
        self.t, self.prev, self.nprev = 0, torch.zeros(2, 3), 0
        self.hist = torch.cat([self.pos, self.goal]).expand(self.m, -1).clone()
        return self._out(False)

    def _out(self, succ):
        s = torch.tensor([succ])
        return TensorDict(observation=self.hist.clone(), ee_pos=self.pos.clone(), success=s,
                          episode_seed=torch.tensor([self.seed_now]),
                          mp=TensorDict(prev_action=self.prev.clone(), num_prev=torch.tensor([min(self.nprev, 2)])),
                          done=s | (self.t >= self.max_steps), terminated=s.clone(),
                          truncated=~s & (self.t >= self.max_steps),
                          reward=s.float())

    def _step(self, td):
        a = td["action"].clamp(-1, 1)
        self.pos, self.t = self.pos + 0.05 * a, self.t + 1
        self.hist = torch.cat([self.hist[1:], torch.cat([self.pos, self.goal])[None]])
        self.prev, self.nprev = torch.stack([self.prev[1], a]), self.nprev + 1
        return self._out(bool((self.pos - self.goal).norm() < 0.02))


def toy_factory(seed=0, seed_stride=1, max_steps=60):
    return TransformedEnv(ToyReach(seed, seed_stride, max_steps), InitTracker())


class ToyExpert(TensorDictModuleBase):
    """Constant chunk of H copies of the clipped direction to the goal."""

    def __init__(self, H=12, gain=0.5):
        super().__init__()
        self.in_keys, self.out_keys, self.H, self.gain = ["observation"], ["action_chunk"], H, gain
        self.horizon = H  # the chunk length evaluate executes by default

    def forward(self, td):
        o = td["observation"][..., -1, :]
        a = ((o[..., 3:] - o[..., :3]) / 0.05).clamp(-1, 1) * self.gain
        td["action_chunk"] = a.unsqueeze(-2).expand(*a.shape[:-1], self.H, 3).clone()
        return td


class RandomChunk(TensorDictModuleBase):
    def __init__(self, D, H=12):
        super().__init__()
        self.in_keys, self.out_keys, self.D, self.H = ["observation"], ["action_chunk"], D, H
        self.horizon = H
        self.g = torch.Generator().manual_seed(0)

    def forward(self, td):
        td["action_chunk"] = torch.rand(*td.batch_size, self.H, self.D, generator=self.g) * 2 - 1
        return td


class ZeroChunkPolicy(ChunkPolicy):
    horizon = 12

    def _generate(self, observation, pixels, init_pos, init_vel):
        return torch.zeros(init_pos.shape[0], 12, init_pos.shape[-1])


def test_wilson_interval():
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    lo, hi = wilson_interval(10, 20)
    assert math.isclose(lo + hi, 1.0) and 0.29 < lo < 0.30
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0, 0)


def test_toy_rollout_records_seeds_paths_and_replans_every_n_exec():
    res = evaluate(ToyExpert(), "toy", seeds=[7, 8, 9], env_factory=toy_factory, dt=0.1, n_exec=4, progress=False)
    assert res.seeds == [7, 8, 9] and res.success == [True, True, True]
    for L, first, path, act in zip(res.lengths, res.first_success, res.paths, res.actions):
        assert first == L - 1  # the episode ends at its first success
        assert path.shape == (L + 1, 3) and act.shape == (L, 3)
        # the path is the integrated executed actions (ee after every step)
        assert torch.allclose(path[1:] - path[:-1], 0.05 * act, atol=1e-6)
    # open loop over 4 actions: ceil(L / 4) policy calls per episode
    assert res.num_calls == [math.ceil(L / 4) for L in res.lengths]
    assert len(res.call_times) >= sum(res.num_calls)  # + calls past the last recorded episode
    assert set(res.metrics) >= {"nonsmooth_robust", "nonsmooth_literal", "ldlj", "path_length_m"}


def test_batched_workers_cover_consecutive_seeds_identically():
    one = evaluate(ToyExpert(), "toy", seeds=[0, 1, 2, 3, 4], env_factory=toy_factory, dt=0.1, progress=False)
    two = evaluate(ToyExpert(), "toy", seeds=[0, 1, 2, 3, 4], env_factory=toy_factory, dt=0.1, progress=False,
                   num_envs=2, parallel=False)
    assert two.seeds == one.seeds == [0, 1, 2, 3, 4]
    assert two.lengths == one.lengths
    for a, b in zip(one.paths, two.paths):
        assert torch.allclose(a, b)


def test_failures_are_truncated_at_the_limit():
    res = evaluate(RandomChunk(3), "toy", seeds=[0, 1], env_factory=lambda seed, seed_stride: toy_factory(
        seed, seed_stride, max_steps=15), dt=0.1, progress=False)
    assert res.success == [False, False] and res.lengths == [15, 15] and res.first_success == [-1, -1]
    assert res.success_rate == 0.0 and res.ci95[0] == 0.0


def test_json_and_tensordict_round_trip(tmp_path):
    res = evaluate(ToyExpert(), "toy", seeds=[0, 1], env_factory=toy_factory, dt=0.1, progress=False)
    path = res.to_json(str(tmp_path / "r.json"))
    back = EvalResult.from_json(path)
    assert back.lengths == res.lengths and back.seeds == res.seeds
    assert torch.allclose(back.paths[1], res.paths[1])
    assert json.load(open(path))["summary"]["success_rate"] == res.success_rate
    td = res.to_tensordict()
    assert td.batch_size == (2,) and td["path"].shape[1] == max(res.lengths) + 1
    d = json.load(open(path))
    d["format_version"] = 999
    with pytest.raises(ValueError, match="format_version"):
        EvalResult.from_dict(d)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="at least one episode"):
        evaluate(ToyExpert(), "toy", 0, env_factory=toy_factory, dt=0.1, progress=False)
    with pytest.raises(ValueError, match="at least one episode"):
        evaluate(ToyExpert(), "toy", seeds=[], env_factory=toy_factory, dt=0.1, progress=False)
    wrong_act = ZeroChunkPolicy(Normalizer.identity(6, 4), dt=0.1)
    with pytest.raises(ValueError, match="4-D actions but the env takes 3-D"):
        evaluate(wrong_act, "toy", seeds=[0], env_factory=toy_factory, dt=0.1, progress=False)
    wrong_obs = ZeroChunkPolicy(Normalizer.identity(39, 3), dt=0.1)
    with pytest.raises(ValueError, match="39-D observations"):
        evaluate(wrong_obs, "toy", seeds=[0], env_factory=toy_factory, dt=0.1, progress=False)
    with pytest.raises(ValueError, match="n_exec=8 exceeds the policy's chunk of 4"):
        evaluate(ToyExpert(H=4), "toy", seeds=[0], env_factory=toy_factory, dt=0.1, n_exec=8, progress=False)
    unsized = ToyExpert(H=4)
    del unsized.horizon  # no horizon to read: 12 actions per call, and TorchRL's wrapper refuses the 4-step chunk
    with pytest.raises(RuntimeError, match="replan_interval"):
        evaluate(unsized, "toy", seeds=[0], env_factory=toy_factory, dt=0.1, progress=False)


def test_n_exec_defaults_to_the_whole_chunk():
    """A policy trained on H-step windows runs its whole chunk: H actions per call (H = 4 here), not 12."""
    res = evaluate(ToyExpert(H=4, gain=0.2), "toy", seeds=[0, 1], env_factory=toy_factory, dt=0.1, progress=False)
    assert res.n_exec == 4 and res.num_calls == [math.ceil(L / 4) for L in res.lengths]
    assert min(res.lengths) > 4  # several calls per episode, so the count tells 4 from 12


def test_chunk_policy_runs_in_the_harness():
    res = evaluate(ZeroChunkPolicy(Normalizer.identity(6, 3), dt=0.1), "toy", seeds=[0],
                   env_factory=toy_factory, dt=0.1, progress=False)
    assert res.lengths == [60] and torch.allclose(res.paths[0], res.paths[0][:1].expand(61, 3))


def test_a_policy_evaluated_on_another_task_than_its_demos_warns(tmp_path):
    """MetaWorld's tasks share their observation and action sizes, so no shape check tells a drawer-open policy
    from a dial-turn one: a loaded policy knows its demos' task, and evaluate warns on another one."""
    from torchrl_frmd.checkpoint import save_checkpoint
    from torchrl_frmd.evaluation import load_policy
    from torchrl_frmd.networks import MPDDenoiser

    den = MPDDenoiser(6, 3, dt=0.1, n_layers=1, d_model=32)
    save_checkpoint(tmp_path / "t.pt", {"kind": "teacher", "model_config": den.config, "model": den.state_dict(),
                                        "ema": den.state_dict(), "metadata": {"dt": 0.1, "task": "mydata/reach"},
                                        "normalizer": Normalizer.identity(6, 3).state_dict()})
    assert load_policy(tmp_path / "t.pt")[0].task == "mydata/reach"
    policy = ZeroChunkPolicy(Normalizer.identity(6, 3), dt=0.1)
    assert policy.task is None  # built in code: nothing to compare
    kw = dict(seeds=[0], env_factory=toy_factory, dt=0.1, progress=False, max_steps=5)
    policy.task = "toy"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate(policy, "toy", **kw)
    policy.task = "mydata/reach"
    with pytest.warns(UserWarning, match="trained on mydata/reach demos and is evaluated on toy"):
        evaluate(policy, "toy", **kw)


# ----------------------------------------------------------------------------------------------- MetaWorld
metaworld = pytest.importorskip("metaworld")


class ScriptedMetaWorld(TensorDictModuleBase):
    """MetaWorld's scripted expert as a 1-action chunk policy (reads the newest raw observation frame)."""

    def __init__(self, task_name):
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        self.expert = ENV_POLICY_MAP[task_name]()
        self.in_keys, self.out_keys = ["observation"], ["action_chunk"]

    def forward(self, td):
        obs = td["observation"][..., -1, :].double().reshape(-1, 39).numpy()
        act = np.stack([np.clip(self.expert.get_action(o), -1, 1) for o in obs])
        td["action_chunk"] = torch.as_tensor(act, dtype=torch.float32).reshape(*td.batch_size, 1, 4)
        return td


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_scripted_expert_succeeds_and_random_fails_on_metaworld():
    expert = evaluate(ScriptedMetaWorld("drawer-open-v3"), "metaworld/drawer-open-v3", 3, n_exec=1, progress=False)
    assert expert.success_rate == 1.0 and expert.seeds == [100000, 100001, 100002]
    assert all(70 < L < 120 for L in expert.lengths)  # docs/protocol.md §Tasks: 90 [86, 93] on demo seeds
    assert expert.paths[0].shape == (expert.lengths[0] + 1, 3)
    rand = evaluate(RandomChunk(4), "metaworld/drawer-open-v3", 2, max_steps=100, progress=False)
    assert rand.success_rate == 0.0 and rand.lengths == [100, 100]


def test_evaluate_keeps_the_callers_thread_count():
    """Closing a TorchRL batched env resets torch's thread count; a training run evaluating in-process must
    not silently continue with another setting (it made DP training 10x slower on a loaded 2-core box)."""
    prev = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        evaluate(ToyExpert(), "toy", seeds=[0], env_factory=toy_factory, dt=0.1, progress=False)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(prev)


def test_cli_split_and_exploration_pick_the_seeds_and_the_noise(monkeypatch, capsys):
    import torchrl_frmd.evaluation.cli as ev_mod
    from torchrl.envs.utils import ExplorationType

    seen = {}

    def fake_evaluate(policy, task, episodes, seeds=None, exploration_type=None, n_exec=-1, **kw):
        seen.update(seeds=list(seeds), exploration=exploration_type, n_exec=n_exec)
        n = len(seeds)
        return EvalResult(task, seeds=seeds, success=[True] * n, lengths=[3] * n, first_success=[2] * n,
                          paths=[torch.zeros(4, 3)] * n, actions=[torch.zeros(3, 2)] * n, call_times=[1e-3] * n,
                          n_exec=12, dt=0.1)

    monkeypatch.setattr(ev_mod, "load_policy", lambda *a, **k: (None, {"metadata": {"task": "toy"}}))
    monkeypatch.setattr(ev_mod, "evaluate", fake_evaluate)
    assert ev_mod.cli(["ckpt.pt", "--episodes", "3", "--no-progress"]) == 0
    # n_exec None: evaluate executes the policy's whole chunk
    assert seen == {"seeds": [100000, 100001, 100002], "exploration": ExplorationType.DETERMINISTIC, "n_exec": None}
    assert ev_mod.cli(["ckpt.pt", "--episodes", "2", "--split", "validation", "--exploration", "random",
                       "--n-exec", "4"]) == 0
    assert seen == {"seeds": [200000, 200001], "exploration": ExplorationType.RANDOM, "n_exec": 4}
    assert "success 2/2" in capsys.readouterr().out


def test_loading_a_checkpoint_imports_no_training_stage(tmp_path):
    """``load_policy`` goes from the checkpoint's kind to its policy class (``torchrl_frmd.restore``): in a fresh
    process, importing the evaluation package and loading a checkpoint of every built-in kind imports no stage
    module and not the stage registry (no config, builder or loss of a training method)."""
    import subprocess
    import sys

    from torchrl_frmd.baselines.diffusion_policy import DiffusionUnet
    from torchrl_frmd.checkpoint import save_checkpoint
    from torchrl_frmd.networks import ConsistencyModel, MPDDenoiser

    torch.manual_seed(0)
    den = MPDDenoiser(5, 2, dt=0.1, n_layers=1, d_model=32)
    nets = {"teacher": den, "frmd": ConsistencyModel(den), "dp": DiffusionUnet(5, 2, down_dims=(16, 32, 64))}
    for kind, net in nets.items():
        save_checkpoint(tmp_path / f"{kind}.pt", {"kind": kind, "model_config": net.config, "model": net.state_dict(),
                                                  "ema": net.state_dict(), "metadata": {"dt": 0.1},
                                                  "normalizer": Normalizer.identity(5, 2).state_dict()})
    code = ("import sys\n"
            "from torchrl_frmd.evaluation import load_policy\n"
            "names = [type(load_policy(sys.argv[1] + f'/{k}.pt')[0]).__name__ for k in ('teacher', 'frmd', 'dp')]\n"
            "print(names)\n"
            "print(sorted(m for m in sys.modules if m.startswith(('torchrl_frmd.stages', 'torchrl_frmd.registry'))))\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    names, stage_modules = out.stdout.strip().splitlines()[-2:]
    assert names == "['MPDTeacher', 'FRMDActor', 'DiffusionPolicy']"
    assert stage_modules == "[]"


def _refuse_bare_tokens(token):
    raise AssertionError(f"a bare {token} token: not JSON (RFC 8259)")


def test_result_files_are_strict_json_with_undefined_values_as_null(tmp_path):
    """The LDLJ of a too-short path and the call-time quantiles of no call are NaN in memory; every JSON file the
    project writes has ``null`` there, which any JSON reader parses, and reading it back keeps them undefined."""
    ev = EvalResult("t", seeds=[0, 1], success=[True, False], lengths=[2, 9], first_success=[1, -1], paths=None,
                    actions=[], call_times=[], n_exec=12, dt=0.1,
                    metrics={"ldlj": [float("nan"), -3.0], "nonsmooth_robust": [1.0, float("inf")]})
    path = ev.to_json(str(tmp_path / "eval.json"))
    on_disk = json.loads(open(path).read(), parse_constant=_refuse_bare_tokens)
    assert on_disk["metrics"]["ldlj"] == [None, -3.0] and on_disk["summary"]["call_ms"]["p50"] is None
    back = EvalResult.from_json(path)
    assert back.metric_summary()["ldlj/all"] == -3.0 and back.metric_summary()["nonsmooth_robust/all"] == 1.0
    write_json(tmp_path / "report.json", {"p50": np.float32("nan"), "n": np.int64(3), "x": torch.tensor(0.5)})
    assert json.loads((tmp_path / "report.json").read_text(), parse_constant=_refuse_bare_tokens) == {
        "p50": None, "n": 3, "x": 0.5}
    EvalHistory(tmp_path / "run").append({"step": 10, "success_rate": 0.5, "heldout_loss": float("nan")})
    json.loads((tmp_path / "run" / "eval_history.jsonl").read_text(), parse_constant=_refuse_bare_tokens)
    assert read_eval_history(tmp_path / "run")[0]["heldout_loss"] is None

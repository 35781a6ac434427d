"""Stages as plugins: a fourth method, defined and registered in this file only, runs through ``run_stage``,
``frmd evaluate`` and ``frmd bench suite --preset micro`` with no edit to the engine, eval or suite code.

The method is a tiny behaviour-cloning baseline: an MLP from the observation history to the action chunk,
trained with a mean-squared error (``docs/design.md``, *How to add a method*, is this file in prose).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

from torchrl_frmd import cli
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.policy import ChunkPolicy
from torchrl_frmd.presets import TrainConfig
from torchrl_frmd.registry import get_stage, register_stage, stage_names, unregister_stage
from torchrl_frmd.restore import policy_class
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.engine import ResumeError
from torchrl_frmd.stages import Stage, TrainingSetup, finish_stage, run_stage

pytest.importorskip("metaworld")

TASK = "metaworld/drawer-open-v3"
SLUG = "metaworld_drawer-open-v3"


# ---------------------------------------------------------------------------------------------------
# the plugin: config, network, loss, policy, builder, Stage
# ---------------------------------------------------------------------------------------------------
_MICRO = dict(steps=20, batch_size=16, warmup_steps=2, eval_every=0, eval_episodes=1, ckpt_every=10, log_every=5,
              progress=False)


@dataclasses.dataclass
class ToyConfig(TrainConfig):
    hidden: int = dataclasses.field(default=32, metadata={"help": "MLP width"})
    horizon: int = dataclasses.field(default=12, metadata={"help": "chunk length H"})
    frame_stack: int = dataclasses.field(default=3, metadata={"help": "observation frames m"})

    PRESETS: ClassVar[dict] = {"micro": _MICRO, "cpu-small": {**_MICRO, "steps": 200}}


class ToyNet(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, *, horizon: int = 12, frame_stack: int = 3, hidden: int = 32):
        super().__init__()
        self.config = dict(obs_dim=obs_dim, action_dim=action_dim, horizon=horizon, frame_stack=frame_stack,
                           hidden=hidden)
        self.horizon, self.action_dim = horizon, action_dim
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(frame_stack * obs_dim, hidden), nn.Tanh(),
                                 nn.Linear(hidden, horizon * action_dim))

    @classmethod
    def from_config(cls, config: dict) -> "ToyNet":
        cfg = dict(config)
        return cls(cfg.pop("obs_dim"), cfg.pop("action_dim"), **cfg)

    def forward(self, observation):  # (B, m, S) -> (B, H, D)
        return self.mlp(observation).reshape(-1, self.horizon, self.action_dim)


class ToyLoss(LossModule):
    actor_network: nn.Module
    actor_network_params: object
    target_actor_network_params: object

    def __init__(self, net: ToyNet):
        super().__init__()
        self.convert_to_functional(net, "actor_network")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict):
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = self.actor_network(tensordict["observation"])  # (B, H, D), normalised
        return TensorDict(loss_bc=((pred - tensordict["action_chunk"]) ** 2).mean())


class ToyPolicy(ChunkPolicy):
    checkpoint_kind = "toy-bc"
    model_class = ToyNet

    def __init__(self, model: ToyNet, normalizer, dt: float, **kwargs):
        super().__init__(normalizer, dt, writes_params=False, **kwargs)
        self.model = model

    @property
    def nfe(self) -> int:
        return 1

    def _generate(self, observation, pixels, init_pos, init_vel):
        return self.model(observation)


def build(dataset, cfg: ToyConfig) -> TrainingSetup:
    info = DatasetInfo.of(dataset)
    info.check(cfg)
    net = ToyNet(info.obs_dim, info.action_dim, horizon=cfg.horizon, frame_stack=cfg.frame_stack, hidden=cfg.hidden)
    normalizer = dataset.normalizer
    return TrainingSetup(ToyLoss(net), net, None, {}, lambda m: ToyPolicy(m, normalizer, info.dt))


STAGE = Stage(name="toy", kind="toy-bc", config=ToyConfig, build=build, policy=ToyPolicy,
              evaluations={"toy": {"label": "toy BC"}}, description="a behaviour-cloning MLP (test plugin)")


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_stage("toy", f"{__name__}:STAGE")  # a lazy import string, like the built-in stages
    yield
    unregister_stage("toy")


# ---------------------------------------------------------------------------------------------------
# the suite, run_stage and frmd evaluate, on the plugin
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def suite_dir(registered, tmp_path_factory):
    from torchrl_frmd.suite import cli as suite_cli

    prev = torch.get_num_threads()
    out = tmp_path_factory.mktemp("suite_toy") / "results"
    assert suite_cli(["suite", "--preset", "micro", "--tasks", TASK, "--out", str(out), "--no-progress",
                      "--stages", "toy"]) == 0
    torch.set_num_threads(prev)
    return out


def test_the_registry_finds_the_plugin_by_name_and_kind():
    assert stage_names()[-1] == "toy" and get_stage("toy") is STAGE and policy_class("toy-bc") is ToyPolicy
    with pytest.raises(ValueError, match="already registered"):
        register_stage("toy", STAGE)
    with pytest.raises(ValueError, match="unknown stage 'toi'"):
        get_stage("toi")


def test_a_stage_and_its_policy_name_the_same_kind():
    """The kind a stage writes is the kind its policy class loads (``frmd evaluate`` finds the class by it)."""
    with pytest.raises(ValueError, match="writes checkpoints of kind 'toy' but its policy ToyPolicy loads kind "
                                         "'toy-bc'"):
        dataclasses.replace(STAGE, kind="toy")


def test_suite_trains_evaluates_and_reports_the_plugin(suite_dir):
    res = json.loads((suite_dir / SLUG / "task_result.json").read_text())
    assert list(res["methods"]) == ["toy"] and res["labels"] == {"toy": "toy BC"}
    run = res["methods"]["toy"]["0"]
    assert run["episodes"] == 2 and 0 <= run["success_rate"] <= 1
    assert res["latency"]["toy"]["nfe"] == 1 and res["latency"]["toy"]["p50_ms"] > 0
    steps, values = res["curves"]["toy"]["0"]  # from the run's eval_history.jsonl
    assert steps == [20] and len(values) == 1
    assert (suite_dir / SLUG / "toy_s0" / "eval_history.jsonl").exists()
    assert "toy BC" in (suite_dir / "success_table.md").read_text()


def test_finish_stage_trains_resumes_an_interrupted_run_and_leaves_a_finished_one(suite_dir, tmp_path):
    data = suite_dir / SLUG / "data"
    cfg = get_stage("toy").preset("micro", steps=6, ckpt_every=3, eval_episodes=0)
    whole = finish_stage("toy", data, tmp_path / "whole", cfg)  # a new run trains
    assert whole == tmp_path / "whole" / "checkpoints" / "last.pt"  # no evaluation ran: no best.pt
    done = load_checkpoint(whole, STAGE.kind)
    assert done["step"] == 6
    # an interrupted run: its last.pt is the state at step 3 (what a Ctrl-C there leaves)
    cut = tmp_path / "cut" / "checkpoints"
    finish_stage("toy", data, tmp_path / "cut", cfg)
    (cut / "last.pt").write_bytes((cut / "step_0000003.pt").read_bytes())
    assert load_checkpoint(cut / "last.pt", STAGE.kind)["step"] == 3
    finish_stage("toy", data, tmp_path / "cut", cfg)
    resumed = load_checkpoint(cut / "last.pt", STAGE.kind)
    assert resumed["step"] == 6
    for k, v in done["model"].items():  # the exact resume: as if never interrupted
        assert torch.equal(v, resumed["model"][k]), k
    before = (cut / "last.pt").stat().st_mtime_ns
    assert finish_stage("toy", data, tmp_path / "cut", cfg) == cut / "last.pt"  # finished: nothing trains
    assert (cut / "last.pt").stat().st_mtime_ns == before
    # a finished run is reused only for the request that made it: another seed or a smaller budget is refused,
    # named, and nothing is written
    for other, field in ((dataclasses.replace(cfg, seed=1), "seed: 0 -> 1"),
                         (dataclasses.replace(cfg, steps=4, warmup_steps=1), "steps: 6 -> 4")):
        with pytest.raises(ResumeError, match=field):
            finish_stage("toy", data, tmp_path / "cut", other)
    assert (cut / "last.pt").stat().st_mtime_ns == before


def test_run_stage_trains_the_plugin_and_frmd_evaluate_loads_it(suite_dir, tmp_path, capsys):
    data = suite_dir / SLUG / "data"
    cfg = get_stage("toy").preset("micro", steps=6, ckpt_every=3, eval_episodes=0)
    res = run_stage("toy", data, tmp_path / "run", cfg)
    assert res.step == 6 and res.last_checkpoint.name == "last.pt" and len(res.losses) == 6
    again = run_stage("toy", data, tmp_path / "run", cfg, resume=True)  # a finished run: nothing left to do
    assert again.step == 6 and again.losses == []
    capsys.readouterr()
    assert cli.main(["evaluate", str(tmp_path / "run"), "--episodes", "1", "--max-steps", "12",
                     "--no-progress"]) == 0
    assert f"{TASK}: success" in capsys.readouterr().out
    with pytest.raises(TypeError, match="ToyConfig"):
        run_stage("toy", data, tmp_path / "other", get_stage("dp").preset("micro"))


def test_more_threads_than_cores_is_named_and_still_trains(suite_dir, tmp_path, monkeypatch):
    """num_threads above the cores this process may use is legal but slows every step: the run says so."""
    data = suite_dir / SLUG / "data"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    before = torch.get_num_threads()
    try:
        with pytest.warns(UserWarning, match="num_threads 2 exceeds the 1 cores this process may use"):
            res = run_stage("toy", data, tmp_path / "run", get_stage("toy").preset("micro", steps=2, num_threads=2,
                                                                                   eval_episodes=0))
    finally:
        torch.set_num_threads(before)
    assert res.step == 2

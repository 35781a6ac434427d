"""Env wrappers, task registry, PreviousActions (issue 3)."""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import pytest  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs, step_mdp  # noqa: E402

from torchrl_frmd import keys as K  # noqa: E402
from torchrl_frmd.envs import PreviousActions, make_batched_env, make_env  # noqa: E402
from torchrl_frmd.tasks import (DEMO_SEED_BASE, EVAL_SEED_BASE, SUITE, VALIDATION_SEED_BASE,  # noqa: E402
                                demo_seeds, eval_seeds, get_task, metaworld_task_names, validation_seeds)

torch.set_num_threads(1)
_has_maniskill = True
try:
    import mani_skill  # noqa: F401
except ImportError:  # pragma: no cover
    _has_maniskill = False


# ------------------------------------------------------------------------------------------------ registry
def test_suite_tiers_and_limits():
    tiers = [s.tier for s in SUITE.values()]
    assert (tiers.count("easy"), tiers.count("medium"), tiers.count("hard")) == (4, 5, 3)
    assert sum(s.simulator == "metaworld" for s in SUITE.values()) == 6
    assert get_task("maniskill/PegInsertionSide-v1").max_steps == 300
    assert get_task("maniskill/StackCube-v1").max_steps == 200
    assert get_task("metaworld/pick-place-wall-v3").tier == "hard"
    assert all(s.control_mode == "pd_joint_pos" for s in SUITE.values() if s.simulator == "maniskill")


def test_every_metaworld_task_resolves():
    names = metaworld_task_names()
    assert len(names) == 50
    for n in names:
        spec = get_task(f"metaworld/{n}")
        assert spec.dt == 0.0125 and spec.max_steps == 500 and spec.action_dim == 4


def test_unknown_task_lists_close_matches():
    with pytest.raises(ValueError, match="drawer-open-v3"):
        get_task("metaworld/drawer-opne-v3")
    with pytest.raises(ValueError, match="Close matches"):
        get_task("drawer-opn-v3")
    with pytest.raises(ValueError, match="task ids look like|Task ids look like"):
        get_task("mujoco/foo")


@pytest.mark.skipif(not _has_maniskill, reason="mani-skill not installed")
def test_unknown_maniskill_task():
    with pytest.raises(ValueError, match="PushCube-v1"):
        get_task("maniskill/PushCub-v1")
    assert get_task("maniskill/PickCube-v1", control_mode="pd_ee_delta_pose").control_mode == "pd_ee_delta_pose"


def test_seed_sets_disjoint():
    demo, ev, val = set(demo_seeds(1000)), set(eval_seeds(50)), set(validation_seeds(50))
    assert not demo & ev and min(ev) == EVAL_SEED_BASE and min(demo) == DEMO_SEED_BASE
    assert not val & ev and not val & demo and min(val) == VALIDATION_SEED_BASE
    with pytest.raises(ValueError, match="overlap"):
        demo_seeds(10, base=EVAL_SEED_BASE - 5)
    with pytest.raises(ValueError, match="n must be"):
        eval_seeds(VALIDATION_SEED_BASE - EVAL_SEED_BASE + 1)  # would run into the validation seeds


def test_batched_env_seed_stride_for_several_workers():
    env = make_batched_env("metaworld/reach-v3", 2, seed=10, seed_stride=4, max_steps=5)
    try:
        first = env.reset()["episode_seed"].flatten().tolist()
        env.rollout(20, break_when_any_done=False)  # 5-step episodes: every env resets
        later = env.reset()["episode_seed"].flatten().tolist()
    finally:
        env.close()
    assert first == [10, 11] and all(s >= 14 and (s - 10) % 4 in (0, 1) for s in later)  # worker 1 would use 12, 13
    with pytest.raises(ValueError, match="seed_stride"):
        make_batched_env("metaworld/reach-v3", 2, seed_stride=1)


def test_in_training_rollouts_use_validation_seeds(monkeypatch):
    """The rollouts that pick best.pt must not see the final evaluation's episodes (selection bias)."""
    import torchrl_frmd.evaluation.rollout as ev_mod
    from torchrl_frmd.evaluation.rollout import rollout_evaluator

    seen = {}

    def fake_rollout(policy, task, episodes, *, seeds, env_factory, **kw):
        seen.update(seeds=list(seeds), env=env_factory.keywords, obs=kw["obs"])
        return type("R", (), {"success_rate": 0.5, "lengths": [10]})()

    monkeypatch.setattr(ev_mod, "evaluate", fake_rollout)
    out = rollout_evaluator(lambda m: m, "metaworld/reach-v3", episodes=3)(None, 0)
    assert seen["seeds"] == validation_seeds(3) and not set(seen["seeds"]) & set(eval_seeds(1000))
    assert out == {"success_rate": 0.5, "episode_length": 10.0}
    assert seen["obs"] == "state" and seen["env"]["frame_stack"] == 3
    # the dataset's observation setup reaches the env the rollouts use (pixels of its size, from its camera)
    pixels = {"obs": "proprio+pixels", "image_size": 32, "camera": "corner"}
    rollout_evaluator(lambda m: m, "metaworld/reach-v3", episodes=1, frame_stack=2, env_kwargs=pixels)(None, 0)
    assert seen["obs"] == "proprio+pixels"
    assert {k: seen["env"][k] for k in (*pixels, "frame_stack", "terminate_on_success")} == {
        **pixels, "frame_stack": 2, "terminate_on_success": True}


def test_missing_extra_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "metaworld.env_dict", None)
    with pytest.raises(ImportError, match=r"torchrl-frmd\[metaworld\]"):
        make_env("metaworld/reach-v3")
    monkeypatch.setitem(sys.modules, "mani_skill.envs", None)
    with pytest.raises(ImportError, match=r"torchrl-frmd\[maniskill\]"):
        make_env("maniskill/PushCube-v1")


def test_no_render_device_message(monkeypatch):
    import gymnasium.envs.mujoco.mujoco_rendering as mr

    def boom(*a, **k):  # what a missing OSMesa/EGL looks like at the first render
        raise RuntimeError("Could not create GL context")

    monkeypatch.setattr(mr.MujocoRenderer, "render", boom)
    with pytest.raises(RuntimeError, match="make setup"):
        make_env("metaworld/reach-v3", obs="pixels")


def test_bad_obs_mode():
    with pytest.raises(ValueError, match="obs must be one of"):
        make_env("metaworld/reach-v3", obs="rgb")


# ------------------------------------------------------------------------------------------------ MetaWorld
def test_metaworld_specs_keys_and_seeding():
    env = make_env("metaworld/reach-v3", seed=7, max_steps=6)
    check_env_specs(env)
    env.set_seed(7)
    td = env.rollout(13, break_when_any_done=False)  # episodes of 6 steps: seeds 7, 8, 9
    assert td["observation"].shape == (13, 3, 39) and td["observation"].dtype == torch.float32
    assert td["ee_pos"].shape == (13, 3) and td["success"].dtype == torch.bool
    assert td["episode_seed"][:, 0].tolist() == [7] * 6 + [8] * 6 + [9]
    assert td["is_init"][:, 0].nonzero().squeeze(-1).tolist() == [0, 6, 12]
    assert td["next", "truncated"][:, 0].nonzero().squeeze(-1).tolist() == [5, 11]
    # reset observation repeated by CatFrames, then the history shifts
    first = td["observation"][0]
    assert (first == first[-1]).all()
    assert torch.equal(td["next", "observation"][0][-2], first[-1])
    assert torch.equal(td["ee_pos"][0], first[-1, :3])
    # per-episode configurations differ, the same seed reproduces
    assert not torch.equal(td["observation"][0, -1], td["observation"][6, -1])
    env.set_seed(8)
    assert torch.equal(env.reset()["observation"][-1], td["observation"][6, -1])


def test_previous_actions_semantics():
    env = make_env("metaworld/reach-v3", seed=0, max_steps=4)
    td = env.rollout(6, break_when_any_done=False)
    a = td["action"]
    prev, num = td["mp", "prev_action"], td["mp", "num_prev"][:, 0]
    assert num.tolist() == [0, 1, 2, 2, 0, 1]
    assert (prev[0] == 0).all() and (prev[4] == 0).all()
    assert torch.equal(prev[1, 1], a[0]) and (prev[1, 0] == 0).all()
    assert torch.equal(prev[3], a[1:3])
    assert torch.equal(prev[5, 1], a[4])


def test_step_refuses_a_missing_or_nonfinite_action_before_the_simulator():
    env = make_env("metaworld/reach-v3", seed=0, max_steps=4)
    td = env.reset()
    td["action_chunk"] = torch.zeros(12, 4)  # a chunk policy run without MultiStepActorWrapper
    with pytest.raises(KeyError, match="MultiStepActorWrapper"):
        env.step(td.clone())
    td = env.reset()
    td["action"] = torch.tensor([0.1, float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite action"):
        env.step(td.clone())
    td["action"] = torch.full((4,), 0.1)  # the env is still usable, and nothing NaN was recorded
    out = env.step(td)["next"]
    assert torch.isfinite(out["observation"]).all() and torch.isfinite(out["mp", "prev_action"]).all()


def test_previous_actions_partial_reset():
    t = PreviousActions()
    t._action_shape_dtype = lambda: ((3,), torch.float32)  # no parent env: give the action shape directly
    old = TensorDict({("mp", "prev_action"): torch.ones(2, 2, 3), ("mp", "num_prev"): torch.full((2, 1), 2),
                      "_reset": torch.tensor([[True], [False]])}, [2])
    out = t._reset(old, TensorDict({}, [2]))
    assert (out["mp", "prev_action"][0] == 0).all() and (out["mp", "prev_action"][1] == 1).all()
    assert out["mp", "num_prev"][:, 0].tolist() == [0, 2]


@pytest.mark.filterwarnings("ignore:Constant")
def test_terminate_on_success_and_expert():
    from metaworld.policies import ENV_POLICY_MAP

    env = make_env("metaworld/reach-v3", seed=3)
    pol = ENV_POLICY_MAP["reach-v3"]()
    td = env.reset()
    for t in range(200):
        td["action"] = torch.as_tensor(pol.get_action(env.base_env.last_raw_obs)).clamp(-1, 1)
        td = env.step(td)
        if td["next", "done"]:
            break
        td = step_mdp(td)
    assert bool(td["next", "success"]) and bool(td["next", "terminated"]) and not bool(td["next", "truncated"])
    assert t < 150


def test_batched_env_seeds_and_specs():
    env = make_batched_env("metaworld/reach-v3", 2, seed=20, max_steps=3)
    check_env_specs(env)
    td = env.rollout(7, break_when_any_done=False)  # check_env_specs consumed one reset per worker
    seeds = td["episode_seed"][..., 0]
    assert seeds.shape == (2, 7)
    used = set(seeds.flatten().tolist())
    assert used == {22, 23, 24, 25, 26, 27}  # worker 0: 22, 24, 26; worker 1: 23, 25, 27
    env.close()


def test_metaworld_pixels_specs():
    env = make_env("metaworld/reach-v3", obs="state+pixels", seed=0, image_size=32, max_steps=3)
    check_env_specs(env)
    td = env.rollout(2)
    assert td["pixels"].shape == (2, 3, 3, 32, 32) and td["pixels"].dtype == torch.uint8
    assert td["pixels"].float().std() > 1  # a real image, not a blank buffer
    env.close()


# ------------------------------------------------------------------------------------------------ ManiSkill
@pytest.mark.skipif(not _has_maniskill, reason="mani-skill not installed")
def test_maniskill_specs_and_keys():
    env = make_env("maniskill/PushCube-v1", seed=5, max_steps=4)
    check_env_specs(env)
    env.set_seed(5)
    td = env.rollout(5, break_when_any_done=False)
    assert td["observation"].shape == (5, 3, 35) and td["action"].shape == (5, 8)
    assert td["episode_seed"][:, 0].tolist() == [5, 5, 5, 5, 6]
    assert td["next", "truncated"][:, 0].tolist() == [False, False, False, True, False]
    ee = env.base_env.unwrapped.agent.tcp.pose.p.reshape(-1)
    assert torch.allclose(td["next", "ee_pos"][-1], ee)
    assert td[K.NUM_PREV][:, 0].tolist() == [0, 1, 2, 2, 0]
    env.close()


@pytest.mark.skipif(not _has_maniskill, reason="mani-skill not installed")
def test_maniskill_control_upsample_runs_the_controller_faster_with_a_training_rate_history():
    env = make_env("maniskill/PushCube-v1", seed=5, control_upsample=5)
    assert env.base_env.unwrapped.control_freq == 100 and env.base_env.unwrapped.sim_freq == 100
    assert env.base_env.max_steps == 500  # 5 x the task's 100 steps: the same 5 s
    check_env_specs(env)
    td = env.rollout(11, break_when_any_done=False)
    obs = td["next", "observation"]
    assert obs.shape == (11, 3, 35)
    # frames are 5 env steps (one training period) apart; the previous actions are consecutive env steps
    assert torch.equal(obs[10, 1], obs[5, 2]) and torch.equal(obs[10, 0], obs[0, 2])
    assert torch.equal(td["next", K.PREV_ACTION][4], torch.stack([td["action"][3], td["action"][4]]))
    env.close()


def test_control_upsample_refuses_relative_actions():
    with pytest.raises(ValueError, match="per-step end-effector displacements"):
        make_env("metaworld/reach-v3", control_upsample=2)
    with pytest.raises(ValueError, match="integer"):
        make_env("metaworld/reach-v3", control_upsample=0)
    if _has_maniskill:
        with pytest.raises(ValueError, match="deltas"):
            make_env("maniskill/PushCube-v1", control_upsample=5, control_mode="pd_joint_delta_pos")


@pytest.mark.skipif(not _has_maniskill, reason="mani-skill not installed")
def test_a_policy_trained_in_another_controller_is_evaluated_in_it(tmp_path):
    """The controller is part of what a policy was trained on (an action means a joint target in pd_joint_pos, an
    end-effector pose in pd_ee_pose): the dataset records it, the training-time rollouts, the restored policy's
    ``env_kwargs`` and ``evaluate`` use it; without it the 7-D pose actions do not fit the task's 8-D default."""
    from torchrl_frmd.data.dataset import DemoDataset
    from torchrl_frmd.evaluation import evaluate, load_policy
    from torchrl_frmd.presets import TeacherConfig
    from torchrl_frmd.stages import run_stage

    task = "maniskill/PickCube-v1"
    env = make_env(task, control_mode="pd_ee_pose", seed=0, max_steps=15)
    td = env.rollout(30, break_when_any_done=False)  # two 15-step episodes of random pose targets
    env.close()
    steps = TensorDict({"observation": td["observation"][:, -1], "action": td["action"],
                        "episode": torch.arange(2).repeat_interleave(15)}, [30])
    with pytest.raises(ValueError, match="action: the task's has 8 dims, the steps' 7"):  # refused when made
        DemoDataset.from_tensordict(steps, task=task, horizon=4, frame_stack=2)
    data = DemoDataset.from_tensordict(steps, task=task, control_mode="pd_ee_pose", out=tmp_path / "data",
                                       horizon=4, frame_stack=2)
    assert data.task_spec().control_mode == "pd_ee_pose"
    assert data.info.env_kwargs == {"obs": "state", "control_mode": "pd_ee_pose"}

    cfg = TeacherConfig.preset("micro", steps=2, horizon=4, num_basis=4, frame_stack=2, batch_size=4,
                               eval_every=2, eval_episodes=1, eval_max_steps=3, progress=False)
    result = run_stage("teacher", tmp_path / "data", tmp_path / "run", cfg)  # its rollouts run in pd_ee_pose
    assert result.best_success_rate is not None
    policy, _ = load_policy(tmp_path / "run" / "checkpoints" / "best.pt")
    assert policy.env_kwargs == {"obs": "state", "control_mode": "pd_ee_pose"}
    res = evaluate(policy, task, episodes=1, max_steps=3, progress=False)
    assert res.lengths == [3] and res.actions[0].shape == (3, 7)

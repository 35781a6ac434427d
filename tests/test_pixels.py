"""Pixels and proprioception (FRMD Sec. III-A observations): the ``proprio+pixels`` envs and datasets, the
``cpu-pixels`` presets, the random-shift augmentation (training windows only), uint8 images end to end, and the
refusal of a camera or image size the policy was not trained on."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_frmd import cli
from torchrl_frmd.bench import example_input
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.data import DemoDataset, collect_demos
from torchrl_frmd.data.augment import RandomShift, shift_images
from torchrl_frmd.encoders import ConvEncoder, ImageEncoder
from torchrl_frmd.envs import make_env
from torchrl_frmd.evaluation import evaluate, load_policy
from torchrl_frmd.keys import env_setup, parse_obs_mode
from torchrl_frmd.presets import DistillConfig, DPConfig, TeacherConfig
from torchrl_frmd.stages import run_stage
from torchrl_frmd.stages.run import build_engine
from torchrl_frmd.suite import SUITE_PRESETS, SuiteError, run_task

SIZE = 32  # px: small enough for fast tests, large enough for the conv encoder's 8x8 map
#: micro networks with the cpu-pixels image fields (tiny widths)
PIXEL_MICRO = dict(frame_stack=2, image_encoder="conv", image_width=8, image_keypoints=4, image_feature_dim=8,
                   crop_pad=2, eval_episodes=0, logger="none")


@pytest.fixture(scope="module")
def pixel_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("pixels") / "reach"
    return collect_demos("metaworld/reach-v3", 2, out, obs="proprio+pixels", image_size=SIZE, progress=False)


@pytest.fixture(scope="module")
def pixel_teacher(pixel_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("pixel_teacher") / "teacher"
    run_stage("teacher", pixel_demos, out, TeacherConfig.preset("micro", steps=3, **PIXEL_MICRO))
    return out


# ------------------------------------------------------------------------------------------------ observations
def test_proprio_is_the_first_entries_of_the_metaworld_state():
    state = make_env("metaworld/reach-v3", obs="state", seed=3, frame_stack=1)
    proprio = make_env("metaworld/reach-v3", obs="proprio+pixels", seed=3, frame_stack=1, image_size=SIZE)
    try:
        a, b = state.reset(), proprio.reset()
        assert b["observation"].shape == (1, 4) and a["observation"].shape == (1, 39)
        assert torch.equal(b["observation"], a["observation"][..., :4])  # hand xyz and gripper, nothing of the task
        assert b["pixels"].dtype == torch.uint8 and b["pixels"].shape == (1, 3, SIZE, SIZE)
        assert b["pixels"].float().std() > 10  # a rendered scene, not a blank frame
        assert proprio.observation_spec["observation"].shape == (1, 4)
    finally:
        state.close()
        proprio.close()


def test_maniskill_proprio_is_the_joint_state():
    pytest.importorskip("mani_skill")
    env = make_env("maniskill/PushCube-v1", obs="proprio", seed=0, frame_stack=1)
    try:
        td = env.rollout(3)
        robot = env.base_env.unwrapped.agent.robot
        want = torch.cat([robot.get_qpos().reshape(-1), robot.get_qvel().reshape(-1)]).float()
        assert torch.allclose(td["next", "observation"][-1, -1], want)
        assert td["observation"].shape[-1] == 2 * robot.get_qpos().shape[-1]
    finally:
        env.close()


def test_maniskill_proprio_pixels_are_the_sensor_camera_frames():
    pytest.importorskip("mani_skill")
    env = make_env("maniskill/PushCube-v1", obs="proprio+pixels", seed=0, frame_stack=2, image_size=SIZE)
    try:
        td = env.reset()
        assert env.base_env.camera == "base_camera"
        assert td["pixels"].shape == (2, 3, SIZE, SIZE) and td["pixels"].dtype == torch.uint8
        assert td["observation"].shape == (2, 18) and td["pixels"].float().std() > 5
    finally:
        env.close()


def test_an_unknown_camera_is_named_with_the_cameras_there_are():
    with pytest.raises(ValueError, match="no camera 'nope'.*corner2"):
        make_env("metaworld/reach-v3", obs="proprio+pixels", camera="nope", image_size=SIZE)


def test_observation_modes_and_their_env_arguments():
    assert parse_obs_mode("proprio") == (True, False) and parse_obs_mode("pixels") == (False, True)
    with pytest.raises(ValueError, match="unknown observation mode 'rgb'"):
        parse_obs_mode("rgb")
    assert env_setup({"obs_mode": "proprio+pixels", "image_size": 64, "camera": "corner2"}) == {
        "obs": "proprio+pixels", "image_size": 64, "camera": "corner2"}
    assert env_setup({"obs_mode": "state", "image_size": 64, "camera": "corner2"}) == {"obs": "state"}


# ------------------------------------------------------------------------------------------------ the dataset
def test_the_dataset_stores_uint8_images_and_names_its_camera(pixel_demos):
    meta = json.loads((pixel_demos / "metadata.json").read_text())
    assert (meta["obs_mode"], meta["camera"], meta["image_size"], meta["obs_dim"]) == (
        "proprio+pixels", "corner2", SIZE, 4)
    ds = DemoDataset(pixel_demos, batch_size=4, horizon=12, frame_stack=2, seed=0)
    assert ds.raw["pixels"].dtype == torch.uint8  # the memmap holds uint8; the encoder normalises
    batch = ds.sample()
    assert batch["pixels"].dtype == torch.uint8 and batch["pixels"].shape == (4, 2, 3, SIZE, SIZE)
    # no image transform: the windows are the stored frames exactly
    assert torch.equal(batch["pixels"], ds.raw["pixels"][batch["pixels_index"]])
    assert ds.info.env_kwargs == {"obs": "proprio+pixels", "image_size": SIZE, "camera": "corner2"}


# ------------------------------------------------------------------------------------------------ augmentation
def test_shift_equals_replicate_padding_and_a_crop():
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (5, 2, 3, 9, 11), generator=g, dtype=torch.uint8)
    dy, dx = torch.tensor([-3, 0, 2, 3, 1]), torch.tensor([1, -2, 0, 3, -3])
    out = shift_images(images, dy, dx)
    pad = 3
    padded = torch.nn.functional.pad(images.float().flatten(0, 1), (pad,) * 4, mode="replicate").unflatten(0, (5, 2))
    for n in range(5):
        y0, x0 = pad + int(dy[n]), pad + int(dx[n])
        assert torch.equal(out[n].float(), padded[n, ..., y0:y0 + 9, x0:x0 + 11])
    assert out.dtype == torch.uint8


def test_random_shift_moves_every_frame_of_a_window_alike():
    frame = torch.randint(0, 256, (3, 16, 16), dtype=torch.uint8)
    td = TensorDict({"pixels": frame.expand(64, 2, 3, 16, 16).clone()}, [64])
    out = RandomShift(3, generator=torch.Generator().manual_seed(1))(td.clone())["pixels"]
    assert torch.equal(out[:, 0], out[:, 1])  # one offset per window: the motion between frames is kept
    assert (out != td["pixels"]).flatten(1).any(1).float().mean() > 0.8  # most windows moved
    assert torch.equal(RandomShift(0)(td.clone())["pixels"], td["pixels"])
    with pytest.raises(ValueError, match="pad must be an integer >= 0"):
        RandomShift(-1)


def test_training_samples_are_shifted_and_evaluation_sees_the_rendered_frames(pixel_demos, tmp_path):
    engine = build_engine("teacher", pixel_demos, tmp_path / "t", TeacherConfig.preset("micro", **PIXEL_MICRO))
    data = engine.data
    assert isinstance(data.image_transform, RandomShift) and data.image_transform.pad == 2
    torch.manual_seed(0)
    batch = data.sample()
    raw = data.raw["pixels"][batch["pixels_index"]]
    assert not torch.equal(batch["pixels"], raw) and batch["pixels"].dtype == torch.uint8
    # evaluation: the env's frames reach the policy untouched (the augmentation lives in the dataset only)
    seen = []
    policy = _recording_policy(seen)
    env_frames = make_env("metaworld/reach-v3", obs="proprio+pixels", image_size=SIZE, frame_stack=2, seed=100000)
    try:
        first = env_frames.reset()["pixels"]
    finally:
        env_frames.close()
    evaluate(policy, "metaworld/reach-v3", 1, max_steps=2, obs="proprio+pixels", image_size=SIZE, progress=False)
    assert torch.equal(seen[0][0], first)


def test_fixed_windows_carry_the_unshifted_frames_and_a_pixel_loss_reads_them(pixel_demos, tmp_path):
    from torchrl_frmd.losses import fixed_noise_loss

    engine = build_engine("teacher", pixel_demos, tmp_path / "t", TeacherConfig.preset("micro", **PIXEL_MICRO))
    data = engine.data  # its image_transform shifts the sampled batches; the held-out loss's windows are not
    windows = data.fixed_windows(16, seed=3)
    assert windows.shape[0] == 16 and torch.equal(windows["pixels"], data.raw["pixels"][windows["pixels_index"]])
    assert torch.equal(data.fixed_windows(16, seed=3)["pixels_index"], windows["pixels_index"])  # a fixed choice
    value = fixed_noise_loss(engine.loss_module, windows)
    assert value > 0 and value == fixed_noise_loss(engine.loss_module, windows)


def test_a_resumed_run_draws_the_same_shifts(pixel_demos, tmp_path):
    cfg = TeacherConfig.preset("micro", steps=6, ckpt_every=2, **PIXEL_MICRO)
    ref = build_engine("teacher", pixel_demos, tmp_path / "ref", cfg).run()

    class Kill(Exception):
        pass

    def kill(engine, step, td):
        if step == 5:
            raise Kill

    run = build_engine("teacher", pixel_demos, tmp_path / "run", cfg)
    run.callbacks.append(kill)
    with pytest.raises(Kill):
        run.run()
    torch.manual_seed(123)  # a fresh process: only the checkpoint can make the shifts match
    resumed = build_engine("teacher", pixel_demos, tmp_path / "run", cfg).run(resume=True)
    assert resumed.losses == ref.losses[4:]  # steps 5 and 6, bit for bit: the same windows and the same offsets


def test_crop_pad_without_images_is_refused_before_training(toy_dataset, tmp_path):
    data = toy_dataset(tmp_path / "state")
    with pytest.raises(ValueError, match="crop_pad=2 shifts images, but the dataset has none"):
        build_engine("teacher", data, tmp_path / "t", TeacherConfig.preset("micro", crop_pad=2, eval_episodes=0))
    assert not (tmp_path / "t" / "checkpoints").exists()


# ------------------------------------------------------------------------------------------------ the presets
def test_cpu_pixels_presets():
    for cls in (TeacherConfig, DPConfig):
        cfg = cls.preset("cpu-pixels")
        assert (cfg.frame_stack, cfg.image_encoder, cfg.image_width, cfg.image_keypoints, cfg.image_feature_dim,
                cfg.crop_pad) == (2, "conv", 16, 32, 64, 4)
        assert (cfg.steps, cfg.batch_size, cfg.lr) == (3000, 128, 3e-4)  # the cpu-small budget
    student = DistillConfig.preset("cpu-pixels")
    assert (student.crop_pad, student.steps) == (4, 2000)
    assert TeacherConfig.preset("cpu-pixels").backbone == "encoder"  # the cpu-small teacher network
    assert TeacherConfig.preset("paper").image_encoder == "resnet18" and TeacherConfig.preset("cpu-small").crop_pad == 0
    suite = SUITE_PRESETS["cpu-pixels"]
    assert (suite.obs, suite.image_size, suite.stage_preset, suite.episodes) == ("proprio+pixels", 64, "cpu-pixels", 40)


def test_cpu_pixels_networks_train_on_uint8_frames(pixel_demos):
    from torchrl_frmd.stages.dp import build as build_dp
    from torchrl_frmd.stages.teacher import build as build_teacher

    ds = DemoDataset(pixel_demos, batch_size=2, horizon=12, frame_stack=2, seed=0)
    for build, cls in ((build_teacher, TeacherConfig), (build_dp, DPConfig)):
        setup = build(ds, cls.preset("cpu-pixels"))
        image = setup.model.encoder.image
        assert isinstance(image.backbones[0], ConvEncoder) and image.out_dim == 64
        assert image.backbones[0].stages[0].out_channels == 16
        out = setup.loss_module(ds.sample())
        loss = sum(v for k, v in out.items() if k.startswith("loss"))
        assert torch.isfinite(loss)
        loss.backward()
        assert image.backbones[0].stages[0].weight.grad.abs().sum() > 0  # the images reach the loss


def test_conv_encoder_shapes_and_gradients():
    enc = ImageEncoder((3, 64, 64), out_dim=12, backbone="conv", base_width=8, num_keypoints=4)
    pix = torch.randint(0, 256, (3, 2, 3, 64, 64), dtype=torch.uint8)
    out = enc(pix)
    assert out.shape == (3, 2, 12)
    out.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    with pytest.raises(ValueError, match="unknown image backbone 'vit'"):
        ImageEncoder((3, 64, 64), backbone="vit")


# ------------------------------------------------------------------------------------------------ evaluation
def test_a_loaded_policy_knows_its_observations(pixel_teacher):
    policy, _ = load_policy(str(pixel_teacher))
    assert policy.env_kwargs == {"obs": "proprio+pixels", "image_size": SIZE, "camera": "corner2"}
    res = evaluate(policy, "metaworld/reach-v3", 1, max_steps=3, progress=False)  # builds that env itself
    assert res.lengths == [3]
    td = example_input(policy)  # the latency input carries images of the training size
    assert td["pixels"].shape == (1, 2, 3, SIZE, SIZE) and td["pixels"].dtype == torch.uint8
    assert td["observation"].shape == (1, 2, 4)


def test_another_camera_or_image_size_is_refused(pixel_teacher, capsys):
    policy, _ = load_policy(str(pixel_teacher))
    with pytest.raises(ValueError, match="trained on camera 'corner2', not 'topview'"):
        evaluate(policy, "metaworld/reach-v3", 1, max_steps=3, camera="topview", progress=False)
    with pytest.raises(ValueError, match=f"trained on image size {SIZE}, not 64"):
        evaluate(policy, "metaworld/reach-v3", 1, max_steps=3, image_size=64, progress=False)
    # an env factory of its own that renders another size is caught by the env check
    other = lambda seed, seed_stride: make_env("metaworld/reach-v3", obs="proprio+pixels", image_size=48,  # noqa: E731
                                               frame_stack=2, seed=seed, seed_stride=seed_stride, max_steps=3)
    with pytest.raises(ValueError, match=f"trained on {SIZE}x{SIZE} images but the env renders 48x48"):
        evaluate(policy, "metaworld/reach-v3", 1, max_steps=3, env_factory=other, progress=False)
    assert cli.main(["evaluate", str(pixel_teacher), "--episodes", "1", "--max-steps", "3", "--camera", "corner",
                     "--no-progress"]) == 1
    assert "trained on camera 'corner2', not 'corner'" in capsys.readouterr().err


def test_a_state_policy_refuses_a_camera_and_policies_of_other_observations_share_no_input(pixel_teacher, tmp_path):
    from torchrl_frmd.bench import policies_from_checkpoints

    data = collect_demos("metaworld/reach-v3", 1, tmp_path / "state", progress=False)
    state_run = tmp_path / "state_teacher"
    run_stage("teacher", data, state_run, TeacherConfig.preset("micro", steps=2, frame_stack=2, eval_episodes=0,
                                                                 logger="none"))
    policy, _ = load_policy(str(state_run))
    assert policy.env_kwargs == {"obs": "state"}
    with pytest.raises(ValueError, match="the policy reads no images"):
        evaluate(policy, "metaworld/reach-v3", 1, max_steps=3, camera="corner2", progress=False)
    with pytest.raises(ValueError, match="read different observations"):
        policies_from_checkpoints({"pixels": {"path": str(pixel_teacher)}, "state": {"path": str(state_run)}})


def test_a_policy_built_in_code_is_checked_against_its_network_image_size():
    from torchrl_frmd.networks import MPDDenoiser
    from torchrl_frmd.normalize import Normalizer
    from torchrl_frmd.teacher import MPDTeacher

    net = MPDDenoiser(4, 4, obs_frames=2, dt=0.0125, n_layers=1, d_model=16, n_heads=2, image_shape=(3, 48, 48),
                      encoder_kwargs={"image_backbone": "conv", "base_width": 8, "num_keypoints": 4},
                      image_feature_dim=8)
    policy = MPDTeacher(net, Normalizer.identity(4, 4), 0.0125, num_steps=1)
    assert policy.env_kwargs is None
    res = evaluate(policy, "metaworld/reach-v3", 1, max_steps=2, obs="proprio+pixels", progress=False)
    assert res.lengths == [2]  # the env was built at the network's 48 px
    with pytest.raises(ValueError, match="trained on 48x48 images but the env renders 32x32"):
        evaluate(policy, "metaworld/reach-v3", 1, max_steps=2, progress=False,
                 env_factory=lambda seed, seed_stride: make_env("metaworld/reach-v3", obs="proprio+pixels",
                                                                image_size=32, frame_stack=2, seed=seed,
                                                                seed_stride=seed_stride, max_steps=2))


def test_the_pixel_suite_refuses_a_state_dataset(toy_dataset, tmp_path):
    root = tmp_path / "frozen"
    toy_dataset(root / "metaworld_reach-v3")
    with pytest.raises(SuiteError, match="holds 'state' observations but the preset trains on 'proprio\\+pixels'"):
        run_task("metaworld/reach-v3", tmp_path / "out", SUITE_PRESETS["cpu-pixels"], data_root=str(root),
                 progress=False)


def _recording_policy(seen: list):
    """A chunk policy that holds still and records the pixels it is given."""
    from torchrl_frmd.normalize import Normalizer
    from torchrl_frmd.policy import ChunkPolicy

    class Still(ChunkPolicy):
        horizon = 12
        obs_frames = 2

        def _generate(self, observation, pixels, init_pos, init_vel):
            seen.append(pixels.clone())
            return init_pos[:, None].expand(-1, self.horizon, -1)

    return Still(Normalizer.identity(4, 4), dt=0.0125, use_pixels=True, writes_params=False)


def test_a_frozen_encoder_distils_on_the_teachers_features(pixel_demos, pixel_teacher, tmp_path):
    """``freeze_encoder``: the student's observation encoder (image backbone included) stays the teacher's, while
    distillation still moves the rest of the network; without it the encoder trains too."""
    teacher = load_checkpoint(pixel_teacher / "checkpoints" / "last.pt", expected_kind="teacher")["ema"]
    moved = {}
    for frozen in (True, False):
        cfg = DistillConfig.preset("micro", steps=3, freeze_encoder=frozen, crop_pad=2, eval_episodes=0, logger="none")
        run_stage("frmd", pixel_demos, tmp_path / f"s{frozen}", cfg, teacher=pixel_teacher)
        student = load_checkpoint(tmp_path / f"s{frozen}" / "checkpoints" / "last.pt", expected_kind="frmd")["model"]
        weights = {k.removeprefix("denoiser."): v for k, v in student.items() if k.removeprefix("denoiser.") in teacher}
        enc = [k for k in weights if k.startswith("encoder.")]
        rest = [k for k in weights if not k.startswith("encoder.") and weights[k].is_floating_point()]
        assert any(k.startswith("encoder.image.") for k in enc) and rest
        moved[frozen] = (any(not torch.equal(weights[k], teacher[k]) for k in enc),
                         any(not torch.equal(weights[k], teacher[k]) for k in rest))
    assert moved[True] == (False, True) and moved[False] == (True, True)

"""ManiSkill 3 as a TorchRL ``EnvBase`` (CPU backend, one env, batch size ``[]``).

TorchRL has no ManiSkill wrapper, and ``GymWrapper`` fails on ManiSkill's batched-tensor outputs with an
unbatched action space (``docs/data.md`` §ManiSkill and ``GymWrapper``; the ``HideNumEnvs`` trick works around it).
This ``EnvBase`` does the same thing explicitly: it drops the ``num_envs=1`` batch dim of every output,
reads ``info["success"]`` (a tensor, a python bool at reset) itself, ignores ManiSkill's own
terminate-on-success in favour of ``terminate_on_success`` and truncates at ``max_steps`` (the protocol's
limits, longer than ManiSkill's defaults, ``docs/protocol.md`` §ManiSkill).

Keys: ``"observation"`` (S,) float32 (flat ``obs_mode="state"``; with ``proprio`` the robot's joint positions and
velocities, (2 * joints,)), ``"pixels"`` (3, h, w) uint8 (the ``base_camera`` sensor), ``"success"`` (1,) bool,
``"ee_pos"`` (3,) = ``agent.tcp.pose.p`` after the step,
``"episode_seed"`` (1,) int64, ``"reward"`` (1,).

GPU backend: ``sim_backend="gpu"`` with ``num_envs > 1`` needs a batched ``EnvBase`` (batch size
``[num_envs]``, partial resets through ManiSkill's ``env_idx`` reset option); that variant is not built here
(no CUDA on the development machine). On CPU, use :func:`torchrl_frmd.envs.make_batched_env`.
"""

from __future__ import annotations


import numpy as np
import torch

from torchrl_frmd.envs.common import SeededTaskEnv, stack_steps, step_record
from torchrl_frmd.envs.metaworld import SETUP_HINT
from torchrl_frmd.tasks import DEFAULT_CAMERA, MISSING_EXTRA, TaskSpec

__all__ = ["ManiSkillEnv", "run_motion_planner"]


def control_sim_freq(dt: float, control_upsample: int) -> tuple[int, int]:
    """``(control_freq, sim_freq)`` for a controller ``control_upsample`` times faster than ``1 / dt``.

    ManiSkill needs ``sim_freq`` to be a multiple of ``control_freq``; the physics keeps its default 100 Hz
    whenever that allows (k = 1 or 5 at 20 Hz), and otherwise runs at the next multiple above it.

    Examples:
        >>> control_sim_freq(0.05, 5), control_sim_freq(0.05, 2), control_sim_freq(0.05, 1)
        ((100, 100), (40, 120), (20, 100))
    """
    control = int(round(control_upsample / dt))
    sim = 100 if 100 % control == 0 else control * -(-100 // control)
    return control, sim


def _make_gym(spec: TaskSpec, *, pixels: bool, image_size: int, max_steps: int, camera: str | None,
              control_upsample: int = 1, privileged: bool = True):
    try:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the envs)
    except ImportError as err:
        raise ImportError(MISSING_EXTRA["maniskill"]) from err
    obs_mode = ("state+rgb" if privileged else "rgb") if pixels else "state"
    kw = dict(obs_mode=obs_mode, control_mode=spec.control_mode or "pd_joint_pos",
              sim_backend="cpu", num_envs=1, max_episode_steps=max_steps, render_mode=None)
    if pixels:
        kw["sensor_configs"] = dict(width=image_size, height=image_size)
    if control_upsample > 1:
        control, sim = control_sim_freq(spec.dt, control_upsample)
        kw["sim_config"] = dict(sim_freq=sim, control_freq=control)
    try:
        return gym.make(spec.name, **kw)
    except RuntimeError as err:
        if "render" in str(err).lower() or "vulkan" in str(err).lower() or "device" in str(err).lower():
            raise RuntimeError(f"ManiSkill/SAPIEN: {SETUP_HINT} ({err})") from err
        raise


class ManiSkillEnv(SeededTaskEnv):
    """One ManiSkill task on the CPU backend; batch size ``[]`` (module docstring for keys).

    Args:
        spec: the task (``torchrl_frmd.tasks.get_task``); ``spec.control_mode`` picks the controller.
        seed, seed_stride: the k-th reset uses episode seed ``seed + k * seed_stride``.
        max_steps: episode limit (default ``spec.max_steps``).
        state, pixels: which observations to emit.
        proprio: ``"observation"`` is the robot's joint positions and velocities (``agent.robot.get_qpos()``,
            ``get_qvel()``), not the privileged flat state (object poses, goal).
        image_size: sensor camera resolution.
        camera: sensor camera name (default ``"base_camera"``).
        terminate_on_success: ``terminated`` at the first successful step.
        control_upsample: run the controller this many times faster than the task's ``1 / dt``
            (:func:`control_sim_freq`); the episode limit then defaults to that many times the task's.
    """

    def __init__(self, spec: TaskSpec, *, seed: int = 0, seed_stride: int = 1, max_steps: int | None = None,
                 state: bool = True, pixels: bool = False, proprio: bool = False, image_size: int = 84,
                 camera: str | None = None, terminate_on_success: bool = True, device="cpu",
                 control_upsample: int = 1):
        max_steps = max_steps or spec.max_steps * int(control_upsample)
        super().__init__(spec, seed=seed, seed_stride=seed_stride, max_steps=max_steps, state=state, pixels=pixels,
                         proprio=proprio, image_size=image_size, terminate_on_success=terminate_on_success,
                         device=device)
        self.camera = camera or DEFAULT_CAMERA["maniskill"]
        self.control_upsample = int(control_upsample)
        self._gym = _make_gym(spec, pixels=pixels, image_size=image_size, max_steps=self.max_steps, camera=camera,
                              control_upsample=self.control_upsample, privileged=not self.proprio)
        want = control_sim_freq(spec.dt, self.control_upsample)[0]
        if int(self._gym.unwrapped.control_freq) != want:
            raise RuntimeError(f"ManiSkill runs {spec.name} at {self._gym.unwrapped.control_freq} Hz, not the "
                               f"{want} Hz asked for (control_upsample={self.control_upsample}, dt={spec.dt})")
        self.last_step = None  # (obs, reward, terminated, truncated, info) of the last gym call

        obs, _ = self._gym.reset(seed=self._next_seed)
        obs_shape = self._flat_state(obs).shape if state else None
        pixel_shape = (3, *self._pixels(obs).shape[-2:]) if pixels else None
        act = self._gym.action_space
        self._set_specs(obs_shape, pixel_shape, act.low, act.high)

    # -- helpers -------------------------------------------------------------------------------------------
    @property
    def unwrapped(self):
        """ManiSkill's ``BaseEnv`` (agent, scene, ``get_state``...)."""
        return self._gym.unwrapped

    @property
    def gym_env(self):
        return self._gym

    def _flat_state(self, obs) -> torch.Tensor:
        if self.proprio:
            robot = self._gym.unwrapped.agent.robot
            return torch.cat([robot.get_qpos().reshape(-1), robot.get_qvel().reshape(-1)]).float()  # (2 * joints,)
        if self.pixels:  # obs_mode "state+rgb": the same flat privileged state as obs_mode "state"
            obs = obs["state"]
        return obs.reshape(-1).float()  # (S,)

    def _pixels(self, obs) -> torch.Tensor:
        sensors = obs["sensor_data"]
        if self.camera not in sensors:
            raise ValueError(f"{self.task.name} has no sensor camera {self.camera!r}; its cameras: {sorted(sensors)}")
        rgb = sensors[self.camera]["rgb"]  # (1, h, w, 3) uint8
        return rgb[0].permute(2, 0, 1).contiguous()  # (3, h, w)

    def _obs_td(self, obs, success: bool) -> dict:
        base = self._gym.unwrapped
        out = {"success": torch.tensor([bool(success)], device=self.device),
               "ee_pos": base.agent.tcp.pose.p.reshape(-1)[:3].float().to(self.device),
               "episode_seed": torch.tensor([self._episode_seed], dtype=torch.int64, device=self.device)}
        if self.state:
            out["observation"] = self._flat_state(obs).to(self.device)
        if self.pixels:
            out["pixels"] = self._pixels(obs).to(self.device)
        return out

    # -- SeededTaskEnv hooks -------------------------------------------------------------------------------
    def _sim_reset(self, seed: int):
        obs, info = self._gym.reset(seed=seed)
        self.last_step = (obs, None, None, None, info)
        return obs, bool(_scalar(info.get("success", False)))  # a python bool at reset, a tensor after a step

    def _sim_step(self, action: torch.Tensor):
        # ManiSkill's own terminate-on-success and time limit are ignored: the base class decides both
        obs, reward, term, trunc, info = self._gym.step(action.to("cpu", torch.float32).reshape(1, -1))  # (1, D)
        self.last_step = (obs, reward, term, trunc, info)
        return obs, _scalar(reward), bool(_scalar(info.get("success", False)))

    def close(self, *, raise_if_closed: bool = True):
        gym_env = self.__dict__.get("_gym")
        if gym_env is not None:
            gym_env.close()
        super().close(raise_if_closed=raise_if_closed)


def _scalar(x):
    if isinstance(x, torch.Tensor):
        return x.reshape(-1)[0].item()
    if isinstance(x, np.ndarray):
        return x.reshape(-1)[0].item()
    return x


# ------------------------------------------------------------------------------------------------- expert
class _PlannerDriver:
    """Gym-like front for ManiSkill's motion planner that steps the *TorchRL* env (make_env pipeline).

    The planner calls ``reset(seed=...)`` and ``step(action)``; each call goes through the transformed env, so
    the recorded observations are exactly what a policy sees online, and every step is logged.
    """

    def __init__(self, env, max_steps: int):
        from torchrl.envs.utils import step_mdp

        self._step_mdp = step_mdp
        self.env = env
        self.base = env.base_env
        self.max_steps = max_steps
        self.records: list[dict] = []
        self.success_once = False
        self.td = None

    @property
    def unwrapped(self):
        return self.base.unwrapped

    def __getattr__(self, name):  # action_space, observation_space, ... from the gym env
        return getattr(self.base.gym_env, name)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.env.set_seed(int(seed))
        self.td = self.env.reset()
        self.records.clear()
        self.success_once = False
        obs, _, _, _, info = self.base.last_step
        return obs, info

    def step(self, action):
        if len(self.records) >= self.max_steps:
            raise _EpisodeTooLong(self.max_steps)
        td = self.td
        state = self.unwrapped.get_state().reshape(-1).float()  # env state before the action
        td["action"] = torch.as_tensor(np.asarray(action), dtype=torch.float32).reshape(-1)
        td = self.env.step(td)
        rec = step_record(td)
        rec["env_state"] = state
        self.records.append(rec)
        self.success_once |= bool(td["next", "success"])
        self.td = self._step_mdp(td)
        return self.base.last_step


class _EpisodeTooLong(RuntimeError):
    pass


def run_motion_planner(env, task: TaskSpec, seed: int, max_steps: int, extra_steps: int = 0) -> dict | None:
    """Run ManiSkill's motion-planning solution for ``task`` at ``seed`` through ``env`` (a ``make_env`` env with
    ``terminate_on_success=False``); returns per-step arrays or ``None`` when the plan fails or does not end in
    success (ManiSkill's own criterion: ``info["success"]`` at the plan's last step)."""
    import contextlib
    import io

    try:
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS
    except ImportError as err:
        raise ImportError(f"{MISSING_EXTRA['maniskill']} (the motion planner needs mplib==0.1.1 and numpy<2)") from err
    if task.name not in MP_SOLUTIONS:
        raise ValueError(f"no ManiSkill motion-planning solution for {task.name}; available: {sorted(MP_SOLUTIONS)}")
    driver = _PlannerDriver(env, max_steps)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the solutions print planner diagnostics
            res = MP_SOLUTIONS[task.name](driver, seed=seed, debug=False, vis=False)
    except _EpisodeTooLong:
        return None
    except Exception:  # planning failures raise from inside mplib/solutions ("cannot find valid solution")
        return None
    if res == -1 or not driver.records:
        return None
    if not bool(_scalar(res[-1]["success"])):
        return None
    return stack_steps(driver.records, seed)

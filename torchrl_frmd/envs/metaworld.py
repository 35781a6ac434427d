"""MetaWorld v3 as a TorchRL ``EnvBase``, re-seeded every episode.

Why not ``GymWrapper``: MetaWorld's ``info`` holds python floats (TorchRL's info readers crash on them), its
declared observation Box is wrong on the goal dims, and the evaluation protocol needs a *fresh* task
configuration per episode (``reference/evaluation_protocol.md`` §2). A ~100-line ``EnvBase`` does all three
directly: the goal-observable env class with ``_freeze_rand_vec=False, seeded_rand_vec=True`` and
``env.seed(s)`` before each ``reset()``, so every configuration is a pure function of its episode seed.

Episode seeds: the k-th reset after ``set_seed(s)`` (or construction with ``seed=s``) uses ``s + k*stride``
(``stride=1`` unless several workers share a seed range, see :func:`torchrl_frmd.envs.make_batched_env`).
The seed in use is written to ``"episode_seed"`` (1,) int64.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_frmd.tasks import MISSING_EXTRA, TaskSpec, mujoco_gl_defaults

mujoco_gl_defaults()  # before metaworld/mujoco are imported (see tasks.mujoco_gl_defaults)

__all__ = ["MetaWorldEnv", "SETUP_HINT", "done_spec"]

SETUP_HINT = ("no rendering device: run `make setup` (scripts/setup_system.sh), which installs OSMesa for "
              "MetaWorld images (MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa) and Mesa lavapipe (Vulkan) for "
              "ManiSkill")


def done_spec(device) -> Composite:
    """``done``/``terminated``/``truncated`` (1,) bool."""
    return Composite({k: Categorical(2, (1,), dtype=torch.bool, device=device)
                      for k in ("done", "terminated", "truncated")}, device=device)


def _goal_observable_cls(name: str):
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as err:
        raise ImportError(MISSING_EXTRA["metaworld"]) from err
    key = f"{name}-goal-observable"
    if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
        raise ValueError(f"unknown MetaWorld v3 task {name!r}")
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key]


class MetaWorldEnv(EnvBase):
    """One MetaWorld v3 task; batch size ``[]``.

    Keys: ``"observation"`` (39,) float32 (when ``state``), ``"pixels"`` (3, h, w) uint8 (when ``pixels``),
    ``"success"`` (1,) bool (``info["success"]``), ``"ee_pos"`` (3,) float32 (hand position ``obs[:3]``),
    ``"episode_seed"`` (1,) int64, ``"reward"`` (1,), and ``done``/``terminated``/``truncated``.

    Args:
        spec: the task (``torchrl_frmd.tasks.get_task``).
        seed: seed of the first episode.
        seed_stride: increment between successive episode seeds.
        max_steps: episode limit (MetaWorld's ``max_path_length`` is set to it); default ``spec.max_steps``.
        state, pixels: which observations to emit.
        image_size: square render size.
        camera: MetaWorld camera name.
        terminate_on_success: set ``terminated`` at the first successful step.
    """

    def __init__(self, spec: TaskSpec, *, seed: int = 0, seed_stride: int = 1, max_steps: int | None = None,
                 state: bool = True, pixels: bool = False, image_size: int = 84, camera: str = "corner2",
                 terminate_on_success: bool = True, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = spec
        self.max_steps = int(max_steps or spec.max_steps)
        self.state, self.pixels = state, pixels
        self.image_size, self.camera = image_size, camera
        self.terminate_on_success = terminate_on_success
        self.seed_stride = int(seed_stride)
        self._next_seed = int(seed)
        self._t = 0

        self._env = _goal_observable_cls(spec.name)()
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = self.max_steps
        if pixels:
            self._setup_renderer()
        obs_dim = int(self._env.observation_space.shape[0])
        act = self._env.action_space

        obs = {"success": Unbounded((1,), dtype=torch.bool, device=device),
               "ee_pos": Unbounded((3,), dtype=torch.float32, device=device),
               "episode_seed": Unbounded((1,), dtype=torch.int64, device=device)}
        if state:
            obs["observation"] = Unbounded((obs_dim,), dtype=torch.float32, device=device)
        if pixels:
            obs["pixels"] = Bounded(0, 255, (3, image_size, image_size), dtype=torch.uint8, device=device)
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(torch.as_tensor(act.low, dtype=torch.float32),
                                   torch.as_tensor(act.high, dtype=torch.float32), (act.shape[0],),
                                   dtype=torch.float32, device=device)
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=device)
        self.full_done_spec = done_spec(device)

    # -- rendering -------------------------------------------------------------------------------------------
    def _setup_renderer(self):
        try:
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            self._env.render_mode = "rgb_array"
            old = getattr(self._env, "mujoco_renderer", None)
            if old is not None:
                old.close()
            self._env.mujoco_renderer = MujocoRenderer(self._env.model, self._env.data, width=self.image_size,
                                                       height=self.image_size, camera_name=self.camera)
            self._render()
        except ImportError:
            raise
        except Exception as err:  # GL context creation failures come as many exception types
            raise RuntimeError(f"{SETUP_HINT} (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {err})") from err

    def _render(self) -> torch.Tensor:
        img = self._env.render()[::-1]  # MuJoCo renders bottom-up; (h, w, 3) uint8
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).contiguous()  # (3, h, w)

    # -- EnvBase ---------------------------------------------------------------------------------------------
    def _obs_td(self, obs: np.ndarray, success: bool) -> dict:
        self.last_raw_obs = obs  # float64 (39,), what scripted experts read
        out = {"success": torch.tensor([success], device=self.device),
               "ee_pos": torch.as_tensor(obs[:3], dtype=torch.float32, device=self.device),
               "episode_seed": torch.tensor([self._episode_seed], dtype=torch.int64, device=self.device)}
        if self.state:
            out["observation"] = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if self.pixels:
            out["pixels"] = self._render().to(self.device)
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode_seed = self._next_seed
        self._next_seed += self.seed_stride
        self._env.seed(self._episode_seed)
        obs, _ = self._env.reset()
        self._t = 0
        out = self._obs_td(obs, False)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=[], device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float32)
        obs, reward, _, truncated, info = self._env.step(action)
        self._t += 1
        success = bool(info.get("success", 0.0))
        terminated = success and self.terminate_on_success
        truncated = bool(truncated) or self._t >= self.max_steps
        out = self._obs_td(obs, success)
        out.update(reward=torch.tensor([float(reward)], dtype=torch.float32, device=self.device),
                   done=torch.tensor([terminated or truncated], device=self.device),
                   terminated=torch.tensor([terminated], device=self.device),
                   truncated=torch.tensor([truncated], device=self.device))
        return TensorDict(out, batch_size=[], device=self.device)

    def _set_seed(self, seed: int | None):
        if seed is not None:
            self._next_seed = int(seed)

    @property
    def next_episode_seed(self) -> int:
        """Seed the next ``reset()`` will use."""
        return self._next_seed

    @property
    def raw_env(self):
        """The underlying MetaWorld env (e.g. for scripted experts reading its state)."""
        return self._env

    def close(self, *, raise_if_closed: bool = True):
        renderer = getattr(self._env, "mujoco_renderer", None) if hasattr(self, "_env") else None
        if self.pixels and renderer is not None:
            renderer.close()
        super().close(raise_if_closed=raise_if_closed)

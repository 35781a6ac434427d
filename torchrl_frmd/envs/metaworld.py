"""MetaWorld v3 as a TorchRL ``EnvBase``, re-seeded every episode.

Why not ``GymWrapper``: MetaWorld's ``info`` holds python floats (TorchRL's info readers crash on them), its
declared observation Box is wrong on the goal dims, and the evaluation protocol needs a *fresh* task
configuration per episode (``docs/protocol.md`` §Seeds). A ~100-line ``EnvBase`` does all three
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

from torchrl_frmd.envs.common import SeededTaskEnv
from torchrl_frmd.tasks import DEFAULT_CAMERA, MISSING_EXTRA, TaskSpec, mujoco_gl_defaults

mujoco_gl_defaults()  # before metaworld/mujoco are imported (see tasks.mujoco_gl_defaults)

__all__ = ["MetaWorldEnv", "SETUP_HINT", "PROPRIO_DIM"]

#: MetaWorld's proprioception: the first entries of its observation, hand position (3) and gripper opening (1)
PROPRIO_DIM = 4

SETUP_HINT = ("no rendering device: run `make setup` (scripts/setup_system.sh), which installs OSMesa for "
              "MetaWorld images (MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa) and Mesa lavapipe (Vulkan) for "
              "ManiSkill")


def _goal_observable_cls(name: str):
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as err:
        raise ImportError(MISSING_EXTRA["metaworld"]) from err
    key = f"{name}-goal-observable"
    if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
        raise ValueError(f"unknown MetaWorld v3 task {name!r}")
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key]


def _camera_names(model) -> set[str]:
    """The names of the cameras of a MuJoCo model."""
    import mujoco

    return {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)}


class MetaWorldEnv(SeededTaskEnv):
    """One MetaWorld v3 task; batch size ``[]``.

    Images are rendered without multisampling, shadows and reflections, which dominate the cost of a software
    (OSMesa) render; collection and evaluation render alike (``docs/benchmarks.md`` §Pixels; pixel data collected
    before this rendering looks different: re-collect it).

    Keys: ``"observation"`` (39,) float32 (when ``state``; with ``proprio`` the hand position and gripper opening,
    ``obs[:4]``, (4,)), ``"pixels"`` (3, h, w) uint8 (when ``pixels``),
    ``"success"`` (1,) bool (``info["success"]``), ``"ee_pos"`` (3,) float32 (hand position ``obs[:3]``),
    ``"episode_seed"`` (1,) int64, ``"reward"`` (1,), and ``done``/``terminated``/``truncated``.

    Args:
        spec: the task (``torchrl_frmd.tasks.get_task``).
        seed: seed of the first episode.
        seed_stride: increment between successive episode seeds.
        max_steps: episode limit (MetaWorld's ``max_path_length`` is set to it); default ``spec.max_steps``.
        state, pixels: which observations to emit.
        proprio: ``"observation"`` is the proprioception ``obs[:4]`` (hand xyz, gripper), not all 39 entries.
        image_size: square render size.
        camera: MetaWorld camera name (default ``"corner2"``, :data:`~torchrl_frmd.tasks.DEFAULT_CAMERA`).
        terminate_on_success: set ``terminated`` at the first successful step.
    """

    def __init__(self, spec: TaskSpec, *, seed: int = 0, seed_stride: int = 1, max_steps: int | None = None,
                 state: bool = True, pixels: bool = False, proprio: bool = False, image_size: int = 84,
                 camera: str | None = None, terminate_on_success: bool = True, device="cpu"):
        super().__init__(spec, seed=seed, seed_stride=seed_stride, max_steps=max_steps, state=state, pixels=pixels,
                         proprio=proprio, image_size=image_size, terminate_on_success=terminate_on_success,
                         device=device)
        self.camera = camera or DEFAULT_CAMERA["metaworld"]
        self._env = _goal_observable_cls(spec.name)()
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = self.max_steps
        if pixels:
            self._setup_renderer()
        act = self._env.action_space
        obs_shape = (PROPRIO_DIM,) if self.proprio else self._env.observation_space.shape
        self._set_specs(obs_shape, (3, image_size, image_size), act.low, act.high)

    # -- rendering -------------------------------------------------------------------------------------------
    def _setup_renderer(self):
        try:
            import mujoco
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            self._env.render_mode = "rgb_array"
            old = getattr(self._env, "mujoco_renderer", None)
            if old is not None:
                old.close()
            if self.camera not in _camera_names(self._env.model):
                raise ValueError(f"MetaWorld has no camera {self.camera!r}; its cameras: "
                                 f"{sorted(_camera_names(self._env.model))}")
            self._env.model.vis.quality.offsamples = 0  # no multisampling (read when the GL context is made)
            self._env.mujoco_renderer = MujocoRenderer(self._env.model, self._env.data, width=self.image_size,
                                                       height=self.image_size, camera_name=self.camera)
            viewer = self._env.mujoco_renderer._get_viewer("rgb_array")
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self._render()
        except ValueError:
            raise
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
            state = obs[:PROPRIO_DIM] if self.proprio else obs
            out["observation"] = torch.as_tensor(state, dtype=torch.float32, device=self.device)
        if self.pixels:
            out["pixels"] = self._render().to(self.device)
        return out

    def _sim_reset(self, seed: int):
        self._env.seed(seed)
        obs, _ = self._env.reset()
        return obs, False

    def _sim_step(self, action: torch.Tensor):
        obs, reward, _, _, info = self._env.step(action.cpu().numpy().astype(np.float32))
        return obs, reward, bool(info.get("success", 0.0))  # MetaWorld reports success as a python float

    @property
    def raw_env(self):
        """The underlying MetaWorld env (e.g. for scripted experts reading its state)."""
        return self._env

    def close(self, *, raise_if_closed: bool = True):
        renderer = getattr(self._env, "mujoco_renderer", None) if hasattr(self, "_env") else None
        if self.pixels and renderer is not None:
            renderer.close()
            # drop the GL contexts now: freed by the garbage collector at interpreter exit, mujoco's OSMesa
            # context raises from __del__ once its module is torn down
            renderer._viewers.clear()
            self._env.mujoco_renderer = None
        super().close(raise_if_closed=raise_if_closed)

"""The skeleton shared by the simulator envs: one task, batch size ``[]``, re-seeded every episode.

Subclasses open the simulator and implement three hooks; this class owns the specs, the episode-seed
sequence (the k-th reset uses ``seed + k * seed_stride``), the step counter and the done flags::

    _sim_reset(seed) -> (obs, success)            the simulator's reset at an explicit episode seed
    _sim_step(action) -> (obs, reward, success)   one control step
    _obs_td(obs, success) -> dict                 the per-step keys (observation, pixels, success, ee_pos, ...)
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_frmd.tasks import TaskSpec

__all__ = ["SeededTaskEnv", "done_spec", "step_record", "stack_steps"]


def done_spec(device) -> Composite:
    """``done``/``terminated``/``truncated`` (1,) bool."""
    return Composite({k: Categorical(2, (1,), dtype=torch.bool, device=device)
                      for k in ("done", "terminated", "truncated")}, device=device)


class SeededTaskEnv(EnvBase):
    """Base of :class:`~torchrl_frmd.envs.metaworld.MetaWorldEnv` and
    :class:`~torchrl_frmd.envs.maniskill.ManiSkillEnv`.

    Args:
        spec: the task (``torchrl_frmd.tasks.get_task``).
        seed, seed_stride: the k-th reset uses episode seed ``seed + k * seed_stride``.
        max_steps: episode limit (default ``spec.max_steps``); the step that reaches it is ``truncated``.
        state, pixels: which observations to emit.
        proprio: ``"observation"`` holds the robot's proprioception only (the subclass says what that is), not the
            privileged simulator state.
        image_size: square render size.
        terminate_on_success: set ``terminated`` at the first successful step.
    """

    #: the render camera's name (subclasses set it)
    camera: str | None = None

    def __init__(self, spec: TaskSpec, *, seed: int = 0, seed_stride: int = 1, max_steps: int | None = None,
                 state: bool = True, pixels: bool = False, proprio: bool = False, image_size: int = 84,
                 terminate_on_success: bool = True, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = spec
        self.max_steps = int(max_steps or spec.max_steps)
        self.state, self.pixels, self.proprio = state, pixels, bool(proprio) and state
        self.image_size = image_size
        self.terminate_on_success = terminate_on_success
        self.seed_stride = int(seed_stride)
        self._next_seed = int(seed)
        self._episode_seed = int(seed)
        self._t = 0

    # -- hooks -------------------------------------------------------------------------------------------
    def _sim_reset(self, seed: int):  # pragma: no cover - abstract
        raise NotImplementedError

    def _sim_step(self, action: torch.Tensor):  # pragma: no cover - abstract
        raise NotImplementedError

    def _obs_td(self, obs, success: bool) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- specs -------------------------------------------------------------------------------------------
    def _set_specs(self, obs_shape, pixel_shape, action_low, action_high) -> None:
        """Observation/action/reward/done specs from the simulator's sizes (``pixel_shape`` (3, h, w) or None)."""
        dev = self.device
        specs = {"success": Unbounded((1,), dtype=torch.bool, device=dev),
                 "ee_pos": Unbounded((3,), dtype=torch.float32, device=dev),
                 "episode_seed": Unbounded((1,), dtype=torch.int64, device=dev)}
        if self.state:
            specs["observation"] = Unbounded(tuple(obs_shape), dtype=torch.float32, device=dev)
        if self.pixels:
            specs["pixels"] = Bounded(0, 255, tuple(pixel_shape), dtype=torch.uint8, device=dev)
        self.observation_spec = Composite(specs)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.action_spec = Bounded(low, high, tuple(low.shape), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=dev)
        self.full_done_spec = done_spec(dev)

    # -- EnvBase -----------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode_seed = self._next_seed
        self._next_seed += self.seed_stride
        obs, success = self._sim_reset(self._episode_seed)
        self._t = 0
        out = self._obs_td(obs, success)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=[], device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            have = sorted(map(str, tensordict.keys(True, True)))
            hint = (": a chunk policy writes 'action_chunk'; wrap it in torchrl's MultiStepActorWrapper(policy, n_steps"
                    "=policy.horizon, action_keys=['action']), which executes the chunk one action per step"
                    if "action_chunk" in tensordict.keys() else "")
            raise KeyError(f"{type(self).__name__}.step needs {self.action_key!r}, an env-scale action of shape "
                           f"{tuple(self.action_spec.shape)}; the tensordict has {have}{hint}")
        if not bool(torch.isfinite(action).all()):  # refused before the simulator sees it (or prev_action records it)
            raise ValueError(f"{type(self).__name__}.step refuses a non-finite action {action.tolist()}: NaN/inf "
                             "would reach the simulator (and the previous-action record the policy reads)")
        obs, reward, success = self._sim_step(action.detach())
        self._t += 1
        terminated = bool(success) and self.terminate_on_success
        truncated = self._t >= self.max_steps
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


# ---------------------------------------------------------------------------------------------------
# per-step records of a demo episode (written by the experts of data/collect.py and envs/maniskill.py)
# ---------------------------------------------------------------------------------------------------
def step_record(td) -> dict:
    """Per-step entries of a make_env tensordict (frame_stack=1 collection env)."""
    rec = {"action": td["action"], "ee_pos": td["ee_pos"],
           "next_ee_pos": td["next", "ee_pos"], "next_success": td["next", "success"],
           "next_terminated": td["next", "terminated"], "next_truncated": td["next", "truncated"]}
    if "observation" in td.keys():
        rec["observation"] = td["observation"][-1]
        rec["next_observation"] = td["next", "observation"][-1]
    if "pixels" in td.keys():
        rec["pixels"] = td["pixels"][-1]
    return {k: v.detach().cpu().clone() for k, v in rec.items()}


def stack_steps(steps: list[dict], seed: int, extra: dict | None = None) -> dict:
    """One episode's :func:`step_record` list as per-key stacked numpy arrays, plus its episode ``seed``."""
    out = {k: torch.stack([s[k] for s in steps]).numpy() for k in steps[0]}
    if extra:
        out.update(extra)
    out["seed"] = seed
    return out

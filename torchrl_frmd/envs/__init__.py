"""One call to a correctly wrapped MetaWorld / ManiSkill env (``docs/design.md`` keys).

:func:`make_env` returns a ``TransformedEnv`` with batch size ``[]``::

    base env (MetaWorldEnv | ManiSkillEnv)            observation (S,), pixels (3,h,w), success, ee_pos, episode_seed
      -> InitTracker                                   is_init
      -> StepCounter                                   step_count (and truncation at max_steps)
      -> UnsqueezeTransform(-2) + CatFrames(m, -2)     observation (m, S) raw, padded by repeating the reset obs
      -> UnsqueezeTransform(-4) + CatFrames(m, -4)     pixels (m, 3, h, w) uint8, same padding
      -> PreviousActions                               ("mp","prev_action") (2, D), ("mp","num_prev") (1,)

Episodes stop at the first success when ``terminate_on_success=True`` (the default; success is any-step,
``docs/protocol.md`` §Success and stopping), otherwise they run to ``max_steps``.
Seeding: the k-th reset uses episode seed ``seed + k * seed_stride``; ``env.set_seed(s)`` restarts the sequence
at ``s``. The seed of the running episode is in ``"episode_seed"``.

:func:`make_batched_env` builds ``num_envs`` copies in a ``SerialEnv``/``ParallelEnv`` (what
``MultiStepActorWrapper`` needs, even for one env: ``make_batched_env(task, 1)``); worker i uses seeds
``seed + i``, ``seed + i + num_envs``, ... so the workers together cover ``seed, seed+1, ...`` without overlap.
Why a batch dim and why the ``ParallelEnv`` has no shared buffers: ``docs/design.md`` §Env batching.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

from torchrl.envs import (CatFrames, Compose, EnvBase, InitTracker, ParallelEnv, SerialEnv, StepCounter,
                          TransformedEnv, UnsqueezeTransform)

from torchrl_frmd.envs.transforms import FrameStride, PreviousActions
from torchrl_frmd.keys import OBS_MODES, is_proprio, parse_obs_mode
from torchrl_frmd.tasks import TaskSpec, get_task

__all__ = ["make_env", "make_base_env", "make_batched_env", "batched_env", "PreviousActions", "FrameStride"]


def _parse_obs(obs: str) -> tuple[bool, bool]:
    if obs not in OBS_MODES:
        raise ValueError(f"obs must be one of {OBS_MODES}, got {obs!r}")
    return parse_obs_mode(obs)


def make_base_env(task: str | TaskSpec, *, obs: str = "state", seed: int = 0, seed_stride: int = 1,
                  max_steps: int | None = None, device="cpu", image_size: int = 84,
                  control_mode: str | None = None, terminate_on_success: bool = True,
                  camera: str | None = None, control_upsample: int = 1) -> EnvBase:
    """The untransformed simulator env (flat per-step observation); see :func:`make_env` for arguments."""
    spec = task if isinstance(task, TaskSpec) else get_task(task, control_mode=control_mode)
    if control_mode is not None and spec.simulator == "maniskill":
        spec = spec.with_(control_mode=control_mode)
    _check_upsample(spec, control_upsample)
    state, pixels = _parse_obs(obs)
    kw = dict(seed=seed, seed_stride=seed_stride, max_steps=max_steps, state=state, pixels=pixels,
              proprio=is_proprio(obs), image_size=image_size, terminate_on_success=terminate_on_success,
              device=device)
    if camera is not None:
        kw["camera"] = camera
    if spec.simulator == "metaworld":
        from torchrl_frmd.envs.metaworld import MetaWorldEnv  # lazy: the MetaWorld adapter (simulator extra)

        return MetaWorldEnv(spec, **kw)
    if spec.simulator == "maniskill":
        from torchrl_frmd.envs.maniskill import ManiSkillEnv  # lazy: the ManiSkill adapter (simulator extra)

        return ManiSkillEnv(spec, control_upsample=control_upsample, **kw)
    raise ValueError(f"unknown simulator {spec.simulator!r}")  # pragma: no cover


def _check_upsample(spec: TaskSpec, control_upsample: int) -> None:
    if isinstance(control_upsample, bool) or int(control_upsample) != control_upsample or control_upsample < 1:
        raise ValueError(f"control_upsample must be an integer >= 1, got {control_upsample!r}")
    if control_upsample == 1:
        return
    if spec.simulator != "maniskill":
        raise ValueError(f"control_upsample={control_upsample}: {spec.task_id} is a MetaWorld task, whose actions are "
                         "per-step end-effector displacements, so a faster controller would change what an action "
                         "means; only absolute targets (ManiSkill pd_joint_pos, pd_ee_pose) can be upsampled")
    if "delta" in (spec.control_mode or ""):
        raise ValueError(f"control_upsample={control_upsample}: the controller {spec.control_mode!r} takes deltas per "
                         "control step, so a faster controller would change what an action means; use an absolute "
                         "one such as pd_joint_pos")


def frame_transforms(frame_stack: int, *, state: bool = True, pixels: bool = False, stride: int = 1) -> list:
    """The observation-history transforms of :func:`make_env` (shared with offline window checks).

    ``stride`` > 1 keeps ``frame_stack`` frames ``stride`` env steps apart (:class:`FrameStride`): the history a
    policy trained at ``stride`` times the env's period expects."""
    if frame_stack < 1:
        raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
    n = (frame_stack - 1) * stride + 1
    out = []
    if state:
        out += [UnsqueezeTransform(-2, in_keys=["observation"], out_keys=["observation"]),
                CatFrames(N=n, dim=-2, in_keys=["observation"], out_keys=["observation"])]
        if stride > 1:
            out.append(FrameStride(stride, -2, in_keys=["observation"]))
    if pixels:
        out += [UnsqueezeTransform(-4, in_keys=["pixels"], out_keys=["pixels"]),
                CatFrames(N=n, dim=-4, in_keys=["pixels"], out_keys=["pixels"])]
        if stride > 1:
            out.append(FrameStride(stride, -4, in_keys=["pixels"]))
    return out


def make_env(task: str | TaskSpec, *, obs: str = "state", seed: int = 0, frame_stack: int = 3,
             max_steps: int | None = None, device="cpu", image_size: int = 84, control_mode: str | None = None,
             terminate_on_success: bool = True, seed_stride: int = 1, camera: str | None = None,
             control_upsample: int = 1) -> TransformedEnv:
    """A TorchRL env for ``task`` with FRMD's keys (module docstring).

    Args:
        task: task id (``"metaworld/drawer-open-v3"``, ``"maniskill/PlugCharger-v1"``) or a ``TaskSpec``.
        obs: an observation mode of :data:`~torchrl_frmd.keys.OBS_MODES`: ``"state"`` (the privileged simulator
            state), ``"proprio"`` (the robot's own sensing only), either with ``"+pixels"``, or ``"pixels"``.
        seed: episode seed of the first reset (the k-th reset uses ``seed + k * seed_stride``).
        frame_stack: observation history m.
        max_steps: episode limit; default the task's (``tasks.get_task(task).max_steps``).
        device: device of the output tensors (simulation runs on CPU).
        image_size: square render size with pixels.
        control_mode: ManiSkill controller (default ``"pd_joint_pos"``); ignored by MetaWorld.
        terminate_on_success: end the episode at the first successful step.
        seed_stride: increment between successive episode seeds.
        camera: render camera (MetaWorld default ``"corner2"``; ManiSkill default its sensor camera).
        control_upsample: k; step the controller k times faster than the task's period (ManiSkill with an
            absolute controller only: ``sim_config`` control_freq = k / dt), for a policy built with
            ``upsample=k`` (``docs/design.md`` §Control-rate upsampling). The observation history keeps frames
            k steps apart (the training rate), ``("mp","prev_action")`` holds consecutive actions (dt / k apart)
            and the episode limit defaults to k times the task's.

    Raises:
        ValueError: unknown task (close matches listed) or bad ``obs``.
        ImportError: simulator not installed (names the ``pip install torchrl-frmd[...]`` extra).
        RuntimeError: no rendering device (points to ``make setup`` / ``scripts/setup_system.sh``).

    Examples:
        >>> env = make_env("metaworld/reach-v3", seed=3, max_steps=20)
        >>> td = env.rollout(5)
        >>> td["observation"].shape, td["mp", "prev_action"].shape, td["mp", "num_prev"][:3, 0].tolist()
        (torch.Size([5, 3, 39]), torch.Size([5, 2, 4]), [0, 1, 2])
        >>> bool((td["observation"][0] == td["observation"][0, -1]).all())  # reset obs repeated
        True
    """
    state, pixels = _parse_obs(obs)
    base = make_base_env(task, obs=obs, seed=seed, seed_stride=seed_stride, max_steps=max_steps, device=device,
                         image_size=image_size, control_mode=control_mode,
                         terminate_on_success=terminate_on_success, camera=camera,
                         control_upsample=control_upsample)
    transforms = [InitTracker(), StepCounter()]
    transforms += frame_transforms(frame_stack, state=state, pixels=pixels, stride=control_upsample)
    transforms.append(PreviousActions())
    return TransformedEnv(base, Compose(*transforms))


def make_batched_env(task: str | TaskSpec, num_envs: int, *, parallel: bool = False, seed: int = 0,
                     seed_stride: int | None = None, **kwargs) -> SerialEnv | ParallelEnv:
    """``num_envs`` copies of :func:`make_env` in a ``SerialEnv`` (default) or ``ParallelEnv`` (:func:`batched_env`).

    Worker i starts at episode seed ``seed + i`` with stride ``seed_stride`` (default ``num_envs``), so episode
    seeds never repeat across workers. Several such envs (one per process of a multi-process TorchRL
    collector, ``E`` envs each) stay disjoint with ``seed=seed0 + w * E, seed_stride=W * E`` for worker
    ``w`` of ``W`` (see ``examples/collector_rollout.py --num-collectors``). Other keyword arguments go to
    :func:`make_env`.

    Examples:
        >>> env = make_batched_env("metaworld/reach-v3", 2, seed=10, max_steps=5)
        >>> td = env.reset()
        >>> td.batch_size, td["episode_seed"].flatten().tolist()
        (torch.Size([2]), [10, 11])
        >>> env.close()
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    stride = num_envs if seed_stride is None else int(seed_stride)
    if stride < num_envs:
        raise ValueError(f"seed_stride={stride} < num_envs={num_envs} would replay episode seeds across workers")
    fns = [functools.partial(make_env, task, seed=seed + i, seed_stride=stride, **kwargs) for i in range(num_envs)]
    return batched_env(fns, parallel=parallel)


def batched_env(env_fns: Sequence[Callable[[], EnvBase]], *, parallel: bool = False) -> SerialEnv | ParallelEnv:
    """A ``SerialEnv`` (in-process) or ``ParallelEnv`` (one process per env) over ``env_fns``, batch ``[len]``.

    The ``ParallelEnv`` is built with ``use_buffers=False``. With its shared buffers (TorchRL's default),
    ``ParallelEnv.step_and_maybe_reset`` returns a root tensordict holding only the env's own spec keys, so the
    chunk cache that ``MultiStepActorWrapper`` keeps in the tensordict (``"action_chunk"``, ``"counter"``) is
    dropped after the first step of ``env.rollout(..., break_when_any_done=False)`` and of every collector, and
    the wrapper fails with "Cannot initialize the wrapper with partial is_init signal". Without buffers it steps
    through ``EnvBase.step_and_maybe_reset``, which carries every root entry to the next step as ``SerialEnv``
    does (``docs/design.md`` §Env batching, with a TorchRL-only reproduction).

    Examples:
        >>> import functools
        >>> fns = [functools.partial(make_env, "metaworld/reach-v3", seed=s, max_steps=n) for s, n in [(0, 3), (1, 5)]]
        >>> env = batched_env(fns)
        >>> env.rollout(6, break_when_any_done=False)["step_count"][..., 0].tolist()  # each resets at its limit
        [[0, 1, 2, 0, 1, 2], [0, 1, 2, 3, 4, 0]]
        >>> env.close()
    """
    fns = list(env_fns)
    if not fns:
        raise ValueError("batched_env needs at least one env factory")
    if parallel:
        return ParallelEnv(len(fns), fns, use_buffers=False)
    return SerialEnv(len(fns), fns)

"""Task registry: the 12-task benchmark suite and a resolver for any MetaWorld / ManiSkill task id.

Task ids are namespaced strings, ``"metaworld/<name>-v3"`` or ``"maniskill/<EnvId>"``. The suite, its tiers
(4 easy / 5 medium / 3 hard), episode limits and expert success rates follow
``docs/protocol.md`` §Tasks (a proposal; the paper names no task list). Any other MetaWorld v3
task or ManiSkill env id still resolves through :func:`get_task`, with the simulator's defaults.

Seeds (``docs/protocol.md`` §Seeds): demos use episode seeds ``DEMO_SEED_BASE + k`` (k < ``EVAL_SEED_BASE``),
evaluation uses :func:`eval_seeds`, so the two sets are disjoint by construction. The rollouts *during* training
that pick ``best.pt`` use :func:`validation_seeds`, a third disjoint set, so a final evaluation of ``best.pt`` on
the evaluation seeds is not biased by the selection.

Examples:
    >>> spec = get_task("metaworld/drawer-open-v3")
    >>> spec.tier, spec.dt, spec.max_steps, spec.action_dim
    ('easy', 0.0125, 500, 4)
    >>> sum(s.tier == "hard" for s in SUITE.values()), len(SUITE)
    (3, 12)
    >>> get_task("maniskill/PlugCharger-v1").max_steps
    300
    >>> eval_seeds(3), validation_seeds(2)
    ([100000, 100001, 100002], [200000, 200001])
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Optional

__all__ = ["TaskSpec", "SUITE", "DEFAULT_CAMERA", "get_task", "task_slug", "eval_seeds", "validation_seeds",
           "demo_seeds", "DEMO_SEED_BASE", "HELDOUT_SEED_BASE",
           "EVAL_SEED_BASE", "VALIDATION_SEED_BASE",
           "metaworld_task_names", "maniskill_task_names", "MISSING_EXTRA", "mujoco_gl_defaults"]

#: first episode seed of expert demonstrations (demo k uses ``DEMO_SEED_BASE + k`` or a later seed on failure)
DEMO_SEED_BASE = 0
#: first episode seed of held-out demos (``--heldout-data``: the loss on demos a policy never trained on); far
#: above the training demos' attempts, below the evaluation seeds
HELDOUT_SEED_BASE = 50_000
#: first evaluation seed; demo seeds are always below it
EVAL_SEED_BASE = 100_000
#: first validation seed (in-training rollouts for checkpoint selection); evaluation seeds stay below it
VALIDATION_SEED_BASE = 200_000

METAWORLD_DT = 0.0125  # frame_skip 5 x 2.5 ms (80 Hz)
MANISKILL_DT = 0.05  # 20 Hz control
METAWORLD_MAX_STEPS = 500
#: the render camera of each simulator's pixel observations unless one is named (``make_env(camera=...)``)
DEFAULT_CAMERA = {"metaworld": "corner2", "maniskill": "base_camera"}

#: install hint per simulator
MISSING_EXTRA = {
    "metaworld": "MetaWorld is not installed: `pip install torchrl-frmd[metaworld]`",
    "maniskill": "ManiSkill is not installed: `pip install torchrl-frmd[maniskill]`",
}


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static description of one task.

    Attributes:
        task_id: namespaced id, ``"metaworld/drawer-open-v3"`` or ``"maniskill/PlugCharger-v1"``.
        simulator: ``"metaworld"`` or ``"maniskill"``.
        name: the simulator's own name (``"drawer-open-v3"``, ``"PlugCharger-v1"``).
        tier: ``"easy"|"medium"|"hard"`` for suite tasks, ``None`` otherwise.
        dt: control period in seconds.
        max_steps: episode limit used for demos and evaluation.
        control_mode: ManiSkill controller (``"pd_joint_pos"`` by default); ``None`` for MetaWorld.
        obs_dim, action_dim: state-observation and action sizes when known without building the env.
        expert: where the expert comes from (``"metaworld.policies:<Class>"`` or ``"mani_skill.mp:<EnvId>"``).
        expert_success: expert success rate measured in the protocol (seeds 0-19), if known.
    """

    task_id: str
    simulator: str
    name: str
    tier: Optional[str]
    dt: float
    max_steps: int
    control_mode: Optional[str] = None
    obs_dim: Optional[int] = None
    action_dim: Optional[int] = None
    expert: Optional[str] = None
    expert_success: Optional[float] = None

    def with_(self, **changes) -> "TaskSpec":
        """A copy with some fields replaced (e.g. another ``control_mode``)."""
        return dataclasses.replace(self, **changes)


def _mw(name: str, tier: Optional[str], success: Optional[float] = None) -> TaskSpec:
    return TaskSpec(f"metaworld/{name}", "metaworld", name, tier, METAWORLD_DT, METAWORLD_MAX_STEPS, None, 39, 4,
                    f"metaworld.policies.ENV_POLICY_MAP[{name!r}]", success)


def _ms(name: str, tier: Optional[str], limit: int, obs_dim: Optional[int], success: Optional[float] = None,
        control_mode: str = "pd_joint_pos") -> TaskSpec:
    action_dim = 8 if control_mode == "pd_joint_pos" else None
    return TaskSpec(f"maniskill/{name}", "maniskill", name, tier, MANISKILL_DT, limit, control_mode, obs_dim,
                    action_dim, f"mani_skill.examples.motionplanning.panda.run.MP_SOLUTIONS[{name!r}]", success)


#: the 12-task suite of ``docs/protocol.md`` §Tasks (tiers are configuration values, not constants)
SUITE: dict[str, TaskSpec] = {s.task_id: s for s in [
    _mw("dial-turn-v3", "easy", 1.0),
    _mw("drawer-open-v3", "easy", 1.0),
    _ms("PushCube-v1", "easy", 100, 35, 0.95),
    _ms("PullCube-v1", "easy", 100, 35, 1.0),
    _mw("basketball-v3", "medium", 1.0),
    _mw("hammer-v3", "medium", 1.0),
    _mw("bin-picking-v3", "medium", 1.0),
    _ms("PickCube-v1", "medium", 100, 42, 1.0),
    _ms("StackCube-v1", "medium", 200, 48, 1.0),
    _mw("pick-place-wall-v3", "hard", 1.0),
    _ms("PegInsertionSide-v1", "hard", 300, 43, 0.65),
    _ms("PlugCharger-v1", "hard", 300, 46, 0.60),
]}

# ManiSkill tasks outside the suite that have motion-planning experts (docs/protocol.md §Other tasks): longer
# limits than ManiSkill's defaults so the expert fits.
_MANISKILL_EXTRA_LIMITS = {"LiftPegUpright-v1": 250, "PullCubeTool-v1": 350, "StackPyramid-v1": 300,
                           "PlaceSphere-v1": 100}


def task_slug(task_id: str) -> str:
    """A task id as a directory name: ``"metaworld/drawer-open-v3"`` -> ``"metaworld_drawer-open-v3"``."""
    return task_id.replace("/", "_")


def eval_seeds(n: int) -> list[int]:
    """The first ``n`` evaluation episode seeds (``docs/protocol.md`` §Seeds: 100000, 100001, ...)."""
    if not 0 <= n <= VALIDATION_SEED_BASE - EVAL_SEED_BASE:
        raise ValueError(f"n must be in [0, {VALIDATION_SEED_BASE - EVAL_SEED_BASE}], got {n}")
    return list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + n))


def validation_seeds(n: int) -> list[int]:
    """The first ``n`` validation episode seeds (200000, 200001, ...): the in-training rollouts that select
    ``best.pt``; disjoint from the demo and the evaluation seeds."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return list(range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + n))


def demo_seeds(n: int, base: int = DEMO_SEED_BASE) -> list[int]:
    """Candidate demo episode seeds ``base .. base+n-1``; raises if they would reach the evaluation seeds."""
    if base < 0 or base + n > EVAL_SEED_BASE:
        raise ValueError(f"demo seeds [{base}, {base + n}) overlap the evaluation seeds (>= {EVAL_SEED_BASE})")
    return list(range(base, base + n))


def mujoco_gl_defaults() -> None:
    """Default MuJoCo to OSMesa (CPU rendering) when no display and no choice was made.

    Must run before ``mujoco`` is first imported; ``MUJOCO_GL=egl`` set by the user (GPU machines) wins.
    """
    import os

    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def metaworld_task_names() -> list[str]:
    """The 50 MetaWorld v3 task names (needs ``metaworld``)."""
    mujoco_gl_defaults()
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(MISSING_EXTRA["metaworld"]) from err
    return sorted(ALL_V3_ENVIRONMENTS)


def maniskill_task_names() -> list[str]:
    """All registered ManiSkill env ids (needs ``mani-skill``; importing it takes a few seconds)."""
    try:
        import mani_skill.envs  # noqa: F401  (registers the envs)
        from mani_skill.utils.registration import REGISTERED_ENVS
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(MISSING_EXTRA["maniskill"]) from err
    return sorted(REGISTERED_ENVS)


def _unknown(task_id: str, candidates: list[str]) -> ValueError:
    close = difflib.get_close_matches(task_id, candidates, n=5, cutoff=0.5)
    hint = f" Close matches: {', '.join(close)}." if close else ""
    return ValueError(f"unknown task {task_id!r}.{hint} Task ids look like 'metaworld/drawer-open-v3' or "
                      f"'maniskill/PlugCharger-v1' (suite: {', '.join(SUITE)}).")


def get_task(task_id: str, *, control_mode: Optional[str] = None) -> TaskSpec:
    """Resolve a task id to its :class:`TaskSpec`.

    Suite tasks come from :data:`SUITE`; any other MetaWorld v3 task or ManiSkill env id gets the
    simulator's defaults (tier ``None``). A bare name (``"reach-v3"``, ``"PushCube-v1"``) is accepted when it
    belongs to exactly one simulator.

    Args:
        task_id: ``"metaworld/<name>"`` or ``"maniskill/<EnvId>"``.
        control_mode: override the ManiSkill controller (ignored for MetaWorld).

    Raises:
        ValueError: unknown id (the message lists close matches).
        ImportError: the task's simulator is not installed (the message names the extra).

    Examples:
        >>> get_task("reach-v3").task_id
        'metaworld/reach-v3'
        >>> try:
        ...     get_task("metaworld/drawer-opn-v3")
        ... except ValueError as e:
        ...     print("drawer-open-v3" in str(e))
        True
    """
    if not isinstance(task_id, str):
        raise TypeError(f"task id must be a string, got {type(task_id).__name__}")
    if task_id in SUITE:
        spec = SUITE[task_id]
    elif "/" in task_id:
        sim, name = task_id.split("/", 1)
        sim = sim.lower()
        if sim == "metaworld":
            spec = _resolve_metaworld(task_id, name)
        elif sim == "maniskill":
            spec = _resolve_maniskill(task_id, name)
        else:
            raise _unknown(task_id, list(SUITE))
    else:
        return get_task(_bare(task_id), control_mode=control_mode)
    if control_mode is not None and spec.simulator == "maniskill" and control_mode != spec.control_mode:
        spec = spec.with_(control_mode=control_mode, action_dim=8 if control_mode == "pd_joint_pos" else None)
    return spec


def _bare(name: str) -> str:
    for sid in SUITE:
        if sid.split("/", 1)[1] == name:
            return sid
    try:
        mw = metaworld_task_names()
    except ImportError:
        mw = []
    if name in mw:
        return f"metaworld/{name}"
    if name.endswith("-v1") and name[:1].isupper():
        return f"maniskill/{name}"
    cands = [f"metaworld/{n}" for n in mw] + list(SUITE)
    raise _unknown(name, cands + [c.split("/", 1)[1] for c in cands])


def _resolve_metaworld(task_id: str, name: str) -> TaskSpec:
    names = metaworld_task_names()
    if name not in names:
        raise _unknown(task_id, [f"metaworld/{n}" for n in names])
    return _mw(name, None)


def _resolve_maniskill(task_id: str, name: str) -> TaskSpec:
    names = maniskill_task_names()
    if name not in names:
        raise _unknown(task_id, [f"maniskill/{n}" for n in names])
    from mani_skill.utils.registration import REGISTERED_ENVS

    default_limit = REGISTERED_ENVS[name].max_episode_steps or 100
    limit = _MANISKILL_EXTRA_LIMITS.get(name, default_limit)
    try:
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS
        has_expert = name in MP_SOLUTIONS
    except Exception:  # the planner (mplib) is optional for env use
        has_expert = False
    spec = _ms(name, None, limit, None)
    return spec if has_expert else spec.with_(expert=None)

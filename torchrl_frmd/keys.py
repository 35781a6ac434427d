"""Default TensorDict keys used across ``torchrl_frmd``, in one place.

TorchRL's standard names are used wherever they exist (``"observation"``, ``"pixels"``, ``"action"``,
``"done"``, ``"is_init"``...). FRMD-specific entries are nested under the short ``"mp"`` namespace.
See ``docs/design.md`` for shapes and which space (raw or normalised) each key lives in. The observation modes
(:data:`OBS_MODES`) say which of ``"observation"`` and ``"pixels"`` an env, a dataset or a policy carries.
"""

from torchrl_frmd.tasks import DEFAULT_CAMERA

OBSERVATION = "observation"
PIXELS = "pixels"
ACTION = "action"
ACTION_CHUNK = "action_chunk"
ACTION_IS_PAD = "action_is_pad"
IS_INIT = "is_init"
SUCCESS = "success"
EE_POS = "ee_pos"
EPISODE = "episode"

INIT_POS = ("mp", "init_pos")
INIT_VEL = ("mp", "init_vel")
PREV_ACTION = ("mp", "prev_action")
NUM_PREV = ("mp", "num_prev")
MP_PARAMS = ("mp", "params")

#: observation modes of an env / dataset / policy: what ``"observation"`` holds and whether ``"pixels"`` is read.
#: ``state`` is the simulator's privileged state (object poses, goals); ``proprio`` only the robot's own sensing
#: (MetaWorld: hand position and gripper opening; ManiSkill: joint positions and velocities), as a real robot
#: has (FRMD Sec. III-A: RGB images plus proprioception).
OBS_MODES = ("state", "pixels", "state+pixels", "proprio", "proprio+pixels")


def parse_obs_mode(mode: str | None) -> tuple[bool, bool]:
    """``(reads "observation", reads "pixels")`` of an observation mode (``None`` means ``"state"``).

    Examples:
        >>> parse_obs_mode("state+pixels"), parse_obs_mode("proprio+pixels"), parse_obs_mode("pixels")
        ((True, True), (True, True), (False, True))
    """
    mode = mode or "state"
    if mode not in OBS_MODES:
        raise ValueError(f"unknown observation mode {mode!r}; expected one of {OBS_MODES}")
    return mode != "pixels", "pixels" in mode


def is_proprio(mode: str | None) -> bool:
    """Whether ``"observation"`` holds proprioception only (``proprio`` modes), not the privileged state."""
    parse_obs_mode(mode)
    return (mode or "").startswith("proprio")


def image_shape_of(meta) -> tuple[int, int, int] | None:
    """``(3, h, w)`` of the images a dataset's (or a checkpoint's) metadata describes; ``None`` without pixels.

    Read from ``shapes["pixels"]`` (the recorded tensor shape), else ``image_size`` (square images).

    Examples:
        >>> image_shape_of({"obs_mode": "proprio+pixels", "image_size": 64}), image_shape_of({"obs_mode": "state"})
        ((3, 64, 64), None)
    """
    meta = meta or {}
    if not parse_obs_mode(meta.get("obs_mode"))[1]:
        return None
    shapes = meta.get("shapes") or {}
    if "pixels" in shapes:
        return tuple(int(s) for s in shapes["pixels"])[-3:]
    if meta.get("image_size") is not None:
        return (3, int(meta["image_size"]), int(meta["image_size"]))
    return None


def env_setup(meta) -> dict:
    """The :func:`torchrl_frmd.envs.make_env` arguments that give a policy the observations and the controller its
    training data had: ``obs`` (the mode); with pixels, ``image_size`` and ``camera`` (the recorded one; else the
    simulator's default, which every collection used before the camera was recorded); and the recorded
    ``control_mode`` (ManiSkill: the controller the actions command, which fixes their meaning and size).

    Examples:
        >>> env_setup({"obs_mode": "proprio+pixels", "image_size": 64, "camera": "corner2"})
        {'obs': 'proprio+pixels', 'image_size': 64, 'camera': 'corner2'}
        >>> env_setup({"obs_mode": "state", "control_mode": "pd_ee_pose"}), env_setup({})
        ({'obs': 'state', 'control_mode': 'pd_ee_pose'}, {'obs': 'state'})
    """
    meta = meta or {}
    out = {"obs": meta.get("obs_mode") or "state"}
    shape = image_shape_of(meta)
    if shape is not None:
        out["image_size"] = int(shape[-1])
        camera = meta.get("camera") or DEFAULT_CAMERA.get(meta.get("simulator"))  # older datasets: the default
        if camera is not None:
            out["camera"] = str(camera)
    if meta.get("control_mode") is not None:
        out["control_mode"] = str(meta["control_mode"])
    return out

"""Default TensorDict keys used across ``torchrl_frmd``, in one place.

TorchRL's standard names are used wherever they exist (``"observation"``, ``"pixels"``, ``"action"``,
``"done"``, ``"is_init"``...). FRMD-specific entries are nested under the short ``"mp"`` namespace.
See ``docs/design.md`` for shapes and which space (raw or normalised) each key lives in.
"""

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

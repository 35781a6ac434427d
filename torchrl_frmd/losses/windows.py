"""The demo-window keys the losses read (``docs/design.md``)."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict.utils import NestedKey

from torchrl_frmd import keys as K


@dataclass
class WindowKeys:
    """The demo-window keys both losses read (``docs/design.md``); each loss's ``_AcceptedKeys`` extends it."""

    observation: NestedKey = K.OBSERVATION
    pixels: NestedKey = K.PIXELS
    action_chunk: NestedKey = K.ACTION_CHUNK
    action_is_pad: NestedKey = K.ACTION_IS_PAD
    init_pos: NestedKey = K.INIT_POS
    init_vel: NestedKey = K.INIT_VEL

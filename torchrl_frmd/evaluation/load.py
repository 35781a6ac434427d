"""Loading a policy to evaluate it: the checkpoint's ``kind`` -> its policy class (:mod:`torchrl_frmd.restore`).

Nothing here knows how a policy was trained: the built-in policy classes are imported (which records their
kinds), a plugin's class is known once its module is imported, and the training stages are never imported.
"""

from __future__ import annotations

from torchrl_frmd.actor import FRMDActor
from torchrl_frmd.baselines.diffusion_policy import DiffusionPolicy
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.restore import policy_class
from torchrl_frmd.teacher import MPDTeacher

__all__ = ["load_policy", "BUILT_IN_POLICIES"]

#: the policy classes of the built-in methods (importing them records their checkpoint kinds)
BUILT_IN_POLICIES = (MPDTeacher, FRMDActor, DiffusionPolicy)


def load_policy(path: str, *, kind: str | None = None, num_steps: int | None = None, **overrides):
    """Build the policy stored in checkpoint ``path``; returns ``(policy, checkpoint payload)``.

    The checkpoint's ``kind`` picks the policy class (:func:`torchrl_frmd.restore.policy_class`), whose
    ``from_checkpoint_dict`` rebuilds it. ``kind`` checks the kind (clear error on mismatch); ``num_steps`` (and
    ``overrides``) replace the policy's sampling options (``None`` keeps the run's).
    """
    ckpt = load_checkpoint(path, kind)
    try:
        cls = policy_class(ckpt["kind"])
    except ValueError as e:
        raise ValueError(f"checkpoint {path} has unknown kind {ckpt['kind']!r}: {e}") from e
    return cls.from_checkpoint_dict(ckpt, num_steps=num_steps, **overrides), ckpt

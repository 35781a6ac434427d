"""``DatasetInfo``: what a stage needs to know about a demo dataset, read once and typed.

:class:`~torchrl_frmd.data.dataset.DemoDataset` builds one from its ``metadata.json`` and window settings
(``DemoDataset.info``); builders read its fields instead of looking keys up in the metadata dict, and
:meth:`DatasetInfo.check` is the one fit check of a dataset against a stage config.

Examples:
    >>> info = DatasetInfo.from_metadata({"task": "toy", "obs_dim": 5, "action_dim": 2, "dt": 0.1,
    ...                                   "obs_mode": "state", "frame_stack": 3, "horizon": 12})
    >>> info.use_state, info.use_pixels, info.image_shape
    (True, False, None)
    >>> from torchrl_frmd.presets import TeacherConfig
    >>> info.check(TeacherConfig.preset("micro"))  # fits: returns None
    >>> try:
    ...     info.check(TeacherConfig.preset("micro", horizon=8))
    ... except ValueError as e:
    ...     print(e)
    dataset horizon=12 but config horizon=8
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from torchrl_frmd.keys import env_setup, image_shape_of, parse_obs_mode

__all__ = ["DatasetInfo"]

@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """Typed facts of a demo dataset (fields are ``None`` when the dataset does not record them).

    Attributes:
        task: task id (``"metaworld/drawer-open-v3"``); ``None`` for datasets of no registered task.
        obs_dim: S, the state-observation size. action_dim: D.
        dt: control period (s).
        obs_mode: one of :data:`~torchrl_frmd.keys.OBS_MODES` (``"state"``, ``"proprio+pixels"``, ...).
        image_shape: ``(3, h, w)`` of the pixel observations (``None`` without pixels).
        camera: the camera the pixels come from (``None`` without pixels or when not recorded).
        control_mode: the controller the actions command (ManiSkill, e.g. ``"pd_joint_pos"``; ``None`` for
            MetaWorld).
        frame_stack: m, observation frames per window. horizon: H, the chunk length of the windows.
    """

    task: str | None = None
    obs_dim: int | None = None
    action_dim: int | None = None
    dt: float | None = None
    obs_mode: str = "state"
    image_shape: tuple[int, int, int] | None = None
    camera: str | None = None
    control_mode: str | None = None
    frame_stack: int | None = None
    horizon: int | None = None

    def __post_init__(self):
        parse_obs_mode(self.obs_mode)  # validates

    @property
    def use_state(self) -> bool:
        return parse_obs_mode(self.obs_mode)[0]

    @property
    def use_pixels(self) -> bool:
        return parse_obs_mode(self.obs_mode)[1]

    @classmethod
    def from_metadata(cls, meta: Mapping[str, Any] | None, *, normalizer=None, horizon: int | None = None,
                      frame_stack: int | None = None) -> "DatasetInfo":
        """Read ``metadata.json`` (plus the window settings and the normaliser's dims, when given).

        Raises:
            ValueError: the metadata and the normaliser disagree on the dims, or an unknown obs mode.
        """
        md = dict(meta or {})
        obs_dim = md.get("obs_dim") or getattr(normalizer, "obs_dim", None)
        action_dim = md.get("action_dim") or getattr(normalizer, "action_dim", None)
        if normalizer is not None and (normalizer.obs_dim, normalizer.action_dim) != (obs_dim, action_dim):
            raise ValueError(f"dataset metadata says obs_dim={obs_dim}, action_dim={action_dim} but its normalizer "
                             f"has {normalizer.obs_dim}, {normalizer.action_dim}")
        mode = md.get("obs_mode") or "state"
        image = image_shape_of(md)
        horizon = horizon if horizon is not None else md.get("horizon")
        frame_stack = frame_stack if frame_stack is not None else md.get("frame_stack")
        return cls(task=md.get("task"), obs_dim=None if obs_dim is None else int(obs_dim),
                   action_dim=None if action_dim is None else int(action_dim),
                   dt=None if md.get("dt") is None else float(md["dt"]), obs_mode=mode, image_shape=image,
                   camera=md.get("camera") if image is not None else None, control_mode=md.get("control_mode"),
                   frame_stack=None if frame_stack is None else int(frame_stack),
                   horizon=None if horizon is None else int(horizon))

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The :func:`torchrl_frmd.envs.make_env` arguments that reproduce these observations and this controller
        online (:func:`~torchrl_frmd.keys.env_setup`): ``obs``, with pixels ``image_size`` and ``camera`` (when
        recorded), and ``control_mode`` (when recorded). A policy trained here is evaluated in that env.

        Examples:
            >>> DatasetInfo(obs_mode="proprio+pixels", image_shape=(3, 64, 64), camera="corner2").env_kwargs
            {'obs': 'proprio+pixels', 'image_size': 64, 'camera': 'corner2'}
        """
        meta: dict[str, Any] = {"obs_mode": self.obs_mode, "camera": self.camera, "control_mode": self.control_mode}
        if self.image_shape is not None:
            meta["shapes"] = {"pixels": list(self.image_shape)}
        return env_setup(meta)

    @classmethod
    def of(cls, dataset: Any) -> "DatasetInfo":
        """The info of a dataset object: its ``info`` when it has one, else read from its ``metadata``."""
        info = getattr(dataset, "info", None)
        if isinstance(info, DatasetInfo):
            return info
        return cls.from_metadata(getattr(dataset, "metadata", None), normalizer=getattr(dataset, "normalizer", None),
                                 horizon=getattr(dataset, "horizon", None))

    def check(self, cfg: Any) -> None:
        """Raise ``ValueError`` when a stage config cannot train on this dataset (before anything is built).

        Checks that the dims and ``dt`` are known (the state size only when the mode reads state), that pixel
        data has an image shape, that image augmentation (``crop_pad``) is asked for only with pixels, and that the
        config's ``frame_stack`` / ``horizon`` (when it has them) equal the dataset windows'.
        """
        missing = [n for n, v in (("obs_dim", self.obs_dim if self.use_state else 0),
                                  ("action_dim", self.action_dim), ("dt", self.dt)) if v is None]
        if missing:
            raise ValueError(f"the dataset does not give {', '.join(missing)} (metadata.json or its normaliser)")
        if self.use_pixels and self.image_shape is None:
            raise ValueError("the dataset has pixels but its metadata gives neither shapes['pixels'] nor image_size")
        pad = getattr(cfg, "crop_pad", 0)
        if pad and not self.use_pixels:
            raise ValueError(f"crop_pad={pad} shifts images, but the dataset has none (obs_mode {self.obs_mode!r}); "
                             "collect with --obs proprio+pixels, or pass --crop-pad 0")
        if pad and self.image_shape is not None and 2 * pad >= min(self.image_shape[-2:]):
            raise ValueError(f"crop_pad={pad} is too large for {self.image_shape[-2]}x{self.image_shape[-1]} images")
        for name in ("frame_stack", "horizon"):
            have, want = getattr(self, name), getattr(cfg, name, None)
            if have is not None and want is not None and int(have) != int(want):
                raise ValueError(f"dataset {name}={have} but config {name}={want}")

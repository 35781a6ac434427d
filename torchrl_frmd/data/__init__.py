"""Expert demonstrations: collection (:mod:`.collect`) and the windowed replay buffer (:mod:`.dataset`).

Imports are lazy so ``import torchrl_frmd.data`` does not pull simulators in.
"""

from __future__ import annotations

__all__ = ["collect_demos", "DemoDataset", "load_demos"]


def __getattr__(name):
    if name == "collect_demos":
        from torchrl_frmd.data.collect import collect_demos

        return collect_demos
    if name in ("DemoDataset", "load_demos"):
        from torchrl_frmd.data import dataset

        return getattr(dataset, name)
    raise AttributeError(name)

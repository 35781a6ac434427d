"""torchrl_frmd: TorchRL-native Fast Robot Motion Diffusion (FRMD).

ProDMP action-chunk decoding, an MPD teacher (diffusion over ProDMP-decoded chunks) and its one-step
consistency-distilled student ``FRMDActor``, with MetaWorld/ManiSkill envs, demo datasets, one training
engine and an evaluation harness. Every submodule loads on first use, so ``import torchrl_frmd`` imports no torch
(the ``frmd`` entry point handles signals before its heavy imports, :mod:`torchrl_frmd.interrupt`).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> submodule that defines it (imported lazily; keeps the import graph acyclic and fast)
_LAZY = {
    "ProDMPDecoder": "torchrl_frmd.prodmp",
    "Normalizer": "torchrl_frmd.normalize",
    "MPDDenoiser": "torchrl_frmd.networks",
    "MPDTeacher": "torchrl_frmd.teacher",
    "FRMDActor": "torchrl_frmd.actor",
    "ConsistencyModel": "torchrl_frmd.networks",
    "PolicyInputs": "torchrl_frmd.modules",
    "ObservationEncoderModule": "torchrl_frmd.modules",
    "InitialLatent": "torchrl_frmd.modules",
    "ConsistencyHead": "torchrl_frmd.modules",
    "DenoisingSampler": "torchrl_frmd.modules",
    "ProDMPDecoderModule": "torchrl_frmd.modules",
    "ChunkOutput": "torchrl_frmd.modules",
    "MPDLoss": "torchrl_frmd.losses",
    "ConsistencyDistillationLoss": "torchrl_frmd.losses",
    "make_env": "torchrl_frmd.envs",
    "DemoDataset": "torchrl_frmd.data.dataset",
    "evaluate": "torchrl_frmd.evaluation",
    "run_stage": "torchrl_frmd.stages",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchrl_frmd' has no attribute {name!r}")

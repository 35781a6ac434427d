"""Test-session settings: one intra-op thread (tiny models run faster single-threaded, and results do not
depend on the thread count), no RL warnings, and headless MuJoCo rendering."""

import os

os.environ.setdefault("RL_WARNINGS", "0")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import torch  # noqa: E402

torch.set_num_threads(1)

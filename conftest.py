"""Test-session settings: one intra-op thread (tiny models run faster single-threaded, and results do not
depend on the thread count), no RL warnings, and headless MuJoCo rendering."""

import os

os.environ.setdefault("RL_WARNINGS", "0")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import torch  # noqa: E402

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------------
# shared fixtures: tiny demo datasets written by the project (no simulator)
# ---------------------------------------------------------------------------------------------------
import pathlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    """Every test starts on one intra-op thread, whatever an earlier test (or a run's ``num_threads``) set."""
    torch.set_num_threads(1)
    yield


def _toy_episodes(lengths=(20, 25), seed=0, obs_dim=5, action_dim=2, first_seed=0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"action": rng.uniform(-1, 1, (n, action_dim)).astype(np.float32),
             "observation": rng.normal(size=(n, obs_dim)).astype(np.float32),
             "next_observation": rng.normal(size=(n, obs_dim)).astype(np.float32),
             "ee_pos": np.zeros((n, 3), np.float32), "next_ee_pos": np.zeros((n, 3), np.float32),
             "next_success": np.ones((n, 1), bool), "next_terminated": np.zeros((n, 1), bool),
             "next_truncated": np.zeros((n, 1), bool), "seed": first_seed + s} for s, n in enumerate(lengths)]


def _toy_dataset(path, *, lengths=(20, 25), seed=0, obs_dim=5, action_dim=2, task="toy", overwrite=False,
                 first_seed=0, **metadata) -> pathlib.Path:
    from torchrl_frmd.data.store import episodes_to_tensordict, write_dataset

    episodes = episodes_to_tensordict(_toy_episodes(lengths, seed, obs_dim, action_dim, first_seed))
    return pathlib.Path(write_dataset(path, episodes, {"task": task, "dt": 0.1, "tier": None, **metadata},
                                      overwrite=overwrite))


@pytest.fixture(scope="session")
def toy_episodes():
    """``toy_episodes(lengths=(20, 25), seed=0, obs_dim=5, action_dim=2, first_seed=0)``: random episodes as
    ``collect`` records them (every step a success, none terminated; episode seeds first_seed, first_seed + 1...)."""
    return _toy_episodes


@pytest.fixture(scope="session")
def toy_dataset():
    """``toy_dataset(path, lengths=..., seed=..., obs_dim=5, action_dim=2, task="toy", overwrite=False,
    first_seed=0, **metadata)``: write :func:`toy_episodes` as a project dataset (dt 0.1 unless ``metadata``
    says otherwise) at ``path``; returns the path."""
    return _toy_dataset

"""Demo collection, on-disk format and DemoDataset windows (issue 3)."""

import json
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from torchrl_frmd import keys as K  # noqa: E402
from torchrl_frmd.data import collect as C, store as S  # noqa: E402
from torchrl_frmd.data.dataset import DatasetError, DemoDataset, ShardSampler, load_demos, window_indices  # noqa: E402
from torchrl_frmd.envs import make_env  # noqa: E402
from torchrl_frmd.normalize import init_conditions  # noqa: E402
from torchrl_frmd.tasks import EVAL_SEED_BASE, eval_seeds  # noqa: E402

torch.set_num_threads(1)
try:
    import mani_skill  # noqa: F401
    _has_maniskill = True
except ImportError:  # pragma: no cover
    _has_maniskill = False


@pytest.fixture(scope="module")
def mw_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw") / "reach"
    return C.collect_demos("metaworld/reach-v3", 2, out, progress=False, seed_base=5)


@pytest.fixture(scope="module")
def ms_dir(tmp_path_factory):
    if not _has_maniskill:
        pytest.skip("mani-skill not installed")
    out = tmp_path_factory.mktemp("ms") / "push"
    return C.collect_demos("maniskill/PushCube-v1", 2, out, progress=False, max_steps=90)


def _online_matches_windows(path, episode):
    """Replay a demo's actions in make_env at the demo's seed; compare every window with the online inputs."""
    ds = DemoDataset(path, batch_size=4, seed=0)
    meta, norm, w = ds.metadata, ds.normalizer, ds.windows()
    ep = ds.episode(episode)
    rows = (w["episode"] == episode).nonzero().squeeze(-1)
    env = make_env(meta["task"], seed=int(ep["episode_seed"][0]), max_steps=meta["max_steps"],
                   terminate_on_success=False)
    td = env.reset()
    for t in range(ep.shape[0]):
        r = int(rows[t])
        assert int(w["step"][r]) == t
        torch.testing.assert_close(norm.normalize_obs(td["observation"]), w[K.OBSERVATION][r], rtol=0, atol=0)
        prev_n = norm.normalize_action(td[K.PREV_ACTION])
        p, v = init_conditions(prev_n, td[K.NUM_PREV], meta["dt"])
        torch.testing.assert_close(p, w[K.INIT_POS][r], rtol=0, atol=1e-6)
        torch.testing.assert_close(v, w[K.INIT_VEL][r], rtol=0, atol=1e-4)
        td["action"] = ep["action"][t].clone()
        td = env.step(td)
        torch.testing.assert_close(td["next", "ee_pos"], ep["next", "ee_pos"][t], rtol=0, atol=0)
        td = step_mdp(td)
    assert bool(td["success"]) or bool(ep["next", "success"].any())
    env.close()
    return ep.shape[0]


def test_metaworld_windows_equal_online_env(mw_dir):
    assert _online_matches_windows(mw_dir, 1) > 10


@pytest.mark.skipif(not _has_maniskill, reason="mani-skill not installed")
def test_maniskill_windows_equal_online_env(ms_dir):
    assert _online_matches_windows(ms_dir, 0) > 10
    meta = json.loads((ms_dir / "metadata.json").read_text())
    assert meta["control_mode"] == "pd_joint_pos" and meta["action_dim"] == 8 and meta["dt"] == 0.05
    assert meta["shapes"]["env_state"][0] > 0  # env states recorded for exact replay


def test_windows_match_torchrl_transforms(mw_dir):
    """Precomputed windows equal TorchRL's offline CatFrames + ActionChunkTransform."""
    from torchrl.envs import ActionChunkTransform, CatFrames, UnsqueezeTransform

    ds = DemoDataset(mw_dir, batch_size=4, horizon=12)
    raw, w, norm = ds.raw, ds.windows(), ds.normalizer
    for e in range(ds.num_episodes):
        ep = ds.episode(e).to_tensordict()
        ep["observation"] = norm.normalize_obs(ep["observation"])
        ep["action"] = norm.normalize_action(ep["action"])
        td = ep.unsqueeze(0).refine_names(None, "time")
        td = UnsqueezeTransform(-2, in_keys=["observation"], out_keys=["obs_hist"])(td)
        td = CatFrames(N=3, dim=-2, in_keys=["obs_hist"], out_keys=["obs_hist"])(td)
        td = ActionChunkTransform(12, action_key="action", chunk_key="chunk", pad_key="pad")(td)
        td.names = None
        rows = (w["episode"] == e).nonzero().squeeze(-1)
        torch.testing.assert_close(td["obs_hist"][0], w[K.OBSERVATION][rows], rtol=0, atol=0)
        torch.testing.assert_close(td["chunk"][0], w[K.ACTION_CHUNK][rows], rtol=0, atol=0)
        assert torch.equal(td["pad"][0], w[K.ACTION_IS_PAD][rows])
    assert raw.shape[0] == len(ds)


def test_init_conditions_definition(mw_dir):
    ds = DemoDataset(mw_dir, batch_size=4)
    w, a_n, dt = ds.windows(), ds.normalizer.normalize_action(ds.raw["action"]), ds.dt
    steps = w["step"]
    starts = (steps == 0).nonzero().squeeze(-1)
    for s in starts.tolist():
        assert (w[K.INIT_POS][s] == 0).all() and (w[K.INIT_VEL][s] == 0).all()
        torch.testing.assert_close(w[K.INIT_POS][s + 1], a_n[s])
        assert (w[K.INIT_VEL][s + 1] == 0).all()
        for t in (2, 5):
            torch.testing.assert_close(w[K.INIT_POS][s + t], a_n[s + t - 1])
            torch.testing.assert_close(w[K.INIT_VEL][s + t], (a_n[s + t - 1] - a_n[s + t - 2]) / dt)
    # padding at the episode end repeats the last action and is masked
    last = ((steps[1:] == 0).nonzero().squeeze(-1)).tolist() + [len(ds) - 1]
    e0_end = last[0]
    assert w[K.ACTION_IS_PAD][e0_end].tolist() == [False] + [True] * 11
    assert torch.equal(w[K.ACTION_CHUNK][e0_end][-1], a_n[e0_end])


def test_window_indices_padding():
    o, a, pad, prev, n, t = window_indices(torch.tensor([0, 0, 1, 1, 1, 1]), 3, 3)
    assert o.tolist()[:3] == [[0, 0, 0], [0, 0, 1], [2, 2, 2]]
    assert a.tolist()[1] == [1, 1, 1] and pad.tolist()[1] == [False, True, True]
    assert a.tolist()[3] == [3, 4, 5] and prev.tolist()[5] == [3, 4] and n[:, 0].tolist() == [0, 1, 0, 1, 2, 2]


def test_sample_normalised_and_metadata(mw_dir):
    ds = DemoDataset(mw_dir, batch_size=64, seed=1)
    b = ds.sample()
    assert b["observation"].shape == (64, 3, 39) and b["action_chunk"].shape == (64, 12, 4)
    assert b["action_chunk"].abs().max() <= 1 + 1e-5  # min-max normalised
    m = ds.metadata
    assert m["task"] == "metaworld/reach-v3" and m["obs_dim"] == 39 and m["action_dim"] == 4
    assert m["frame_stack"] == 3 and m["horizon"] == 12 and m["dt"] == 0.0125 and m["obs_mode"] == "state"
    with pytest.raises(RuntimeError, match="doesn't allow writing|not allow"):
        ds.extend(b)


def test_seeds_recorded_and_disjoint(mw_dir):
    data, meta = load_demos(mw_dir)
    seeds = meta["seeds"]["demo"]
    assert seeds == [5, 6]  # seed_base=5, reach's expert always succeeds
    per_episode = [int(data["episode_seed"][data["episode"] == e][0]) for e in range(2)]
    assert per_episode == seeds
    assert max(seeds) < EVAL_SEED_BASE and not set(seeds) & set(eval_seeds(50))
    assert meta["seeds"]["eval_seed_base"] == EVAL_SEED_BASE
    assert "torchrl" in meta["versions"] and meta["format_version"] == S.FORMAT_VERSION


def test_shards_disjoint(mw_dir):
    seen = []
    for rank in range(2):
        ds = DemoDataset(mw_dir, batch_size=512, rank=rank, world_size=2, seed=0, verify=False)
        seen.append(set(ds.sample()["index"].tolist()))
    assert seen[0] and seen[1] and not seen[0] & seen[1]
    assert all(i % 2 == 0 for i in seen[0]) and all(i % 2 == 1 for i in seen[1])
    with pytest.raises(ValueError, match="rank"):
        ShardSampler(rank=2, world_size=2)


# ---------------------------------------------------------------------------------------------- bad input
def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_atomic_write_interrupted(tmp_path, monkeypatch):
    out = tmp_path / "ds"

    def boom(*a, **k):
        raise KeyboardInterrupt  # e.g. Ctrl-C while the checksum is computed

    monkeypatch.setattr(S, "content_checksum", boom)
    with pytest.raises(KeyboardInterrupt):
        C.collect_demos("metaworld/reach-v3", 1, out, progress=False)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # temp dir cleaned up


def test_partial_dir_never_loads(mw_dir, tmp_path):
    bad = _copy(mw_dir, tmp_path / "partial")
    (bad / "metadata.json").unlink()  # what a killed writer leaves at most (it writes metadata last)
    with pytest.raises(DatasetError, match="partial"):
        DemoDataset(bad)
    with pytest.raises(DatasetError, match="partial"):
        DemoDataset(_copy(mw_dir, tmp_path / "x.tmp-1234"))
    with pytest.raises(FileNotFoundError):
        DemoDataset(tmp_path / "nope")


def test_corrupt_checksum_names_file(mw_dir, tmp_path):
    bad = _copy(mw_dir, tmp_path / "corrupt")
    f = bad / "data" / "action.memmap"
    raw = bytearray(f.read_bytes())
    raw[5] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum mismatch.*action.memmap"):
        DemoDataset(bad)


def test_a_dataset_without_its_checksum_is_named_so_not_called_corrupt(mw_dir, tmp_path):
    bare = _copy(mw_dir, tmp_path / "bare")
    meta = json.loads((bare / "metadata.json").read_text())
    del meta["checksum"]
    (bare / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"metadata.json has no content checksum.*verify=False"):
        DemoDataset(bare)
    assert len(DemoDataset(bare, verify=False)) > 0  # the escape hatch the message names


def test_wrong_format_version(mw_dir, tmp_path):
    bad = _copy(mw_dir, tmp_path / "old")
    meta = json.loads((bad / "metadata.json").read_text())
    meta["format_version"] = 0
    (bad / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="metadata.json: format_version 0"):
        DemoDataset(bad)
    (bad / "metadata.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        DemoDataset(bad)


def test_nan_dataset_names_file(mw_dir, tmp_path):
    bad = _copy(mw_dir, tmp_path / "nan")
    f = bad / "data" / "observation.memmap"
    arr = np.fromfile(f, dtype=np.float32)
    arr[3] = np.nan
    arr.tofile(f)
    meta = json.loads((bad / "metadata.json").read_text())  # a NaN that came with a *valid* checksum
    meta["checksum"]["data"] = S.content_checksum(bad / "data")
    (bad / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="observation.memmap: contains NaN"):
        DemoDataset(bad)


def test_existing_out_dir_not_overwritten(mw_dir, tmp_path):
    before = (mw_dir / "metadata.json").read_bytes()
    with pytest.raises(FileExistsError, match="--overwrite"):
        C.collect_demos("metaworld/reach-v3", 1, mw_dir, progress=False)
    assert (mw_dir / "metadata.json").read_bytes() == before
    assert C.cli(["--task", "metaworld/reach-v3", "--num-demos", "1", "--out", str(mw_dir), "--no-progress"]) == 2
    # --overwrite replaces it atomically
    other = _copy(mw_dir, tmp_path / "ow")
    assert C.cli(["--task", "metaworld/reach-v3", "--num-demos", "1", "--out", str(other), "--no-progress",
                  "--overwrite", "--seed-base", "40"]) == 0
    assert load_demos(other)[1]["seeds"]["demo"] == [40]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ow"]


def test_unknown_task_cli(tmp_path, capsys):
    assert C.cli(["--task", "metaworld/drawer-opn-v3", "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "drawer-open-v3" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_shortfall_keeps_what_it_got(tmp_path, monkeypatch):
    real = C.run_expert_episode

    def flaky(task, seed, **kw):  # an expert that fails on odd seeds
        return None if seed % 2 else real(task, seed, **kw)

    monkeypatch.setattr(C, "run_expert_episode", flaky)
    out = tmp_path / "short"
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        C.collect_demos("metaworld/reach-v3", 3, out, progress=False, max_attempts=4)
    assert any(issubclass(r.category, C.CollectionShortfall) for r in rec)
    with pytest.raises(DatasetError, match=r"a collection that fell short: 2 of the 3 demos requested in 4 expert "
                                           r"attempts .* --max-attempts M .*allow_partial=True"):
        load_demos(out)  # kept, but never trained on without a word
    meta = load_demos(out, allow_partial=True)[1]
    assert meta["complete"] is False and meta["seeds"]["demo"] == [0, 2] and meta["seeds"]["failed"] == [1, 3]
    assert meta["num_episodes"] == 2 and meta["seeds"]["attempts"] == 4
    monkeypatch.setattr(C, "run_expert_episode", lambda *a, **k: None)
    with pytest.raises(RuntimeError, match="0 of 2 attempts"):
        C.collect_demos("metaworld/reach-v3", 1, tmp_path / "none", progress=False, max_attempts=2)
    assert not (tmp_path / "none").exists()


def test_fit_report_cli(mw_dir, capsys):
    from torchrl_frmd.data.dataset import cli_fit_report

    assert cli_fit_report(["--data", str(mw_dir), "--num-basis", "4", "12"]) == 0
    out = capsys.readouterr().out
    assert "num_basis" in out and len(out.strip().splitlines()) == 4


@pytest.mark.parametrize("flags, message", [(["--max-windows", "0"], "--max-windows must be >= 1, got 0"),
                                            (["--max-windows", "-1"], "--max-windows must be >= 1, got -1"),
                                            (["--num-basis", "4", "0"], "--num-basis must be >= 1, got 0"),
                                            (["--horizon", "0"], "--horizon must be >= 1, got 0")])
def test_fit_report_cli_refuses_bad_sizes_by_flag(toy_dataset, tmp_path, capsys, flags, message):
    from torchrl_frmd.data.dataset import cli_fit_report

    with pytest.raises(SystemExit) as exit_:
        cli_fit_report(["--data", str(toy_dataset(tmp_path / "ds"))] + flags)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and "Traceback" not in err


def test_fit_report_refuses_what_has_no_window(toy_dataset, tmp_path, capsys):
    from torchrl_frmd.data.dataset import cli_fit_report, fit_report

    data = toy_dataset(tmp_path / "ds", lengths=(20, 25))
    with pytest.raises(ValueError, match="max_windows -1"):  # would silently have dropped a window
        fit_report(data, [4], max_windows=-1)
    assert cli_fit_report(["--data", str(data), "--horizon", "30"]) == 2  # longer than every episode
    assert "no chunk of horizon 30 fits inside an episode" in capsys.readouterr().err
    assert cli_fit_report(["--data", str(data), "--horizon", "20", "--num-basis", "4"]) == 0  # exactly one fits
    assert "ProDMP fit of 7 normalised action chunks (H=20)" in capsys.readouterr().out


def test_a_horizon_longer_than_every_episode_is_named(toy_dataset, tmp_path):
    """Every chunk would end in padding (legal, the last action repeated): the dataset warns, naming the longest
    episode; a horizon that one episode holds is quiet."""
    data = toy_dataset(tmp_path / "ds", lengths=(20, 25))
    with pytest.warns(UserWarning, match="no chunk of horizon 26 fits inside an episode \\(the longest has 25 steps"):
        DemoDataset(data, batch_size=4, horizon=26)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert DemoDataset(data, batch_size=4, horizon=25).horizon == 25


def test_a_partial_dataset_is_refused_unless_allowed(toy_dataset, tmp_path):
    """An interrupted or short collection (what ``frmd collect`` keeps) is refused by load_demos, DemoDataset and
    from_tensordict, naming the path, the demos it has of those requested and the way out; allow_partial uses it."""
    kept = {"num_episodes": 2, "num_requested": 100, "task": "toy"}
    cases = {"interrupted": dict(interrupted=True, complete=False), "short": dict(interrupted=False, complete=False)}
    for name, flags in cases.items():
        data = toy_dataset(tmp_path / name, **kept, **flags)
        for load in (load_demos, lambda p, **kw: DemoDataset(p, batch_size=4, **kw)):
            with pytest.raises(DatasetError) as err:
                load(data)
            msg = str(err.value)
            assert f"{data} is a partial dataset" in msg and "2 of the 100 demos requested" in msg
            assert "frmd collect --task toy --num-demos 100" in msg and "--out NEW_DIR" in msg
            assert "allow_partial=True" in msg and "use these 2 demos knowingly" in msg
            assert ("--max-attempts" in msg) is (name == "short")  # the same seeds would fall short again
        assert load_demos(data, allow_partial=True)[0].shape[0] == 45
        assert len(DemoDataset(data, batch_size=4, allow_partial=True)) == 45
    done = toy_dataset(tmp_path / "done", **kept, interrupted=False, complete=True)
    assert load_demos(done)[1]["complete"] is True
    assert load_demos(toy_dataset(tmp_path / "plain"))[1].get("complete") is None  # no such entry: not partial
    steps = load_demos(done)[0]
    with pytest.raises(DatasetError, match="a collection that fell short"):  # before anything is written
        DemoDataset.from_tensordict(steps, task="mydata/toy", dt=0.1, complete=False, out=tmp_path / "made")
    assert not (tmp_path / "made").exists()
    made = DemoDataset.from_tensordict(steps, task="mydata/toy", dt=0.1, complete=False, out=tmp_path / "made",
                                       allow_partial=True)
    assert made.metadata["complete"] is False


def test_pixel_windows_equal_online_env(tmp_path):
    path = C.collect_demos("metaworld/reach-v3", 1, tmp_path / "px", obs="pixels", image_size=32, progress=False)
    ds = DemoDataset(path, batch_size=16, seed=0)
    assert ds.use_pixels and ds.metadata["recorded_obs"] == "state+pixels"
    b = ds.sample()
    assert b["pixels"].shape == (16, 3, 3, 32, 32) and b["pixels"].dtype == torch.uint8
    w, ep = ds.windows(), ds.episode(0)
    env = make_env("metaworld/reach-v3", obs="state+pixels", image_size=32, seed=int(ep["episode_seed"][0]),
                   terminate_on_success=False)
    td = env.reset()
    for t in range(6):
        assert torch.equal(td["pixels"], ds.raw["pixels"][w["pixels_index"][t]])
        td["action"] = ep["action"][t].clone()
        td = step_mdp(env.step(td))
    env.close()

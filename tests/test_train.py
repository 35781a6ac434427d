"""Tests of the training engine, checkpoints and presets (tiny toy models, synthetic in-memory data)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import warnings

import numpy as np

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_frmd import checkpoint as ckpt_mod
from torchrl_frmd.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from torchrl_frmd.presets import (DPConfig, DistillConfig, TeacherConfig, TrainConfig, add_config_args,
                                  config_from_args, resume_mismatches)
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.engine import Engine, NonFiniteLossError, ResumeError, make_ema
from torchrl_frmd.stages.teacher import build as build_teacher
from torchrl_frmd.suite import SUITE_PRESETS

os.environ.setdefault("RL_WARNINGS", "0")
W_TRUE = torch.tensor([[1.0, -2.0, 0.5, 0.0]])


class ToyNet(nn.Module):
    """Linear regressor with dropout (so resume must restore the dropout RNG too)."""

    def __init__(self, dropout: float = 0.2):
        super().__init__()
        self.lin = nn.Linear(4, 8)
        self.out = nn.Linear(8, 1)
        self.drop = nn.Dropout(dropout)
        self.config = {"dropout": dropout}

    def forward(self, x):
        return self.out(self.drop(torch.tanh(self.lin(x))))


class ToyLoss(LossModule):
    """MSE regression plus input noise from the global RNG; optional NaN at a given call."""

    actor_network: nn.Module
    actor_network_params: object
    target_actor_network_params: object

    def __init__(self, net, *, target: bool = False, nan_at: int | None = None):
        super().__init__()
        self.convert_to_functional(net, "actor_network", create_target_params=target)
        self.calls, self.nan_at = 0, nan_at

    def forward(self, tensordict):
        self.calls += 1
        x = tensordict["x"] + 0.01 * torch.randn_like(tensordict["x"])  # global-RNG noise, like MPDLoss
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = self.actor_network(x)
        loss = ((pred - tensordict["y"]) ** 2).mean()
        if self.nan_at is not None and self.calls == self.nan_at:
            loss = loss * float("nan")
        return TensorDict(loss_mse=loss, pred_mean=pred.detach().mean())


class ToyData:
    """Sampler with its own generator (checkpointed by the engine, like DemoDataset's)."""

    def __init__(self, batch_size: int = 32, seed: int = 1):
        self.generator = torch.Generator().manual_seed(seed)
        self.batch_size = batch_size

    def sample(self):
        x = torch.randn(self.batch_size, 4, generator=self.generator)
        return TensorDict(x=x, y=x @ W_TRUE.T, batch_size=[self.batch_size])


def _cfg(**kw):
    base = dict(steps=12, batch_size=32, lr=1e-2, warmup_steps=3, ema_decay=0.9, ema_power=0.75,
                eval_every=0, eval_episodes=0, ckpt_every=4, log_every=2, logger="none", progress=False)
    base.update(kw)
    return TrainConfig(**base)


def _engine(tmp, cfg=None, *, seed=0, target=False, nan_at=None, evaluate=None, callbacks=(), logger=None):
    torch.manual_seed(seed)
    net = ToyNet()
    loss = ToyLoss(net, target=target, nan_at=nan_at)
    updater = SoftUpdate(loss, eps=0.9) if target else None
    kw = {} if logger is None else {"logger": logger}
    return Engine(loss, ToyData(), cfg or _cfg(), model=net, run_dir=tmp, kind="toy", target_updater=updater,
                  evaluate=evaluate, callbacks=callbacks, **kw)


# ---------------------------------------------------------------------------------------------------
def test_loss_falls_through_engine(tmp_path):
    cfg = _cfg(steps=150, lr=3e-2, warmup_steps=10, ckpt_every=0)
    engine = _engine(tmp_path, cfg)
    res = engine.run()
    assert res.step == 150
    first, last = np.mean(res.losses[:10]), np.mean(res.losses[-10:])
    assert last < 0.1 * first, (first, last)
    # the final step always writes a checkpoint, even with ckpt_every=0
    assert load_checkpoint(tmp_path, "toy", which="last")["step"] == 150


def test_a_warmup_as_long_as_the_run_is_named_once_at_the_config():
    with pytest.warns(UserWarning, match="warmup_steps 500 >= steps 300: the learning rate rises"):
        TrainConfig(steps=300, warmup_steps=500)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warm-up shorter than the run says nothing
        TrainConfig(steps=3000, warmup_steps=500)


def test_lr_schedule_warmup_then_cosine(tmp_path):
    lrs = []
    cfg = _cfg(steps=10, warmup_steps=4, lr=1.0, ckpt_every=0)
    engine = _engine(tmp_path, cfg, callbacks=[lambda e, s, td: lrs.append(e.optimizer.param_groups[0]["lr"])])
    engine.run()
    # lrs[k] is the lr for step k+2 (after the scheduler stepped past step k+1)
    assert lrs[:3] == pytest.approx([0.5, 0.75, 1.0])
    assert lrs[3] == pytest.approx(1.0) and lrs[-1] == pytest.approx(0.0, abs=1e-12)
    assert all(a >= b for a, b in zip(lrs[3:], lrs[4:]))  # monotone cosine decay


def test_soft_update_steps_once_per_optimizer_step(tmp_path):
    calls = {"updater": 0, "opt": 0}
    mu = 0.9
    engine = _engine(tmp_path, _cfg(steps=7, ckpt_every=0), target=True)
    updater = engine.target_updater
    orig_step = updater.step

    def counted_step():
        calls["updater"] += 1
        assert calls["updater"] == calls["opt"], "target update must follow an optimizer step"
        return orig_step()

    updater.step = counted_step
    engine.optimizer.register_step_post_hook(lambda *a: calls.__setitem__("opt", calls["opt"] + 1))
    # expected target: theta-_0 = theta_0, theta-_k = mu theta-_{k-1} + (1 - mu) theta_k
    expected = [p.detach().clone() for p in engine.model.parameters()]
    onlines = []
    engine.callbacks.append(lambda e, s, td: onlines.append([p.detach().clone() for p in e.model.parameters()]))
    engine.run()
    assert calls == {"updater": 7, "opt": 7}
    for online in onlines:
        expected = [mu * t + (1 - mu) * o for t, o in zip(expected, online)]
    targets = list(engine.loss_module.target_actor_network_params.flatten_keys().values())
    onl = list(engine.loss_module.actor_network_params.flatten_keys().values())
    by_shape = {tuple(t.shape): t for t in targets}
    for e, o in zip(expected, onl):
        assert torch.allclose(by_shape[tuple(o.shape)], e, atol=1e-6)
    assert engine.loss_module.calls == 7  # the loss forward ran once per step and never stepped the target


def test_ema_warmup_formula():
    lin = nn.Linear(1, 1, bias=False)
    ema = make_ema(lin, decay=0.99, power=0.75)
    values, expected = [3.0, -1.0, 2.0, 5.0], None
    with torch.no_grad():
        for k, v in enumerate(values):
            lin.weight.fill_(v)
            ema.update_parameters(lin)
            if k == 0:
                expected = v  # first update copies
            else:
                d = min(0.99, 1 - (1 + k) ** -0.75)
                expected = d * expected + (1 - d) * v
    assert float(ema.module.weight) == pytest.approx(expected, rel=1e-6)
    assert make_ema(lin, 0.0) is None


class _Kill(Exception):
    pass


def test_resume_after_kill_is_bit_identical(tmp_path):
    def fake_eval(model, step):  # consumes RNG: the engine must isolate it
        torch.randn(100), np.random.rand(3)
        return {"success_rate": step / 100}

    cfg = _cfg(steps=12, ckpt_every=4, eval_every=3, eval_episodes=1)
    ref = _engine(tmp_path / "ref", cfg, target=True, evaluate=fake_eval)
    ref_res = ref.run()

    def kill(engine, step, td):
        if step == 10:
            raise _Kill

    run = _engine(tmp_path / "run", cfg, target=True, evaluate=fake_eval, callbacks=[kill])
    with pytest.raises(_Kill):
        run.run()
    assert load_checkpoint(tmp_path / "run", "toy", which="last")["step"] == 8
    # a new process: different init seed, so only the checkpoint can make it match; another evaluation
    # cadence (allowed on resume) must not change the training randomness either
    resumed = _engine(tmp_path / "run", dataclasses.replace(cfg, eval_every=1), seed=123, target=True,
                      evaluate=fake_eval)
    res = resumed.run(resume=True)
    assert res.step == 12
    assert res.losses == ref_res.losses[8:]  # bit-identical floats for steps 9..12
    for a, b in zip(ref.model.state_dict().values(), resumed.model.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(ref.eval_model.state_dict().values(), resumed.eval_model.state_dict().values()):
        assert torch.equal(a, b)
    assert torch.equal(ref.loss_module.target_actor_network_params["lin", "weight"],
                       resumed.loss_module.target_actor_network_params["lin", "weight"])


def test_resume_truncates_csv_rows_written_after_the_checkpoint(tmp_path):
    cfg = _cfg(steps=8, ckpt_every=4, log_every=1, logger="csv")

    def kill(engine, step, td):
        if step == 6:
            raise _Kill

    with pytest.raises(_Kill):
        _engine(tmp_path, cfg, callbacks=[kill]).run()
    _engine(tmp_path, cfg).run(resume=True)
    rows = (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 9))


def test_a_fresh_run_after_one_that_died_before_its_first_checkpoint_starts_new_logs(tmp_path):
    cfg = _cfg(steps=8, ckpt_every=4, log_every=1, logger="csv")

    def kill(engine, step, td):
        if step == 3:
            raise _Kill

    with pytest.raises(_Kill):  # no checkpoint yet: the same command may start again, fresh
        _engine(tmp_path, cfg, callbacks=[kill]).run()
    _engine(tmp_path, cfg).run()
    rows = (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 9))  # not 1, 2, 3, 1, 2, ...


def test_resume_with_another_evaluation_protocol_chooses_best_among_the_new_evaluations(tmp_path, capsys):
    rates = iter([1.0, 0.3, 0.5])  # a lucky early evaluation, then two under the new protocol

    def fake_eval(model, step):
        return {"success_rate": next(rates)}

    cfg = _cfg(steps=12, ckpt_every=4, eval_every=4, eval_episodes=2)
    with pytest.raises(_Kill):
        _engine(tmp_path, cfg, evaluate=fake_eval, callbacks=[lambda e, step, td: step == 6 and _raise()]).run()
    assert load_checkpoint(tmp_path, "toy", which="best")["best"] == {"step": 4, "success_rate": 1.0}
    capsys.readouterr()
    _engine(tmp_path, dataclasses.replace(cfg, eval_episodes=40), evaluate=fake_eval).run(resume=True)
    assert "eval_episodes 2 -> 40" in capsys.readouterr().err
    best = load_checkpoint(tmp_path, "toy", which="best")
    assert best["step"] == 12 and best["best"] == {"step": 12, "success_rate": 0.5}
    # the same protocol keeps the best so far (a resumed run selects as an uninterrupted one)
    rates = iter([1.0, 0.3, 0.5])
    other = tmp_path / "same"
    with pytest.raises(_Kill):
        _engine(other, cfg, evaluate=fake_eval, callbacks=[lambda e, step, td: step == 6 and _raise()]).run()
    _engine(other, cfg, evaluate=fake_eval).run(resume=True)
    assert load_checkpoint(other, "toy", which="best")["best"] == {"step": 4, "success_rate": 1.0}


def _raise():
    raise _Kill


def test_atomic_checkpoint_survives_crash_mid_write(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"kind": "toy", "step": 1, "w": torch.arange(1000.0)})

    def torn_save(obj, f, *a, **k):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_mod.torch, "save", torn_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"kind": "toy", "step": 2, "w": torch.zeros(1000)})
    monkeypatch.undo()
    ck = load_checkpoint(path, "toy")
    assert ck["step"] == 1 and torch.equal(ck["w"], torch.arange(1000.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # no temp file left behind


def test_corrupt_truncated_and_wrong_checkpoints_raise(tmp_path):
    good = save_checkpoint(tmp_path / "a.pt", {"kind": "teacher", "step": 1, "w": torch.ones(4096)})
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.pt").write_bytes(os.urandom(256))
    (tmp_path / "empty.pt").write_bytes(b"")
    for name in ("trunc.pt", "garbage.pt", "empty.pt"):
        with pytest.raises(CheckpointError, match="truncated or corrupt"):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="expected a 'frmd'"):
        load_checkpoint(good, expected_kind="frmd")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"kind": "teacher", "format_version": FORMAT_VERSION + 1}, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="format_version"):
        load_checkpoint(tmp_path / "future.pt")
    torch.save({"weights": torch.ones(1)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a torchrl_frmd checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="kind"):
        save_checkpoint(tmp_path / "x.pt", {"step": 1})


def test_resume_from_corrupt_checkpoint_is_an_error_not_a_fresh_start(tmp_path):
    _engine(tmp_path, _cfg(steps=4)).run()
    last = tmp_path / "checkpoints" / "last.pt"
    data = last.read_bytes()
    last.unlink()  # last.pt is a hard link of step_4: rewrite it, do not truncate both
    last.write_bytes(data[:100])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        _engine(tmp_path, _cfg(steps=8)).run(resume=True)


def test_incompatible_resume_and_accidental_overwrite_raise(tmp_path):
    _engine(tmp_path, _cfg(steps=4)).run()
    with pytest.raises(ResumeError, match="lr: 0.01 -> 0.02"):
        _engine(tmp_path, _cfg(steps=4, lr=2e-2)).run(resume=True)
    with pytest.raises(ResumeError, match="already holds checkpoints"):
        _engine(tmp_path, _cfg(steps=4)).run()
    with pytest.raises(ResumeError, match="does not exist"):
        _engine(tmp_path / "fresh", _cfg(steps=4)).run(resume=True)
    # fields marked resume_ok (evaluation/logging cadence) may change
    res = _engine(tmp_path, _cfg(steps=4, log_every=3, ckpt_every=2)).run(resume=True)
    assert res.step == 4 and res.losses == []
    # a checkpoint of another kind
    other = _engine(tmp_path, _cfg(steps=4))
    other.kind = "teacher"
    with pytest.raises(CheckpointError, match="holds a 'toy'"):
        other.run(resume=True)


def test_resume_mismatches_ignores_resume_ok_fields():
    a, b = TeacherConfig(), TeacherConfig(eval_every=7, progress=False, n_layers=3)
    assert resume_mismatches(dataclasses.asdict(a), b) == {"n_layers": (6, 3)}


def test_nonfinite_loss_stops_with_step_and_keeps_last_good_checkpoint(tmp_path):
    engine = _engine(tmp_path, _cfg(steps=12, ckpt_every=5), nan_at=7)
    with pytest.raises(NonFiniteLossError) as err:
        engine.run()
    assert err.value.step == 7 and "step 7" in str(err.value)
    dump = torch.load(err.value.batch_path, weights_only=True)
    assert dump["step"] == 7 and dump["batch"]["x"].shape == (32, 4)
    assert torch.isnan(dump["loss"]["loss_mse"])
    ck = load_checkpoint(tmp_path, "toy", which="last")
    assert ck["step"] == 5
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*")) == ["step_0000005.pt"]


def test_best_checkpoint_kept_by_rollout_success(tmp_path):
    rates = iter([0.2, 0.8, 0.5, 0.8, 0.3])
    seen = {}

    def fake_eval(model, step):
        assert not model.training  # the EMA copy, in eval mode
        seen[step] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"success_rate": next(rates), "mean_return": 1.0}

    cfg = _cfg(steps=10, eval_every=2, eval_episodes=3, ckpt_every=5, logger="csv")
    res = _engine(tmp_path, cfg, evaluate=fake_eval).run()
    # evaluations at 2, 4, 6, 8, 10; the tie 0.8 at step 8 goes to the later step
    assert (res.best_step, res.best_success_rate) == (8, 0.8)
    best = load_checkpoint(tmp_path, "toy", which="best")
    assert best["step"] == 8 and best["best"] == {"step": 8, "success_rate": 0.8}
    for k, v in seen[8].items():
        assert torch.equal(best["ema"][k], v)  # best.pt holds the evaluated (EMA) weights
    assert load_checkpoint(tmp_path, "toy", which="last")["step"] == 10
    rows = (tmp_path / "logs" / "scalars" / "eval" / "success_rate.csv").read_text().split()
    assert [float(r.split(",")[1]) for r in rows] == [0.2, 0.8, 0.5, 0.8, 0.3]
    assert (tmp_path / "logs" / "scalars" / "train" / "loss.csv").exists()


@pytest.mark.skipif(__import__("importlib").util.find_spec("tensorboard") is not None, reason="tensorboard installed")
def test_tensorboard_without_the_package_names_the_fix(tmp_path):
    with pytest.raises(ImportError, match="--logger csv"):
        _engine(tmp_path, _cfg(steps=2, logger="tensorboard")).run()


def test_eval_model_is_ema_and_differs_from_raw(tmp_path):
    engine = _engine(tmp_path, _cfg(steps=20, ckpt_every=0))
    engine.run()
    raw, ema = engine.model.lin.weight, engine.eval_model.lin.weight
    assert not torch.equal(raw, ema)
    assert ema.requires_grad is False


# ---------------------------------------------------------------------------------------------------
# presets and CLI wiring
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls,kw,field", [
    (TrainConfig, {"lr": 0.0}, "lr"),
    (TrainConfig, {"steps": 0}, "steps"),
    (TrainConfig, {"ema_decay": 1.0}, "ema_decay"),
    (TrainConfig, {"logger": "mlflow"}, "logger"),
    (TrainConfig, {"betas": (0.9, 1.5)}, "betas"),
    (TeacherConfig, {"d_model": 130, "n_heads": 4}, "n_heads"),
    (TeacherConfig, {"dropout_attn": 1.0}, "dropout_attn"),
    (TeacherConfig, {"eval_sampler": "rk4"}, "eval_sampler"),
    (TeacherConfig, {"init_token": False}, "init_token"),  # a relative goal needs y0 (Trap 5)
    (DistillConfig, {"num_scales": 10, "skip": 10}, "skip"),
    (DistillConfig, {"target_ema": 1.0}, "target_ema"),
])
def test_presets_validate(cls, kw, field):
    with pytest.raises(ValueError, match=field):
        cls(**kw)


def test_presets_cover_every_stage_and_have_help():
    for cls in (TeacherConfig, DistillConfig, DPConfig):
        assert set(cls.PRESETS) == {"micro", "cpu-small", "cpu-long", "cpu-pixels", "paper"}
        for name in cls.PRESETS:
            assert isinstance(cls.preset(name), cls)
        assert all(f.metadata.get("help") for f in dataclasses.fields(cls))
    paper = TeacherConfig.preset("paper")
    assert (paper.n_layers, paper.n_heads, paper.d_model, paper.dropout_attn) == (6, 4, 256, 0.3)
    assert (paper.batch_size, paper.lr, paper.weight_decay, paper.steps, paper.warmup_steps) == \
        (128, 1e-4, 1e-6, 30_000, 500)
    assert DistillConfig.preset("paper").target_ema == 0.95 and paper.ema_decay == 0.999
    small = TeacherConfig.preset("cpu-small")
    assert (small.n_layers, small.d_model, small.n_heads, small.batch_size) == (4, 128, 4, 128)
    # docs/teacher.md: the cpu-small teacher is the full-attention encoder without dropout; the paper keeps MPD's
    assert (small.backbone, small.dropout_attn) == ("encoder", 0.0)
    assert (paper.backbone, TeacherConfig.preset("micro").backbone) == ("transformer", "transformer")
    # §Copying the previous action: the CPU teachers do not see it; cpu-pixels and the paper keep MPD's convention
    sees = {name: (TeacherConfig.preset(name).relative_goal, TeacherConfig.preset(name).init_token)
            for name in TeacherConfig.PRESETS}
    assert sees == {"micro": (True, True), "cpu-small": (False, False), "cpu-long": (False, False),
                    "cpu-pixels": (True, True), "paper": (True, True)}
    assert DPConfig.preset("cpu-small").d_model == 128
    with pytest.raises(ValueError, match="unknown preset"):
        TeacherConfig.preset("huge")


def test_cpu_long_is_cpu_small_at_five_times_the_budget():
    """docs/teacher.md §Budget: only the budget changes, the same for the teacher and Diffusion Policy."""
    for cls in (TeacherConfig, DPConfig):
        small, long_ = dataclasses.asdict(cls.preset("cpu-small")), dataclasses.asdict(cls.preset("cpu-long"))
        changed = {k for k in small if small[k] != long_[k]}
        assert changed == {"steps", "eval_every"} and (long_["steps"], long_["eval_every"]) == (15_000, 2500)
    assert DistillConfig.preset("cpu-long") == DistillConfig.preset("cpu-small")
    suite = SUITE_PRESETS["cpu-long"]
    assert suite.stage_preset == "cpu-long" and suite.episodes == 40 and suite.num_demos == 100
    assert suite.stage_overrides["frmd"]["steps"] == SUITE_PRESETS["cpu-small"].stage_overrides["frmd"]["steps"]


def test_the_sighted_teacher_from_the_blind_presets():
    """cpu-small hides the previous action: --relative-goal alone is refused with the flag that completes it, and
    --relative-goal --init-token gives MPD's convention back (docs/teacher.md §Copying the previous action)."""
    p = argparse.ArgumentParser()
    add_config_args(p, TeacherConfig)
    with pytest.raises(ValueError, match="give --init-token too"):
        config_from_args(TeacherConfig.preset("cpu-small"), p.parse_args(["--relative-goal"]))
    cfg = config_from_args(TeacherConfig.preset("cpu-small"), p.parse_args(["--relative-goal", "--init-token"]))
    assert (cfg.relative_goal, cfg.init_token) == (True, True)
    assert cfg.steps == TeacherConfig.preset("cpu-small").steps


def test_argparse_exposes_every_field():
    p = argparse.ArgumentParser()
    add_config_args(p, DistillConfig)
    ns = p.parse_args(["--skip", "3", "--betas", "0.9", "0.99", "--no-teacher-ema", "--metric", "pseudo_huber"])
    cfg = config_from_args(DistillConfig.preset("cpu-small"), ns)
    assert (cfg.skip, cfg.betas, cfg.teacher_ema, cfg.metric) == (3, (0.9, 0.99), False, "pseudo_huber")
    assert cfg.steps == DistillConfig.PRESETS["cpu-small"]["steps"]  # untouched fields keep the preset
    flags = {a.dest for a in p._actions}
    assert {f.name for f in dataclasses.fields(DistillConfig)} <= flags
    with pytest.raises(SystemExit):
        p.parse_args(["--metric", "l7"])


class _FakeDataset:
    def __init__(self, **meta):
        self.metadata = {"obs_dim": 5, "action_dim": 2, "dt": 0.1, "frame_stack": 3, "task": "x", **meta}
        self.horizon = meta.pop("horizon", 12)


def test_dataset_model_mismatch_raises_before_training():
    cfg = TeacherConfig.preset("micro")
    with pytest.raises(ValueError, match="frame_stack=2"):
        DatasetInfo.of(_FakeDataset(frame_stack=2)).check(cfg)
    with pytest.raises(ValueError, match="horizon=8"):
        DatasetInfo.of(_FakeDataset(horizon=8)).check(cfg)
    with pytest.raises(ValueError, match="obs_dim"):
        build_teacher(_FakeDataset(obs_dim=None), cfg)


def test_cli_train_teacher_end_to_end_and_resume_errors(tmp_path, capsys, toy_dataset):
    from torchrl_frmd.teacher import MPDTeacher
    from torchrl_frmd.stages.cli import cli_train_teacher

    data = toy_dataset(tmp_path / "data")
    out = tmp_path / "run"
    base = ["--data", str(data), "--out", str(out), "--preset", "micro", "--eval-episodes", "0"]
    assert cli_train_teacher(base + ["--steps", "6", "--ckpt-every", "3"]) == 0
    ck = load_checkpoint(out, "teacher", which="last")
    assert ck["step"] == 6 and ck["config"]["n_layers"] == 2 and ck["metadata"]["obs_dim"] == 5
    teacher = MPDTeacher.from_checkpoint(out)  # the export path: EMA weights + normaliser + dt
    assert teacher.num_steps == TeacherConfig.preset("micro").eval_num_steps
    # resuming with another architecture is refused with the differing field named
    assert cli_train_teacher(base + ["--steps", "6", "--resume", "--d-model", "64"]) == 1
    assert "d_model: 32 -> 64" in capsys.readouterr().err
    # a fresh run into a used directory is refused; --resume on a finished run is a no-op
    assert cli_train_teacher(base + ["--steps", "6"]) == 1
    assert cli_train_teacher(base + ["--steps", "6", "--resume"]) == 0
    # bad config values are rejected before anything runs
    assert cli_train_teacher(base + ["--lr", "-1"]) == 2


def test_a_teacher_blind_to_the_previous_action_and_its_student(tmp_path, toy_dataset):
    """--no-init-token --no-relative-goal reach the denoiser, its checkpoint, the restored policy and the FRMD
    student distilled from it (the student copies the teacher's architecture)."""
    from torchrl_frmd.actor import FRMDActor
    from torchrl_frmd.stages.cli import cli_distill, cli_train_teacher
    from torchrl_frmd.teacher import MPDTeacher

    data = toy_dataset(tmp_path / "data")
    common = ["--data", str(data), "--preset", "micro", "--eval-episodes", "0", "--steps", "2", "--warmup-steps", "1"]
    teacher_dir, student_dir = tmp_path / "teacher", tmp_path / "student"
    assert cli_train_teacher([*common, "--out", str(teacher_dir), "--no-init-token", "--no-relative-goal"]) == 0
    ck = load_checkpoint(teacher_dir, "teacher", which="last")
    assert ck["config"]["init_token"] is False and ck["model_config"]["init_token"] is False
    assert ck["model_config"]["relative_goal"] is False
    teacher = MPDTeacher.from_checkpoint(teacher_dir)
    assert [m.init_token for m in teacher.modules() if hasattr(m, "init_token")] == [False]
    assert cli_distill([*common, "--out", str(student_dir), "--teacher", str(teacher_dir)]) == 0
    student = FRMDActor.from_checkpoint(student_dir)
    nets = [m for m in student.modules() if hasattr(m, "init_token")]  # the student's denoiser
    assert nets and all(m.init_token is False and not m.decoder.relative_goal for m in nets)

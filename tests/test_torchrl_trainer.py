"""A stock ``torchrl.trainers.Trainer`` on a ``DemoDataset`` (issue 19, "Demos from anywhere"): the package's
``OfflineCollector`` and ``OfflineReplayBufferTrainer``, and clear errors for the two set-ups that do not work."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate
from torchrl.trainers import ReplayBufferTrainer, TargetNetUpdaterHook, Trainer

from torchrl_frmd.data import DemoDataset, OfflineCollector, OfflineReplayBufferTrainer
from torchrl_frmd.losses import ConsistencyDistillationLoss
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.screen import MissingKeyError
from torchrl_frmd.teacher import MPDTeacher

S, D, BATCH = 5, 2, 8


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, toy_dataset):
    return toy_dataset(tmp_path_factory.mktemp("demos") / "toy", obs_dim=S, action_dim=D)


def _setup(demo_dir, iterations, optim_steps):
    torch.manual_seed(0)
    ds = DemoDataset(demo_dir, batch_size=BATCH, seed=0)
    teacher = MPDTeacher(MPDDenoiser(S, D, dt=0.1, n_layers=1, d_model=16, n_heads=2, dropout_attn=0.0),
                         ds.normalizer, ds.dt)
    loss = ConsistencyDistillationLoss.from_teacher(teacher, num_scales=10)
    updater = SoftUpdate(loss, eps=0.9)
    trainer = Trainer(collector=OfflineCollector(total_frames=iterations), total_frames=iterations, frame_skip=1,
                      optim_steps_per_batch=optim_steps, loss_module=loss,
                      optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3), progress_bar=False,
                      log_interval=10**9)
    return ds, loss, updater, trainer


def test_stock_trainer_trains_on_a_demo_dataset(demo_dir):
    ds, loss, updater, trainer = _setup(demo_dir, iterations=3, optim_steps=2)
    OfflineReplayBufferTrainer(ds).register(trainer)
    trainer.register_op("post_optim", TargetNetUpdaterHook(updater))
    seen = []
    loss.register_forward_pre_hook(lambda module, args: seen.append(args[0].batch_size))
    online0, target0 = loss.actor_network_params.data.clone(), loss.target_actor_network_params.clone()
    before = [p.detach().clone() for p in loss.deployable_actor().parameters()]
    trainer.train()
    assert trainer._optim_count == 6 and seen == [torch.Size([BATCH])] * 6  # every step got a batch of windows
    moved = lambda now, then: max(float((v - then.get(k)).abs().max()) for k, v in now.items(True, True))  # noqa
    d_online, d_target = moved(loss.actor_network_params.data, online0), moved(loss.target_actor_network_params,
                                                                              target0)
    assert 0 < d_target < d_online  # the EMA stepped after every optimiser step, trailing the student
    after = list(loss.deployable_actor().parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))  # the deployable actor holds the trained weights
    # the hook's checkpoint state is the sampler's RNG, not the dataset's windows
    state = trainer._modules["replay_buffer"].state_dict()
    assert set(state) == {"sampler"}
    draws = ds.sample()["step"]
    ds.sampler.load_state_dict(state["sampler"])
    assert torch.equal(ds.sample()["step"], draws)


def test_offline_collector_resumes_where_it_stopped():
    collector = OfflineCollector(total_frames=4)
    it = iter(collector)
    next(it), next(it)
    resumed = OfflineCollector(total_frames=4)
    resumed.load_state_dict(collector.state_dict())
    assert [b.batch_size for b in resumed] == [torch.Size([1])] * 2
    with pytest.raises(ValueError, match="frames_per_batch"):
        OfflineCollector(total_frames=1, frames_per_batch=2)


def test_torchrls_own_replay_buffer_hook_is_told_what_to_use(demo_dir):
    ds, loss, _, trainer = _setup(demo_dir, iterations=1, optim_steps=1)
    ReplayBufferTrainer(ds).register(trainer)  # extends the dataset with each (empty) collector batch
    with pytest.raises(RuntimeError, match="read-only.*OfflineReplayBufferTrainer"):
        trainer.train()
    with pytest.raises(RuntimeError, match="read-only"):
        ds.extend(TensorDict({"action_chunk": torch.zeros(1, 12, D)}, [1]))


def test_a_trainer_without_a_sampling_hook_names_the_missing_batch(demo_dir):
    ds, loss, _, _ = _setup(demo_dir, iterations=1, optim_steps=1)
    trainer = Trainer(collector=OfflineCollector(total_frames=1), total_frames=1, frame_skip=1,
                      optim_steps_per_batch=1, loss_module=loss, replay_buffer=ds,  # the local backend ignores it
                      optimizer=torch.optim.Adam(loss.parameters()), progress_bar=False)
    with pytest.raises(MissingKeyError, match="ConsistencyDistillationLoss needs 'action_chunk'.*no entries.*"
                                              "'process_optim_batch' hook"):
        trainer.train()

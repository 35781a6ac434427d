"""DDP through the engine: 2 gloo processes on CPU == 1 process on the combined batch."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.presets import TrainConfig
from torchrl_frmd.engine import Engine, ResumeError

os.environ.setdefault("RL_WARNINGS", "0")
PER_RANK, WORLD, STEPS = 16, 2, 4


class _Loss(LossModule):
    actor_network: nn.Module
    actor_network_params: object
    target_actor_network_params: object

    def __init__(self, net):
        super().__init__()
        self.convert_to_functional(net, "actor_network")

    def forward(self, tensordict):
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = self.actor_network(tensordict["x"])
        return TensorDict(loss_mse=((pred - tensordict["y"]) ** 2).mean())


def _net(seed):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 2))


class _Shard:
    """Step t's combined batch is 2*PER_RANK fixed rows; rank r of w gets its contiguous slice."""

    def __init__(self, rank, world):
        g = torch.Generator().manual_seed(5)
        self.x = torch.randn(64, 3, generator=g)
        self.y = torch.sin(self.x[:, :2]) + self.x[:, 2:]
        self.rank, self.world, self.t = rank, world, 0

    def sample(self):
        idx = torch.randperm(64, generator=torch.Generator().manual_seed(100 + self.t))[:PER_RANK * WORLD]
        self.t += 1
        n = len(idx) // self.world
        idx = idx[self.rank * n:(self.rank + 1) * n]
        return TensorDict(x=self.x[idx], y=self.y[idx], batch_size=[n])


def _cfg(batch):
    return TrainConfig(steps=STEPS, batch_size=batch, lr=5e-2, warmup_steps=2, grad_clip=0.5, ema_decay=0.5,
                       ema_power=0.0, eval_every=0, eval_episodes=0, ckpt_every=2, logger="none", progress=False,
                       device="cpu")


def _worker(rank, port, out_dir):
    from torchrl_frmd.engine import init_distributed

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(WORLD), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed("cpu")
    assert (ctx.rank, ctx.world_size, ctx.backend) == (rank, WORLD, "gloo")
    net = _net(seed=rank)  # different init per rank: the engine must broadcast rank 0's weights
    norms = []
    engine = Engine(_Loss(net), _Shard(rank, WORLD), _cfg(PER_RANK), model=net, run_dir=out_dir, kind="toy",
                    callbacks=[lambda e, s, td: norms.append(e.last_grad_norm)])
    res = engine.run()
    state = {k: v.clone() for k, v in net.state_dict().items()}
    torch.save({"state": state, "losses": res.losses, "norms": norms}, os.path.join(out_dir, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(120)
def test_two_process_gloo_equals_one_process_on_combined_batch(tmp_path):
    mp.spawn(_worker, args=(_free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)

    net, norms = _net(seed=0), []
    single = Engine(_Loss(net), _Shard(0, 1), _cfg(PER_RANK * WORLD), model=net, run_dir=tmp_path / "single",
                    kind="toy", callbacks=[lambda e, s, td: norms.append(e.last_grad_norm)])
    res = single.run()
    # the recorded loss and the (pre-clip) gradient norm are those of the combined batch; AdamW itself is
    # blind to a gradient scale, so these catch a sum-instead-of-mean all-reduce
    assert r0["losses"] == pytest.approx(res.losses, rel=1e-5) and r1["losses"] == r0["losses"]
    assert r0["norms"] == pytest.approx(norms, rel=1e-5)
    r0, r1 = r0["state"], r1["state"]
    start = _net(seed=0).state_dict()
    for k, v in net.state_dict().items():
        assert torch.equal(r0[k], r1[k])  # ranks stay in lockstep
        # float32 sums in a different order: agreement to ~1e-6 after 4 AdamW steps of lr 5e-2
        assert torch.allclose(r0[k], v, atol=2e-6, rtol=1e-5), (k, (r0[k] - v).abs().max())
        assert not torch.allclose(v, start[k])  # the weights did move

    ck = load_checkpoint(tmp_path, "toy", which="last")  # written by rank 0 only, with both RNG streams
    assert ck["step"] == STEPS and ck["world_size"] == WORLD and len(ck["rng"]) == WORLD
    net2 = _net(seed=0)
    with pytest.raises(ResumeError, match="2 process"):
        Engine(_Loss(net2), _Shard(0, 1), _cfg(PER_RANK), model=net2, run_dir=tmp_path, kind="toy").run(resume=True)

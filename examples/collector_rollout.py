"""``FRMDActor`` inside a TorchRL ``Collector``: one network call per 12-action chunk, replanned every 12 steps.

    python examples/collector_rollout.py --student runs/distill_metaworld/student     # a distilled policy
    python examples/collector_rollout.py                                               # random weights (wiring demo)
    python examples/collector_rollout.py --num-collectors 2                            # 2 worker processes

The actor writes ``"action_chunk"`` (B, 12, D) in env scale; ``MultiStepActorWrapper`` executes it one action per
env step and re-queries the actor every ``--replan`` steps or when an episode starts (``is_init`` from the env's
``InitTracker``); the ``PreviousActions`` transform of ``torchrl_frmd.envs.make_env`` supplies the ProDMP initial
conditions, so each new chunk starts where the previous one ended::

    env step    0 ... 11 | 12 ... 23 | ...
    actor call  x        | x         |      (x = one FRMD network evaluation)
    "counter"   1 ... 12 | 1  ... 12 |

The collector runs under DETERMINISTIC exploration here (the fixed initial latent: repeatable rollouts); under
``RANDOM`` the latent is drawn from N(0, sigma_max^2 I).

With ``--num-collectors W`` > 1 TorchRL's ``Collector(..., num_collectors=W, sync=True)`` (a
``MultiSyncCollector``) steps ``W`` worker processes, each with its own batched env of ``--num-envs`` envs; the
workers' episode seeds are kept disjoint through ``make_batched_env(seed=..., seed_stride=...)``.
``MultiStepActorWrapper`` needs a *batched* env (batch size ``[E]``, even ``[1]``): with an unbatched env its
re-planning mask turns the batch into ``[1]`` and the cached chunk no longer lines up (TorchRL 0.14.1).
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MultiStepActorWrapper

from torchrl_frmd.actor import ConsistencyModel, FRMDActor
from torchrl_frmd.checkpoint import load_checkpoint
from torchrl_frmd.envs import make_batched_env, make_env
from torchrl_frmd.networks import MPDDenoiser
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.tasks import get_task



def make_policy(student: str | None, task: str):

    if student is not None:
        return FRMDActor.from_checkpoint(student)


    env = make_env(task, max_steps=2)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    env.close()
    torch.manual_seed(0)
    net = MPDDenoiser(obs_dim, act_dim, dt=get_task(task).dt, n_layers=1, d_model=32, dropout_attn=0.0)
    return FRMDActor(ConsistencyModel(net), Normalizer.identity(obs_dim, act_dim), get_task(task).dt)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--student", default=None, help="student run dir / checkpoint (default: random weights)")
    p.add_argument("--task", default=None, help="task (default: the checkpoint's, else metaworld/drawer-open-v3)")
    p.add_argument("--num-envs", type=int, default=2, help="envs stepped side by side (SerialEnv)")
    p.add_argument("--frames-per-batch", type=int, default=120, help="frames per collector batch (all envs)")
    p.add_argument("--total-frames", type=int, default=240)
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    p.add_argument("--replan", type=int, default=None,
                   help="re-query the actor every this many steps (default: its whole chunk, actor.horizon)")
    p.add_argument("--num-collectors", type=int, default=1, help="worker processes (MultiSyncCollector when > 1)")
    p.add_argument("--seed", type=int, default=0, help="episode seed of the first env")
    a = p.parse_args(argv)


    task = a.task
    if task is None and a.student is not None:
        task = (load_checkpoint(a.student, expected_kind="frmd").get("metadata") or {}).get("task")
    task = task or "metaworld/drawer-open-v3"
    actor = make_policy(a.student, task).eval()
    calls = []
    workers, per_worker = a.num_collectors, a.num_envs
    if workers == 1:  # the actor runs in this process: count its calls
        actor.register_forward_pre_hook(lambda module, args: calls.append(args[0]["step_count"].flatten().tolist()))
    policy = MultiStepActorWrapper(actor, n_steps=actor.horizon, replan_interval=a.replan or actor.horizon)
    # worker w plays episode seeds seed + w*E + i + k*W*E (env i, k-th reset): disjoint across all envs
    # the env of the actor's training data: its observations and controller (a loaded checkpoint's env_kwargs)
    env_kw = dict(actor.env_kwargs or {}, frame_stack=actor.obs_frames or 3)
    env_fns = [functools.partial(make_batched_env, task, per_worker, seed=a.seed + w * per_worker,
                                 seed_stride=workers * per_worker, max_steps=a.max_steps, **env_kw)
               for w in range(workers)]
    common = dict(frames_per_batch=a.frames_per_batch, total_frames=a.total_frames,
                  exploration_type=ExplorationType.DETERMINISTIC)
    if workers == 1:
        collector = Collector(env_fns[0](), policy, **common)
    else:
        collector = Collector(env_fns, policy, num_collectors=workers, sync=True, **common)
    calls.clear()  # the collector calls the policy once at construction to read its output specs
    t0, frames = time.perf_counter(), 0
    try:
        with torch.no_grad():
            for i, batch in enumerate(collector):
                frames += batch.numel()
                shape = tuple(batch.batch_size)  # (envs, steps) or (workers, envs, steps)
                flat = batch.reshape(-1, shape[-1])  # (all envs, steps)
                succ = flat["next", "success"].any(dim=1).flatten().tolist()
                seeds = sorted(set(flat["episode_seed"].flatten().tolist()))
                print(f"batch {i}: {shape} ({'workers x ' if len(shape) == 3 else ''}envs x steps), action_chunk "
                      f"{tuple(batch['action_chunk'].shape)}, counter of env 0: {flat['counter'][0, :14, 0].tolist()}"
                      f"..., success per env {succ}, episode seeds {seeds}")
    finally:
        collector.shutdown()
    if workers == 1:
        print(f"{frames} frames in {time.perf_counter() - t0:.1f} s; {len(calls)} actor calls "
              f"(one per {a.replan} steps per episode, batched over the envs); env step counts at each call: {calls}")
    else:
        print(f"{frames} frames in {time.perf_counter() - t0:.1f} s from {workers} worker processes "
              f"(the actor runs in the workers: re-planning shows in the counters above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

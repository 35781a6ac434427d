"""The ProDMP decoder at the end of someone else's policy: a ``ProbabilisticActor`` over ProDMP weights in a Collector.

    python examples/prodmp_head.py                                   # reach-v3, 2 envs, 240 frames, no training
    python examples/prodmp_head.py --dist normal --upsample 5 --out runs/prodmp_head_normal

The policy is a plain TorchRL stack; only the last two modules come from ``torchrl_frmd.modules``::

    observation (m, S), ("mp","prev_action") (2, D), ("mp","num_prev")        <- make_batched_env (PreviousActions)
      PolicyInputs          -> ("mp","observation"), ("mp","init_pos") (D,), ("mp","init_vel") (D,)
      MLP + NormalParamExtractor (TensorDictModule)   -> "loc", "scale" (D, N+1)
      ProbabilisticActor (TanhNormal in [-w, w], or Normal)  -> ("mp","params") (D, N+1): N weights + goal per DoF
      ProDMPDecoderModule   -> ("mp","positions") (H, D): the chunk at dt..H*dt (FRMD Eqs. 1-3)
      ChunkOutput           -> "action_chunk" (H, D), env scale, clipped to [-1, 1]
    MultiStepActorWrapper(replan_interval=12) executes the chunk one action per env step.

Nothing is trained: the MLP has random weights and ``w`` (``--weight-scale``) keeps the sampled ProDMP weights
small (the decoder's auto-scaled basis turns unit weights into unit motions, ``docs/prodmp.md``). Whatever the
weights, every chunk starts at the initial conditions: ``init_pos = a_(t-1)``, the last executed action, and
``init_vel = (a_(t-1) - a_(t-2)) / dt`` (``docs/design.md``, *TensorDict keys*; ``docs/prodmp.md`` §Initial
conditions and decode times). The example prints the keys, checks these boundary conditions on every actor call
(the chunk at t = 0 from ``decoder.decode_at``, and the join with the actions the env executed) and plots a few
chunks per DoF to ``--out/chunks.png``. ``--upsample k`` also decodes each chunk at ``dt / k`` with
``ProDMPDecoderModule(upsample=k)`` (what a controller k times faster would execute; every k-th sample is the
chunk itself) and draws that finer curve; the env still steps at ``dt``.
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MultiStepActorWrapper, ProbabilisticActor, TanhNormal

from torchrl_frmd import keys as K
from torchrl_frmd.envs import make_batched_env
from torchrl_frmd.files import check_writable_arg
from torchrl_frmd.modules import ChunkOutput, PolicyInputs, ProDMPDecoderModule
from torchrl_frmd.normalize import Normalizer
from torchrl_frmd.plots import save_figure
from torchrl_frmd.prodmp import ProDMPDecoder
from torchrl_frmd.tasks import get_task

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)



def make_policy(frames: int, obs_dim: int, act_dim: int, dt: float, *, hidden: int = 64, num_basis: int = 12,
                horizon: int = 12, dist: str = "tanh_normal", weight_scale: float = 0.2):
    """The chunk policy as one ``TensorDictSequential`` (module docstring) and its ``ProDMPDecoder``."""


    norm = Normalizer.identity(obs_dim, act_dim)  # MetaWorld actions already live in [-1, 1]
    decoder = ProDMPDecoder(act_dim, num_basis=num_basis, dt=dt, traj_steps=horizon, auto_scale_basis=True)
    n1 = num_basis + 1
    # someone else's network: flattened frames -> loc and scale of the D x (N+1) ProDMP weights
    scale_at_zero = 1.0 if dist == "tanh_normal" else 0.5 * weight_scale
    net = nn.Sequential(nn.Flatten(-2), nn.Linear(frames * obs_dim, hidden), nn.Tanh(),
                        nn.Linear(hidden, act_dim * 2 * n1), nn.Unflatten(-1, (act_dim, 2 * n1)),
                        NormalParamExtractor(scale_mapping=f"biased_softplus_{scale_at_zero}"))
    head = TensorDictModule(net, in_keys=[("mp", "observation")], out_keys=["loc", "scale"])
    if dist == "tanh_normal":  # bounded weights: every sample lies in [-w, w]
        actor = ProbabilisticActor(head, in_keys=["loc", "scale"], out_keys=[K.MP_PARAMS],
                                   distribution_class=TanhNormal,
                                   distribution_kwargs={"low": -weight_scale, "high": weight_scale, "event_dims": 2})
    elif dist == "normal":  # mean squashed into [-w, w], spread ~ w / 2
        squash = TensorDictModule(lambda loc: weight_scale * torch.tanh(loc), in_keys=["loc"], out_keys=["loc"])
        actor = ProbabilisticActor(TensorDictSequential(head, squash), in_keys=["loc", "scale"],
                                   out_keys=[K.MP_PARAMS], distribution_class=torch.distributions.Normal)
    else:
        raise ValueError(f"dist must be 'tanh_normal' or 'normal', got {dist!r}")
    policy = TensorDictSequential(PolicyInputs(norm, prev_dt=dt, use_state=True), actor,
                                  ProDMPDecoderModule(decoder), ChunkOutput(norm, horizon=decoder.traj_steps))
    return policy, decoder


def print_keys(title: str, td) -> None:
    print(title)
    for key in sorted(td.keys(True, True), key=str):
        print(f"    {str(key):34s} {tuple(td.get(key).shape)}")


def check_boundary_conditions(calls, data, decoder, dt: float, replan: int) -> dict:
    """Max errors of the initial conditions over all actor calls (normalised = env scale here: identity).

    * ``pos(0)``, ``vel(0)``: the decoded chunk at its initial time (``decode_at(0)``) vs init_pos / init_vel;
    * ``join pos``, ``join vel``: init_pos vs the last action the env executed, init_vel vs the finite difference
      of the last two (a chunk continues the motion where the previous one was cut);
    * ``executed``: the env's actions vs the chunk entries ``MultiStepActorWrapper`` should have sent.
    """

    executed = {}  # (episode seed, step) -> the action the env executed there
    rows = data.reshape(-1)
    for seed, step, action in zip(rows["episode_seed"].reshape(-1).tolist(), rows["step_count"].reshape(-1).tolist(),
                                  rows["action"]):
        executed[(seed, step)] = action
    err = dict.fromkeys(("pos0", "vel0", "join_pos", "join_vel", "executed"), 0.0)
    vel_scale, n_joins = 1.0, 0
    for c in calls:
        params, y0, dy0 = c["mp", "params"], c["mp", "init_pos"], c["mp", "init_vel"]
        p0, v0 = decoder.decode_at(torch.zeros(1), params, y0, dy0)  # (n, 1, D) each
        err["pos0"] = max(err["pos0"], float((p0[:, 0] - y0).abs().max()))
        err["vel0"] = max(err["vel0"], float((v0[:, 0] - dy0).abs().max()))
        vel_scale = max(vel_scale, float(dy0.abs().max()))
        for i, (seed, step) in enumerate(zip(c["episode_seed"].reshape(-1).tolist(),
                                             c["step_count"].reshape(-1).tolist())):
            last, before = executed.get((seed, step - 1)), executed.get((seed, step - 2))
            if step >= 1 and last is not None:
                err["join_pos"] = max(err["join_pos"], float((y0[i] - last).abs().max()))
                n_joins += 1
            if step >= 2 and last is not None and before is not None:
                err["join_vel"] = max(err["join_vel"], float((dy0[i] - (last - before) / dt).abs().max()))
            for j in range(replan):
                a = executed.get((seed, step + j))
                if a is not None:
                    err["executed"] = max(err["executed"], float((a - c["action_chunk"][i, j]).abs().max()))
    err["vel_scale"], err["joins"] = vel_scale, n_joins
    return err


def plot_chunks(calls, data, decoder, dt: float, upsample: int, num_chunks: int, out: str) -> str:
    """The first ``num_chunks`` chunks of env 0's first episode, one panel per DoF; returns the PNG path."""


    fine = ProDMPDecoderModule(decoder, upsample=upsample)
    seed0 = int(data["episode_seed"].reshape(-1)[0])
    rows = data.reshape(-1)
    mask = rows["episode_seed"].reshape(-1) == seed0
    steps, actions = rows["step_count"].reshape(-1)[mask], rows["action"][mask]
    chunks = [(c, i) for c in calls for i, s in enumerate(c["episode_seed"].reshape(-1).tolist()) if s == seed0]
    chunks = chunks[:num_chunks]
    d = actions.shape[-1]
    fig, axes = plt.subplots(d, 1, figsize=(8, 1.9 * d), sharex=True, squeeze=False)
    times = (torch.arange(1, decoder.traj_steps * upsample + 1) * fine.dt).tolist()  # after the initial time
    for n, (c, i) in enumerate(chunks):
        t_init = (int(c["step_count"].reshape(-1)[i]) - 1) * dt  # the initial time: the last executed action
        pos = fine(c[i:i + 1].clone())["mp", "positions"][0]  # (k*H, D)
        y0, dy0 = c["mp", "init_pos"][i], c["mp", "init_vel"][i]
        for k in range(d):
            ax = axes[k, 0]
            ax.plot([t_init] + [t_init + t for t in times], [float(y0[k])] + pos[:, k].tolist(), color=f"C{n}",
                    lw=1.5, label=f"chunk {n} (step {int(c['step_count'].reshape(-1)[i])})" if k == 0 else None)
            ax.plot(t_init, float(y0[k]), "o", mfc="none", color=f"C{n}", ms=7)  # init_pos
            tangent = torch.tensor([-1.0, 1.0]) * 1.5 * dt  # init_vel as the slope through init_pos
            ax.plot((t_init + tangent).tolist(), (y0[k] + dy0[k] * tangent).tolist(), "--", color=f"C{n}", lw=1)
    last = max((int(c["step_count"].reshape(-1)[i]) for c, i in chunks), default=0) + decoder.traj_steps
    keep = steps < last
    for k in range(d):
        ax = axes[k, 0]
        ax.plot((steps[keep] * dt).tolist(), actions[keep][:, k].tolist(), "k.", ms=4,
                label="executed action" if k == 0 else None)
        ax.axhline(1.0, color="0.6", lw=0.8)
        ax.axhline(-1.0, color="0.6", lw=0.8)  # ChunkOutput clips to the env's action range
        ax.set_ylabel(f"DoF {k}")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper left")
    axes[0, 0].set_title(f"ProDMP chunks from random weights (episode seed {seed0}); circle + dashes: init_pos and "
                         f"init_vel; lines at dt/{upsample}", fontsize=9)
    axes[-1, 0].set_xlabel("time (s)")
    path = os.path.join(out, "chunks.png")
    save_figure(fig, path)  # refuses a chunks.png this project did not write
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="metaworld/reach-v3")
    p.add_argument("--num-envs", type=int, default=2, help="envs stepped side by side (SerialEnv)")
    p.add_argument("--frames-per-batch", type=int, default=120, help="frames per collector batch (all envs)")
    p.add_argument("--total-frames", type=int, default=240)
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    p.add_argument("--replan", type=int, default=12, help="re-query the policy every this many steps (<= 12)")
    p.add_argument("--hidden", type=int, default=64, help="MLP width")
    p.add_argument("--dist", choices=("tanh_normal", "normal"), default="tanh_normal")
    p.add_argument("--weight-scale", type=float, default=0.2, help="w: the sampled ProDMP weights stay near [-w, w]")
    p.add_argument("--upsample", type=int, default=4, help="also decode at dt/k for the plot (1: off)")
    p.add_argument("--plot-chunks", type=int, default=4, help="chunks of env 0 in the plot")
    p.add_argument("--seed", type=int, default=0, help="torch seed and episode seed of the first env")
    p.add_argument("--out", default="runs/prodmp_head", help="output dir (chunks.png)")
    a = p.parse_args(argv)
    check_writable_arg(p, os.path.join(a.out, "chunks.png"), "figure", hint="give a new --out")  # before any work


    torch.manual_seed(a.seed)
    dt, horizon = get_task(a.task).dt, 12
    env = make_batched_env(a.task, a.num_envs, seed=a.seed, max_steps=a.max_steps)
    frames, obs_dim = env.observation_spec["observation"].shape[-2:]
    act_dim = env.action_spec.shape[-1]
    policy, decoder = make_policy(frames, obs_dim, act_dim, dt, hidden=a.hidden, horizon=horizon, dist=a.dist,
                                  weight_scale=a.weight_scale)
    print(f"{a.task}: dt={dt} s, observation ({frames}, {obs_dim}), D={act_dim}; decoder: {decoder.extra_repr()}")
    calls = []  # what the policy wrote at each call (MultiStepActorWrapper keeps only the chunk in the rollout)
    policy.register_forward_hook(lambda module, args, out: calls.append(out.detach().clone()))
    wrapper = MultiStepActorWrapper(policy, n_steps=horizon, replan_interval=a.replan)
    collector = Collector(env, wrapper, frames_per_batch=a.frames_per_batch, total_frames=a.total_frames,
                          exploration_type=ExplorationType.RANDOM)  # sample the weights
    calls.clear()  # the collector calls the policy once at construction to read its output specs
    batches = []
    try:
        with torch.no_grad():
            for batch in collector:
                batches.append(batch.clone())
    finally:
        collector.shutdown()
    data = torch.cat(batches, dim=-1)  # (envs, steps)

    print_keys(f"collected tensordict {tuple(data.batch_size)} (envs x steps), leaves:", data.exclude("next"))
    print_keys("one policy call (what the ProDMP head reads and writes), leaves:", calls[0])
    err = check_boundary_conditions(calls, data, decoder, dt, a.replan)
    tol_pos, tol_vel = 1e-5, 1e-5 * err["vel_scale"]
    print(f"boundary conditions over {len(calls)} policy calls ({err['joins']} chunk joins):")
    print(f"    max |pos(0) - init_pos|                  = {err['pos0']:.2e}   (tolerance {tol_pos:.0e})")
    print(f"    max |vel(0) - init_vel|                  = {err['vel0']:.2e}   (tolerance {tol_vel:.0e}, "
          f"|init_vel| up to {err['vel_scale']:.3g} /s)")
    print(f"    max |init_pos - last executed action|    = {err['join_pos']:.2e}")
    print(f"    max |init_vel - (a[t-1] - a[t-2]) / dt|  = {err['join_vel']:.2e}")
    print(f"    max |executed action - chunk entry|      = {err['executed']:.2e}")
    chunks = torch.cat([c["action_chunk"] for c in calls])
    clipped = float((torch.cat([c["mp", "positions"] for c in calls]).abs() > 1).float().mean())
    steps = (data["action"][:, 1:] - data["action"][:, :-1]).abs()
    print(f"action chunks in [{float(chunks.min()):.2f}, {float(chunks.max()):.2f}], {100 * clipped:.1f}% of the "
          f"decoded samples clipped; max |a[t] - a[t-1]| = {float(steps.max()):.3f}")
    up_err = 0.0
    if a.upsample > 1:
        fine = ProDMPDecoderModule(decoder, upsample=a.upsample)
        for c in calls:
            pos = fine(c.select(*fine.in_keys).clone())["mp", "positions"]
            up_err = max(up_err, float((pos[..., a.upsample - 1::a.upsample, :] - c["mp", "positions"]).abs().max()))
        print(f"upsample {a.upsample}: chunks of {decoder.traj_steps * a.upsample} samples at dt/{a.upsample} = "
              f"{fine.dt:.4g} s; max |every {a.upsample}-th sample - the chunk| = {up_err:.1e}")
    path = plot_chunks(calls, data, decoder, dt, a.upsample, a.plot_chunks, a.out)
    finite = bool(torch.isfinite(data["action"]).all() and torch.isfinite(chunks).all())
    ok = (finite and err["pos0"] <= tol_pos and err["vel0"] <= tol_vel and err["join_pos"] <= tol_pos
          and err["join_vel"] <= tol_vel and err["executed"] == 0.0 and up_err == 0.0)
    print(f"plot: {path}")
    print(f"{data.numel()} frames, {len(calls)} policy calls; boundary conditions {'met' if ok else 'VIOLATED'}")
    return dict(err, frames=data.numel(), calls=len(calls), upsample_err=up_err, finite=finite, ok=ok, plot=path)


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)

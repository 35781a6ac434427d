"""Where does the roughness of a 100 Hz ManiSkill run come from? Expert demos replayed open-loop, five ways.

``docs/results.md`` (§Control-rate upsampling) found a PushCube policy run at 100 Hz (``set_upsample(5)``) *rougher*
than at its 20 Hz training rate, even sampled at 20 Hz. A learned policy mixes two things: the faster controller
and the trajectory it is fed between the 20 Hz samples. This script separates them without any learned policy:
it replays each expert demo's recorded 20 Hz joint targets from the demo's own episode seed, open-loop, as

``20hz``        the recorded targets at 20 Hz (the demo itself);
``hold``        the 100 Hz controller, each 20 Hz target held for 5 control steps -- the same drive targets at
                the same simulation steps as ``20hz`` (pd_joint_pos sets its drive target once per action and does
                not interpolate), so any difference is the controller rate alone;
``linear``      100 Hz, targets linearly interpolated between successive 20 Hz targets;
``prodmp``      100 Hz, each 12-step chunk fitted by the ProDMP decoder (Eqs. 2-3; 13 parameters per DoF for 12
                samples, so the fit passes through every 20 Hz target) from the initial conditions a policy uses
                (the last executed target and its finite-difference velocity), decoded at ``dt / 5``
                (``ProDMPDecoder.decode_upsampled``): what an upsampled policy would emit if its chunk were the demo;
``prodmp+vel``  as ``prodmp`` with ManiSkill's ``pd_joint_pos_vel`` controller, the ProDMP velocities as the drive's
                velocity targets (a feed-forward; with ``pd_joint_pos`` the drive's velocity target is zero).

``--policy RUN_DIR`` replays a learned policy's own actions instead of the demos': the policy runs closed-loop
at its training rate on the test seeds (DETERMINISTIC), and each episode's executed 20 Hz actions are replayed in
the variants above and in one more,

``own``         100 Hz, the policy's own upsampled chunks: for each call the same ProDMP parameters and initial
                conditions decoded at ``dt / 5``, as ``set_upsample(5)`` emits them (the first target held from an
                episode's start, ``hold_first_target``; every 5th target is the executed 20 Hz action), open-loop.

A policy run closed-loop at 100 Hz is rougher than at 20 Hz even sampled at 20 Hz (``docs/results.md``). If ``own``
is as smooth as ``20hz`` at 20 Hz sampling, the policy's curves between the 20 Hz targets are not the cause and the
roughness comes from the closed loop (what the policy emits from the states a 100 Hz run reaches); if ``own`` is
rougher, the curves are.

For each it reports the success rate (at any step; the episodes are not cut at success, so every variant runs the
same demo to its end) and the end-effector path's robust non-smooth count and LDLJ (``docs/protocol.md``
§Smoothness), both at the rate the env ran and on the path sampled every 5th step (20 Hz), so all rows compare at
one sampling rate.

Usage::

    frmd collect --task maniskill/PushCube-v1 --num-demos 20 --out DATA_ROOT/pushcube20
    python benchmarks/control_rate_replay.py DATA_ROOT/pushcube20 --episodes 20 --json results/replay.json
    python benchmarks/control_rate_replay.py --policy RUNS/.../frmd_s0 --episodes 40 --variants 20hz hold prodmp own
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import torch
from torchrl.envs.utils import step_mdp

from torchrl_frmd import metrics as M
from torchrl_frmd.checkpoint import atomic_write_text
from torchrl_frmd.data.dataset import load_demos
from torchrl_frmd.envs import make_env
from torchrl_frmd.evaluation import evaluate, load_policy
from torchrl_frmd.files import check_writable_arg, json_text, marker
from torchrl_frmd.policy import episode_starts, hold_first_target
from torchrl_frmd.prodmp import ProDMPDecoder
from torchrl_frmd.tasks import eval_seeds, get_task

VARIANTS = ("20hz", "hold", "linear", "prodmp", "prodmp+vel", "own")


def fine_targets(actions: torch.Tensor, variant: str, k: int, dt: float, horizon: int = 12):
    """(T*k, D) positions and (T*k, D) velocities (``None`` unless the variant feeds velocities) for ``variant``."""
    T, D = actions.shape
    if variant == "hold":
        return actions.repeat_interleave(k, dim=0), None
    prev = torch.cat([actions[:1], actions[:-1]])                              # a[t-1] (a[0] at t = 0)
    if variant == "linear":
        frac = torch.arange(1, k + 1, dtype=actions.dtype) / k                 # (k,)
        fine = prev[:, None] + frac[None, :, None] * (actions - prev)[:, None]  # (T, k, D)
        return fine.reshape(T * k, D), None
    dec = ProDMPDecoder(num_dof=D, num_basis=horizon, dt=dt, traj_steps=horizon).double()
    pos, vel = [], []
    for t in range(0, T, horizon):
        chunk = actions[t:t + horizon].double()
        n = chunk.shape[0]
        if n < horizon:  # pad the last chunk by holding its final target
            chunk = torch.cat([chunk, chunk[-1:].expand(horizon - n, D)])
        y0 = actions[t - 1].double() if t > 0 else actions[0].double()
        dy0 = (actions[t - 1] - actions[t - 2]).double() / dt if t > 1 else torch.zeros(D, dtype=torch.float64)
        params = dec.fit(chunk[None], y0[None], dy0[None])
        p, v = dec.decode_upsampled(params, y0[None], dy0[None], k)
        pos.append(p[0, :n * k])
        vel.append(v[0, :n * k])
    return torch.cat(pos).float(), (torch.cat(vel).float() if variant == "prodmp+vel" else None)


def policy_episodes(checkpoint: str, task: str, episodes: int, k: int) -> list[dict]:
    """The policy's closed-loop test episodes at its training rate, with its own upsampled chunks.

    Returns per episode its seed, the executed actions (T, D), the fine targets (T * k, D) (each call's ProDMP
    parameters and initial conditions decoded at ``dt / k``, clamped as the policy clamps its chunks), the success
    and the end-effector path of the closed-loop run.
    """
    policy, _ = load_policy(checkpoint)
    if policy.prodmp_decoder() is None:
        raise SystemExit(f"{checkpoint}: not a ProDMP policy (no chunk to upsample)")
    original, calls = policy.chunk_from_raw, []

    def chunk_from_raw(obs, pix, prev, num_prev, is_init=None):
        chunk, params, obs_n = original(obs, pix, prev, num_prev, is_init)
        _, _, init_pos, init_vel = policy._normalize(obs, pix, prev, num_prev, is_init)
        fine_n, _ = policy.prodmp_decoder().decode_upsampled(params, init_pos, init_vel, k, velocities=False)
        fine_n, _ = hold_first_target(fine_n, k, num_prev, is_init)  # as set_upsample(k) emits it
        fine = policy.normalizer.unnormalize_action(fine_n)
        if policy.clip:
            _, low, high = policy._chunk_space(fine.shape[-2])
            fine = torch.clamp(fine, low, high)
        start = bool(episode_starts(num_prev, is_init).reshape(-1)[0])
        calls.append((start, fine[0]))
        return chunk, params, obs_n

    policy.chunk_from_raw = chunk_from_raw
    res = evaluate(policy, task, seeds=eval_seeds(episodes), num_envs=1, progress=False)  # one env: calls in order
    runs = []
    for start, fine in calls:
        if start:
            runs.append([])
        runs[-1].append(fine)
    out = []
    for i, (seed, actions) in enumerate(zip(res.seeds, res.actions)):
        fine = torch.cat(runs[i])[:actions.shape[0] * k]
        gap = float((fine[k - 1::k] - actions).abs().max())  # every k-th fine target is the executed action
        if gap > 1e-4:
            raise SystemExit(f"episode {i}: the upsampled chunks miss the executed actions by {gap:.2e}")
        out.append({"seed": int(seed), "actions": actions.clone(), "fine": fine, "success": bool(res.success[i]),
                    "path": res.paths[i]})
    return out


def replay(task: str, seed: int, actions: torch.Tensor, variant: str, k: int, dt: float,
           own: torch.Tensor | None = None) -> dict:
    """One open-loop replay; returns the end-effector path (N+1, 3) and whether it succeeded at any step.

    ``own``: the fine targets of the ``own`` variant (:func:`policy_episodes`).
    """
    fine = variant != "20hz"
    mode = "pd_joint_pos_vel" if variant == "prodmp+vel" else "pd_joint_pos"
    if variant == "own":
        targets, vels = own, None
    else:
        targets, vels = fine_targets(actions, variant, k, dt) if fine else (actions, None)
    if vels is not None:  # (arm pos 7, arm vel 7, gripper 1); the gripper keeps its position target
        targets = torch.cat([targets[:, :-1], vels[:, :-1], targets[:, -1:]], dim=-1)
    env = make_env(task, seed=seed, frame_stack=1, control_upsample=k if fine else 1, control_mode=mode,
                   max_steps=targets.shape[0] + 1, terminate_on_success=False)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    td = env.reset()
    path, success = [td["ee_pos"].clone()], False
    for a in targets:
        td.set("action", torch.minimum(torch.maximum(a, low), high))
        td = env.step(td)
        path.append(td["next", "ee_pos"].clone())
        success = success or bool(td["next", "success"])
        td = step_mdp(td)
    env.close()
    return {"path": torch.stack(path), "success": success}


def smoothness(path: torch.Tensor, dt: float, stride: int) -> tuple[float, float]:
    q = path[::stride].double()
    return float(M.nonsmooth_count_robust(q)), float(M.ldlj(q, dt * stride))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", nargs="?", help="a ManiSkill demo dataset (frmd collect) with an absolute joint "
                   "controller")
    p.add_argument("--policy", default=None, help="instead of demos: a ProDMP policy's run directory or .pt, "
                   "rolled out closed-loop at its training rate and its own actions replayed")
    p.add_argument("--task", default="maniskill/PushCube-v1", help="the task of --policy")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--factor", type=int, default=5, help="controller rate multiple of the task's")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--json", default=None, help="also write the per-episode rows here")
    a = p.parse_args(argv)
    if a.json:
        check_writable_arg(p, a.json, "evaluation", hint="give a new file name for --json")  # before the replays
    if (a.data is None) == (a.policy is None):
        p.error("give a demo dataset or --policy RUN_DIR (one of the two)")
    if "own" in a.variants and a.policy is None:
        p.error("the 'own' variant replays a policy's own upsampled chunks: it needs --policy")
    torch.set_num_threads(1)
    k = a.factor
    t0 = time.perf_counter()
    if a.policy is None:
        raw, meta = load_demos(a.data)
        if meta.get("simulator") != "maniskill" or meta.get("control_mode") != "pd_joint_pos":
            p.error(f"{a.data}: needs a ManiSkill pd_joint_pos dataset, got {meta.get('task')} / "
                    f"{meta.get('control_mode')}")
        task, dt = meta["task"], float(meta["dt"])
        sources = []
        for e in range(min(a.episodes, int(meta["num_episodes"]))):
            steps = raw[raw["episode"] == e]
            sources.append({"seed": int(steps["episode_seed"][0]), "actions": steps["action"].clone(), "fine": None})
    else:
        task, dt = a.task, get_task(a.task).dt
        sources = policy_episodes(a.policy, task, a.episodes, k)
        closed = [smoothness(e["path"], dt, 1) for e in sources]
        print(f"closed loop at {round(1 / dt)} Hz: {sum(e['success'] for e in sources)}/{len(sources)} successes, "
              f"non-smooth {sum(c[0] for c in closed) / len(closed):.2f}, LDLJ "
              f"{sum(c[1] for c in closed if math.isfinite(c[1])) / len(closed):.2f}")
    episodes = len(sources)
    rows = {v: [] for v in a.variants}
    for e, src in enumerate(sources):
        seed, actions = src["seed"], src["actions"]
        for v in a.variants:
            r = replay(task, seed, actions, v, k, dt, own=src["fine"])
            stride = 1 if v == "20hz" else k
            native = smoothness(r["path"], dt if v == "20hz" else dt / k, 1)
            coarse = smoothness(r["path"], dt if v == "20hz" else dt / k, stride)
            rows[v].append({"episode": e, "seed": seed, "success": r["success"], "nonsmooth_native": native[0],
                            "ldlj_native": native[1], "nonsmooth_20hz": coarse[0], "ldlj_20hz": coarse[1]})
    wall = time.perf_counter() - t0

    def mean(xs):
        xs = [x for x in xs if math.isfinite(x)]
        return sum(xs) / len(xs) if xs else float("nan")

    what = f"episodes of {a.policy}" if a.policy else "demos"
    print(f"{task}: {episodes} {what} replayed open-loop, controller x{k} for the fine variants, {wall:.0f} s\n")
    print("| variant | controller | success | non-smooth (native) | LDLJ (native) | non-smooth (20 Hz sampling) | "
          "LDLJ (20 Hz sampling) |\n|---|---|---|---|---|---|---|")
    for v, rs in rows.items():
        hz = round(1 / dt) * (1 if v == "20hz" else k)
        ctrl = f"{'pd_joint_pos_vel' if v == 'prodmp+vel' else 'pd_joint_pos'} {hz} Hz"
        succ = sum(r["success"] for r in rs)
        print(f"| {v} | {ctrl} | {succ}/{len(rs)} | {mean([r['nonsmooth_native'] for r in rs]):.2f} | "
              f"{mean([r['ldlj_native'] for r in rs]):.2f} | {mean([r['nonsmooth_20hz'] for r in rs]):.2f} | "
              f"{mean([r['ldlj_20hz'] for r in rs]):.2f} |")
    if a.json:
        atomic_write_text(a.json, json_text({**marker("evaluation"), "data": a.data, "policy": a.policy, "task": task,
                                              "factor": k, "rows": rows}, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

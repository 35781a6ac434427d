"""Where a MetaWorld pick policy leaves its expert: on-policy action gap to the scripted policy, by phase.

A diagnostic for ``docs/teacher.md`` (§Budget): two policies with the same demos and budget can score far apart
(the teacher and Diffusion Policy on bin-picking there), and the success rate alone does not say where the weaker
one goes wrong. This script rolls each checkpoint out on seeded episodes (the
validation seeds unless ``--split test``), as ``frmd evaluate`` does (``MultiStepActorWrapper`` executing the whole
chunk, the fixed latent of ``DETERMINISTIC``), and at every visited state asks MetaWorld's scripted policy -- the
one that made the demos (``metaworld.policies``, clipped to [-1, 1] as ``frmd collect`` does) -- what it would
do. The gap ``|a - a_expert|`` (mean over steps and action dimensions) is split by the phase of the step, read
from the object's position in the observation (hand ``obs[0:3]``, object ``obs[4:7]``):

* ``approach``: the steps before the hand first comes within 5 cm of the object;
* ``at object``: from then until the object first rises 2 cm above its start height;
* ``lifted``: from that first lift to the end (a dropped object stays in this phase);

and by the episode's outcome (success or failure). Each episode is also classed by how far it got: never reached
the object, reached it and never lifted it, lifted it and did not succeed, succeeded. A large gap in ``approach``
on failed episodes (the first steps of an episode, from initial states like the demos') says the policy does not
reproduce the demos on new initial states (generalisation); a gap only after the grasp says the carrying or
placing is off.
The expert is stateless (its action depends on the observation alone), so asking it at a state the policy reached
is exact. Prints markdown tables::

    python benchmarks/expert_gap.py RUNS/long/metaworld_bin-picking-v3/teacher_s0 \\
        RUNS/long/metaworld_bin-picking-v3/dp_s0 [--episodes 20] [--split validation]

``--expert`` adds the scripted policy itself as a row (its gap is 0 by construction: a check of the script).

``--probe-copy`` asks, at every chunk start of a policy's own rollout, whether the policy follows its previous
action rather than the observation: it queries the policy again at the same state with the previous actions
(``("mp", "prev_action")``, both entries) replaced by the expert's action there, and compares the second half of
each chunk (steps H/2+1..H, where the ProDMP boundary terms have died out, so what is left is the network's
choice) with the expert's action at the chunk's start state. If the gap falls when only the previous action is
the expert's, the policy copies its previous action. A policy that ignores the previous action (Diffusion
Policy) scores the same gap both ways: the control.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiStepActorWrapper

from torchrl_frmd import keys as K
from torchrl_frmd import tasks
from torchrl_frmd.data.collect import expert_action, metaworld_expert
from torchrl_frmd.envs import make_batched_env
from torchrl_frmd.evaluation import load_policy
from torchrl_frmd.evaluation.rollout import default_n_exec

PHASES = ("approach", "at object", "lifted")
OUTCOMES = ("no reach", "no lift", "lifted, failed", "succeeded")
NEAR, LIFT = 0.05, 0.02  # metres: hand-object distance of "at object", object rise of "lifted"


def scripted_policy(task: str):
    """MetaWorld's scripted policy of ``task`` (``"metaworld/bin-picking-v3"``), the one behind its demos."""
    spec = tasks.get_task(task)
    if spec.simulator != "metaworld":
        raise ValueError(f"{task}: no MetaWorld scripted policy for it (a {spec.simulator} task)")
    return metaworld_expert(spec)


def expert_actions(expert, obs: torch.Tensor) -> torch.Tensor:
    """The scripted policy's actions (T, D) at the current frames ``obs`` (T, S), clipped as demos are."""
    return torch.as_tensor(np.stack([expert_action(expert, o.double().numpy()) for o in obs]))


class ExpertActor(TensorDictModuleBase):
    """The scripted policy as a TorchRL actor (``--expert``): reads the newest frame of ``observation``."""

    def __init__(self, expert):
        super().__init__()
        self.expert = expert
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td):
        obs = td.get("observation")
        cur = obs[..., -1, :] if obs.dim() > 1 else obs
        act = expert_actions(self.expert, cur.reshape(-1, cur.shape[-1])).reshape(*cur.shape[:-1], -1)
        return td.set("action", act)


def episode(env, actor, expert, max_steps: int, probe=None) -> dict:
    """One episode: its outcome class and, per phase, the summed gap and step count; with ``probe`` (the policy
    inside ``actor``) also the copy probe's summed gaps over the chunk starts (module docstring)."""
    roll = env.rollout(max_steps, actor, break_when_any_done=True)[0]  # batch [1] -> one episode (T,)
    obs = roll.get("observation")
    cur = obs[:, -1] if obs.dim() == 3 else obs  # the newest frame of the stack
    act = roll.get("action").reshape(cur.shape[0], -1)
    ex = expert_actions(expert, cur)
    gap = (act - ex).abs().mean(-1)
    hand, obj = cur[:, 0:3], cur[:, 4:7]
    lifted = (obj[:, 2] - obj[0, 2]) > LIFT
    near = (hand - obj).norm(dim=-1) < NEAR
    # phases in time: before the first reach, from it to the first lift, from the first lift on
    reached, rose = near.cumsum(0) > 0, lifted.cumsum(0) > 0
    phase = torch.where(rose, 2, torch.where(reached, 1, 0))
    success = bool(roll.get(("next", "success")).any())
    outcome = 3 if success else (2 if lifted.any() else (1 if near.any() else 0))
    out = {"success": success, "outcome": outcome,
           "gap": [float(gap[phase == p].sum()) for p in range(3)],
           "steps": [int((phase == p).sum()) for p in range(3)]}
    if probe is not None:
        out["copy"] = copy_probe(probe, roll, ex)
    return out


def copy_probe(policy, roll, ex: torch.Tensor) -> tuple[float, float, int]:
    """``(summed gap as run, summed gap with the previous action := the expert's, chunk starts)``."""
    starts = (roll.get("counter").reshape(-1) == 1).nonzero().flatten()
    td = roll[starts].select(*policy.in_keys, strict=False).clone()
    swapped = td.clone()
    swapped.set(K.PREV_ACTION, ex[starts].unsqueeze(-2).expand_as(td.get(K.PREV_ACTION)).clone())
    swapped.set(K.NUM_PREV, torch.full_like(td.get(K.NUM_PREV), 2))  # two equal actions: no initial velocity
    swapped.set("is_init", torch.zeros_like(td.get("is_init")))
    gaps = []
    for batch in (td, swapped):
        chunk = policy(batch).get(K.ACTION_CHUNK)  # (n, H, D)
        late = chunk[:, chunk.shape[1] // 2:].mean(1)
        gaps.append(float((late - ex[starts]).abs().mean(-1).sum()))
    return gaps[0], gaps[1], int(starts.numel())


def run_rows(actor, expert, task: str, seeds: list[int], frame_stack: int, max_steps: int,
             probe=None) -> list[dict]:
    rows = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for seed in seeds:
            # batched even for one env: MultiStepActorWrapper caches a wrong chunk on an unbatched one (docs/data.md)
            env = make_batched_env(task, 1, seed=seed, frame_stack=frame_stack, max_steps=max_steps)
            try:
                rows.append(episode(env, actor, expert, max_steps, probe))
            finally:
                env.close()
    return rows


def table(results: dict[str, list[dict]]) -> str:
    head = ("| run | episodes | success | " + " | ".join(OUTCOMES) + " | "
            + " | ".join(f"gap {p}, success / failure" for p in PHASES) + " |")
    lines = [head, "|" + "---|" * (3 + len(OUTCOMES) + len(PHASES))]
    for name, rows in results.items():
        counts = [sum(r["outcome"] == k for r in rows) for k in range(len(OUTCOMES))]
        cells = []
        for p in range(len(PHASES)):
            parts = []
            for won in (True, False):
                g = sum(r["gap"][p] for r in rows if r["success"] == won)
                n = sum(r["steps"][p] for r in rows if r["success"] == won)
                parts.append(f"{g / n:.3f}" if n else "-")
            cells.append(" / ".join(parts))
        wins = sum(r["success"] for r in rows)
        lines.append(f"| {name} | {len(rows)} | {100 * wins / len(rows):.1f} % | "
                     + " | ".join(map(str, counts)) + " | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def copy_table(results: dict[str, list[dict]]) -> str:
    lines = ["| run | chunk starts | gap of the chunk's second half, as run | the same, previous action := expert's |",
             "|---|---|---|---|"]
    for name, rows in results.items():
        probes = [r["copy"] for r in rows if "copy" in r]
        if probes:
            n = sum(c[2] for c in probes)
            as_run, swapped = (sum(c[i] for c in probes) / n for i in (0, 1))
            lines.append(f"| {name} | {n} | {as_run:.3f} | {swapped:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="*", help="checkpoints or run directories (their best.pt), one row each")
    p.add_argument("--task", default=None, help="default: the task the first checkpoint was trained on")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--split", choices=("validation", "test"), default="validation")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--expert", action="store_true", help="add the scripted policy itself as a row (gap 0)")
    p.add_argument("--probe-copy", action="store_true",
                   help="also re-query each chunk with the previous action replaced by the expert's (copying)")
    args = p.parse_args(argv)
    if not args.runs and not args.expert:
        p.error("name at least one run, or --expert")
    if args.episodes < 1 or (args.max_steps is not None and args.max_steps < 1):
        p.error(f"--episodes and --max-steps must be >= 1, got {args.episodes} and {args.max_steps}")
    torch.set_num_threads(args.threads)
    seeds = (tasks.validation_seeds if args.split == "validation" else tasks.eval_seeds)(args.episodes)
    policies = [load_policy(run)[0].eval() for run in args.runs]
    task = args.task or next((getattr(pol, "task", None) for pol in policies), None)
    if task is None:
        p.error("the checkpoints name no task (or --expert alone): pass --task")
    try:
        expert = scripted_policy(task)  # a task without a scripted expert is named before any rollout
    except ValueError as e:
        p.error(str(e))
    limit = args.max_steps or tasks.get_task(task).max_steps
    results = {}
    for run, policy in zip(args.runs, policies):
        actor = MultiStepActorWrapper(policy, replan_interval=default_n_exec(policy))
        results[pathlib.Path(run).name] = run_rows(actor, expert, task, seeds, int(getattr(policy, "obs_frames", 3)),
                                                   limit, probe=policy if args.probe_copy else None)
    if args.expert:
        results["scripted expert"] = run_rows(ExpertActor(expert), expert, task, seeds, 1, limit)
    print(f"{task}, {args.episodes} {args.split} episodes (seeds {seeds[0]}+)\n")
    print(table(results))
    if args.probe_copy:
        print("\nCopy probe (mean |chunk - expert| per action dimension, at the chunk starts of each run):\n")
        print(copy_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

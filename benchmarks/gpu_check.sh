#!/usr/bin/env bash
# GPU readiness in one command (docs/benchmarks.md §GPU check): on a machine with one CUDA GPU and the project
# installed (`make setup`, or `pip install -e ".[all]"` beside a CUDA torch), in about 5-8 minutes:
#   1. the device, torch and CUDA versions;
#   2. 20 scripted reach-v3 demos (CPU, seconds);
#   3. the `paper` preset's teacher (6 layers, 256 wide, MPD's causal decoder) for STEPS optimiser steps on the GPU,
#      then FRMD distilled from it for STEPS/3 steps, and the paper-size Diffusion Policy for STEPS steps;
#      training-time rollouts are off: this checks the GPU path and its speed, not the policies;
#   4. latency at batch 1 on the GPU, FRMD (1 step) vs the teacher at 10 steps vs Diffusion Policy (DDIM 10),
#      interleaved in rounds in one process (torchrl_frmd.bench, synchronised clock reads);
#   5. ManiSkill's GPU-batched simulation (sim_backend="gpu", 64 envs, random actions): steps/s, if it starts.
#      The project has no batched ManiSkill EnvBase yet, so this is the simulator alone.
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]     # default runs/gpu_check; STEPS=300 ITERS=300 DEVICE=cuda by default
#   STEPS=5 ITERS=3 DEVICE=cpu bash benchmarks/gpu_check.sh runs/gpu_smoke    # a smoke run of the script on a CPU
#
# OUT_DIR must be new or a folder this script made before (it holds a .gpu_check marker) and nothing but what the
# script writes there (data, teacher, frmd, dp, gpu_check.log): only those are replaced, anything else is refused
# before any work. Everything printed also goes to OUT_DIR/gpu_check.log.
set -euo pipefail
OUT=${1:-runs/gpu_check}
STEPS=${STEPS:-300}
ITERS=${ITERS:-300}
DEVICE=${DEVICE:-cuda}
PY=${PYTHON:-python}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} RL_WARNINGS=${RL_WARNINGS:-0}

OWN=(.gpu_check gpu_check.log data teacher frmd dp)  # every entry this script writes into OUT
if [[ -L $OUT ]] || [[ -e $OUT && ! -d $OUT ]]; then
  echo "gpu_check: $OUT is a symbolic link or a file; give a new OUT_DIR" >&2; exit 2
fi
if [[ -d $OUT && -n $(ls -A "$OUT") ]]; then
  [[ -f $OUT/.gpu_check ]] || { echo "gpu_check: $OUT exists and was not made by this script; give a new OUT_DIR" >&2
                                exit 2; }
  for entry in "$OUT"/* "$OUT"/.[!.]*; do
    [[ -e $entry || -L $entry ]] || continue
    name=$(basename "$entry")
    if [[ ! " ${OWN[*]} " == *" $name "* ]]; then
      echo "gpu_check: $OUT holds $name, which this script did not write; move it out or give a new OUT_DIR" >&2
      exit 2
    fi
  done
  for name in "${OWN[@]}"; do rm -rf "${OUT:?}/$name"; done  # the previous check's own outputs only
fi
mkdir -p "$OUT"; touch "$OUT/.gpu_check"
exec > >(tee "$OUT/gpu_check.log") 2>&1
SECONDS=0
stamp() { echo "== [$SECONDS s] $*"; }

stamp "device"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
$PY -c "import torch, torchrl, tensordict; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
'available', torch.cuda.is_available(), '| torchrl', torchrl.__version__, '| tensordict', tensordict.__version__)"

stamp "collect 20 reach-v3 demos"
frmd collect --task metaworld/reach-v3 --num-demos 20 --out "$OUT/data" --no-progress

common=(--data "$OUT/data" --preset paper --device "$DEVICE" --eval-episodes 0 --no-progress --log-every 50)
stamp "teacher: paper preset, $STEPS steps"
frmd train teacher "${common[@]}" --out "$OUT/teacher" --steps "$STEPS" --warmup-steps $((STEPS / 10)) \
  --ckpt-every "$STEPS"
stamp "FRMD: distil $((STEPS / 3 + 1)) steps"
frmd train frmd "${common[@]}" --teacher "$OUT/teacher/checkpoints/last.pt" --out "$OUT/frmd" \
  --steps $((STEPS / 3 + 1)) --warmup-steps 0 --ckpt-every $((STEPS / 3 + 1)) --no-eval-at-start
stamp "Diffusion Policy: paper preset, $STEPS steps"
frmd train dp "${common[@]}" --out "$OUT/dp" --steps "$STEPS" --warmup-steps $((STEPS / 10)) --ckpt-every "$STEPS"
for r in teacher frmd dp; do
  echo "$r: $(tail -n 1 "$OUT/$r/logs/scalars/train/loss.csv" 2>/dev/null || echo 'no loss log') (step,loss)"
done

stamp "latency at batch 1 on $DEVICE"
$PY - "$OUT" "$DEVICE" "$ITERS" <<'PYEOF'
import sys

import torch

from torchrl_frmd.bench import hardware_string, policies_from_checkpoints, time_interleaved

out, device, iters = sys.argv[1], sys.argv[2], int(sys.argv[3])
specs = {"FRMD (1 step)": {"path": f"{out}/frmd/checkpoints/last.pt"},
         "MPD teacher (10 steps)": {"path": f"{out}/teacher/checkpoints/last.pt", "num_steps": 10},
         "Diffusion Policy (DDIM 10)": {"path": f"{out}/dp/checkpoints/last.pt", "num_steps": 10}}
policies, example = policies_from_checkpoints(specs)
policies = {k: p.to(device) for k, p in policies.items()}
stats = time_interleaved(policies, example.to(device), warmup=min(30, iters), iters=iters,
                         rounds=min(10, iters), threads=None if device.startswith("cuda") else 1)
print(hardware_string())
print("| policy | NFE | p50 ms | p90 ms | ratio to FRMD (p50) |")
print("|---|---|---|---|---|")
base = stats["FRMD (1 step)"].p50_ms
for name, s in stats.items():
    print(f"| {name} | {s.nfe} | {s.p50_ms:.3f} | {s.p90_ms:.3f} | {s.p50_ms / base:.2f} |")
if device.startswith("cuda"):
    print(f"max GPU memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")
PYEOF

stamp "ManiSkill GPU simulation"
$PY - <<'PYEOF' || echo "ManiSkill GPU simulation did not run (see the error above)"
import time

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the envs)
import torch

if not torch.cuda.is_available():
    raise SystemExit("no CUDA device: skipped")
env = gym.make("PickCube-v1", num_envs=64, obs_mode="state", control_mode="pd_joint_pos", sim_backend="gpu")
env.reset(seed=0)
steps = 100
t0 = time.perf_counter()
for _ in range(steps):
    env.step(env.action_space.sample())
torch.cuda.synchronize()
dt = time.perf_counter() - t0
print(f"PickCube-v1, 64 envs, sim_backend=gpu: {steps * 64 / dt:.0f} env steps/s ({dt / steps * 1e3:.1f} ms per batch)")
env.close()
PYEOF
stamp "done"

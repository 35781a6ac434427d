#!/usr/bin/env bash
# The budget study of docs/teacher.md (§Budget): the cpu-small teacher and Diffusion Policy trained to 30k optimiser
# steps on two medium tasks, with training-time rollouts on 20 *validation* episodes (seeds 200000+) every 2500
# steps. The cosine schedule spans the 30k steps, so each curve is one long run, not a set of short ones.
# Resumable: a finished run is skipped, an interrupted one resumes from its last.pt (checkpoints every 500: a session that ends mid-run loses at most 500 steps).
#
#   bash benchmarks/budget_curves.sh QUEUE [DATA_ROOT] [RUNS]
#
# QUEUE: a (the teachers), b (Diffusion Policy), pick (teacher then DP on PickCube), bin (the same on bin-picking),
# or one run's name (teacher_PickCube, dp_PickCube, teacher_bin-picking, dp_bin-picking).
#
# Run it from a snapshot of a commit, not from a working tree you edit: a run imports modules lazily (the simulator
# adapters at its first evaluation), so an edit made meanwhile reaches it half-way. For example:
#   git worktree add --detach SNAP HEAD && PYTHONPATH=SNAP nohup bash SNAP/benchmarks/budget_curves.sh pick ... &
#
# DATA_ROOT holds maniskill_PickCube-v1 and metaworld_bin-picking-v3 (100 expert demos each,
# `frmd collect --task T --num-demos 100 --out DATA_ROOT/<slug>`). One run is 2-4 h of one core on a 2-core CPU;
# the two queues run side by side, one single-thread process each.
set -euo pipefail
QUEUE=${1:?usage: budget_curves.sh a|b|pick|bin|RUN_NAME [DATA_ROOT] [RUNS]}
DATA=${2:-data}
RUNS=${3:-runs/budget}
mkdir -p "$RUNS"

run() {  # stage name dataset [field overrides...]
  local stage=$1 name=$2 data=$3; shift 3
  local out=$RUNS/$name extra=()
  [[ -f $out/DONE ]] && return 0
  [[ -f $out/checkpoints/last.pt ]] && extra=(--resume)
  frmd train "$stage" --data "$DATA/$data" --out "$out" --preset cpu-small --num-threads 1 \
    --steps 30000 --eval-every 2500 --eval-episodes 20 --ckpt-every 500 --no-progress "${extra[@]}" "$@" \
    && touch "$out/DONE"
}

P=maniskill_PickCube-v1
B=metaworld_bin-picking-v3
case $QUEUE in
  a) run teacher teacher_PickCube $P; run teacher teacher_bin-picking $B ;;
  b) run dp dp_PickCube $P; run dp dp_bin-picking $B ;;
  pick) run teacher teacher_PickCube $P; run dp dp_PickCube $P ;;
  bin) run teacher teacher_bin-picking $B; run dp dp_bin-picking $B ;;
  teacher_PickCube|dp_PickCube) run "${QUEUE%%_*}" "$QUEUE" $P ;;
  teacher_bin-picking|dp_bin-picking) run "${QUEUE%%_*}" "$QUEUE" $B ;;
  *) echo "unknown queue $QUEUE (a, b, pick, bin or a run name)" >&2; exit 2 ;;
esac

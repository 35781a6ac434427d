#!/usr/bin/env bash
# Does distillation help a blind teacher? (docs/frmd.md §With the blind teacher, its one step is already what
# distillation aims at). In every finished blind cell the teacher's one step already scores as its 10-step sampler,
# and where the suite's 1000 CD steps (lr 1e-4) moved the student's validation success at all they lowered it
# (bin-picking 100 -> 75 %, PickCube 70 -> 50 % after 500 steps), so `best.pt` stayed at step 0. This study
# separates the optimiser from the target: the suite's distillation of the two finished `cpu-long` teachers, with
# ONE change per row against it, 1 thread, training-time rollouts on 40 *validation* episodes (seeds 200000+)
# every 250 steps (evaluation draws no training randomness, so the base row trains as the suite's student did):
#
#   base     the suite's distillation (`--preset cpu-long --steps 1000 --warmup-steps 100`, lr 1e-4)
#   lr3e-5   a third of the learning rate: if the drop is optimiser noise, it shrinks
#   lr3e-4   three times it (the PullCube study's winner for a sighted teacher, docs/frmd.md)
#
# Then the table (benchmarks/summarize_runs.py). Resumable: a finished row is skipped, an interrupted one resumes
# from its last.pt (written every 250 steps).
#
#   bash benchmarks/cd_blind.sh RUNS_LONG [OUT]     # RUNS_LONG: the tier runs' results directory; OUT: runs/cd_blind
#
# RUNS_LONG/<slug>/teacher_s0 must be finished (the suite's task_result.json names the demos it trained on). A row
# is ~15-25 min of one core on a 2-core CPU (1000 CD steps and five 40-episode evaluations).
set -euo pipefail
shopt -s inherit_errexit  # a failure inside $(...) stops the script too
LONG=${1:?usage: cd_blind.sh RUNS_LONG [OUT]}
OUT=${2:-runs/cd_blind}
mkdir -p "$OUT"

data_of() {  # task dir -> the demos its suite run trained on
  python -c 'import json, sys; print(json.load(open(sys.argv[1]))["data_dir"])' "$1/task_result.json"
}

row() {  # slug name [field overrides...]
  local slug=$1 name=$2; shift 2
  local task_dir=$LONG/$slug out=$OUT/$slug/$name extra=()
  [[ -f $out/DONE ]] && return 0
  [[ -f $out/checkpoints/last.pt ]] && extra=(--resume)
  frmd distill --data "$(data_of "$task_dir")" --teacher "$task_dir/teacher_s0/checkpoints/best.pt" --out "$out" \
    --preset cpu-long --steps 1000 --warmup-steps 100 --eval-every 250 --eval-episodes 40 --ckpt-every 250 \
    --num-threads 1 --seed 0 --no-progress "${extra[@]}" "$@" && touch "$out/DONE"
}

SLUGS=(maniskill_PickCube-v1 metaworld_bin-picking-v3)
for slug in "${SLUGS[@]}"; do
  row "$slug" base
  row "$slug" lr3e-5 --lr 3e-5
  row "$slug" lr3e-4 --lr 3e-4
done
for slug in "${SLUGS[@]}"; do
  echo "## $slug"
  python "$(dirname "$0")/summarize_runs.py" "$OUT/$slug"/{base,lr3e-5,lr3e-4} --labels base "lr 3e-5" "lr 3e-4"
done

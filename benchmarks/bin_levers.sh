#!/usr/bin/env bash
# The bin-picking lever study of docs/teacher.md (§Budget): Diffusion Policy's 30k-step curve on bin-picking keeps
# rising past 15k (80 % at 15k, 90 % at 20k) while the teacher's peaks at 15k (55 %) and falls; DP's U-Net has four
# times the teacher's parameters. The `cpu-long` teacher (15k steps, one cosine schedule) on
# metaworld/bin-picking-v3 with ONE change per row against that baseline, 1 thread, training-time rollouts on 40
# *validation* episodes (seeds 200000+) every 2500 steps; then the table. The levers: the width (the paper's
# d_model 256: 4.24 M parameters, 2.4x the step time, docs/benchmarks.md) and regularisation (attention dropout
# 0.1 and MPD's 0.3; AdamW weight decay 0.1), the two explanations of a curve that falls after its peak: too little
# capacity or over-fitting 100 demos (the held-out loss of the 30k teachers points at the second, docs/teacher.md).
# Added 2026-12-25, and run first: a teacher that does not see the previous action. The base row's teacher copies
# it (with the observation fixed, replacing the previous action by the expert's turns its chunk into the
# expert's, docs/teacher.md §Copying the previous action); `--no-init-token` hides (y0, dy0) from the denoiser
# (the chunk still starts at y0 through the ProDMP boundary terms), which needs an absolute goal
# (`--no-relative-goal`), so the absolute goal alone is a row too. Since blind became the cpu-long default
# (2026-12-25), every other row names the base recipe explicitly (--relative-goal --init-token).
# Every evaluation also logs the loss on held-out demos (--heldout-data); at the end: the table, then each row's
# kept checkpoints scored on both sets (heldout_loss.py).
# Resumable: a finished row is skipped, an interrupted one resumes from its last.pt (written every 500 steps).
#
#   bash benchmarks/bin_levers.sh [DATA_ROOT] [RUNS]      # defaults: data, runs/bin_levers
#
# DATA_ROOT/metaworld_bin-picking-v3 holds `frmd collect --task metaworld/bin-picking-v3 --num-demos 100` (made
# here when absent). Run it from a snapshot of a commit (see benchmarks/budget_curves.sh). A row is ~1-1.5 h of one
# core on a 2-core CPU (d256 about 2.5 h).
set -euo pipefail
shopt -s inherit_errexit  # a failure inside $(...) stops the script too
DATA=${1:-data}
RUNS=${2:-runs/bin_levers}
TASK=metaworld/bin-picking-v3
mkdir -p "$RUNS" "$DATA"
source "$(dirname "$0")/demos.sh"  # collect_once: a partial dataset is never taken for a collected one

collected() {  # dir seed_base num_demos -> dir (collected once)
  local dir=$1
  collect_once "$dir" --task $TASK --num-demos "$3" --seed-base "$2" --no-progress
  echo "$dir"
}

row() {  # name [field overrides...]
  local name=$1; shift
  local out=$RUNS/$name extra=()
  [[ -f $out/DONE ]] && return 0
  [[ -f $out/checkpoints/last.pt ]] && extra=(--resume)
  frmd train teacher --data "$B" --out "$out" --preset cpu-long --num-threads 1 --eval-episodes 40 \
    --ckpt-every 500 --heldout-data "$H" --no-progress "${extra[@]}" "$@" && touch "$out/DONE"
}

# assignments: a failed collection stops the script here. H: 50 demos of other seeds, whose loss every
# evaluation logs beside the training demos' (--heldout-data, docs/data.md §5; the base row ran before it had it)
B=$(collected "$DATA/metaworld_bin-picking-v3" 0 100)
H=$(collected "$DATA/heldout_bin-picking-v3" 50000 50)
# Order: base, then the copying rows (blind, absgoal), then regularisation (the 30k teacher's training loss falls
# five-fold after its validation peak, docs/teacher.md), then the width (the longest row).
row base    --relative-goal --init-token  # baseline: the cpu-long teacher before 2026-12-25 (width 128, no
                                          # dropout, weight decay 1e-6, relative goal, the previous action seen)
row blind                                 # cpu-long as it is since 2026-12-25: --no-relative-goal --no-init-token
row absgoal --no-relative-goal --init-token  # the absolute goal alone (blind needs it; the previous action seen)
# the levers below change one thing against the base row (the recipe the study started from)
row drop01  --relative-goal --init-token --dropout-attn 0.1  # regularisation: attention dropout 0.1
row wd0.1   --relative-goal --init-token --weight-decay 0.1  # regularisation: AdamW weight decay 0.1 (~20 % shrink)
row drop03  --relative-goal --init-token --dropout-attn 0.3  # regularisation: MPD's attention dropout (Table II)
row d256    --relative-goal --init-token --d-model 256       # width: the paper's 256

ROWS=("$RUNS"/base "$RUNS"/blind "$RUNS"/absgoal "$RUNS"/drop01 "$RUNS"/wd0.1 "$RUNS"/drop03 "$RUNS"/d256)
python "$(dirname "$0")/summarize_runs.py" "${ROWS[@]}"
# every kept checkpoint's loss on the held-out demos beside the training demos' (benchmarks/heldout_loss.py)
for r in "${ROWS[@]}"; do
  echo "## $r"; python "$(dirname "$0")/heldout_loss.py" "$r" "$B" "$H"
done

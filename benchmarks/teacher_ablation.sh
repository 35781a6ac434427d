#!/usr/bin/env bash
# The teacher study of docs/teacher.md: one `frmd train-teacher` run per row, each the cpu-small preset with ONE
# field changed, 3000 steps, 1 thread, training-time rollouts on 40 *validation* episodes (seeds 200000+) at steps
# 1000 / 2000 / 3000; then the table.  Resumable: a finished row is skipped, an interrupted one resumes.
#
#   bash benchmarks/teacher_ablation.sh [DATA_ROOT] [RUNS]      # defaults: data, runs/teacher_ablation
#
# DATA_ROOT holds the datasets (100 scripted demos each; `frmd collect --task T --num-demos 100 --out ...`):
#   metaworld_dial-turn-v3, maniskill_PushCube-v1 and, for the demo-tail row, tail10_dial-turn
#   (`frmd collect --task metaworld/dial-turn-v3 --num-demos 100 --extra-steps 10 --out DATA_ROOT/tail10_dial-turn`).
# One row is ~10-25 min of one core on a 2-core CPU; rows of two invocations may run side by side.
set -euo pipefail
DATA=${1:-data}
RUNS=${2:-runs/teacher_ablation}
mkdir -p "$RUNS"

row() {  # name dataset [field overrides...]
  local name=$1 data=$2; shift 2
  local out=$RUNS/$name extra=()
  [[ -f $out/DONE ]] && return 0
  [[ -f $out/checkpoints/last.pt ]] && extra=(--resume)
  frmd train-teacher --data "$DATA/$data" --out "$out" --preset cpu-small --num-threads 1 --eval-episodes 40 \
    --no-progress "${extra[@]}" "$@" && touch "$out/DONE"
}

D=metaworld_dial-turn-v3
P=maniskill_PushCube-v1
row D_enc      $D                                              # baseline: cpu-small (encoder, sigma read-out, dropout 0)
row D_mpd01    $D --backbone transformer --dropout-attn 0.1    # the previous cpu-small: MPD's causal decoder
row D_mpd0     $D --backbone transformer --dropout-attn 0      # MPD's decoder without dropout
row D_enc_d01  $D --dropout-attn 0.1                           # encoder with dropout 0.1
row D_pool     $D --backbone encoder_pool                      # encoder, mean read-out
row D_tail10   tail10_dial-turn                                # demos recorded 10 steps past the first success
row P_enc      $P
row P_mpd01    $P --backbone transformer --dropout-attn 0.1

python "$(dirname "$0")/summarize_runs.py" "$RUNS"/D_* "$RUNS"/P_*
# evaluation-only rows (sampler steps, zero vs sampled initial latent) on the baseline's best.pt:
#   frmd evaluate RUNS/D_enc/checkpoints/best.pt --split validation --episodes 40 [--num-steps 1] [--exploration random]

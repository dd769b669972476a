#!/bin/bash
# The four-method Move Pen comparison of Table I at the size a 2-core CPU trains in about an
# hour (the GPU-scale run is in experiments/RESULTS.md). Every model is the `debug` size
# (≈0.2 M parameters) at 56² local views and a 64×128 ERP, trained from scratch on the same
# scripted-expert episodes for the same steps and seed; only PanoVLA's panorama encoder is
# pretrained (seg + depth) and frozen, as in the paper.
#
#   bash experiments/table1_cpu.sh [OUT_DIR] [EPISODES] [STEPS] [TRIALS_PER_SETTING]
#   PANO_H=128 METHODS=panovla bash experiments/table1_cpu.sh runs/table1_cpu_erp128
#       (a larger ERP for the panorama methods; pi05 never sees it)
set -euo pipefail
D=${1:-runs/table1_cpu}
EPISODES=${2:-150}
STEPS=${3:-2000}
TRIALS=${4:-15}
PANO_H=${PANO_H:-64}
METHODS=${METHODS:-pi05 pi05_pano pi05_stacked_pano panovla}
PY=${PY:-.venv/bin/python}
mkdir -p "$D"
step() { echo "### $(date -u +%H:%M:%S) $*"; }

step "collect $EPISODES training and 90 held-out episodes"
$PY -m experiments.collect --task move_pen --episodes "$EPISODES" --out "$D/data" \
  --image-size 56 --pano-height "$PANO_H" --seed 0
$PY -m experiments.collect --task move_pen --episodes 90 --out "$D/heldout" \
  --image-size 56 --pano-height "$PANO_H" --seed 200000
$PY -c "from pathlib import Path; from experiments.demo import build_tokenizer; \
build_tokenizer(Path('$D/data'))"
$PY -m data_pipeline.stats "$D/data"

step "pretrain the tiny panorama encoder"
$PY -m experiments.pretrain_pano --data "$D/data" --out "$D/pano_encoder" --variant tiny \
  --pano-height "$PANO_H" --steps 1500 --batch 16

COMMON=(data.source=dataset "data.dataset=$D/data" data.num_workers=0 model.max_token_len=96
  model.image_size=56,56 "model.pano_size=$PANO_H,$((2 * PANO_H))" model.pano_token_grid=4,8
  model.action_horizon=32 batch_size_per_device=32 "num_train_steps=$STEPS" save_every=500
  log_every=100 frozen=pano_encoder overwrite=true)
RUNS=()
for m in $METHODS; do
  step "train $m for $STEPS steps"
  extra=()
  [ "$m" = panovla ] && extra=("pano_encoder=$D/pano_encoder")
  $PY -m experiments.train --config "debug_$m" --no-progress "${COMMON[@]}" "${extra[@]}" \
    "checkpoint_dir=$D/$m"
  RUNS+=("$D/$m")
done

step "offline: held-out action error and first-turn direction"
$PY -m experiments.offline_eval --checkpoint "${RUNS[@]}" --data "$D/heldout" \
  --out "$D/offline" || echo "offline evaluation failed (see above)"

step "closed loop: $TRIALS trials per setting in batched MJX"
$PY -m experiments.evaluate --checkpoint "${RUNS[@]}" --task move_pen --trials "$TRIALS" \
  --envs "$TRIALS" --max-steps 300 --video-envs 3 --out "$D/eval"
step done

#!/bin/bash
# The four-method Move Pen comparison of Table I at the size a 2-core CPU trains: the CPU recipe
# (`cpu_<method>_move_pen`: the tiny geometry with a 128-wide action expert, the state as a
# prefix token and on every action token, a decaying learning rate; ≈ 0.85 M parameters, nothing
# frozen, all trained from scratch) on the same scripted-expert episodes for the same steps and
# seed, 28² local views and a 16×32 ERP unless PANO_H says otherwise. Closed loop in the plain-MuJoCo twin under the paper's
# protocol (15 trials per task), offline figures on held-out episodes. `priv` adds the
# privileged-state pi05 (object positions in the state's padding): the learner's own ceiling.
#
#   bash experiments/table1_cpu.sh [OUT_DIR] [EPISODES] [STEPS]
#   PANO_H=32 METHODS="priv panovla" bash experiments/table1_cpu.sh runs/table1_cpu_erp32
set -euo pipefail
D=${1:-runs/table1_cpu}
EPISODES=${2:-60}
STEPS=${3:-6000}
PANO_H=${PANO_H:-16}
METHODS=${METHODS:-priv pi05 pi05_pano pi05_stacked_pano panovla}
PY=${PY:-.venv/bin/python}
mkdir -p "$D"
step() { echo "### $(date -u +%H:%M:%S) $*"; }

step "collect $EPISODES training and 30 held-out episodes"
$PY -m experiments.collect --task move_pen --episodes "$EPISODES" --out "$D/data" \
  --image-size 28 --pano-height "$PANO_H" --seed 0
$PY -m experiments.collect --task move_pen --episodes 30 --out "$D/heldout" \
  --image-size 28 --pano-height "$PANO_H" --seed 200000
$PY -m data_pipeline.prompt_vocab "$D/data"
$PY -m data_pipeline.stats "$D/data"

RUNS=()
for m in $METHODS; do
  cfg=$m extra=()
  if [ "$m" = priv ]; then cfg=pi05 extra=(data.privileged_state=true); fi
  step "train $m for $STEPS steps"
  $PY -m experiments.train --config "cpu_${cfg}_move_pen" --no-progress "data.dataset=$D/data" \
    "model.pano_size=$PANO_H,$((2 * PANO_H))" "num_train_steps=$STEPS" \
    "optimizer.decay_steps=$STEPS" "save_every=$STEPS" "checkpoint_dir=$D/$m" overwrite=true \
    "${extra[@]}"
  RUNS+=("$D/$m")
done

step "offline: held-out action error and first-turn direction"
OFFLINE=()
for r in "${RUNS[@]}"; do [ "$(basename "$r")" = priv ] || OFFLINE+=("$r"); done
$PY -m experiments.offline_eval --checkpoint "${OFFLINE[@]}" --data "$D/heldout" \
  --out "$D/offline" || echo "offline evaluation failed (see above)"

step "closed loop: the paper's protocol in the plain-MuJoCo twin"
for r in "${RUNS[@]}"; do
  $PY -m experiments.evaluate --checkpoint "$r" --task move_pen --envs 15 --backend twin \
    --video-envs 3 --out "$D/eval_$(basename "$r")"
done
step done

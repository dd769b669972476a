#!/bin/bash
# Table I's Move Pen comparison at the `small` tier (≈ 6-9 M parameters, 56² local views, a
# 64×128 ERP), sized for one 10-minute call on one GPU: collect the scripted-expert episodes,
# fit the prompt vocabulary and norm stats, then per method train `small_<method>_move_pen` from
# scratch and evaluate it in closed loop (plain-MuJoCo twins, cameras and policy on the GPU).
# Methods run in order until DEADLINE seconds would be passed (estimated from the previous
# method's duration); finished methods' results stay. `priv` is the privileged-state pi05
# (object positions in the state's padding), the check that the learner itself works.
#
#   bash experiments/table1_small.sh [OUT_DIR]
#   EPISODES=60 STEPS=3000 TRIALS=15 DEADLINE=540 METHODS="priv pi05 panovla" bash ...
set -uo pipefail
D=${1:-runs/table1_small}
EPISODES=${EPISODES:-60}
STEPS=${STEPS:-3000}
TRIALS=${TRIALS:-15}
DEADLINE=${DEADLINE:-540}
METHODS=${METHODS:-priv pi05 panovla pi05_pano pi05_stacked_pano}
PY=${PY:-python3}
mkdir -p "$D"
T0=$(date +%s)
step() { echo "### $(( $(date +%s) - T0 )) s: $*"; }

step "collect $EPISODES Move Pen episodes"
$PY -m experiments.collect --task move_pen --episodes "$EPISODES" --out "$D/data" \
  --image-size 56 --pano-height 64 --seed 0 || exit 1
$PY -m data_pipeline.prompt_vocab "$D/data" || exit 1
$PY -m data_pipeline.stats "$D/data" || exit 1

last=0
for m in $METHODS; do
  now=$(( $(date +%s) - T0 ))
  if (( now + last > DEADLINE )); then
    step "skip $m: $now s used, the last method took $last s, deadline $DEADLINE s"
    continue
  fi
  start=$(date +%s)
  cfg=$m extra=()
  if [ "$m" = priv ]; then cfg=pi05 extra=(data.privileged_state=true); fi
  step "train small_${cfg}_move_pen ($m) for $STEPS steps"
  $PY -m experiments.train --config "small_${cfg}_move_pen" --no-progress "data.dataset=$D/data" \
    "num_train_steps=$STEPS" "optimizer.decay_steps=$STEPS" "save_every=$STEPS" \
    "checkpoint_dir=$D/$m" "data.num_workers=${WORKERS:-0}" overwrite=true "${extra[@]}" \
    || { step "train $m failed"; continue; }
  step "closed loop $m: $TRIALS trials per setting"
  $PY -m experiments.evaluate --checkpoint "$D/$m" --task move_pen --trials "$TRIALS" \
    --envs "$TRIALS" --backend twin --video-envs 0 --out "$D/eval_$m" || step "eval $m failed"
  last=$(( $(date +%s) - start ))
done
step done

#!/bin/bash
# Table I's Move Pen comparison on one GPU, sized for one 10-minute device call: collect the
# scripted-expert episodes (with DART action noise unless NOISE is empty), fit the prompt
# vocabulary and norm stats, train every method at once (one process each, sharing the card:
# models this small leave a GPU mostly idle, so concurrent runs cost little more than one), then
# evaluate each in closed loop (plain-MuJoCo twins, cameras and policy on the GPU) unless EVAL=0.
# `priv` is the privileged-state pi05 (object positions in the state's padding): the check that
# the learner itself works. `panovla_pre` is PanoVLA with the paper's panorama encoder recipe:
# pretrained on these episodes' ERP segmentation and depth (experiments.pretrain_pano,
# PRETRAIN_STEPS steps) and frozen; its training starts once the pretraining is done. TIER
# picks the recipe: `small` (≈ 6-9 M parameters, 56² local views, 64×128 ERP), `cpu` (the
# 2-core CPU recipe, 28² views, 16×32 ERP, here for more steps than a CPU gives) or `kp`
# (experiments/configs.py's kp tier: the CPU model on a pretrained keypoint encoder at 56²,
# 64×128 ERP, the first frames weighted). With PACK=DIR each run directory (assets, latest
# checkpoint) is packed into DIR/<method>.tar.gz, one file per method, to bring back from a
# machine that keeps no disk (without the optimizer moments: what evaluation and serving read).
#
#   bash experiments/table1_small.sh [OUT_DIR]
#   TIER=cpu STEPS=12000 EVAL=0 PACK=$OUT METHODS="priv panovla" bash ... /tmp/t1
#   TIER=cpu PANO_H=64 GRID=8,16 bash ...       (the CPU recipe with a 64x128 ERP)
#   METHODS="panovla_pre early=panovla_pre" EXTRA_early="data.early_frames=4 data.early_repeat=20"
#                                               (NAME=METHOD: METHOD's run with EXTRA_NAME added)
#   TIER=kp EPISODES=180 NOISE= STEPS=16000 METHODS="pi05 panovla_pre pi05_pano pi05_stacked_pano" \
#     EXTRA="image_encoder=$PWD/runs/keypoint_encoder/encoder" bash ...
#                                               (the image recipe of RESULTS.md's G8, on the encoder
#                                               experiments/keypoint_encoder.sh saves; two methods
#                                               a call, one training seed each, on an H100/H200)
set -uo pipefail
D=${1:-runs/table1_small}
TIER=${TIER:-small}
EPISODES=${EPISODES:-60}
STEPS=${STEPS:-3000}
TRIALS=${TRIALS:-15}
NOISE=${NOISE-0.02,0.02,0.1}
EVAL=${EVAL:-1}
TRAIN_TIMEOUT=${TRAIN_TIMEOUT:-420}
# A run cut at TRAIN_TIMEOUT keeps its last save: eight a run, since G9 (RESULTS.md) lost 1,500
# steps at a quarter's interval.
SAVE_EVERY=${SAVE_EVERY:-$(( (STEPS + 7) / 8 ))}
METHODS=${METHODS:-priv pi05 panovla pi05_pano pi05_stacked_pano}
PRETRAIN_STEPS=${PRETRAIN_STEPS:-1000}
PY=${PY:-python3}
case "$TIER" in
  small) tier_image=56 tier_pano=64 tier_grid=8,16 tier_encoder=small ;;
  cpu) tier_image=28 tier_pano=16 tier_grid=2,4 tier_encoder=tiny ;;
  kp) tier_image=56 tier_pano=64 tier_grid=8,16 tier_encoder=tiny ;;
  *) echo "TIER must be small, cpu or kp, got $TIER" >&2; exit 2 ;;
esac
# IMAGE (local views' side), PANO_H (ERP height) and GRID (the panorama adapter's pooled
# rows,cols) override the tier's; EXTRA adds overrides to every run (space-separated), and
# COLLECT_ARGS flags to the collection (e.g. "--grasp-dwell 10").
IMAGE=${IMAGE:-$tier_image}
PANO_H=${PANO_H:-$tier_pano}
GRID=${GRID:-$tier_grid}
read -r -a extra_all <<<"${EXTRA:-}"
read -r -a collect_args <<<"${COLLECT_ARGS:-}"
mkdir -p "$D"
T0=$(date +%s)
step() { echo "### $(( $(date +%s) - T0 )) s: $*"; }

# DATA=DIR trains on a dataset collected beforehand (e.g. on a CPU, carried to the device, with
# its prompt vocabulary and norm stats) instead of collecting EPISODES here; its views must be
# IMAGE² and its ERP PANO_H high.
if [ -n "${DATA:-}" ]; then
  [ -e "$DATA/manifest.json" ] || { echo "DATA=$DATA: no manifest.json there" >&2; exit 2; }
  ln -sfn "$(realpath "$DATA")" "$D/data"
  step "train on $DATA ($(grep -o '"num_episodes": *[0-9]*' "$DATA/manifest.json"))"
else
  noise=()
  if [ -n "$NOISE" ]; then noise=(--action-noise "$NOISE"); fi
  step "collect $EPISODES Move Pen episodes at ${IMAGE}² / ERP ${PANO_H}, action noise '${NOISE}' ${COLLECT_ARGS:-}"
  # COLLECT_WORKERS processes run and render the attempts (the dataset does not depend on it:
  # 180 episodes took 65-97 s with 7 on a 16-core GPU host, 190 s in one); the card idles.
  JAX_PLATFORMS=cpu $PY -m experiments.collect --task move_pen --episodes "$EPISODES" \
    --out "$D/data" --image-size "$IMAGE" --pano-height "$PANO_H" --seed 0 "${noise[@]}" \
    "${collect_args[@]}" \
    --workers "${COLLECT_WORKERS:-$(( $(nproc) > 2 ? $(nproc) / 2 : 1 ))}" >"$D/collect.log" 2>&1 \
    || { tail -5 "$D/collect.log"; exit 1; }
  tail -6 "$D/collect.log"
fi
[ -e "$D/data/tokenizer.model" ] || $PY -m data_pipeline.prompt_vocab "$D/data" || exit 1
[ -e "$D/data/norm_stats.json" ] || $PY -m data_pipeline.stats "$D/data" || exit 1

n=$(wc -w <<<"$METHODS")
# WORKERS: grain worker processes per run (default 2). On an H200 (jax 0.11.2, 2026-12-24) three
# cpu-tier runs at once trained at 44-48 steps/s each with 2 workers, against 12-20 in-process
# (WORKERS=0; 2026-12-23, H100). Workers start without the accelerator (data_pipeline.loader).
# Each process may take its share of the card's memory (JAX preallocates 75% by default).
# MEM_FRACTION overrides the share, for several of these scripts on one card.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM_FRACTION:-$(python3 -c "print(round(0.9 / $n, 3))")}
# TRAIN_UNTIL (epoch seconds) ends training at a wall-clock deadline, whatever collection took.
if [ -n "${TRAIN_UNTIL:-}" ]; then TRAIN_TIMEOUT=$((TRAIN_UNTIL - $(date +%s))); fi
T_TRAIN=$(date +%s)  # a run that waits for the pretraining gets what is left of TRAIN_TIMEOUT
# One pretraining of the panorama encoder for every run based on panovla_pre, in the background;
# those runs wait for its flag file (pretrain.done, or pretrain.failed: they stop).
rm -f "$D/pretrain.done" "$D/pretrain.failed"
if grep -qw panovla_pre <<<"$METHODS"; then
  step "pretrain the panorama encoder, $PRETRAIN_STEPS steps (log $D/pretrain.log)"
  { $PY -m experiments.pretrain_pano --data "$D/data" --out "$D/pano_encoder" \
      --variant "$tier_encoder" --pano-height "$PANO_H" --steps "$PRETRAIN_STEPS" --batch 32 \
      --max-frames 4000 --save-every "$PRETRAIN_STEPS" --overwrite >"$D/pretrain.log" 2>&1 \
      && touch "$D/pretrain.done" || touch "$D/pretrain.failed"; } &
fi
wait_pretrain() {
  until [ -e "$D/pretrain.done" ] || [ -e "$D/pretrain.failed" ]; do sleep 2; done
  [ -e "$D/pretrain.done" ] || { echo "the pretraining failed: $D/pretrain.log"; return 1; }
}
pids=()
names=()
for spec in $METHODS; do
  m=${spec%%=*} base=${spec#*=}  # NAME=METHOD, or METHOD alone
  names+=("$m")
  v="EXTRA_$m"
  read -r -a extra_own <<<"${!v:-}"
  cfg=$base extra=() before=true
  if [ "$base" = priv ]; then cfg=pi05 extra=(data.privileged_state=true); fi
  if [ "$base" = panovla_pre ]; then
    cfg=panovla extra=("pano_encoder=$D/pano_encoder" frozen=pano_encoder) before=wait_pretrain
  fi
  step "train ${TIER}_${cfg}_move_pen ($m) for $STEPS steps (log $D/train_$m.log)"
  { $before && timeout "$((TRAIN_TIMEOUT - $(date +%s) + T_TRAIN))" $PY -m experiments.train \
    --config "${TIER}_${cfg}_move_pen" \
    --no-progress "data.dataset=$D/data" "model.pano_size=$PANO_H,$((2 * PANO_H))" \
    "model.image_size=$IMAGE,$IMAGE" "model.pano_token_grid=$GRID" "num_train_steps=$STEPS" \
    "optimizer.decay_steps=$STEPS" "save_every=$SAVE_EVERY" "checkpoint_dir=$D/$m" \
    "data.num_workers=${WORKERS:-2}" overwrite=true "${extra[@]}" "${extra_all[@]}" \
    "${extra_own[@]}"; \
  } >"$D/train_$m.log" 2>&1 &
  pids+=($!)
done
i=0
for m in "${names[@]}"; do
  if wait "${pids[$i]}"; then step "train $m done: $(grep '"step"' "$D/train_$m.log" | tail -1)"
  else step "train $m failed or timed out:"; tail -3 "$D/train_$m.log"; fi
  i=$((i + 1))
done

for m in "${names[@]}"; do
  [ -d "$D/$m/checkpoints" ] || continue
  if [ "$EVAL" = 1 ]; then
    step "closed loop $m: $TRIALS trials per setting"
    $PY -m experiments.evaluate --checkpoint "$D/$m" --task move_pen --trials "$TRIALS" \
      --envs "$TRIALS" --backend twin --video-envs 0 --out "$D/eval_$m" 2>&1 | grep -v -i warn \
      | tail -4 || step "eval $m failed"
  fi
  if [ -n "${PACK:-}" ]; then
    mkdir -p "$PACK"
    last=$(ls "$D/$m/checkpoints" | sort -n | tail -1) also=()
    if [ -e "$D/pretrain.done" ]; then also=(pano_encoder/encoder.json pano_encoder/predictions.png); fi
    # What evaluation and serving read (params, meta), not the optimizer moments (2x params).
    tar -czf "$PACK/$m.tar.gz" -C "$D" --exclude opt_state "$m/assets" "$m/run.json" \
      "$m/metrics.jsonl" "$m/checkpoints/$last" "${also[@]}" && step "packed $m (step $last): $(du -h "$PACK/$m.tar.gz" | cut -f1)"
  fi
done
step done

#!/bin/bash
# The pretrained local-view encoder of the image recipe that completes Move Pen (RESULTS.md, G1,
# G2, G8): collect pen-shifted scripted-expert episodes (each frame before the grasp rendered
# with the pen moved by up to 0.12 m, the actions untouched, so where the pen is in the image
# cannot be read off the robot's motion), then fit the keypoint encoder kp64x32d1-relu to place
# the pen in the front view (experiments.probe_views, its keypoint head on the frames near the
# pen) and save it for a policy's `image_encoder=DIR model.siglip_variant=kp64x32d1-relu`.
# 20,000 steps took 56-97 s on one H100/H200 (held-out near median 1.25-1.38 cm, 77-80% within
# 3 cm); a 2-core CPU gets about 3,000 steps in 15 minutes, which placed the pen to 3.7 cm.
#
#   bash experiments/keypoint_encoder.sh [OUT_DIR]        (OUT_DIR/encoder: the saved encoder)
#   EPISODES=12 HELDOUT=4 STEPS=20 bash experiments/keypoint_encoder.sh /tmp/kp   (a smoke run)
#   PACK=$OUT bash experiments/keypoint_encoder.sh        (also OUT/keypoint_encoder.tar.gz: the
#                                                         encoder and its probe figures, to bring
#                                                         back from a machine that keeps no disk)
# Run it before table1_small.sh, not beside it: on one 16-core host (H200, 2026-12-25) this
# collection and the policy's, run at once, took 326 s and 208 s, about twice their time alone,
# and left the training a third of its call.
set -uo pipefail
D=${1:-runs/keypoint_encoder}
EPISODES=${EPISODES:-180}  # pen-shifted episodes collected (the last HELDOUT held out)
HELDOUT=${HELDOUT:-30}
IMAGE=${IMAGE:-56}  # the local views' side, as the policy's model.image_size
STEPS=${STEPS:-20000}
PY=${PY:-python3}
mkdir -p "$D"
T0=$(date +%s)
step() { echo "### $(( $(date +%s) - T0 )) s: $*"; }
if [ ! -e "$D/data/manifest.json" ]; then
  step "collect $EPISODES pen-shifted Move Pen episodes at ${IMAGE}² (log $D/collect.log)"
  JAX_PLATFORMS=cpu $PY -m experiments.collect --task move_pen --episodes "$EPISODES" \
    --out "$D/data" --image-size "$IMAGE" --seed 0 --shift-target 0.12 \
    --workers "${COLLECT_WORKERS:-$(( $(nproc) > 2 ? $(nproc) / 2 : 1 ))}" >"$D/collect.log" 2>&1 \
    || { tail -5 "$D/collect.log"; exit 1; }
fi
step "fit the keypoint encoder, $STEPS steps (log $D/probe.log)"
$PY -m experiments.probe_views --data "$D/data" --heldout-episodes "$HELDOUT" \
  --variant kp64x32d1-relu --lr 3e-3 --head keypoints --body pen --train-near \
  --steps "$STEPS" --batch 64 --save-encoder "$D/encoder" --out "$D/probe.json" \
  >"$D/probe.log" 2>&1 || { tail -5 "$D/probe.log"; exit 1; }
grep -v -i warn "$D/probe.log" | tail -4
step "saved $D/encoder"
if [ -n "${PACK:-}" ]; then
  mkdir -p "$PACK"
  tar -czf "$PACK/keypoint_encoder.tar.gz" -C "$D" encoder probe.json \
    && step "packed $PACK/keypoint_encoder.tar.gz: $(du -h "$PACK/keypoint_encoder.tar.gz" | cut -f1)"
fi

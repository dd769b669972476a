#!/bin/bash
# The model benchmarks of issues 9 and 16 on one GPU: the variants not yet timed, each beside its
# baseline (each command is cut at its own timeout, so one stall cannot take the call; PART
# splits the round into device calls of under 10 minutes). Rounds 1-7's commands are in
# BENCHMARKS.md with their figures.
#
#   PART=model bash experiments/bench_gpu.sh [RESULTS_DIR]   (from the repository root)
#   PART=sim bash experiments/bench_gpu.sh [RESULTS_DIR]
#   PART=system bash experiments/bench_gpu.sh [RESULTS_DIR]
#
# Each bench_model call times its variants in one process from the same parameters and inputs
# and reports every variant's difference from the first (sampled actions; first-step loss and
# gradient norm; per-leaf gradient norms): the full-size check that the fused paths compute the
# reference function. Variants that fail (e.g. a kernel cuDNN rejects) are reported and skipped.
set -o pipefail
R=${1:-runs/bench_gpu}
mkdir -p "$R"
export PYTHONUNBUFFERED=1
# JAX takes 75% of the card by default; the 80 GB question needs nearly all of it.
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.95}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
SAVEABLE="model.remat_policy=dots_with_no_batch_dims_saveable"
run() { echo "### $(date -u +%H:%M:%S) $*"; timeout "${STEP_TIMEOUT:-240}" python3 -m experiments.bench_model "$@"; }

# Round 8: what round 7 (BENCHMARKS.md) left. The unrolled flow won sampling and is now the
# full-size default; the remat policy that saves matmul outputs won the paper's step on an H200
# (-11%) but needs 112 GiB there, more than an H100 has. Still untimed: that policy on pi05
# with every parameter trainable (target 3a, batch 32). Each bench_model process spends about
# 100 s on start-up and weights, each compile about 60 s. PART picks the commands: "model" (the
# pi05 pair, about 280 s), "sim" (about 240 s), "system" (bench_gpu_system.sh, about 300 s);
# empty runs model and sim.
PART=${PART:-}
if [ "$PART" = system ]; then
  bash "$(dirname "$0")/bench_gpu_system.sh" "$R/system"
  exit
fi
if [ "$PART" != sim ]; then
  # Target 3a: pi05, all 3.35 B parameters trainable, forward+backward at batch 32 (round 3:
  # 1059.2 ms, 30.2 samples/s with cuDNN in Gemma and SigLIP, now `auto`).
  STEP_TIMEOUT=${STEP_TIMEOUT_TRAIN:-280} run --config pi05 --batch 32 --steps 3 --modes fwdbwd \
    --out "$R/pi05_fwdbwd.json" --variants "auto_saveable:$SAVEABLE;auto:"
fi
if [ "$PART" != model ]; then
  # Target 4: the simulator at batch 1024 (3 local views at 224², ERP 256×512), the full cast
  # beside the per-tile culled renderer. Round 7's culling lost 3x: some tile always
  # overflowed K = 8, so every batch fell back to the full cast. Now the overflowing tiles are
  # cast in full in place (F = 32 or 96 per camera and type) and candidates are picked by rank,
  # not top_k: prediction, 43 -> about 20 tests a ray at K = 4, so 1.5-2x the full cast.
  echo "### $(date -u +%H:%M:%S) bench_sim"
  timeout "${STEP_TIMEOUT_SIM:-300}" python3 -m experiments.bench_sim --batch 1024 --steps 10 \
    --tile 8 --max-candidates 4 --spill-tiles 32 96 --out "$R/sim.json"
fi

#!/bin/bash
# The model benchmarks of issues 9 and 16 on one GPU: the variants not yet timed, each beside its
# baseline (each command is cut at its own timeout, so one stall cannot take the call; with an
# empty compilation cache the whole takes about 14 minutes, so PART splits it into two device
# calls). Rounds 1-6's commands are in BENCHMARKS.md with their figures.
#
#   PART=model bash experiments/bench_gpu.sh [RESULTS_DIR]   (from the repository root)
#   PART=sim bash experiments/bench_gpu.sh [RESULTS_DIR]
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
FLOW_UNROLL="model.flow_unroll=true"
SAVEABLE="model.remat_policy=dots_with_no_batch_dims_saveable"
run() { echo "### $(date -u +%H:%M:%S) $*"; timeout "${STEP_TIMEOUT:-240}" python3 -m experiments.bench_model "$@"; }

# Round 7: what rounds 5 and 6 cut (BENCHMARKS.md). Each bench_model process spends about
# 100 s on start-up and weights before its first compile (H200), and each compile takes about
# 55-60 s, so a command needs 100 s plus 65-70 s per variant. Rounds 4-6 timed the baselines
# (`auto`) three times and every cut took the variant behind them, so the untimed variant now
# comes first. The simulator at batch 1024 needs about 85 s per configuration (round 6). PART
# picks the commands: "model" (the two bench_model calls, about 560 s) or "sim" (about 280 s),
# one device call each; empty runs both.
PART=${PART:-}
if [ "$PART" != sim ]; then
  # Target 1 (action latency, batch 1, 10 flow steps): the flow steps unrolled, then the
  # default sampler (einsum in Gemma, cuDNN in SigLIP: 31.43 ms on an H200 in round 6).
  STEP_TIMEOUT=${STEP_TIMEOUT_SAMPLE:-280} run --config panovla --modes sample \
    --out "$R/panovla_sample.json" \
    --variants "auto_unroll:$FLOW_UNROLL;auto:"
  # Target 3b (the paper's recipe, batch 64): the remat policy that saves the matmul outputs,
  # then auto (cuDNN in both: 1755 ms, MFU 37.5% on an H200 in round 6).
  STEP_TIMEOUT=${STEP_TIMEOUT_TRAIN:-280} run --config panovla --batch 64 --steps 3 --modes step \
    --out "$R/panovla_step.json" \
    --variants "auto_saveable:$SAVEABLE;auto:"
fi
if [ "$PART" != model ]; then
  # Target 4: the simulator at batch 1024 (3 local views at 224², ERP 256×512), the full cast
  # beside the per-tile culled renderer.
  echo "### $(date -u +%H:%M:%S) bench_sim"
  timeout "${STEP_TIMEOUT_SIM:-300}" python3 -m experiments.bench_sim --batch 1024 --steps 10 \
    --tile 8 16 --max-candidates 8 --out "$R/sim.json"
fi

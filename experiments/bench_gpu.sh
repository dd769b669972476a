#!/bin/bash
# The model benchmarks of issues 9 and 16 on one GPU: the variants not yet timed, each beside its
# baseline, in one go (under 10 minutes of compiling and timing on an H100 with an empty
# compilation cache; each command is cut at its own timeout, so one stall cannot take the call).
# Rounds 1-5's commands are in BENCHMARKS.md with their figures.
#
#   bash experiments/bench_gpu.sh [RESULTS_DIR]        (from the repository root)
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

# Round 6: what round 5's cuts left (BENCHMARKS.md). Each bench_model process spends about
# 100 s on start-up and weights before its first compile (H200, round 5), and each compile takes
# about 60 s, so a command's timeout must cover that plus 60-70 s per variant.
# Target 1 (action latency, batch 1, 10 flow steps): the default sampler (einsum in Gemma under
# "auto", cuDNN in SigLIP) against the same with the flow steps unrolled.
STEP_TIMEOUT=${STEP_TIMEOUT_SAMPLE:-240} run --config panovla --modes sample \
  --out "$R/panovla_sample.json" \
  --variants "auto:;auto_unroll:$FLOW_UNROLL"
# Target 3b (the paper's recipe, batch 64): auto (cuDNN in both: rounds 4 and 5's winner)
# against auto with the remat policy that saves the matmul outputs.
STEP_TIMEOUT=${STEP_TIMEOUT_TRAIN:-240} run --config panovla --batch 64 --steps 3 --modes step \
  --out "$R/panovla_step.json" \
  --variants "auto:;auto_saveable:$SAVEABLE"
# Target 4: the simulator at batch 1024 (3 local views at 224², ERP 256×512), the full cast
# beside the per-tile culled renderer.
echo "### $(date -u +%H:%M:%S) bench_sim"
timeout "${STEP_TIMEOUT_SIM:-100}" python3 -m experiments.bench_sim --batch 1024 --steps 10 \
  --tile 8 16 --max-candidates 8 --out "$R/sim.json"

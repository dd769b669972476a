#!/bin/bash
# The model benchmarks of issues 9 and 16 on one GPU: the variants not yet timed, each beside its
# baseline, in one go (under 10 minutes of compiling and timing on an H100 with an empty
# compilation cache; each command is cut at its own timeout, so one stall cannot take the call).
# Rounds 1-3's commands are in BENCHMARKS.md with their figures.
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
FUSED="model.attn_impl=cudnn,model.vision_attn_impl=cudnn"
FLOW_UNROLL="model.flow_unroll=true"
SAVEABLE="model.remat_policy=dots_with_no_batch_dims_saveable"
run() { echo "### $(date -u +%H:%M:%S) $*"; timeout "${STEP_TIMEOUT:-240}" python3 -m experiments.bench_model "$@"; }

# Round 4: what round 3's 160 s cut left untimed (BENCHMARKS.md), each beside its baseline.
# Target 3b (the paper's recipe, batch 64): the einsum baseline, cuDNN attention, and cuDNN with
# the remat policy that saves the matmul outputs (about 40 GiB are free at batch 64). The
# baseline's compile, setup and 3 steps took 161 s in round 3, so this command gets 330 s.
STEP_TIMEOUT=${STEP_TIMEOUT_TRAIN:-330} run --config panovla --batch 64 --steps 3 --modes step \
  --out "$R/panovla_step.json" \
  --variants "base:;fused:$FUSED;fused_saveable:$FUSED,$SAVEABLE"
# Target 1 (action latency, batch 1, 10 flow steps): cuDNN in SigLIP alone (it wins SigLIP's
# kernel 2.5x and loses Gemma's decode), the flow steps unrolled, and both.
STEP_TIMEOUT=${STEP_TIMEOUT_SAMPLE:-220} run --config panovla --modes sample \
  --out "$R/panovla_sample.json" \
  --variants "default:;siglip_cudnn:model.vision_attn_impl=cudnn;flow_unroll:$FLOW_UNROLL;siglip_cudnn_unroll:model.vision_attn_impl=cudnn,$FLOW_UNROLL"

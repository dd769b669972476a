#!/bin/bash
# The model benchmarks of issue 9 on one GPU, optimised variants beside the baseline, in one go
# (about 8 minutes of compiling and timing on an H100 with an empty compilation cache; each
# command is cut at STEP_TIMEOUT seconds, default 240, so one stall cannot take the whole call).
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
LOOPED="model.inference_unroll=false"
PER_STEP_ADARMS="model.precompute_adarms=false"
FLOW_UNROLL="model.flow_unroll=true"
SAVEABLE="model.remat_policy=dots_with_no_batch_dims_saveable"
run() { echo "### $(date -u +%H:%M:%S) $*"; timeout "${STEP_TIMEOUT:-240}" python3 -m experiments.bench_model "$@"; }

# Target 3b (the paper's recipe, batch 64): the einsum baseline, cuDNN attention, and cuDNN with
# the remat policy that saves the matmul outputs (36 GiB are free at batch 64).
run --config panovla --batch 64 --steps 3 --modes step --out "$R/panovla_step.json" \
  --variants "base:;fused:$FUSED;fused_saveable:$FUSED,$SAVEABLE"
# Target 1 (action latency, batch 1, 10 flow steps): cuDNN split by where it runs (Gemma's 32
# queries over the cache, or SigLIP), and the flow steps unrolled.
run --config panovla --modes sample --out "$R/panovla_sample.json" \
  --variants "default:;gemma_cudnn:model.attn_impl=cudnn;siglip_cudnn:model.vision_attn_impl=cudnn;flow_unroll:$FLOW_UNROLL;looped:$LOOPED;per_step_adarms:$PER_STEP_ADARMS"
# The kernels alone at the model's shapes, with finiteness and agreement checks.
echo "### $(date -u +%H:%M:%S) bench_attention"
timeout "${STEP_TIMEOUT:-240}" python3 -m experiments.bench_attention --batch 64 --reps 5 \
  --impls einsum,cudnn --out "$R/attention.json"
# Target 2 (pi05, every parameter trainable, batch 32): the full step, then sampling.
run --config pi05 --modes sample --out "$R/pi05_sample.json" --variants "base:;fused:$FUSED"
run --config pi05 --batch 32 --steps 3 --modes fwdbwd --out "$R/pi05_fwdbwd.json" \
  --variants "fused:$FUSED;base:;fused_saveable:$FUSED,$SAVEABLE" frozen=

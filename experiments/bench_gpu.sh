#!/bin/bash
# The model benchmarks of issue 9 on one GPU, optimised variants beside the baseline, in one go
# (about 4 minutes of compiling and timing on an H100 with an empty compilation cache).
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
run() { echo "### $*"; python3 -m experiments.bench_model "$@"; }

# Target 1 (action latency, batch 1, 10 flow steps) and the issue-2 sample figure.
run --config panovla --modes sample --out "$R/panovla_sample.json" \
  --variants "fused:$FUSED;default:;per_step_adarms:$PER_STEP_ADARMS;looped:$LOOPED"
# Target 3 (the paper's recipe, batch 64) and the issue-2 train-step figure.
run --config panovla --batch 64 --steps 3 --modes step --out "$R/panovla_step.json" \
  --profile "$R/trace_panovla" --variants "fused:$FUSED;base:"
# Target 2 (pi05, every parameter trainable, batch 32): forward + backward, then the full step.
run --config pi05 --batch 32 --steps 3 --modes fwdbwd --out "$R/pi05_fwdbwd.json" \
  --variants "fused:$FUSED;base:" frozen=
run --config pi05 --batch 32 --steps 3 --modes step --out "$R/pi05_step.json" \
  --variants "fused:$FUSED" frozen=
run --config pi05 --modes sample --out "$R/pi05_sample.json" --variants "fused:$FUSED;base:"
# The kernels alone at the model's shapes, with finiteness and agreement checks.
python3 -m experiments.bench_attention --batch 64 --reps 5 --impls einsum,cudnn \
  --out "$R/attention.json"

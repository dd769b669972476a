#!/bin/bash
# The system-level GPU figures of issues 8 and 9 at full size, fresh random weights, one call
# (about 5 minutes on an H100 with an empty compilation cache):
#   - serving: one openpi-protocol client over loopback beside in-process sample_actions, as
#     raw images come and with a trained run's JPEG q95 round trip of each image;
#   - closed-loop evaluation throughput: env-steps/s of batched MJX envs driven by the
#     full-size policy, split into policy, physics and rendering time, at two batch sizes; two
#     batches each, so that the second (`timing.warm` in results.json) is free of compiles.
#
#   bash experiments/gpu_wheels.sh                     (here, once: the wheels the image lacks)
#   bash experiments/bench_gpu_system.sh [RESULTS_DIR] (there, after installing them)
#   ENVS="64" bash experiments/bench_gpu_system.sh ...   (the closed-loop batch sizes to time)
set -o pipefail
R=${1:-runs/bench_gpu_system}
mkdir -p "$R"
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
echo "### serving, full-size panovla, batch 1"
python3 -m experiments.bench_serving --config panovla --requests 100 --warmup 5 --no-progress \
  --out "$R/serving.json"
echo "### serving, full-size panovla, batch 1, images stored as JPEG q95 and read back"
python3 -m experiments.bench_serving --config panovla --requests 100 --warmup 5 --no-progress \
  --image-codec jpeg:95 --out "$R/serving_jpeg95.json"
for envs in ${ENVS:-16 64}; do
  echo "### closed-loop evaluation throughput, full-size panovla, $envs envs"
  python3 -m experiments.evaluate --config panovla --task move_pen --setting left \
    --trials "$((2 * envs))" --envs "$envs" --max-steps 96 --steps-per-chunk 8 --video-envs 0 \
    --out "$R/eval_envs$envs"
done

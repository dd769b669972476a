"""Settings for the whole test suite (CPU, 2 cores, tiny models).

Compilation dominates the suite's time, not execution: XLA's cheapest backend optimisation
level roughly halves it. It is set before JAX is imported, and subprocesses started by tests
inherit it. Production code keeps XLA's defaults. (The rbg PRNG would compile faster still,
but its draws change under vmap, which the batched-vs-single env agreement relies on.)

Many tests compile the same functions again (each `experiments.train` run builds its own jitted
step), so the run keeps a persistent compilation cache: a fresh directory per `pytest`
invocation (no run sees another's executables), made before the workers start, so both workers
and the subprocesses of their tests share it. An entry read while another process is still
writing it fails to decode, and JAX then compiles anew with a warning.
"""

import atexit
import os
import shutil
import tempfile

_FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_XLA}".strip()

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="panovla-test-xla-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# The heaviest files first, ordered by the slowest-test report of `make test` on the 2-core VM
# (2026-12-23); the order is what counts. The single longest test (the batched MJX env, 72 s)
# goes first so that no worker starts it last.
# `--dist loadfile` gives each worker a whole file at a time, in collection order once xdist's
# reorder by test count is off (the Makefile's --no-loadscope-reorder): longest first keeps the
# two workers' last files short, instead of one worker finishing minutes after the other.
HEAVIEST_FILES = (
    "test_sim_env.py",
    "test_models_panovla.py",
    "test_experiments_train.py",
    "test_models_fast_paths.py",
    "test_training.py",
    "test_experiments_evaluate.py",
    "test_sim_experts.py",
    "test_experiments_run_robot.py",
    "test_sim_render.py",
    "test_experiments_offline_eval.py",
    "test_experiments_probe_views.py",
    "test_sim_replay.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))

"""Settings for the whole test suite (CPU, 2 cores, tiny models).

Compilation dominates the suite's time, not execution: XLA's cheapest backend optimisation
level roughly halves it. It is set before JAX is imported, and subprocesses started by tests
inherit it. Production code keeps XLA's defaults. (The rbg PRNG would compile faster still,
but its draws change under vmap, which the batched-vs-single env agreement relies on.)
"""

import os

_FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_XLA}".strip()

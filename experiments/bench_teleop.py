"""Benchmark: latency of one retargeting cycle (body state + IK + base mode choice) on one core.

    python -m experiments.bench_teleop [--cycles 2000] [--json PATH]

Replays a long synthetic recording (walking, turning, side steps, reaching within and beyond the
workspace, grasping; with sensor noise) through the 25 Hz loop and times, for every operating
cycle after a warm-up, the three stages separately and together: ``body`` (body state from the
newest frame), ``ik`` (mink retargeting: targets, two daqp QP steps, integration), ``mode``
(matching costs, dwell/hysteresis, wheel kinematics); ``cycle`` is their sum measured around
all three. The whole controller step (with the safety checks and output clamping) is reported
too. Threads are limited to one (BLAS/OpenMP) and the process is pinned to one CPU core.
Each figure is given as wall-clock latency and as CPU time of the timing thread: on a shared
machine the wall figures include time the scheduler gave to other processes (the load average
is recorded), the CPU figures do not. Target: p99 of ``cycle`` under 4 ms (ten times the 25 Hz
control rate).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from panovla_jax.robot import robot_model  # noqa: E402
from panovla_jax.teleop import stream as st  # noqa: E402
from panovla_jax.teleop import synthetic  # noqa: E402
from panovla_jax.teleop.base_modes import ModeSelector  # noqa: E402
from panovla_jax.teleop.body import BodyEstimator, calibrate  # noqa: E402
from panovla_jax.teleop.controller import Phase, TeleopConfig, TeleopController  # noqa: E402
from panovla_jax.teleop.retarget import Retargeter  # noqa: E402

BODY_OF_SCRIPT = (
    "walk+reach+grasp+ready+release+turn_left+sidestep_left+arc+reach_far+ready+back+"
    "turn_right+reach_side+sidestep_right+stand"
)
TARGET_P99_MS = 4.0


def _cpu_model() -> str:
    """The CPU's model name (Linux), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _stats(samples_s: list[float]) -> dict:
    ms = np.asarray(samples_s) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }


def _recording(cycles: int, warmup: int, seed: int) -> st.TrackerRecording:
    """Calibration, ready pose, then the body of the script repeated to last long enough."""
    segment_s = sum(synthetic.SEGMENTS[n][0] for n in synthetic.parse_script(BODY_OF_SCRIPT))
    repeats = int(np.ceil((cycles + warmup) * 0.04 / segment_s)) + 1
    script = "calibrate+ready+" + "+".join([BODY_OF_SCRIPT] * repeats)
    return synthetic.generate(script, seed=seed, noise=0.002, rotation_noise=0.005)


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.thread_time()


def time_stages(rec: st.TrackerRecording, config: TeleopConfig, cycles: int, warmup: int):
    """Per-stage timings [s] of the retargeting cycle, stages called directly.

    Returns {stage: [wall seconds]} and {stage: [CPU seconds of this thread]}.
    """
    cal = calibrate([f for f in rec.frames if f.pressed("left_controller", st.BUTTON_PRIMARY)])
    estimator = BodyEstimator(cal, config.body)
    retargeter = Retargeter(robot_model(), cal, config.retarget)
    modes = ModeSelector(config.modes)
    ready_end = next(b for name, _, b in rec.meta["segments"] if name == "ready")
    stages = ("body", "ik", "mode", "cycle")
    wall: dict[str, list[float]] = {k: [] for k in stages}
    cpu: dict[str, list[float]] = {k: [] for k in stages}
    n = 0
    for t, frames in st.RecordedSource(rec).ticks(1.0 / config.dt):
        if not frames:
            continue
        if retargeter.anchor_state is None:
            body = estimator.update(frames[-1])
            if t >= ready_end:
                retargeter.anchor(body, t)
            continue
        c0 = _clock()
        body = estimator.update(frames[-1])
        c1 = _clock()
        result = retargeter.step(body, t)
        c2 = _clock()
        modes.step(result.base_velocity, t)
        c3 = _clock()
        n += 1
        if n <= warmup:
            continue
        for k, (a, b) in zip(stages, ((c0, c1), (c1, c2), (c2, c3), (c0, c3))):
            wall[k].append(b[0] - a[0])
            cpu[k].append(b[1] - a[1])
        if len(wall["cycle"]) >= cycles:
            break
    return wall, cpu


def time_controller(rec: st.TrackerRecording, config: TeleopConfig, cycles: int, warmup: int):
    """Wall and CPU timings [s] of whole operating controller steps (safety + stages + clamps)."""
    controller = TeleopController(robot_model(), config)
    wall: list[float] = []
    cpu: list[float] = []
    n = 0
    for t, frames in st.RecordedSource(rec).ticks(1.0 / config.dt):
        c0 = _clock()
        cmd = controller.step(frames, t)
        c1 = _clock()
        if cmd.phase is not Phase.OPERATING:
            continue
        n += 1
        if n > warmup:
            wall.append(c1[0] - c0[0])
            cpu.append(c1[1] - c0[1])
        if len(wall) >= cycles:
            break
    return wall, cpu


def run(cycles: int, warmup: int = 50, seed: int = 0) -> dict:
    config = TeleopConfig()
    rec = _recording(cycles, warmup, seed)
    wall, cpu = time_stages(rec, config, cycles, warmup)
    wall["controller_step"], cpu["controller_step"] = time_controller(rec, config, cycles, warmup)
    p99_wall = float(np.percentile(wall["cycle"], 99) * 1e3)
    p99_cpu = float(np.percentile(cpu["cycle"], 99) * 1e3)
    return {
        "benchmark": "teleop retargeting cycle (body state + IK + mode choice)",
        "cycles": len(wall["cycle"]),
        "wall": {k: _stats(v) for k, v in wall.items()},
        "cpu": {k: _stats(v) for k, v in cpu.items()},
        "target_p99_ms": TARGET_P99_MS,
        "meets_target_wall": p99_wall < TARGET_P99_MS,
        "meets_target_cpu": p99_cpu < TARGET_P99_MS,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "machine": {
            "cpu": _cpu_model(),
            "cores_visible": os.cpu_count(),
            "pinned_to": sorted(os.sched_getaffinity(0))
            if hasattr(os, "sched_getaffinity")
            else None,
            "python": platform.python_version(),
        },
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "solver": config.retarget.solver,
        "qp_steps_per_cycle": config.retarget.iterations,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_teleop", description=__doc__)
    p.add_argument("--cycles", type=int, default=2000, help="timed cycles (≥ 2000 for p99)")
    p.add_argument("--core", type=int, default=None, help="CPU core to pin to (default: last)")
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = p.parse_args(argv)
    if args.cycles < 100:
        print("error: --cycles must be ≥ 100 for meaningful percentiles", file=sys.stderr)
        return 2
    if hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        core = cores[-1] if args.core is None else args.core
        if core not in cores:
            print(f"error: --core {core} not among the usable cores {cores}", file=sys.stderr)
            return 2
        os.sched_setaffinity(0, {core})
    result = run(args.cycles)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tracking-fault detection: when to stop the robot, and when it may resume.

Every control cycle the monitor looks at the frames that arrived since the previous cycle and
rejects any frame with

- a required device not tracked (``valid`` false) → ``lost:<device>``;
- a non-finite position/orientation, or an orientation far from unit norm →
  ``nonfinite:<device>`` / ``corrupt:<device>``;
- a displacement from the previous frame faster than that device can plausibly move →
  ``jump:<device>``;
- a timestamp or sequence number not after the newest accepted one → ``out_of_order`` (older)
  or ``stale`` (a repeat of the same sample);
- a non-finite timestamp, or one ahead of the cycle's time by more than ``max_lead`` (which
  would otherwise make every later sample look out of order) → ``bad_timestamp``;

and, after that, flags ``stale`` if the newest accepted sample is older than ``max_age`` at
the cycle's time (no data, a frozen sender or a stalled link). Any fault makes the cycle a
*hold* (the controller commands zero base velocity and keeps the arm targets) — so a fault is
acted on within the cycle in which its frame arrives. Operation resumes only after the stream
has been clean for ``reacquire_time`` (and at least ``reacquire_frames`` frames); that cycle is
marked ``reacquired`` so the controller re-anchors the operator (no jump) and ramps up.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from panovla_jax.teleop import stream as st

# Plausible peak speeds (m/s): hands and feet move fast (a swing, a step), head and waist less.
DEFAULT_MAX_SPEED = {
    "headset": 4.0,
    "left_controller": 8.0,
    "right_controller": 8.0,
    "waist": 4.0,
    "left_ankle": 8.0,
    "right_ankle": 8.0,
}


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the fault checks."""

    required: tuple[str, ...] = st.DEVICES  # devices whose loss stops the robot
    max_age: float = 0.06  # s: newest accepted sample older than this at a cycle ⇒ stale
    max_lead: float = 0.25  # s: a sample stamped this far after the cycle's time is corrupt
    max_speed: tuple[tuple[str, float], ...] = tuple(DEFAULT_MAX_SPEED.items())  # m/s per device
    jump_window: float = 0.3  # s: frames further apart than this are not compared for jumps
    quat_norm_tolerance: float = 0.1  # |‖q‖ − 1| above this ⇒ corrupt orientation
    reacquire_time: float = 0.2  # s of clean stream before operation resumes
    reacquire_frames: int = 3  # ... and at least this many clean frames

    def __post_init__(self):
        unknown = [d for d in self.required if d not in st.DEVICE_INDEX]
        unknown += [d for d, _ in self.max_speed if d not in st.DEVICE_INDEX]
        if unknown:
            raise ValueError(
                f"SafetyConfig names unknown device(s) {unknown}; known: {', '.join(st.DEVICES)}"
            )


@dataclasses.dataclass(frozen=True)
class SafetyStatus:
    """The verdict of one control cycle."""

    ok: bool  # operate this cycle (False = hold)
    reasons: tuple[str, ...]  # faults seen this cycle, or why still waiting to re-acquire
    frame: st.TrackerFrame | None  # newest accepted frame so far (None before the first)
    fresh: bool  # ``frame`` arrived this cycle
    reacquired: bool  # first ok cycle after a hold: re-anchor the operator


class SafetyMonitor:
    """Stateful per-cycle fault checks (see the module docstring)."""

    def __init__(self, config: SafetyConfig = SafetyConfig()):
        self.config = config
        self._required = np.array([st.DEVICE_INDEX[d] for d in config.required], dtype=int)
        speeds = dict(DEFAULT_MAX_SPEED)
        speeds.update(dict(config.max_speed))
        self._max_speed = np.array([speeds[d] for d in st.DEVICES])
        self.reset()

    def reset(self) -> None:
        """Start over: no sample seen, not engaged (the first clean stretch engages)."""
        self._newest_t = -np.inf  # newest accepted timestamp
        self._newest_seq: int | None = None
        self._prev: st.TrackerFrame | None = None  # previous well-formed frame (jump reference)
        self._clean_since: float | None = None  # timestamp of the first frame of a clean run
        self._clean_frames = 0
        self._last_good: st.TrackerFrame | None = None
        self.engaged = False
        self.faults_seen = 0

    def _frame_faults(self, f: st.TrackerFrame, now: float) -> list[str]:
        cfg = self.config
        if not np.isfinite(f.timestamp) or f.timestamp > now + cfg.max_lead:
            return ["bad_timestamp"]
        if f.timestamp < self._newest_t or (
            self._newest_seq is not None and f.seq < self._newest_seq
        ):
            return ["out_of_order"]
        if f.timestamp == self._newest_t or (
            self._newest_seq is not None and f.seq == self._newest_seq
        ):
            return ["stale"]
        reasons = []
        req = self._required
        pos, quat = f.position[req], f.orientation[req]
        finite = np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1)
        with np.errstate(invalid="ignore", over="ignore"):
            norm_ok = np.abs(np.linalg.norm(quat, axis=1) - 1.0) <= cfg.quat_norm_tolerance
        for k, dev in enumerate(req):
            name = st.DEVICES[dev]
            if not f.valid[dev]:
                reasons.append(f"lost:{name}")
            elif not finite[k]:
                reasons.append(f"nonfinite:{name}")
            elif not norm_ok[k]:
                reasons.append(f"corrupt:{name}")
        prev = self._prev
        if not reasons and prev is not None:
            gap = f.timestamp - prev.timestamp
            if 0 < gap <= cfg.jump_window:
                with np.errstate(over="ignore", invalid="ignore"):
                    step = np.linalg.norm(f.position[req] - prev.position[req], axis=1)
                speed = step / gap
                for k, dev in enumerate(req):
                    if speed[k] > self._max_speed[dev]:
                        reasons.append(f"jump:{st.DEVICES[dev]}")
        return reasons

    def check(self, frames: Sequence[st.TrackerFrame], now: float) -> SafetyStatus:
        """Verdict for the cycle at time ``now`` given the frames arrived since the last one."""
        cfg = self.config
        faults: list[str] = []
        newest: st.TrackerFrame | None = None
        for f in frames:
            reasons = self._frame_faults(f, now)
            ordered = not reasons or reasons[0] not in ("out_of_order", "stale", "bad_timestamp")
            if ordered:
                # A well-formed, in-order frame advances the clock even if a device is bad, so
                # a repeat of it later reads as stale rather than as new data.
                self._newest_t, self._newest_seq = f.timestamp, f.seq
                if not any(r.split(":")[0] in ("lost", "nonfinite", "corrupt") for r in reasons):
                    self._prev = f  # jump reference: the last frame with usable poses
            if reasons:
                faults.extend(reasons)
                self._clean_since, self._clean_frames = None, 0
                continue
            newest = self._last_good = f
            if self._clean_since is None:
                self._clean_since = f.timestamp
            self._clean_frames += 1
        if self._newest_t < now - cfg.max_age:
            faults.append("stale")
            self._clean_since, self._clean_frames = None, 0
        fresh = newest is not None
        last = self._last_good
        if faults:
            self.faults_seen += 1
            self.engaged = False
            return SafetyStatus(False, tuple(dict.fromkeys(faults)), last, fresh, False)
        if self.engaged:
            return SafetyStatus(True, (), last, fresh, False)
        clean_for = -np.inf if self._clean_since is None else self._newest_t - self._clean_since
        if clean_for >= cfg.reacquire_time and self._clean_frames >= cfg.reacquire_frames:
            self.engaged = True
            return SafetyStatus(True, (), last, fresh, True)
        return SafetyStatus(False, ("reacquiring",), last, fresh, False)

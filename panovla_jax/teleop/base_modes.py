"""Cost-driven choice among the base's motion modes (spin, dual Ackermann, crab).

The retargeting gives a desired robot-frame twist (v_x, v_y, ω) that a planar virtual base could
follow exactly; the four-wheel-steering base can execute only what its current mode allows. At
each control cycle every mode's *matching cost* is evaluated against the desired twist (after
clipping it to the base limits):

    c_m = ‖v_des − v_m‖² + (ρ · (ω_des − ω_m))²

where (v_m, ω_m) is the closest twist the mode can execute (``robot.wheels.mode_command``) and ρ
(a length: the wheels' distance from the base centre) turns a rotation-rate error into the speed
error it causes at the wheels. Costs are low-passed over ``cost_tau`` so that tracking noise in
the desired twist averages out instead of flipping the ranking. The cheapest mode is selected
and then runs for at least ``dwell`` seconds; after that the choice is recomputed from the
latest retargeting output, and a different mode takes over only if it beats the current one by
a hysteresis margin (absolute and relative). Exact ties go to the current mode, then to the
order Ackermann, crab, spin (fewest wheel re-steers for driving). With no motion asked for, the
current mode is kept.

The executed command is the chosen mode's closest twist to the clipped desired twist — within
the mode's kinematics (spin: v = 0; crab: ω = 0, one shared steer within ±π/2; Ackermann: v_y =
0, turn radius ≥ its minimum) and the base limits — and the wheel steer angles and rates come
from the robot's wheel kinematics (``robot.wheels.mode_steer``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panovla_jax.robot import WHEEL_POSITIONS, BaseMode, clip_base_command, mode_command, mode_steer

MODE_ORDER = (BaseMode.ACKERMANN, BaseMode.CRAB, BaseMode.SPIN)  # tie-break order
MODE_INDEX = {m: i for i, m in enumerate(MODE_ORDER)}  # stable small ints for recording
WHEEL_RADIUS_FROM_CENTRE = float(np.linalg.norm(WHEEL_POSITIONS[0]))


@dataclasses.dataclass(frozen=True)
class ModeConfig:
    """Mode-switching parameters."""

    dwell: float = 0.2  # s a selected mode runs before the choice is recomputed
    cost_tau: float = 0.08  # s, low-pass time constant of the matching costs (0 = none)
    hysteresis: float = 2.5e-3  # (m/s)², absolute margin a challenger must win by
    hysteresis_ratio: float = 0.5  # ... and this fraction of the current mode's cost
    rotation_radius: float = WHEEL_RADIUS_FROM_CENTRE  # m, ρ in the cost
    still_linear: float = 0.01  # m/s: below this (and still_angular) no motion is asked for
    still_angular: float = 0.02  # rad/s
    initial_mode: BaseMode = BaseMode.ACKERMANN  # mode before the first motion


@dataclasses.dataclass(frozen=True)
class BaseCommand:
    """What the base executes this cycle."""

    mode: BaseMode
    twist: np.ndarray  # [3] (v_x, v_y, ω) executed, robot frame
    steer: np.ndarray  # [4] rad, wheels in robot.WHEEL_NAMES order
    wheel_speed: np.ndarray  # [4] rad/s
    costs: dict  # BaseMode → (low-passed) matching cost the choice was made on
    switched: bool  # the mode changed this cycle


def matching_costs(vx: float, vy: float, omega: float, rho: float) -> dict:
    """Matching cost of each mode for the desired twist (already within the base limits)."""
    out = {}
    for mode in MODE_ORDER:
        mx, my, mw = (float(v) for v in mode_command(mode, vx, vy, omega))
        out[mode] = (vx - mx) ** 2 + (vy - my) ** 2 + (rho * (omega - mw)) ** 2
    return out


class ModeSelector:
    """Keeps the current mode and its dwell timer across control cycles."""

    def __init__(self, config: ModeConfig = ModeConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.mode = self.config.initial_mode
        self._since: float | None = None  # when the current mode was selected
        self._filtered: dict | None = None  # low-passed costs (None: restart from the next)
        self._last_t: float | None = None
        self.switches = 0

    def _low_pass(self, costs: dict, now: float) -> dict:
        tau = self.config.cost_tau
        if self._filtered is None or self._last_t is None or tau <= 0 or now <= self._last_t:
            self._filtered = dict(costs)
        else:
            dt = now - self._last_t
            alpha = dt / (tau + dt)
            self._filtered = {m: c + alpha * (costs[m] - c) for m, c in self._filtered.items()}
        self._last_t = now
        return self._filtered

    def _challenger_wins(self, costs: dict, challenger: BaseMode) -> bool:
        cfg = self.config
        current = costs[self.mode]
        margin = max(cfg.hysteresis, cfg.hysteresis_ratio * current)
        return costs[challenger] < current - margin

    def step(self, desired: np.ndarray, now: float) -> BaseCommand:
        """Select the mode for ``desired`` = (v_x, v_y, ω) [3] at time ``now`` (s)."""
        cfg = self.config
        vx, vy, w = (float(v) for v in clip_base_command(*np.asarray(desired, np.float64)))
        if not np.isfinite([vx, vy, w]).all():
            raise ValueError(f"desired base twist must be finite, got {desired}")
        costs = matching_costs(vx, vy, w, cfg.rotation_radius)
        still = np.hypot(vx, vy) < cfg.still_linear and abs(w) < cfg.still_angular
        switched = False
        if still:
            vx = vy = w = 0.0
            self._filtered = None
        else:
            costs = self._low_pass(costs, now)
        if still:
            pass
        elif self._since is None or now - self._since >= cfg.dwell:
            best = min(MODE_ORDER, key=lambda m: (costs[m], m is not self.mode, MODE_INDEX[m]))
            if self._since is None:
                switched = best is not self.mode
                self.mode, self._since = best, now
            elif best is not self.mode and self._challenger_wins(costs, best):
                self.mode, self._since, switched = best, now, True
        if switched:
            self.switches += 1
        twist = np.array([float(v) for v in mode_command(self.mode, vx, vy, w)])
        steer, speed = mode_steer(self.mode, *twist)
        return BaseCommand(
            mode=self.mode,
            twist=twist,
            steer=np.asarray(steer, np.float64),
            wheel_speed=np.asarray(speed, np.float64),
            costs=costs,
            switched=switched,
        )

    def hold(self) -> BaseCommand:
        """Zero twist in the current mode (safety hold); the dwell timer restarts on resume."""
        self._since = None
        self._filtered = None
        twist = np.zeros(3)
        steer, speed = mode_steer(self.mode, 0.0, 0.0, 0.0)
        return BaseCommand(
            mode=self.mode,
            twist=twist,
            steer=np.asarray(steer, np.float64),
            wheel_speed=np.asarray(speed, np.float64),
            costs={},
            switched=False,
        )

"""Cost-driven choice among the base's motion modes (spin, dual Ackermann, crab).

The retargeting (or a policy, or a scripted expert) gives a desired robot-frame twist
(v_x, v_y, ω) that a planar virtual base could follow exactly; the four-wheel-steering base can
execute only what its current mode allows. Every mode's *matching cost* is evaluated against the
desired twist (after clipping it to the base limits):

    c_m = ‖v_des − v_m‖² + (ρ · (ω_des − ω_m))²

where (v_m, ω_m) is the closest twist the mode can execute (``robot.wheels.mode_command``) and ρ
(a length: the wheels' distance from the base centre) turns a rotation-rate error into the speed
error it causes at the wheels.

The rule (the paper's): a selected mode runs for at least ``dwell`` seconds; after that, every
cycle, the mode of lowest cost is selected. Exact ties go to the current mode, then to the
order Ackermann, crab, spin (fewest wheel re-steers for driving). With no motion asked for, the
current mode is kept and the twist is zero. The first motion after a reset or a hold selects
at once, whatever the dwell.

Two damping options exist, both OFF by default (``ModeConfig``; :data:`DAMPED` turns both on):
``cost_tau`` low-passes the costs (in :class:`ModeSelector` only: it needs state across
cycles), and ``hysteresis`` / ``hysteresis_ratio`` make a challenger win only by a margin.
Measured on the synthetic teleop sessions (closed-loop replay, 2 presets × 2 seeds, figures in
experiments/BENCHMARKS.md, "Base modes"), the paper's rule switches 100-129 times a minute
(13-38 A→B→A returns within 0.5 s per session) where DAMPED switches 42-47 times (1-7
returns): the damping matters for noisy retargeted twists, so teleop configs may choose it;
the default stays the paper's rule, which the simulator and the scripted experts (whose
commands are exactly executable, so costs never tie noisily) use.

The executed command is the chosen mode's closest twist to the clipped desired twist — within
the mode's kinematics (spin: v = 0; crab: ω = 0, one shared steer within ±π/2; Ackermann: v_y =
0, turn radius ≥ its minimum) and the base limits — and the wheel steer angles and rates come
from the robot's wheel kinematics (``robot.wheels.mode_steer``).

:func:`select_mode` and :func:`executable_twist` are the one implementation of the rule and the
mode kinematics over ``xp`` (numpy or jax.numpy, traced modes allowed) that
:class:`ModeSelector` (teleop), the batched MJX env and the plain-MuJoCo env all call; modes
are then small ints (:data:`MODE_INDEX`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from panovla_jax.robot import WHEEL_POSITIONS, BaseMode, clip_base_command, mode_command, mode_steer

MODE_ORDER = (BaseMode.ACKERMANN, BaseMode.CRAB, BaseMode.SPIN)  # tie-break order
MODE_INDEX = {m: i for i, m in enumerate(MODE_ORDER)}  # stable small ints for recording
WHEEL_RADIUS_FROM_CENTRE = float(np.linalg.norm(WHEEL_POSITIONS[0]))
FRESH = 1e9  # s: the elapsed time that stands for "no mode selected yet" (next motion selects)


@dataclasses.dataclass(frozen=True)
class ModeConfig:
    """Mode-switching parameters (defaults: the paper's rule, no damping)."""

    dwell: float = 0.2  # s a selected mode runs before the choice is recomputed
    cost_tau: float = 0.0  # s, low-pass time constant of the costs (0 = none; ModeSelector only)
    hysteresis: float = 0.0  # (m/s)², absolute margin a challenger must win by (0 = none)
    hysteresis_ratio: float = 0.0  # ... and this fraction of the current mode's cost (0 = none)
    rotation_radius: float = WHEEL_RADIUS_FROM_CENTRE  # m, ρ in the cost
    still_linear: float = 0.01  # m/s: below this (and still_angular) no motion is asked for
    still_angular: float = 0.02  # rad/s
    initial_mode: BaseMode = BaseMode.ACKERMANN  # mode before the first motion

    def __post_init__(self):
        for name in ("dwell", "cost_tau", "hysteresis", "hysteresis_ratio", "rotation_radius"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"ModeConfig.{name} must be finite and >= 0, got {value}")


# Damped variant kept for comparison (the pre-paper-rule defaults): a low-pass over 80 ms and a
# challenger must win by 2.5e-3 (m/s)² and by half the current cost.
DAMPED = ModeConfig(cost_tau=0.08, hysteresis=2.5e-3, hysteresis_ratio=0.5)


@dataclasses.dataclass(frozen=True)
class BaseCommand:
    """What the base executes this cycle."""

    mode: BaseMode
    twist: np.ndarray  # [3] (v_x, v_y, ω) executed, robot frame
    steer: np.ndarray  # [4] rad, wheels in robot.WHEEL_NAMES order
    wheel_speed: np.ndarray  # [4] rad/s
    costs: dict  # BaseMode → matching cost the choice was made on (low-passed if cost_tau > 0)
    switched: bool  # the mode changed this cycle


def mode_costs(vx, vy, omega, rho, xp=np):
    """Matching costs [..., 3] (in MODE_ORDER) of a desired twist already within the limits."""
    vx, vy, omega = (xp.asarray(a, dtype=xp.float32) for a in (vx, vy, omega))
    out = []
    for mode in MODE_ORDER:
        mx, my, mw = mode_command(mode, vx, vy, omega, xp)
        out.append((vx - mx) ** 2 + (vy - my) ** 2 + (rho * (omega - mw)) ** 2)
    return xp.stack(out, axis=-1)


def matching_costs(vx: float, vy: float, omega: float, rho: float) -> dict:
    """Matching cost of each mode for the desired twist (already within the base limits)."""
    costs = mode_costs(vx, vy, omega, rho)
    return {m: float(costs[i]) for i, m in enumerate(MODE_ORDER)}


def executable_twist(mode, vx, vy, omega, xp=np):
    """The closest twist [..., 3] that mode index ``mode`` [...] (MODE_INDEX) can execute."""
    mode = xp.asarray(mode)
    options = [xp.stack(mode_command(m, vx, vy, omega, xp), axis=-1) for m in MODE_ORDER]
    out = options[-1]
    for i in range(len(MODE_ORDER) - 2, -1, -1):
        out = xp.where((mode == i)[..., None], options[i], out)
    return out


def is_still(vx, vy, omega, config: ModeConfig, xp=np):
    """True [...] where no motion is asked for (within the stillness thresholds)."""
    return xp.logical_and(
        xp.sqrt(vx * vx + vy * vy) < config.still_linear, xp.abs(omega) < config.still_angular
    )


def select_mode(costs, mode, elapsed, still, config: ModeConfig, xp=np):
    """The rule of the module docstring for one cycle; pure, so MJX can trace it.

    Args: costs [..., 3] (MODE_ORDER), mode [...] int current mode index, elapsed [...] s since
      it was selected (>= FRESH: not yet, the next motion selects at once), still [...] bool no
      motion asked for.
    Returns: (mode [...] int32, restart [...] bool): the mode to execute this cycle, and whether
      its dwell timer starts now.
    """
    mode = xp.asarray(mode, dtype=xp.int32)
    best = xp.argmin(costs, axis=-1).astype(xp.int32)  # first minimum: the MODE_ORDER tie-break
    current = xp.take_along_axis(costs, mode[..., None], axis=-1)[..., 0]
    lowest = xp.min(costs, axis=-1)
    fresh = elapsed >= FRESH / 2
    margin = xp.maximum(config.hysteresis, config.hysteresis_ratio * current)
    wins = xp.logical_or(lowest < current - margin, xp.logical_and(fresh, lowest < current))
    # 1 µs slack: float32 step counts times the control period must meet the dwell exactly.
    due = xp.logical_or(fresh, elapsed >= config.dwell - 1e-6)
    moving = xp.logical_not(still)
    switch = xp.logical_and(xp.logical_and(due, wins), moving)
    new_mode = xp.where(switch, best, mode).astype(xp.int32)
    # A fresh selection starts the dwell even when it keeps the current mode.
    return new_mode, xp.logical_and(moving, xp.logical_or(switch, fresh))


def base_step(mode, elapsed, desired, config: ModeConfig, xp=np):
    """Mode selection and execution of one cycle over ``xp`` (no cost filter: stateless).

    Args: mode [...] int, elapsed [...] s (see :func:`select_mode`), desired [..., 3] commanded
      twist (v_x, v_y, ω), robot frame.
    Returns: (mode [...] int32, restart [...] bool, twist [..., 3] executed, switched [...]).
    """
    if config.cost_tau > 0:
        raise ValueError("base_step has no cost filter; use ModeConfig(cost_tau=0)")
    vx, vy, w = clip_base_command(desired[..., 0], desired[..., 1], desired[..., 2], xp)
    still = is_still(vx, vy, w, config, xp)
    costs = mode_costs(vx, vy, w, config.rotation_radius, xp)
    new_mode, restart = select_mode(costs, mode, elapsed, still, config, xp)
    twist = executable_twist(new_mode, vx, vy, w, xp)
    twist = xp.where(still[..., None], 0.0, twist)
    return new_mode, restart, twist, new_mode != xp.asarray(mode, dtype=xp.int32)


class ModeSelector:
    """Keeps the current mode and its dwell timer across control cycles (teleop, numpy)."""

    def __init__(self, config: ModeConfig = ModeConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.mode = self.config.initial_mode
        self._since: float | None = None  # when the current mode was selected (None: not yet)
        self._filtered: np.ndarray | None = None  # low-passed costs (None: restart from the next)
        self._last_t: float | None = None
        self.switches = 0

    def _low_pass(self, costs: np.ndarray, now: float) -> np.ndarray:
        tau = self.config.cost_tau
        if self._filtered is None or self._last_t is None or tau <= 0 or now <= self._last_t:
            self._filtered = costs.copy()
        else:
            dt = now - self._last_t
            self._filtered = self._filtered + dt / (tau + dt) * (costs - self._filtered)
        self._last_t = now
        return self._filtered

    def step(self, desired: np.ndarray, now: float) -> BaseCommand:
        """Select the mode for ``desired`` = (v_x, v_y, ω) [3] at time ``now`` (s)."""
        cfg = self.config
        desired = np.asarray(desired, np.float64)
        if desired.shape != (3,) or not np.isfinite(desired).all():
            raise ValueError(f"desired base twist must be 3 finite numbers, got {desired}")
        vx, vy, w = (float(v) for v in clip_base_command(*desired))
        still = bool(is_still(vx, vy, w, cfg))
        costs = np.asarray(mode_costs(vx, vy, w, cfg.rotation_radius), np.float64)
        if still:
            self._filtered = None
        else:
            costs = self._low_pass(costs, now)
        elapsed = FRESH if self._since is None else now - self._since
        index, restart = select_mode(costs, MODE_INDEX[self.mode], elapsed, still, cfg)
        mode = MODE_ORDER[int(index)]
        switched = mode is not self.mode
        self.mode = mode
        if restart:
            self._since = now
        self.switches += int(switched)
        twist = np.zeros(3) if still else np.asarray(executable_twist(index, vx, vy, w), float)
        steer, speed = mode_steer(self.mode, *twist)
        return BaseCommand(
            mode=self.mode,
            twist=twist,
            steer=np.asarray(steer, np.float64),
            wheel_speed=np.asarray(speed, np.float64),
            costs={m: float(costs[i]) for i, m in enumerate(MODE_ORDER)},
            switched=switched,
        )

    def hold(self) -> BaseCommand:
        """Zero twist in the current mode (safety hold); the next motion selects at once."""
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

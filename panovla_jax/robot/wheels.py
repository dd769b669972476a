"""RANGER MINI 3 four-wheel-steering kinematics and its three motion modes.

The simulator moves the base through planar joints; this module says what the four steered
wheels would do for a body-frame twist (v_x, v_y, ω), and which twists each motion mode can
execute. Every function takes numpy or jax.numpy through ``xp``; scalar or array inputs
broadcast, and per-wheel outputs gain a trailing axis of 4 in the order of :data:`WHEEL_NAMES`.

Frames: base frame x forward, y left, z up; ω > 0 turns left (counter-clockwise from above).
Steer angles are measured from the base x axis toward y; a wheel speed is its rolling rate in
rad/s, positive when the wheel rolls toward its steer direction.
"""

from __future__ import annotations

import enum

import numpy as np

from panovla_jax import embodiment

WHEEL_NAMES = ("front_left", "front_right", "rear_left", "rear_right")
_HALF_L = embodiment.BASE_WHEELBASE / 2
_HALF_T = embodiment.BASE_TRACK / 2
# Wheel contact points (x, y) in the base frame, in WHEEL_NAMES order.  # [4, 2]
WHEEL_POSITIONS = np.array(
    [[_HALF_L, _HALF_T], [_HALF_L, -_HALF_T], [-_HALF_L, _HALF_T], [-_HALF_L, -_HALF_T]]
)
# The smallest turn radius (ICR to base centre) at which the inner front wheel stays within
# the dual-Ackermann steer limit: T/2 + (L/2) / tan(δ_max) ≈ 0.659 m. The vendor's quoted
# minimum radius (0.4764 m) equals (L/2)/tan(δ_max), i.e. it is measured to the centre line
# of a virtual middle wheel; both bounds are applied and this one is the binding one.
ACKERMANN_MIN_RADIUS = max(
    embodiment.BASE_MIN_TURN_RADIUS,
    _HALF_T + _HALF_L / np.tan(embodiment.BASE_MAX_STEER_ACKERMANN),
)
_STILL = 1e-9  # m/s below which a wheel is considered at rest (steer held at 0)


class BaseMode(enum.Enum):
    """The base's motion modes."""

    SPIN = "spin"  # turn in place: v = 0, wheels tangent to the circle through them
    ACKERMANN = "ackermann"  # dual Ackermann: v_y = 0, front and rear steer mirrored
    CRAB = "crab"  # parallel translation: ω = 0, all wheels share one steer angle


def _fold_steer(steer, speed, xp):
    """Shift steer angles outside ±π/2 by ±π and reverse the wheel speed accordingly."""
    over = steer > np.pi / 2
    under = steer < -np.pi / 2
    steer = xp.where(over, steer - np.pi, xp.where(under, steer + np.pi, steer))
    speed = xp.where(over | under, -speed, speed)
    return steer, speed


def wheel_kinematics(vx, vy, omega, xp=np):
    """Steer angles and wheel rates for a base-frame twist.

    Args: vx, vy (m/s), omega (rad/s), each [...] (broadcast together).
    Returns: (steer [..., 4] rad within ±π/2, speed [..., 4] rad/s, signed).
    Wheel i at (x_i, y_i) moves at (v_x − ω·y_i, v_y + ω·x_i); a wheel at rest keeps steer 0.
    """
    vx, vy, omega = (xp.asarray(a, dtype=xp.float32)[..., None] for a in (vx, vy, omega))
    pos = xp.asarray(WHEEL_POSITIONS, dtype=xp.float32)
    wx = vx - omega * pos[:, 1]
    wy = vy + omega * pos[:, 0]
    norm = xp.sqrt(wx * wx + wy * wy)
    moving = norm > _STILL
    steer = xp.where(moving, xp.arctan2(wy, wx), 0.0)
    speed = norm / embodiment.BASE_WHEEL_RADIUS
    return _fold_steer(steer, speed, xp)


def clip_base_command(vx, vy, omega, xp=np):
    """Scale (v_x, v_y) so |v| ≤ BASE_MAX_LINEAR (direction kept); clip |ω| ≤ BASE_MAX_ANGULAR."""
    vx, vy, omega = (xp.asarray(a, dtype=xp.float32) for a in (vx, vy, omega))
    norm = xp.sqrt(vx * vx + vy * vy)
    scale = xp.minimum(1.0, embodiment.BASE_MAX_LINEAR / xp.maximum(norm, 1e-12))
    omega = xp.clip(omega, -embodiment.BASE_MAX_ANGULAR, embodiment.BASE_MAX_ANGULAR)
    return vx * scale, vy * scale, omega


def _crab_direction(vx, vy, xp):
    """Shared crab steer angle (clamped to the crab limit) and the signed speed along it."""
    moving = xp.sqrt(vx * vx + vy * vy) > _STILL
    angle = xp.where(moving, xp.arctan2(vy, vx), 0.0)
    angle, _ = _fold_steer(angle, angle, xp)
    limit = embodiment.BASE_MAX_STEER_CRAB
    angle = xp.clip(angle, -limit, limit)
    along = vx * xp.cos(angle) + vy * xp.sin(angle)  # projection: closest executable velocity
    return angle, along


def _ackermann_omega(vx, omega, xp):
    """ω limited so the turn radius |v_x/ω| stays ≥ ACKERMANN_MIN_RADIUS."""
    limit = xp.abs(vx) / ACKERMANN_MIN_RADIUS
    return xp.clip(omega, -limit, limit)


def mode_command(mode: BaseMode, vx, vy, omega, xp=np):
    """The closest twist to (v_x, v_y, ω) that ``mode`` can execute; inputs [...] broadcast."""
    vx, vy, omega = (xp.asarray(a, dtype=xp.float32) for a in (vx, vy, omega))
    zero = xp.zeros_like(vx + vy + omega)
    if mode is BaseMode.SPIN:
        return zero, zero, omega + zero
    if mode is BaseMode.CRAB:
        angle, along = _crab_direction(vx, vy, xp)
        return along * xp.cos(angle) + zero, along * xp.sin(angle) + zero, zero
    if mode is BaseMode.ACKERMANN:
        return vx + zero, zero, _ackermann_omega(vx, omega, xp) + zero
    raise ValueError(f"unknown base mode {mode!r}; expected one of {[m.name for m in BaseMode]}")


def mode_steer(mode: BaseMode, vx, vy, omega, xp=np):
    """Steer angles and wheel rates [..., 4] of ``mode`` executing its closest twist.

    Spin: wheels held tangent (perpendicular to the line to the base centre), whatever ω.
    Crab: all four wheels at the shared (clamped) direction. Dual Ackermann with turn radius
    R = v_x/ω: inner front δ = atan((L/2)/(R − T/2)), outer front δ = atan((L/2)/(R + T/2)),
    rear wheels mirrored; straight (ω = 0) gives δ = 0.
    """
    vx, vy, omega = mode_command(mode, vx, vy, omega, xp)
    r = embodiment.BASE_WHEEL_RADIUS
    pos = xp.asarray(WHEEL_POSITIONS, dtype=xp.float32)
    if mode is BaseMode.SPIN:
        tangent = xp.arctan2(pos[:, 0], -pos[:, 1])  # direction of ω > 0 motion, [4]
        dist = xp.sqrt(pos[:, 0] ** 2 + pos[:, 1] ** 2)
        steer, sign = _fold_steer(tangent, xp.ones_like(tangent), xp)
        speed = sign * omega[..., None] * dist / r
        return steer + xp.zeros_like(speed), speed
    if mode is BaseMode.CRAB:
        angle, along = _crab_direction(vx, vy, xp)
        ones = xp.ones((4,), dtype=xp.float32)
        return angle[..., None] * ones, along[..., None] * ones / r
    # Dual Ackermann. The ICR sits at (0, R) with R = v_x/ω (left turn for R > 0); a wheel at
    # (x, y) steers to atan(x / (R − y)) — the inner/outer formulas with y = ±T/2, x = ±L/2.
    turning = xp.abs(omega) > 1e-9
    radius = xp.where(turning, vx / xp.where(turning, omega, 1.0), xp.inf)[..., None]
    steer = xp.where(turning[..., None], xp.arctan(pos[:, 0] / (radius - pos[:, 1])), 0.0)
    _, speed = wheel_kinematics(vx, vy, omega, xp)
    # Wheel speed keeps the sign of v_x: the wheels roll forward when the base drives forward.
    speed = xp.abs(speed) * xp.where(vx < 0, -1.0, 1.0)[..., None]
    return steer, speed

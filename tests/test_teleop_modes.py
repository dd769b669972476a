"""Cost-driven base mode switching: the right mode for each intent, no chattering, executable."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.robot import BaseMode, wheels
from panovla_jax.teleop.base_modes import DAMPED, ModeConfig, ModeSelector, matching_costs

DT = embodiment.CONTROL_DT


def _run(selector: ModeSelector, twists, t0: float = 0.0):
    return [selector.step(np.asarray(v), t0 + k * DT) for k, v in enumerate(twists)]


@pytest.mark.parametrize(
    "twist, mode",
    [
        ((0.0, 0.0, 1.0), BaseMode.SPIN),  # pure rotation
        ((0.0, 0.0, -0.4), BaseMode.SPIN),
        ((0.0, 0.4, 0.0), BaseMode.CRAB),  # lateral
        ((0.2, -0.3, 0.0), BaseMode.CRAB),  # diagonal
        ((0.6, 0.0, 0.5), BaseMode.ACKERMANN),  # forward with a turn (radius 1.2 m)
        ((-0.5, 0.0, -0.3), BaseMode.ACKERMANN),  # reversing with a turn
    ],
)
def test_each_intent_picks_its_mode_and_is_executed_exactly(twist, mode):
    for initial in BaseMode:
        sel = ModeSelector(ModeConfig(initial_mode=initial))
        cmd = _run(sel, [twist] * 3)[-1]
        assert cmd.mode is mode, (initial, cmd.costs)
        # Crab steer is limited to ±1.570 rad, a hair short of π/2: pure lateral loses 0.1 %.
        np.testing.assert_allclose(cmd.twist, twist, atol=1e-3)
        assert cmd.costs[mode] == pytest.approx(0.0, abs=1e-6)


def test_costs_rank_modes_by_what_each_can_execute():
    c = matching_costs(0.5, 0.0, 0.3, rho=0.3)
    assert c[BaseMode.ACKERMANN] < c[BaseMode.CRAB] < c[BaseMode.SPIN]
    # A turn tighter than the Ackermann minimum radius: Ackermann executes only part of ω.
    tight = matching_costs(0.2, 0.0, 1.5, rho=0.3)
    assert tight[BaseMode.ACKERMANN] > 0.0
    assert tight[BaseMode.ACKERMANN] < tight[BaseMode.CRAB]


def test_executed_command_respects_mode_kinematics_and_base_limits():
    rng = np.random.default_rng(0)
    sel = ModeSelector(ModeConfig(dwell=0.0))
    for k in range(300):
        desired = rng.normal(0.0, [1.5, 1.5, 3.0]) * rng.choice([0.1, 1.0, 4.0])
        cmd = sel.step(desired, k * DT)
        vx, vy, w = cmd.twist
        assert np.hypot(vx, vy) <= embodiment.BASE_MAX_LINEAR + 1e-5
        assert abs(w) <= embodiment.BASE_MAX_ANGULAR + 1e-5
        if cmd.mode is BaseMode.SPIN:
            assert vx == 0.0 and vy == 0.0
        elif cmd.mode is BaseMode.CRAB:
            assert w == 0.0
        else:
            assert vy == 0.0
            assert abs(w) <= abs(vx) / wheels.ACKERMANN_MIN_RADIUS + 1e-6
        steer, speed = wheels.mode_steer(cmd.mode, vx, vy, w)
        np.testing.assert_allclose(cmd.steer, steer, atol=1e-6)
        np.testing.assert_allclose(cmd.wheel_speed, speed, atol=1e-5)


# Forward with a gentle turn and a slight lateral drift (Ackermann and crab are close), with
# tracking noise on every component.
INTENT = np.array([0.4, 0.04, 0.25])
NOISE = np.array([0.03, 0.03, 0.05])


def _switches(selector: ModeSelector, seed: int) -> tuple[int, BaseMode]:
    rng = np.random.default_rng(seed)
    modes = [c.mode for c in _run(selector, INTENT + rng.normal(0.0, NOISE, size=(250, 3)))]
    return sum(a is not b for a, b in zip(modes, modes[1:])), modes[-1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_damped_option_does_not_chatter_on_a_noisy_constant_intent(seed):
    for initial in (BaseMode.ACKERMANN, BaseMode.CRAB):
        cfg = dataclasses.replace(DAMPED, initial_mode=initial)
        switches, last = _switches(ModeSelector(cfg), seed)
        assert switches <= 1
        assert last is BaseMode.ACKERMANN


def test_paper_rule_takes_the_cheapest_mode_after_each_dwell():
    """(0.3, 0.12, 0.4): Ackermann costs 0.0144, crab 0.0151. Started in crab (as after a side
    step), the default rule keeps crab for one dwell only, then takes Ackermann."""
    sel = ModeSelector()
    _run(sel, [(0.0, 0.3, 0.0)] * 2)
    assert sel.mode is BaseMode.CRAB
    costs = matching_costs(0.3, 0.12, 0.4, sel.config.rotation_radius)
    assert costs[BaseMode.ACKERMANN] < costs[BaseMode.CRAB]
    cmds = _run(sel, [(0.3, 0.12, 0.4)] * 10, t0=2 * DT)
    switched = next(k for k, c in enumerate(cmds) if c.mode is BaseMode.ACKERMANN)
    # Crab was selected at t = 0; the dwell (0.2 s) ends at the cycle at t = 0.2 s.
    assert (switched + 2) * DT == pytest.approx(sel.config.dwell)
    assert all(c.mode is BaseMode.ACKERMANN for c in cmds[switched:])
    # The damped option keeps the costlier crab: Ackermann does not win by half crab's cost.
    damped = ModeSelector(DAMPED)
    _run(damped, [(0.0, 0.3, 0.0)] * 2)
    assert all(c.mode is BaseMode.CRAB for c in _run(damped, [(0.3, 0.12, 0.4)] * 100, 2 * DT))


def test_without_filter_and_hysteresis_the_same_stream_would_chatter():
    """The no-chatter result above is the filter/hysteresis/dwell at work, not a quiet stream."""
    bare = ModeConfig(dwell=0.0, cost_tau=0.0, hysteresis=0.0, hysteresis_ratio=0.0)
    switches, _ = _switches(ModeSelector(bare), 0)
    assert switches > 10


def test_dwell_then_switch_when_the_intent_changes():
    cfg = ModeConfig(dwell=0.2)
    sel = ModeSelector(cfg)
    cmds = _run(sel, [(0.5, 0.0, 0.4)] * 10 + [(0.0, 0.0, 1.0)] * 10)
    assert cmds[9].mode is BaseMode.ACKERMANN
    # The dwell has long expired: the switch waits only for the low-passed costs to cross.
    switched_at = next(k for k, c in enumerate(cmds) if c.switched and k > 0)
    assert 10 <= switched_at and (switched_at - 10) * DT <= 0.2
    assert all(c.mode is BaseMode.SPIN for c in cmds[switched_at:])
    # Right after a switch the new mode is kept for the dwell even if the intent flips back.
    sel = ModeSelector(cfg)
    cmds = _run(sel, [(0.0, 0.0, 1.0)] * 2 + [(0.0, 0.5, 0.0)] * 10)
    first_crab = next(k for k, c in enumerate(cmds) if c.mode is BaseMode.CRAB)
    assert (first_crab - 0) * DT >= cfg.dwell - 1e-9
    assert all(c.mode is BaseMode.SPIN for c in cmds[:first_crab])


def test_stillness_keeps_the_mode_and_commands_zero():
    sel = ModeSelector()
    _run(sel, [(0.0, 0.3, 0.0)] * 3)
    cmd = _run(sel, [(0.001, 0.0, 0.001)] * 20, t0=1.0)[-1]
    assert cmd.mode is BaseMode.CRAB
    np.testing.assert_array_equal(cmd.twist, 0.0)
    assert sel.hold().twist.tolist() == [0.0, 0.0, 0.0]


def test_base_step_numpy_and_jax_agree_and_keep_mode_zeros():
    """Property over random twists: the pure step (the envs' implementation) executes only the
    selected mode's components, and numpy and jax.numpy (what MJX traces) agree."""
    import jax.numpy as jnp

    from panovla_jax.teleop.base_modes import FRESH, MODE_INDEX, MODE_ORDER, base_step

    rng = np.random.default_rng(3)
    n = 500
    desired = rng.normal(0.0, [0.6, 0.6, 1.5], size=(n, 3)) * rng.choice([0, 1], (n, 3))
    mode = rng.integers(0, 3, n)
    elapsed = rng.choice([0.0, 0.1, 0.3, FRESH], n)
    cfg = ModeConfig()
    got_np = base_step(mode, elapsed, desired.astype(np.float32), cfg)
    got_j = base_step(jnp.asarray(mode), jnp.asarray(elapsed), jnp.asarray(desired), cfg, jnp)
    for a, b in zip(got_np, got_j):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6)
    new_mode, restart, twist, switched = got_np
    zero = {BaseMode.SPIN: (0, 1), BaseMode.CRAB: (2,), BaseMode.ACKERMANN: (1,)}
    for i in range(n):
        for c in zero[MODE_ORDER[new_mode[i]]]:
            assert twist[i, c] == 0.0
    # Within the dwell nothing switches; a switch always restarts the dwell.
    assert not np.any(switched & (elapsed < cfg.dwell))
    assert np.all(restart[switched])
    # The selector (teleop) makes the same choice as the pure step for one cycle.
    for i in range(50):
        sel = ModeSelector(ModeConfig(initial_mode=MODE_ORDER[mode[i]]))
        cmd = sel.step(desired[i], 0.0)
        assert MODE_INDEX[cmd.mode] == base_step(mode[i], FRESH, desired[i], cfg)[0]

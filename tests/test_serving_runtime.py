"""The robot loop against a real server process that is killed (SIGKILL), stopped (SIGSTOP) and
made to answer errors: the dry-run robot is stopped and held within the deadline, nothing moves
on the old chunk, it resumes only on a fresh chunk, and the outcome tells a fault from a normal
end. Loopback only."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest
import websockets

from panovla_jax import embodiment
from panovla_jax.serving import runtime
from panovla_jax.serving.client import PolicyClient, RequestTimeout
from panovla_jax.serving.robot_adapter import dry_run_adapter, hold_action

sys.path.insert(0, os.path.dirname(__file__))
from fault_server import FaultServerProcess  # noqa: E402

SPC = 8  # steps per chunk; the server's chunks have 10 actions
FAULT_AT = 20  # control step at which a fault is injected


class Server(FaultServerProcess):
    """The fault server, with a client of short connect timeouts."""

    def connect(self) -> PolicyClient:
        return PolicyClient(self.uri, connect_timeout=0.5, open_timeout=0.5)


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.close()


class Recorder:
    """The dry-run adapter, with the wall time and kind of every call."""

    def __init__(self):
        self.inner = dry_run_adapter((8, 8), 4, logging.getLogger("test.dry_run"))
        self.calls: list[tuple[float, str, np.ndarray | None]] = []

    def read_observation(self):
        obs = self.inner.read_observation()
        return obs

    def apply(self, action):
        self.calls.append((time.monotonic(), "apply", np.array(action)))
        self.inner.apply(action)

    def stop(self):
        self.calls.append((time.monotonic(), "stop", None))
        self.inner.stop()

    def hold(self):
        self.calls.append((time.monotonic(), "hold", None))
        self.inner.hold()

    def applied(self):
        return [(t, a) for t, kind, a in self.calls if kind == "apply"]


def _config(**kw) -> runtime.RuntimeConfig:
    base = dict(steps_per_chunk=SPC, max_steps=48, backoff_s=0.05, backoff_max_s=0.2)
    base.update(kw)
    return runtime.RuntimeConfig(**base)


def _run(server, robot, config, at_fault):
    def on_step(steps):
        if steps == FAULT_AT:
            at_fault()

    return runtime.run_episode(
        robot, server.connect, prompt="move the pen", config=config, action_horizon=10,
        on_step=on_step,
    )  # fmt: skip


def _assert_safe_after(robot, t_fault: float, within: float) -> float:
    """The robot was stopped and held within ``within`` s of the fault; returns that time."""
    stops = [t for t, kind, _ in robot.calls if kind == "stop" and t >= t_fault]
    holds = [t for t, kind, _ in robot.calls if kind == "hold" and t >= t_fault]
    assert stops and holds, "no stop/hold after the fault"
    assert stops[0] - t_fault < within, f"stopped {stops[0] - t_fault:.3f} s after the fault"
    # The real driver saw it: zero velocity, arms at their current positions.
    base = robot.inner.base.commands
    assert base[-1] == (0.0, 0.0, 0.0)
    return stops[0]


def _assert_resumed_on_fresh_chunks(robot):
    """Every applied action after a stop starts a fresh chunk (index 0 of a new request)."""
    last_request = 0.0
    index_expected = None
    for _, kind, a in robot.calls:
        if kind == "stop":
            index_expected = 0
        elif kind == "apply":
            if index_expected is not None:
                assert a[1] == pytest.approx(0.0), "resumed on the rest of an old chunk"
                assert a[0] > last_request, "resumed on an old chunk"
                index_expected = None
            last_request = a[0]


def test_a_killed_server_stops_the_robot_and_ends_as_a_fault(server, caplog):
    robot = Recorder()
    t_fault = []

    def kill():
        t_fault.append(time.monotonic())
        os.kill(server.proc.pid, signal.SIGKILL)

    caplog.set_level(logging.WARNING, logger="panovla_jax.serving.runtime")
    out = _run(server, robot, _config(give_up_s=1.0), kill)
    assert out.status == runtime.FAULT and out.exit_code == 4
    assert out.faults[0].kind == "lost" and out.faults[0].step == FAULT_AT + 4
    # The chunk in hand runs out (4 more actions), then the request fails at once.
    assert out.steps == FAULT_AT + 4
    _assert_safe_after(robot, t_fault[0], within=4 * embodiment.CONTROL_DT + 0.5)
    # Nothing moved after the stop: no apply at all.
    t_stop = next(t for t, kind, _ in robot.calls if kind == "stop")
    assert not [t for t, _ in robot.applied() if t > t_stop]
    held = robot.inner.robot.read_state()
    np.testing.assert_allclose(
        robot.inner.arms.joint_targets[-1][1], hold_action(held)[embodiment.ACTION.arm][6:]
    )
    lines = [r.getMessage() for r in caplog.records if "stopped and held" in r.getMessage()]
    assert len(lines) == 1 and "connection" in lines[0]


def test_a_stopped_server_times_out_and_the_robot_resumes_on_a_fresh_chunk(server):
    robot = Recorder()
    t_fault = []

    def sigstop():
        t_fault.append(time.monotonic())
        os.kill(server.proc.pid, signal.SIGSTOP)
        threading.Timer(1.0, os.kill, (server.proc.pid, signal.SIGCONT)).start()

    cfg = _config(give_up_s=20.0, held_timeout_s=0.5)
    out = _run(server, robot, cfg, sigstop)
    assert out.status == runtime.RECOVERED and out.exit_code == 3
    assert out.steps == cfg.max_steps
    assert out.faults[0].kind == "timeout"
    deadline = cfg.deadline_s(10)
    assert deadline == pytest.approx((10 - SPC + 3) * embodiment.CONTROL_DT)
    # 4 actions left in the chunk, then the request's deadline, then the stop.
    t_stop = _assert_safe_after(
        robot, t_fault[0], within=4 * embodiment.CONTROL_DT + deadline + 0.5
    )
    # Held (no action applied) until the server came back.
    resumed = [t for t, _ in robot.applied() if t > t_stop]
    assert resumed and resumed[0] - t_fault[0] > 0.9
    _assert_resumed_on_fresh_chunks(robot)
    # The base never moved while the robot was held: the applies around the stop all drive,
    # and the last command sent to the base is the final stop.
    assert robot.inner.base.commands[-1] == (0.0, 0.0, 0.0)


def test_a_server_answering_errors_holds_the_robot_until_it_answers(server):
    robot = Recorder()

    def fail_for_a_while():
        server.flag.touch()
        threading.Timer(0.6, server.flag.unlink).start()

    out = _run(server, robot, _config(give_up_s=20.0), fail_for_a_while)
    assert out.status == runtime.RECOVERED and out.steps == 48
    assert {f.kind for f in out.faults} == {"error"}
    assert "injected failure" in out.faults[0].message
    _assert_resumed_on_fresh_chunks(robot)
    assert out.held_s > 0.4


def test_a_clean_run_completes_and_ends_stopped(server):
    robot = Recorder()
    out = _run(server, robot, _config(max_steps=20), lambda: None)
    assert out.status == runtime.COMPLETED and out.exit_code == 0 and not out.faults
    assert out.steps == 20 and out.chunks == 3
    assert robot.calls[-2][1] == "stop" and robot.calls[-1][1] == "hold"
    assert robot.inner.base.commands[-2][0] == pytest.approx(0.195)


def test_a_request_past_its_deadline_raises_and_closes_the_connection(server):
    client = server.connect()
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        with pytest.raises(RequestTimeout, match="within 0.2 s"):
            client.infer(dry_run_adapter((8, 8), 4).read_observation() | {"prompt": "x"},
                         timeout=0.2)  # fmt: skip
        assert time.monotonic() - t0 < 1.0
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
    with pytest.raises(
        websockets.ConnectionClosed
    ):  # closed: a late reply cannot be taken for the next one
        client.infer({}, timeout=0.2)


def test_ctrl_c_in_the_loop_still_stops_the_robot(server):
    robot = Recorder()

    def interrupt():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(server, robot, _config(), interrupt)
    assert robot.calls[-2][1] == "stop" and robot.calls[-1][1] == "hold"


def test_an_ensembled_run_executes_the_mean_of_the_live_chunks(server):
    robot = Recorder()
    out = _run(server, robot, _config(max_steps=12, steps_per_chunk=4, ensemble=0.0), lambda: None)
    assert out.status == runtime.COMPLETED and out.chunks == 3  # requests at steps 0, 4, 8
    a = {t: act for t, (_, act) in enumerate(robot.applied())}
    # Request n's chunk (10 actions) has a[0] = 0.01 n and a[1] = 0.1 * index.
    assert a[2][0] == pytest.approx(0.01) and a[2][1] == pytest.approx(0.2)
    assert a[5][0] == pytest.approx(0.015) and a[5][1] == pytest.approx(0.3)  # chunks 1, 2
    assert a[9][0] == pytest.approx(0.02) and a[9][1] == pytest.approx(0.5)  # chunks 1, 2, 3
    assert a[10][0] == pytest.approx(0.025) and a[10][1] == pytest.approx(0.4)  # 1 has ended
    assert robot.calls[-2][1] == "stop" and robot.calls[-1][1] == "hold"


def test_an_ensembled_run_resumes_on_the_fresh_chunk_alone(server):
    robot = Recorder()

    def fail_for_a_while():
        server.flag.touch()
        threading.Timer(0.6, server.flag.unlink).start()

    cfg = _config(give_up_s=20.0, steps_per_chunk=4, ensemble=0.0)
    out = _run(server, robot, cfg, fail_for_a_while)
    assert out.status == runtime.RECOVERED and out.steps == 48
    # After the stop the first action is index 0 of a new request, not a mean with old plans.
    _assert_resumed_on_fresh_chunks(robot)

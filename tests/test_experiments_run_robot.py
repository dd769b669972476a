"""``experiments.run_robot`` end to end: the ``--sim`` robot against a real server process that
is killed (SIGKILL), stopped (SIGSTOP) and made to answer errors, each run as its own process
(``python -m experiments.run_robot``), bounded in time; and ``--robot CONFIG`` (``--check`` and a
short run) against the virtual-bus simulated PIPER arms and RANGER base. Loopback only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from experiments import run_robot

sys.path.insert(0, os.path.dirname(__file__))
from fault_server import FaultServerProcess  # noqa: E402

REPO = Path(__file__).parent.parent
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "JAX_PLATFORMS": "cpu"}
RUN_TIMEOUT_S = 120  # a run_robot process never takes longer, faults included
SIM_FLAGS = ["--sim", "move_pen", "--image-size", "16", "--pano-height", "8", "--no-progress"]


class Server(FaultServerProcess):
    """The fault server, waited on by request count."""

    def wait_for_requests(self, n: int, robot: subprocess.Popen, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while self.requests() < n:
            assert robot.poll() is None, f"run_robot ended early: {robot.communicate()}"
            assert time.monotonic() < deadline, "run_robot never got going"
            time.sleep(0.02)


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.close()


def _start_robot(server, tmp_path, *flags) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "experiments.run_robot", "--server", server.uri, *SIM_FLAGS,
           "--json-out", str(tmp_path / "report.json"), *flags]  # fmt: skip
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
    )


def _finish(robot: subprocess.Popen, tmp_path) -> tuple[int, str, str, dict | None]:
    try:
        out, err = robot.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        robot.kill()
        out, err = robot.communicate()
        pytest.fail(f"run_robot did not end within {RUN_TIMEOUT_S} s: {out} {err}")
    report = tmp_path / "report.json"
    return robot.returncode, out, err, json.loads(report.read_text()) if report.exists() else None


def _held_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if "stopped and held" in line]


def test_killed_server_ends_the_sim_run_as_a_fault_with_nothing_moving_after(server, tmp_path):
    robot = _start_robot(server, tmp_path, "--max-steps", "250", "--give-up", "1.0")
    server.wait_for_requests(3, robot)
    t_kill = time.monotonic()
    os.kill(server.proc.pid, signal.SIGKILL)
    rc, out, err, report = _finish(robot, tmp_path)
    took = time.monotonic() - t_kill
    assert rc == 4, (out, err)
    assert out.strip().splitlines()[-1].startswith("fault: no fresh chunk for")
    assert "Traceback" not in err
    lines = _held_lines(err)
    assert len(lines) == 1 and "connection" in lines[0], err
    loop = report["loop"]
    assert loop["status"] == "fault" and loop["exit_code"] == 4
    assert loop["faults"][0]["kind"] == "lost"
    # The chunk in hand ran out, then nothing more was executed: no step past the fault.
    assert loop["steps"] == loop["faults"][0]["step"] < 250
    assert took < 1.0 + 10.0  # give-up plus the reconnect attempts, not the episode's 10 s


def test_stopped_server_times_out_and_the_sim_run_resumes(server, tmp_path):
    robot = _start_robot(server, tmp_path, "--max-steps", "100", "--give-up", "20")
    server.wait_for_requests(3, robot)
    os.kill(server.proc.pid, signal.SIGSTOP)
    threading.Timer(1.5, os.kill, (server.proc.pid, signal.SIGCONT)).start()
    rc, out, err, report = _finish(robot, tmp_path)
    assert rc == 3, (out, err)
    assert out.strip().splitlines()[-1].startswith("recovered: ended after")
    loop = report["loop"]
    # Each hold is one simulated period too (the world goes on while the robot waits), so the
    # simulator's 100-step episode executes a few actions fewer.
    assert 90 <= loop["steps"] <= 100 and loop["faults"][0]["kind"] == "timeout"
    assert "within 0.2 s" in loop["faults"][0]["message"]  # (10 - 8 + 3) control periods
    assert loop["held_s"] > 0.5  # stopped 1.5 s, less the chunk in hand and the deadline
    assert len(_held_lines(err)) == 1 and "resumed on a fresh chunk" in err


def test_erroring_server_holds_the_sim_robot_until_it_answers(server, tmp_path):
    robot = _start_robot(server, tmp_path, "--max-steps", "100", "--request-timeout", "2")
    server.wait_for_requests(3, robot)
    server.flag.touch()
    threading.Timer(0.6, server.flag.unlink).start()
    rc, out, err, report = _finish(robot, tmp_path)
    assert rc == 3, (out, err)
    loop = report["loop"]
    assert {f["kind"] for f in loop["faults"]} == {"error"}
    assert "injected failure" in loop["faults"][0]["message"]
    assert 90 <= loop["steps"] <= 100 and loop["held_s"] > 0.4


def test_a_clean_sim_run_exits_zero(server, tmp_path):
    rc, out, err, report = _finish(
        _start_robot(server, tmp_path, "--max-steps", "24", "--no-realtime"), tmp_path
    )
    assert rc == 0, (out, err)
    assert report["loop"]["chunks"] == 3 and not report["loop"]["faults"]
    assert out.strip().splitlines()[-1] == "completed: ended after 24 steps"
    assert report["stages"] and report["success"] is False


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--request-timeout", "0"], "--request-timeout must be > 0"),
        (["--give-up", "-1"], "--give-up must be > 0"),
        (["--check"], "--check applies to --robot only"),
    ],
)
def test_bad_flags_are_usage_errors(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        run_robot.parse_args(["--server", "ws://127.0.0.1:1", "--dry-run", "--prompt", "x", *flags])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_unreachable_server_is_one_line(capsys):
    t0 = time.monotonic()
    rc = run_robot.main(["--server", "ws://127.0.0.1:9", "--dry-run", "--prompt", "x",
                         "--client", "builtin", "--connect-timeout", "1"])  # fmt: skip
    assert rc == 1
    assert time.monotonic() - t0 < 10  # --connect-timeout bounds the wait (default 30 s)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot reach the policy server")


# ---------------------------------------------------------------- the real rig, simulated


@pytest.fixture
def rig(tmp_path):
    pytest.importorskip("piper_sdk", reason="the 'robot' extra (piper-sdk) is not installed")
    from tests.robot_sim_devices import simulated_rig

    with simulated_rig(tmp_path) as rig:
        yield rig


def test_robot_check_reads_every_device(rig, capsys):
    path, _ = rig
    assert run_robot.main(["--robot", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "ok    left arm" in out and "ok    base" in out and "all devices answered" in out


def test_robot_check_fails_on_a_silent_device(rig, capsys):
    path, devices = rig
    devices["right"].stop()
    assert run_robot.main(["--robot", str(path), "--check"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  right arm" in out and "some devices failed" in out


def test_robot_check_of_a_bad_config_is_one_line(tmp_path, capsys):
    bad = tmp_path / "robot.json"
    bad.write_text("{not json")
    assert run_robot.main(["--robot", str(bad), "--check"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot.json: not JSON" in err[0]


def test_robot_runs_the_loop_and_ends_stopped(rig, server, tmp_path, capsys):
    path, devices = rig
    rc = run_robot.main(["--server", server.uri, "--robot", str(path), "--prompt", "move the pen",
                         "--max-steps", "24", "--no-progress",
                         "--json-out", str(tmp_path / "r.json")])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0, out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["loop"]["steps"] == 24 and report["loop"]["chunks"] == 3
    assert devices["left"].enabled and devices["right"].enabled
    # The server's chunks drive the base at 0.195 m/s; the run ends on the safe stop.
    time.sleep(0.05)
    assert devices["base"].last_command()[1] == (0.0, 0.0, 0.0, 0.0)
    assert out.strip().splitlines()[-1] == "completed: ended after 24 steps"


def test_a_silent_arm_is_a_robot_fault(rig, server, tmp_path, capsys):
    path, devices = rig
    from tests.robot_sim_devices import wait_until

    def stop_the_arm_mid_run():
        # On the loop's first base motion, not on a clock: under CI load the rig's connect alone
        # can outlast any fixed delay, and an arm lost while connecting is a setup error (exit 1).
        def moving():
            return any(cmd[0] != 0.0 for _, cmd in list(devices["base"].commands))

        if wait_until(moving, timeout=30.0):
            devices["left"].stop()

    threading.Thread(target=stop_the_arm_mid_run, daemon=True).start()
    t0 = time.monotonic()
    rc = run_robot.main(["--server", server.uri, "--robot", str(path), "--prompt", "move the pen",
                         "--max-steps", "250", "--no-progress"])  # fmt: skip
    assert rc == run_robot.EXIT_ROBOT_FAULT
    assert time.monotonic() - t0 < 8.0  # not the episode's 10 s
    err = capsys.readouterr().err
    assert "robot fault:" in err and "left arm" in err
    time.sleep(0.05)
    assert devices["base"].last_command()[1] == (0.0, 0.0, 0.0, 0.0)

"""``experiments.retarget`` as a user meets it: a malformed tracker file is one ``FILE:LINE``
error line and a non-zero exit, a usable oddity a ``warning:`` line; ``--live CONFIG`` drives the
same loop from SteamVR (a stand-in of the openvr bindings' IVRSystem), ``--check`` lists the
devices, and a bad config or an unreachable SteamVR is one line."""

from __future__ import annotations

import json

import pytest

from experiments import retarget
from panovla_jax.teleop import stream as st
from panovla_jax.teleop import synthetic


@pytest.fixture(scope="module")
def recording():
    return synthetic.generate("calibrate+ready", seed=0)


def test_a_truncated_tracker_file_is_one_line_and_exit_2(tmp_path, recording, capsys):
    good = st.save_recording(tmp_path / "good.jsonl.gz", recording)
    data = good.read_bytes()
    bad = tmp_path / "cut.jsonl.gz"
    bad.write_bytes(data[: len(data) // 2])
    assert retarget.main(["--input", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {bad}:") and "the gzip stream ends early" in err[0]


def test_a_usable_oddity_is_printed_once_as_a_warning(tmp_path, recording, capsys):
    path = st.save_recording(tmp_path / "odd.jsonl", recording)
    lines = path.read_text().splitlines()
    msg = json.loads(lines[20])
    msg["t"] = json.loads(lines[16])["t"]  # line 21 goes back in time
    lines[20] = json.dumps(msg)
    path.write_text("\n".join(lines) + "\n")
    rc = retarget.main(["--input", str(path), "--out", str(tmp_path / "out"), "--no-record"])
    assert rc == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "odd.jsonl:21" in line]
    assert len(warnings) == 1 and warnings[0].startswith("warning: ")
    assert "timestamp goes back" in warnings[0]


# ------------------------------------------------------------------ live SteamVR (stand-in)


@pytest.fixture
def steamvr(tmp_path, monkeypatch):
    """A tracker config file and SteamVR answering from the stand-in IVRSystem."""
    openvr = pytest.importorskip("openvr", reason="the 'robot' extra (openvr) is not installed")
    from tests.test_robot_openvr import CONFIG, FakeSystem, _pose

    system = FakeSystem()
    system.add(0, openvr.TrackedDeviceClass_HMD, "HMD-1", _pose([0.0, 1.6, -0.1]))
    system.add(3, openvr.TrackedDeviceClass_Controller, "CTL-L", _pose([-0.2, 1.0, -0.3]))
    system.add(4, openvr.TrackedDeviceClass_Controller, "CTL-R", _pose([0.2, 1.0, -0.3]))
    system.add(5, openvr.TrackedDeviceClass_GenericTracker, "LHR-WAIST", _pose([0, 1.0, 0]))
    system.add(6, openvr.TrackedDeviceClass_GenericTracker, "LHR-LFOOT", _pose([-0.1, 0.1, 0]),
               kind="vive_tracker_left_foot")  # fmt: skip
    system.add(7, openvr.TrackedDeviceClass_GenericTracker, "LHR-RFOOT", _pose([0.1, 0.1, 0]))
    system.roles = {
        openvr.TrackedControllerRole_LeftHand: 3,
        openvr.TrackedControllerRole_RightHand: 4,
    }
    calls = []
    monkeypatch.setattr(openvr, "init", lambda app: calls.append("init") or system)
    monkeypatch.setattr(openvr, "shutdown", lambda: calls.append("shutdown"))
    path = tmp_path / "trackers.json"
    path.write_text(json.dumps(CONFIG))
    return path, system, calls


def test_live_check_lists_every_device(steamvr, capsys):
    path, system, calls = steamvr
    system.devices.pop(6)  # the left-ankle tracker is off
    assert retarget.main(["--live", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "headset" in out and "device 0 serial HMD-1, tracking" in out
    assert "left_ankle        role=left_foot: NOT FOUND" in out
    assert calls == ["init", "shutdown"]


def test_live_session_runs_the_teleop_loop_for_its_duration(steamvr, tmp_path, capsys):
    path, _, calls = steamvr
    out = tmp_path / "out"
    rc = retarget.main(["--live", str(path), "--out", str(out), "--duration", "0.4",
                        "--no-record"])  # fmt: skip
    assert rc == 0
    summary = json.loads((out / "replay_summary.json").read_text())
    # 25 Hz for 0.4 s: ticks at 0, 0.04, ..., 0.4 s. A still operator never engages.
    assert summary["cycles"] == 11 and summary["operating_cycles"] == 0
    assert "the operator never engaged" in capsys.readouterr().err
    assert calls == ["init", "shutdown"]


def test_live_with_a_bad_config_or_no_steamvr_is_one_line(steamvr, tmp_path, monkeypatch, capsys):
    path, _, _ = steamvr
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "panovla-openvr-trackers", "version": 1, "devices": {}}')
    assert retarget.main(["--live", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: field 'devices'")

    import openvr

    def no_runtime(app):
        openvr.error_code.InitError.check_error_value(openvr.VRInitError_Init_PathRegistryNotFound)

    monkeypatch.setattr(openvr, "init", no_runtime)
    assert retarget.main(["--live", str(path), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SteamVR is not reachable" in err[0]


def test_input_and_live_are_exclusive(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        retarget.main(["--out", str(tmp_path)])
    assert e.value.code == 2 and "one of --input TRACKS or --live CONFIG" in capsys.readouterr().err


def test_ctrl_c_ends_a_live_session_and_keeps_its_cycles(steamvr, tmp_path):
    path, system, calls = steamvr
    read = system.getDeviceToAbsoluteTrackingPose
    count = []

    def read_then_interrupt(*args):
        count.append(1)
        if len(count) == 6:  # the operator presses Ctrl-C during the sixth sample
            raise KeyboardInterrupt
        return read(*args)

    system.getDeviceToAbsoluteTrackingPose = read_then_interrupt
    out = tmp_path / "out"
    assert retarget.main(["--live", str(path), "--out", str(out), "--no-record"]) == 0
    summary = json.loads((out / "replay_summary.json").read_text())
    assert summary["cycles"] == 5
    assert (out / "replay.png").is_file() and calls == ["init", "shutdown"]

"""The real robot assembled from a config file, against simulated devices: virtual-bus arms and
base, image-sequence cameras. One control period end to end, the device check, config errors."""

import json
import time

import numpy as np
import pytest

from panovla_jax import embodiment
from panovla_jax.robot import faults
from panovla_jax.robot.rig import check_devices, load_robot, load_robot_config
from tests.robot_sim_devices import RIG_FEEDBACK_TIMEOUT, simulated_rig, write_rig_config

pytest.importorskip("piper_sdk", reason="the 'robot' extra (piper-sdk) is not installed")


@pytest.fixture
def sims(tmp_path):
    with simulated_rig(tmp_path) as rig:
        yield rig


def test_check_devices_reports_every_device(sims):
    path, devices = sims
    ok, report = check_devices(load_robot_config(path))
    assert ok, report
    lines = report.splitlines()
    assert len(lines) == 4 and lines[1].startswith("ok    right arm")
    assert lines[0].startswith("ok    left arm") and "q=[+0.000 +1.570 -1.348" in lines[0]
    assert "0/6 joints enabled" in lines[0]  # checking powers nothing
    assert lines[2].startswith("ok    base") and "vehicle normal" in lines[2]
    assert lines[3].startswith("ok    cameras") and "pano 32×16" in lines[3]
    assert "front 32×24" in lines[3]


def test_check_devices_names_what_is_missing(sims, tmp_path):
    path, devices = sims
    devices["right"].stop()
    config = load_robot_config(path)
    ok, report = check_devices(config, settle=0.2)
    assert not ok
    assert "FAIL  right arm" in report and "feedback" in report
    assert "ok    left arm" in report


def test_one_control_period_end_to_end(sims):
    path, devices = sims
    robot = load_robot(path)
    try:
        assert devices["left"].enabled and devices["right"].enabled
        obs = robot.read_observation()
        assert obs["pano"].shape == (16, 32, 3) and obs["images"]["front"].shape == (24, 32, 3)
        np.testing.assert_allclose(
            obs["state"][embodiment.STATE.arm], embodiment.ARM_HOME, atol=1e-4
        )
        np.testing.assert_allclose(obs["state"][embodiment.STATE.base], 0.0, atol=1e-3)
        action = np.zeros(embodiment.ACTION_DIM, np.float32)
        action[embodiment.ACTION.arm] = embodiment.ARM_HOME
        action[embodiment.ACTION.index("left_joint1_target")] = 0.2
        action[embodiment.ACTION.index("right_gripper_cmd")] = 1.0
        action[embodiment.ACTION.index("base_vx")] = 0.3
        start = time.monotonic()
        for _ in range(25):
            robot.apply(action)
            time.sleep(embodiment.CONTROL_DT)
        state = robot.read_observation()["state"]
        # The simulated base integrates in wall time: a loaded machine oversleeps the periods.
        elapsed = time.monotonic() - start
        assert state[embodiment.STATE.index("left_joint1")] == pytest.approx(0.2, abs=1e-3)
        assert state[embodiment.STATE.index("right_gripper")] == 1.0
        assert 0.1 < state[embodiment.STATE.index("base_x")] < 0.3 * elapsed + 0.05
        assert devices["base"].last_command()[1][0] == pytest.approx(0.3)
        assert robot.safe_stop() == []
        time.sleep(0.05)
        assert devices["base"].last_command()[1] == (0.0, 0.0, 0.0, 0.0)
        # A silent arm stops the loop with a fault; the base is stopped by its watchdog.
        devices["left"].stop()
        time.sleep(RIG_FEEDBACK_TIMEOUT + 0.1)
        with pytest.raises(faults.StaleDataError, match="left arm"):
            robot.apply(action)
        time.sleep(0.2)
        assert devices["base"].last_command()[1] == (0.0, 0.0, 0.0, 0.0)
    finally:
        robot.close()


def test_config_errors_name_file_and_field(tmp_path):
    path, _ = write_rig_config(tmp_path)
    doc = json.loads(path.read_text())
    doc["base"]["watchdgo"] = 0.1
    path.write_text(json.dumps(doc))
    with pytest.raises(
        faults.DeviceConfigError, match=r"robot.json: base: unknown field\(s\) \['watchdgo'\]"
    ):
        load_robot_config(path)
    del doc["base"]["watchdgo"]
    doc["arms"]["left"]["speed_percent"] = 300
    path.write_text(json.dumps(doc))
    with pytest.raises(
        faults.DeviceConfigError, match=r"arms.left.speed_percent must be a number in \[1, 100\]"
    ):
        load_robot_config(path)
    doc["arms"]["left"]["speed_percent"] = 50
    doc["cameras"]["pano"]["sources"] = []
    path.write_text(json.dumps(doc))
    with pytest.raises(faults.DeviceConfigError, match="must list 1 or 2 video sources"):
        load_robot_config(path)
    with pytest.raises(faults.DeviceConfigError, match="does not exist"):
        load_robot_config(tmp_path / "nope.json")

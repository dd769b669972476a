"""The SteamVR tracker source against a stand-in of the openvr bindings' IVRSystem interface.

The stand-in fills the bindings' own ctypes structures (TrackedDevicePose_t, VRControllerState_t)
the way the runtime does, so the source's reading of poses, roles, serials, triggers and buttons
is exercised through the real types.
"""

import json
import math
import types

import numpy as np
import pytest

from panovla_jax.teleop.openvr_source import (
    OpenVRSource,
    OpenVRUnavailable,
    connect_steamvr,
    load_tracker_config,
    parse_tracker_config,
)
from panovla_jax.teleop.rotations import quat_to_mat
from panovla_jax.teleop.stream import (
    BUTTON_GRIP,
    BUTTON_PRIMARY,
    DEVICE_INDEX,
    StreamFormatError,
    frame_to_message,
    message_to_frame,
)

openvr = pytest.importorskip("openvr", reason="the 'robot' extra (openvr) is not installed")

CONFIG = {
    "format": "panovla-openvr-trackers",
    "version": 1,
    "devices": {
        "headset": {"role": "hmd"},
        "left_controller": {"role": "left_hand"},
        "right_controller": {"role": "right_hand"},
        "waist": {"serial": "LHR-WAIST"},
        "left_ankle": {"role": "left_foot"},
        "right_ankle": {"serial": "LHR-RFOOT"},
    },
}


class FakeSystem:
    """IVRSystem's tracking calls, answered from a table of devices."""

    def __init__(self):
        self.devices = {}  # index → dict(cls, serial, kind, pose (3×4, y-up), result, ...)
        self.roles = {}  # controller role → index

    def add(self, i, cls, serial, pose, kind="", result=openvr.TrackingResult_Running_OK):
        self.devices[i] = dict(cls=cls, serial=serial, kind=kind, pose=np.asarray(pose, float),
                               result=result, connected=True, pressed=0, trigger=0.0)  # fmt: skip

    def getDeviceToAbsoluteTrackingPose(self, origin, t, poses):
        assert origin == openvr.TrackingUniverseStanding
        for i in range(len(poses)):
            poses[i].bPoseIsValid = False
            poses[i].bDeviceIsConnected = False
        for i, d in self.devices.items():
            for r in range(3):
                for c in range(4):
                    poses[i].mDeviceToAbsoluteTracking.m[r][c] = d["pose"][r, c]
            poses[i].eTrackingResult = d["result"]
            poses[i].bPoseIsValid = d["result"] == openvr.TrackingResult_Running_OK
            poses[i].bDeviceIsConnected = d["connected"]
        return poses

    def getTrackedDeviceClass(self, i):
        d = self.devices.get(i)
        return openvr.TrackedDeviceClass_Invalid if d is None else d["cls"]

    def getStringTrackedDeviceProperty(self, i, prop):
        d = self.devices.get(i)
        if d is None:
            raise openvr.error_code.TrackedProp_InvalidDevice()
        if prop == openvr.Prop_SerialNumber_String:
            return d["serial"]
        if prop == openvr.Prop_ControllerType_String:
            return d["kind"]
        raise openvr.error_code.TrackedProp_UnknownProperty()

    def getInt32TrackedDeviceProperty(self, i, prop):
        if prop == openvr.Prop_Axis0Type_Int32 + 1:
            return openvr.k_eControllerAxis_Trigger
        return 0

    def getTrackedDeviceIndexForControllerRole(self, role):
        return self.roles.get(role, openvr.k_unTrackedDeviceIndexInvalid)

    def getControllerState(self, i):
        state = openvr.VRControllerState_t()
        d = self.devices[i]
        state.ulButtonPressed = d["pressed"]
        state.rAxis[1].x = d["trigger"]
        return True, state


def _pose(p_yup, yaw_about_up=0.0):
    """A 3×4 y-up pose: rotation about +y (up) by the angle, then the position."""
    c, s = math.cos(yaw_about_up), math.sin(yaw_about_up)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.concatenate([rot, np.array(p_yup, float)[:, None]], axis=1)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture
def rig():
    sys = FakeSystem()
    sys.add(0, openvr.TrackedDeviceClass_HMD, "HMD-1", _pose([0.1, 1.6, -0.5], 0.5))
    sys.add(3, openvr.TrackedDeviceClass_Controller, "CTL-L", _pose([-0.2, 1.0, -0.3]))
    sys.add(4, openvr.TrackedDeviceClass_Controller, "CTL-R", _pose([0.2, 1.0, -0.3]))
    sys.add(5, openvr.TrackedDeviceClass_GenericTracker, "LHR-WAIST", _pose([0, 1.0, 0]))
    sys.add(6, openvr.TrackedDeviceClass_GenericTracker, "LHR-LFOOT", _pose([-0.1, 0.1, 0]),
            kind="vive_tracker_left_foot")  # fmt: skip
    sys.add(7, openvr.TrackedDeviceClass_GenericTracker, "LHR-RFOOT", _pose([0.1, 0.1, 0]))
    sys.roles = {
        openvr.TrackedControllerRole_LeftHand: 3,
        openvr.TrackedControllerRole_RightHand: 4,
    }
    clock = Clock()
    src = OpenVRSource(parse_tracker_config(CONFIG), sys, clock=clock)
    return sys, src, clock


def test_poses_roles_serials_and_axes(rig):
    sys, src, clock = rig
    (frame,) = src.poll(clock())
    assert frame.valid.all()
    assert frame.timestamp == 100.0 and frame.seq == 1
    # y-up (x right, y up, -z forward) → z-up (x forward, y left, z up)
    np.testing.assert_allclose(frame.pose("headset")[0], [0.5, -0.1, 1.6], atol=1e-6)
    np.testing.assert_allclose(frame.pose("left_ankle")[0], [0.0, 0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(frame.pose("right_ankle")[0], [0.0, -0.1, 0.1], atol=1e-6)
    # A turn about OpenVR's up axis is a yaw about z here.
    rot = quat_to_mat(frame.pose("headset")[1])
    assert math.atan2(rot[1, 0], rot[0, 0]) == pytest.approx(0.5, abs=1e-6)
    assert rot[2, 2] == pytest.approx(1.0, abs=1e-6)
    # Trigger (axis typed Trigger) and buttons (A → primary, grip → grip).
    sys.devices[4]["trigger"] = 0.75
    sys.devices[4]["pressed"] = (1 << 7) | (1 << 2)
    (frame,) = src.poll()
    assert frame.trigger.tolist() == [0.0, 0.75]
    assert frame.pressed("right_controller", BUTTON_PRIMARY)
    assert frame.pressed("right_controller", BUTTON_GRIP)
    assert not frame.pressed("left_controller", BUTTON_PRIMARY)
    # The frames are the stream's own type: the schema round-trips them.
    again = message_to_frame(frame_to_message(frame))
    np.testing.assert_allclose(again.position, frame.position)


def test_lost_tracking_and_reconnect(rig):
    sys, src, clock = rig
    sys.devices[5]["result"] = openvr.TrackingResult_Running_OutOfRange
    (frame,) = src.poll()
    assert not frame.valid[DEVICE_INDEX["waist"]] and frame.valid.sum() == 5
    # The right-ankle tracker drops out and comes back at another index.
    d = sys.devices.pop(7)
    sys.devices[9] = dict(d, connected=True)
    sys.devices[7] = dict(d, connected=False, serial="gone")
    (frame,) = src.poll()
    assert not frame.valid[DEVICE_INDEX["right_ankle"]]
    clock.t += 0.5  # look-ups of missing devices wait for the resolve interval
    assert not src.poll()[0].valid[DEVICE_INDEX["right_ankle"]]
    clock.t += 0.6
    (frame,) = src.poll()
    assert frame.valid[DEVICE_INDEX["right_ankle"]]
    np.testing.assert_allclose(frame.pose("right_ankle")[0], [0.0, -0.1, 0.1], atol=1e-6)
    report = src.check()
    assert "right_ankle" in report and "device 9 serial LHR-RFOOT" in report


def test_missing_device_reported(rig):
    sys, src, clock = rig
    sys.devices.pop(6)
    src.resolve(force=True)
    assert "left_ankle        role=left_foot: NOT FOUND" in src.check()
    assert not src.poll()[0].valid[DEVICE_INDEX["left_ankle"]]


def test_config_errors_name_file_and_field(tmp_path):
    path = tmp_path / "trackers.json"
    bad = json.loads(json.dumps(CONFIG))
    bad["devices"]["waist"] = {"serial": ""}
    path.write_text(json.dumps(bad))
    with pytest.raises(StreamFormatError, match=r"trackers.json: devices.waist field 'serial'"):
        load_tracker_config(path)
    del bad["devices"]["waist"]
    path.write_text(json.dumps(bad))
    with pytest.raises(StreamFormatError, match=r"missing \['waist'\]"):
        load_tracker_config(path)
    bad["devices"]["waist"] = {"role": "waist"}
    bad["buttons"] = {"primary": 99}
    path.write_text(json.dumps(bad))
    with pytest.raises(StreamFormatError, match="buttons.primary must be an int in 0..63"):
        load_tracker_config(path)
    with pytest.raises(StreamFormatError, match="does not exist"):
        load_tracker_config(tmp_path / "none.json")


def test_no_steamvr_is_one_clear_error():
    def init(app_type):  # what the bindings raise on a machine without SteamVR
        assert app_type == openvr.VRApplication_Background  # never launches SteamVR
        openvr.error_code.InitError.check_error_value(openvr.VRInitError_Init_PathRegistryNotFound)

    bindings = types.SimpleNamespace(
        init=init, VRApplication_Background=openvr.VRApplication_Background,
        error_code=openvr.error_code,
    )  # fmt: skip
    with pytest.raises(OpenVRUnavailable, match="SteamVR is not reachable: .*is SteamVR running"):
        connect_steamvr(bindings)


def test_ticks_pace_samples_at_the_control_rate(rig):
    sys, _, clock = rig
    slept = []

    def sleep(dt):
        slept.append(dt)
        clock.t += dt

    src = OpenVRSource(parse_tracker_config(CONFIG), sys, clock=clock, sleep=sleep)
    ticks = list(src.ticks(25.0, duration=0.2))
    assert [round(t - 100.0, 6) for t, _ in ticks] == [0.0, 0.04, 0.08, 0.12, 0.16, 0.2]
    assert all(len(frames) == 1 and frames[0].valid.all() for _, frames in ticks)
    assert [f.seq for _, (f,) in ticks] == [1, 2, 3, 4, 5, 6]

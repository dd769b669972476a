"""Live tracker frames from SteamVR through the ``openvr`` Python bindings.

A :class:`OpenVRSource` is a :class:`~panovla_jax.teleop.stream.TrackerSource`: each
:meth:`~OpenVRSource.poll` samples the six devices once and returns one
:class:`~panovla_jax.teleop.stream.TrackerFrame`, stamped on this host's clock, so the retargeter
and the safety monitor consume it exactly as they consume the UDP receiver's frames.

Which SteamVR device plays which part comes from a config file (JSON)::

    {"format": "panovla-openvr-trackers", "version": 1,
     "devices": {"headset": {"role": "hmd"},
                 "left_controller": {"role": "left_hand"},
                 "right_controller": {"role": "right_hand"},
                 "waist": {"serial": "LHR-0A1B2C3D"},
                 "left_ankle": {"role": "left_foot"},
                 "right_ankle": {"serial": "LHR-4E5F6A7B"}},
     "buttons": {"primary": 7, "secondary": 1, "grip": 2, "menu": 0}}

A device is named by ``serial`` (``Prop_SerialNumber_String``) or by ``role``: ``hmd`` (the
headset), ``left_hand`` / ``right_hand`` (SteamVR's controller roles), or a tracker role that
SteamVR's "Manage Trackers" page assigns (``waist``, ``left_foot``, ``right_foot``, ``chest``,
…; SteamVR reports it as the controller type ``vive_tracker_<role>``). ``buttons`` (optional)
maps the stream's button bits to OpenVR button ids (``k_EButton_*``; the defaults are A, B/menu,
grip, system). A device that is not found, not connected or not tracking (anything but
``TrackingResult_Running_OK``) is marked invalid in the frame; missing devices are looked up
again at most once a second, so a tracker that reconnects comes back.

Poses: OpenVR's standing universe is y up, x right, −z forward, metres; poses are converted to
the stream's z-up frame with :func:`~panovla_jax.teleop.stream.from_y_up`. The trigger is the
controller axis whose type is ``k_eControllerAxis_Trigger`` (axis 1 if none says so).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from panovla_jax.teleop.rotations import mat_to_quat
from panovla_jax.teleop.stream import (
    BUTTON_GRIP,
    BUTTON_MENU,
    BUTTON_PRIMARY,
    BUTTON_SECONDARY,
    CONTROLLERS,
    DEVICE_INDEX,
    DEVICES,
    N_DEVICES,
    StreamFormatError,
    TrackerFrame,
    from_y_up,
    paced,
)

CONFIG_FORMAT = "panovla-openvr-trackers"
CONFIG_VERSION = 1
CONTROLLER_ROLES = ("left_hand", "right_hand")
# Button bit of the stream → OpenVR button id (k_EButton_A, _ApplicationMenu, _Grip, _System).
DEFAULT_BUTTONS = {"primary": 7, "secondary": 1, "grip": 2, "menu": 0}
_BUTTON_BITS = {
    "primary": BUTTON_PRIMARY,
    "secondary": BUTTON_SECONDARY,
    "grip": BUTTON_GRIP,
    "menu": BUTTON_MENU,
}
_RESOLVE_EVERY = 1.0  # s between look-ups of devices not found


class OpenVRUnavailable(RuntimeError):
    """SteamVR (or the bindings) cannot be reached."""


def load_tracker_config(path: str | Path) -> dict[str, Any]:
    """Read and check a tracker config; errors name the file and the field.

    Returns {"devices": {device: ("role" | "serial", value)}, "buttons": {bit name: button id}}.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise StreamFormatError(f"tracker config {str(path)!r} does not exist") from None
    except ValueError as e:
        raise StreamFormatError(f"{path}: not JSON ({e})") from None
    return parse_tracker_config(doc, str(path))


def parse_tracker_config(doc: Any, where: str = "tracker config") -> dict[str, Any]:
    """Check a tracker config document (see the module docstring)."""
    if not isinstance(doc, dict) or doc.get("format") != CONFIG_FORMAT:
        raise StreamFormatError(f"{where}: not a {CONFIG_FORMAT} file (field 'format')")
    if doc.get("version") != CONFIG_VERSION:
        raise StreamFormatError(
            f"{where}: version {doc.get('version')!r}, this reader knows {CONFIG_VERSION}"
        )
    devices = doc.get("devices")
    if not isinstance(devices, dict):
        raise StreamFormatError(f"{where}: field 'devices' must be an object")
    unknown = set(devices) - set(DEVICES)
    missing = set(DEVICES) - set(devices)
    if unknown or missing:
        raise StreamFormatError(
            f"{where}: field 'devices' must name exactly {', '.join(DEVICES)}"
            + (f"; unknown {sorted(unknown)}" if unknown else "")
            + (f"; missing {sorted(missing)}" if missing else "")
        )
    out: dict[str, tuple[str, str]] = {}
    for name in DEVICES:
        entry = devices[name]
        here = f"{where}: devices.{name}"
        if not isinstance(entry, dict) or len(entry) != 1 or not set(entry) <= {"role", "serial"}:
            raise StreamFormatError(f"{here} must be {{'role': ...}} or {{'serial': ...}}")
        ((key, value),) = entry.items()
        if not isinstance(value, str) or not value:
            raise StreamFormatError(f"{here} field {key!r} must be a non-empty string")
        if key == "role" and name == "headset" and value != "hmd":
            raise StreamFormatError(f"{here}: the headset's role is 'hmd', got {value!r}")
        out[name] = (key, value)
    buttons = dict(DEFAULT_BUTTONS)
    given = doc.get("buttons", {})
    if not isinstance(given, dict) or set(given) - set(DEFAULT_BUTTONS):
        raise StreamFormatError(
            f"{where}: field 'buttons' maps {', '.join(DEFAULT_BUTTONS)} to OpenVR button ids"
        )
    for key, value in given.items():
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 64:
            raise StreamFormatError(
                f"{where}: buttons.{key} must be an int in 0..63, got {value!r}"
            )
        buttons[key] = value
    return {"devices": out, "buttons": buttons}


def _import_openvr():
    try:
        import openvr
    except ImportError as e:
        raise OpenVRUnavailable(
            f"the openvr bindings are not installed ({e}); install the 'robot' extra"
        ) from None
    return openvr


def connect_steamvr(openvr_module=None):
    """IVRSystem of a running SteamVR, as a background application (it never starts SteamVR)."""
    vr = openvr_module or _import_openvr()
    try:
        return vr.init(vr.VRApplication_Background)
    except vr.error_code.OpenVRError as e:
        raise OpenVRUnavailable(f"SteamVR is not reachable: {e} (is SteamVR running?)") from None


def open_tracker_source(config_path: str | Path) -> OpenVRSource:
    """The SteamVR source of a tracker config file (SteamVR must be running)."""
    return OpenVRSource(load_tracker_config(config_path))


class OpenVRSource:
    """The six devices of a tracker config, read from SteamVR (see the module docstring)."""

    def __init__(
        self,
        config: dict[str, Any],
        system=None,
        *,
        openvr_module=None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.vr = openvr_module or _import_openvr()
        self._owns_runtime = system is None  # shut SteamVR's client down only if we started it
        self.system = system if system is not None else connect_steamvr(self.vr)
        self.config = config
        self._clock = clock
        self._sleep = sleep
        self._seq = 0
        self._index: dict[str, int | None] = dict.fromkeys(DEVICES)
        self._trigger_axis: dict[int, int] = {}
        self._last_resolve = -float("inf")
        self._poses = (self.vr.TrackedDevicePose_t * self.vr.k_unMaxTrackedDeviceCount)()

    # -- device look-up -------------------------------------------------------------------
    def _string_prop(self, index: int, prop) -> str | None:
        try:
            return self.system.getStringTrackedDeviceProperty(index, prop)
        except self.vr.error_code.OpenVRError:
            return None

    def _find(self, key: str, value: str) -> int | None:
        vr = self.vr
        if key == "role" and value == "hmd":
            return vr.k_unTrackedDeviceIndex_Hmd
        if key == "role" and value in CONTROLLER_ROLES:
            role = (vr.TrackedControllerRole_LeftHand, vr.TrackedControllerRole_RightHand)[
                CONTROLLER_ROLES.index(value)
            ]
            i = self.system.getTrackedDeviceIndexForControllerRole(role)
            return None if i == vr.k_unTrackedDeviceIndexInvalid else int(i)
        for i in range(vr.k_unMaxTrackedDeviceCount):
            if self.system.getTrackedDeviceClass(i) == vr.TrackedDeviceClass_Invalid:
                continue
            if key == "serial" and self._string_prop(i, vr.Prop_SerialNumber_String) == value:
                return i
            if key == "role":
                kind = self._string_prop(i, vr.Prop_ControllerType_String)
                if kind == f"vive_tracker_{value}":
                    return i
        return None

    def resolve(self, force: bool = False) -> dict[str, int | None]:
        """Device index of each stream device (None: not found), looking up the missing ones."""
        now = self._clock()
        if force or now - self._last_resolve >= _RESOLVE_EVERY:
            self._last_resolve = now
            for name, (key, value) in self.config["devices"].items():
                if self._index[name] is None or force:
                    self._index[name] = self._find(key, value)
        return dict(self._index)

    def _trigger_axis_of(self, index: int) -> int:
        if index not in self._trigger_axis:
            axis = 1
            for k in range(5):
                try:
                    kind = self.system.getInt32TrackedDeviceProperty(
                        index, self.vr.Prop_Axis0Type_Int32 + k
                    )
                except self.vr.error_code.OpenVRError:
                    continue
                if kind == self.vr.k_eControllerAxis_Trigger:
                    axis = k
                    break
            self._trigger_axis[index] = axis
        return self._trigger_axis[index]

    # -- sampling -------------------------------------------------------------------------
    def sample(self) -> TrackerFrame:
        """One frame of the six devices, now."""
        vr = self.vr
        index = self.resolve()
        self.system.getDeviceToAbsoluteTrackingPose(vr.TrackingUniverseStanding, 0.0, self._poses)
        stamp = self._clock()
        pos = np.zeros((N_DEVICES, 3))
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (N_DEVICES, 1))
        valid = np.zeros(N_DEVICES, bool)
        trigger = np.zeros(2)
        buttons = np.zeros(2, np.int64)
        for name, i in index.items():
            if i is None:
                continue
            d = DEVICE_INDEX[name]
            pose = self._poses[i]
            ok = (
                bool(pose.bPoseIsValid)
                and bool(pose.bDeviceIsConnected)
                and pose.eTrackingResult == vr.TrackingResult_Running_OK
            )
            if not ok:
                if not pose.bDeviceIsConnected:
                    self._index[name] = None  # look it up again: its index may change
                continue
            m = np.array([[pose.mDeviceToAbsoluteTracking.m[r][c] for c in range(4)]
                          for r in range(3)])  # fmt: skip
            p, q = from_y_up(m[:, 3], mat_to_quat(m[:, :3]))
            if not (np.isfinite(p).all() and np.isfinite(q).all()):
                continue
            pos[d], quat[d], valid[d] = p, q, True
            if name in CONTROLLERS:
                c = CONTROLLERS.index(name)
                got, state = self.system.getControllerState(i)
                if got:
                    trigger[c] = float(np.clip(state.rAxis[self._trigger_axis_of(i)].x, 0, 1))
                    pressed = int(state.ulButtonPressed)
                    for key, bit in _BUTTON_BITS.items():
                        if pressed >> self.config["buttons"][key] & 1:
                            buttons[c] |= bit
        self._seq += 1
        return TrackerFrame(stamp, self._seq, pos, quat, valid, trigger, buttons)

    def poll(self, now: float | None = None) -> list[TrackerFrame]:
        """TrackerSource: one fresh sample (a live runtime has no backlog to drain)."""
        del now
        return [self.sample()]

    def ticks(
        self, rate_hz: float, duration: float = math.inf
    ) -> Iterator[tuple[float, list[TrackerFrame]]]:
        """Wall-clock control ticks at ``rate_hz`` for ``duration`` s: (time, [one sample]),
        like ``UdpReceiver.ticks``, so the teleop loop drives either source the same way."""
        for _ in paced(rate_hz, duration, self._clock, self._sleep):
            frames = self.poll()
            yield frames[0].timestamp, frames

    def check(self) -> str:
        """A printable line per device: which SteamVR device it is and whether it tracks."""
        index = self.resolve(force=True)
        frame = self.sample()
        lines = []
        for name in DEVICES:
            key, value = self.config["devices"][name]
            i = index[name]
            if i is None:
                lines.append(f"{name:17s} {key}={value}: NOT FOUND")
                continue
            serial = self._string_prop(i, self.vr.Prop_SerialNumber_String) or "?"
            state = "tracking" if frame.valid[DEVICE_INDEX[name]] else "NOT TRACKING"
            p = frame.position[DEVICE_INDEX[name]]
            lines.append(
                f"{name:17s} {key}={value}: device {i} serial {serial}, {state}, "
                f"p=({p[0]:+.2f}, {p[1]:+.2f}, {p[2]:+.2f}) m"
            )
        return "\n".join(lines)

    def close(self) -> None:
        if self._owns_runtime:
            self.vr.shutdown()

"""Simulated PIPER arm and RANGER MINI base on python-can's virtual bus, for the driver tests.

Each device opens its own bus on the driver's virtual channel, decodes the frames the driver
sends (per the vendor protocols, written here from the protocol tables, not from the drivers'
code) and publishes feedback frames like the real device. ``stop()`` silences it (bus loss).
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import threading
import time
import uuid

import can
import cv2
import numpy as np

from panovla_jax import embodiment, spherical
from panovla_jax.robot.cameras import save_fisheye_calibration

_I32x2 = struct.Struct(">ii")


class _Device:
    rate_hz = 200.0

    def __init__(self, channel: str):
        self.bus = can.Bus(channel=channel, interface="virtual", receive_own_messages=False)
        self.received: list[can.Message] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._rx_loop, daemon=True),
            threading.Thread(target=self._tx_loop, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def frames(self, arbitration_id: int) -> list[can.Message]:
        with self._lock:
            return [m for m in self.received if m.arbitration_id == arbitration_id]

    def _rx_loop(self):
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.02)
            if msg is None:
                continue
            with self._lock:
                self.received.append(msg)
                self.on_frame(msg)

    def _tx_loop(self):
        period = 1.0 / self.rate_hz
        while not self._stop.is_set():
            with self._lock:
                self.step(period)
                out = self.feedback()
            for arbitration_id, data in out:
                self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                          is_extended_id=False))  # fmt: skip
            self._stop.wait(period)

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.bus.shutdown()

    def on_frame(self, msg):  # pragma: no cover - overridden
        raise NotImplementedError

    def step(self, dt):  # pragma: no cover - overridden
        raise NotImplementedError

    def feedback(self):  # pragma: no cover - overridden
        raise NotImplementedError


class SimPiper(_Device):
    """A PIPER arm: motors enable on 0x471, joints follow 0x155..0x157 in CAN/MOVE J mode."""

    speed = 2.0  # rad/s the simulated joints move toward their targets

    def __init__(self, channel: str, start=(0.0, 1.57, -1.3485, 0.0, 0.0, 0.0)):
        self.q = [v * 180_000.0 / math.pi for v in start]  # 0.001 deg
        self.target = list(self.q)
        self.enabled = False
        self.can_mode = False
        self.gripper = 70_000  # 0.001 mm, open
        self.gripper_target = 70_000
        self.estopped = False
        super().__init__(channel)

    def on_frame(self, msg):
        d = bytes(msg.data)
        i = msg.arbitration_id
        if i == 0x471 and d[0] in (7, 0xFF):
            self.enabled = d[1] == 0x02
        elif i == 0x151:
            self.can_mode = d[0] == 0x01 and d[1] == 0x01
        elif i == 0x150 and d[0] in (0x01, 0x02):
            self.estopped = d[0] == 0x01
        elif i in (0x155, 0x156, 0x157) and self.enabled and self.can_mode and not self.estopped:
            a, b = _I32x2.unpack(d)
            k = (i - 0x155) * 2
            self.target[k], self.target[k + 1] = a, b
        elif i == 0x159 and self.enabled and d[6] in (0x01, 0x03):
            self.gripper_target = struct.unpack(">i", d[:4])[0]

    def step(self, dt):
        step = self.speed * dt * 180_000.0 / math.pi
        for k in range(6):
            err = self.target[k] - self.q[k]
            self.q[k] += max(-step, min(step, err))
        self.gripper += max(-1000, min(1000, self.gripper_target - self.gripper))

    def feedback(self):
        q = [int(round(v)) for v in self.q]
        status = 0x40 if self.enabled else 0x00  # bit 6: driver enabled
        low_spd = [(0x261 + k, struct.pack(">HhbBH", 240, 30, 30, status, 0)) for k in range(6)]
        return [
            (0x2A1, bytes([0x01 if self.can_mode else 0x00, 0, 0, 0, 0, 0, 0, 0])),
            (0x2A5, _I32x2.pack(q[0], q[1])),
            (0x2A6, _I32x2.pack(q[2], q[3])),
            (0x2A7, _I32x2.pack(q[4], q[5])),
            (0x2A8, struct.pack(">ihBB", int(self.gripper), 0, 0x40, 0)),
            *low_spd,
        ]


class SimRanger(_Device):
    """A RANGER MINI base: obeys 0x141/0x111 under CAN control, reports 0x211/0x221/0x291."""

    rate_hz = 100.0
    command_timeout = 0.5  # s: the firmware's own stop when commands cease

    def __init__(self, channel: str):
        self.can_control = False
        self.mode = 0
        self.mode_changing = 0
        self._mode_wait = 0.0
        self.motion = (0.0, 0.0, 0.0, 0.0)
        self._last_cmd = 0.0
        self.vehicle_state = 0
        self.commands: list[tuple[float, tuple]] = []  # (time, decoded 0x111)
        super().__init__(channel)

    def on_frame(self, msg):
        d = bytes(msg.data)
        i = msg.arbitration_id
        if i == 0x421:
            self.can_control = d[0] == 0x01
        elif i == 0x141 and d[0] != self.mode:
            self.mode, self.mode_changing, self._mode_wait = d[0], 1, 0.05
        elif i == 0x111:
            cmd = tuple(v / 1000.0 for v in struct.unpack(">hhhh", d))
            self.commands.append((time.monotonic(), cmd))
            if self.can_control and not self.mode_changing and self.vehicle_state == 0:
                self.motion, self._last_cmd = cmd, time.monotonic()

    def step(self, dt):
        if self.mode_changing:
            self._mode_wait -= dt
            if self._mode_wait <= 0:
                self.mode_changing = 0
        if time.monotonic() - self._last_cmd > self.command_timeout or self.vehicle_state:
            self.motion = (0.0, 0.0, 0.0, 0.0)

    def feedback(self):
        lin, ang, lat, steer = (max(-32768, min(32767, int(round(v * 1000)))) for v in self.motion)
        return [
            (
                0x211,
                bytes([self.vehicle_state, 0x01 if self.can_control else 0, 0, 240, 0, 0, 0, 0]),
            ),
            (0x221, struct.pack(">hhhh", lin, ang, lat, steer)),
            (0x291, bytes([self.mode, self.mode_changing, 0, 0, 0, 0, 0, 0])),
        ]

    def last_command(self):
        with self._lock:
            return self.commands[-1] if self.commands else None


def wait_until(cond, timeout: float = 2.0) -> bool:
    """Poll ``cond()`` every 10 ms until it holds (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


# Feedback bound of the simulated rig's devices: far wider than the real ones need (0.1 s arm,
# 0.25 s base), because the simulators share 2 loaded cores with the test suite's workers.
RIG_FEEDBACK_TIMEOUT = 1.5


def _bus(channel: str) -> dict:
    return {"channel": channel, "interface": "virtual", "feedback_timeout": RIG_FEEDBACK_TIMEOUT}


def write_rig_config(tmp_path):
    """A robot config file over virtual-bus channels and image-sequence cameras in tmp_path:
    (path, {"left" | "right" | "base": channel})."""
    tag = uuid.uuid4().hex[:6]
    channels = {"left": f"L-{tag}", "right": f"R-{tag}", "base": f"B-{tag}"}
    lens = {"centre": [31.5, 31.5], "radius": 32.0, "fov_deg": 200.0}
    save_fisheye_calibration(tmp_path / "fisheye.json", [lens, lens])
    lenses = spherical.ideal_lenses(64)
    raw = np.concatenate(
        [np.rint(127 + 100 * spherical.calibrated_fisheye_rays(le, 64, 64)[0]) for le in lenses], 1
    ).astype(np.uint8)
    for name in ("pano", *embodiment.LOCAL_CAMERAS):
        img = raw if name == "pano" else np.full((48, 64, 3), 80, np.uint8)
        for i in range(3):
            cv2.imwrite(str(tmp_path / f"{name}_{i:03d}.png"), img)
    doc = {
        "format": "panovla-robot",
        "version": 1,
        "arms": {a: _bus(channels[a]) for a in embodiment.ARMS},
        "base": _bus(channels["base"]),
        "cameras": {
            "pano": {"sources": ["pano_%03d.png"], "calibration": "fisheye.json"},
            **{n: {"source": f"{n}_%03d.png"} for n in embodiment.LOCAL_CAMERAS},
            "pano_height": 16,
            "image_size": [24, 32],
            "max_age": 30.0,  # the image sequences end at once; their frames must stay usable
        },
    }
    # OpenCV opens sequences relative to the working directory: give it absolute patterns.
    doc["cameras"]["pano"]["sources"] = [str(tmp_path / "pano_%03d.png")]
    for n in embodiment.LOCAL_CAMERAS:
        doc["cameras"][n]["source"] = str(tmp_path / f"{n}_%03d.png")
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(doc))
    return path, channels


@contextlib.contextmanager
def simulated_rig(tmp_path):
    """The config of :func:`write_rig_config` with both arms and the base simulated on its
    channels: yields (path, {"left" | "right" | "base": device}); stops them after."""
    path, channels = write_rig_config(tmp_path)
    devices = {
        "left": SimPiper(channels["left"]),
        "right": SimPiper(channels["right"]),
        "base": SimRanger(channels["base"]),
    }
    try:
        yield path, devices
    finally:
        for d in devices.values():
            d.stop()

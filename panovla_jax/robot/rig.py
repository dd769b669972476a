"""The real robot assembled from a config file: PIPER arms, RANGER base, cameras.

:func:`load_robot` builds a :class:`RealRobot`, the serving layer's
:class:`~panovla_jax.serving.robot_adapter.HardwareAdapter` over the real drivers, and
:func:`check_devices` reads every device once and reports what it found (for a ``--check``
mode). The config file (JSON; paths inside it are relative to the file)::

    {"format": "panovla-robot", "version": 1,
     "arms": {"left":  {"channel": "can_left"},
              "right": {"channel": "can_right", "interface": "socketcan", "speed_percent": 50}},
     "base": {"channel": "can_base", "watchdog": 0.12, "feedback_timeout": 0.25},
     "cameras": {"pano": {"sources": [0], "calibration": "fisheye.json"},
                 "front": {"source": 2}, "left_wrist": {"source": 4}, "right_wrist": {"source": 6},
                 "pano_height": 256, "image_size": [224, 224], "max_age": 0.1}}

``pano.sources`` lists one capture (side-by-side lenses, forward lens left) or two (one device
per lens); a source is a device index, a device path or a stream URL. Unknown fields are errors:
a typo in a robot's config must not silently fall back to a default.

:meth:`RealRobot.safe_stop` is the fail-safe a control loop runs on any fault: the base gets
zero twist and the arms hold their measured pose, each attempted even if the other fails.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from panovla_jax import embodiment
from panovla_jax.robot.cameras import (
    DualFisheyeCamera,
    FrameGrabber,
    LocalCamera,
    RigCameras,
    load_fisheye_calibration,
    open_capture,
)
from panovla_jax.robot.can_bus import DEFAULT_BITRATE, CanConfig
from panovla_jax.robot.faults import DeviceConfigError, RobotFault
from panovla_jax.robot.piper import PiperArm, PiperArms, PiperConfig
from panovla_jax.robot.ranger import RangerBase, RangerConfig
from panovla_jax.serving.robot_adapter import HardwareAdapter

log = logging.getLogger(__name__)

CONFIG_FORMAT = "panovla-robot"
CONFIG_VERSION = 1


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The robot's cameras."""

    pano_sources: tuple  # 1 side-by-side capture or 2 (one per lens): index, path or URL
    calibration: Path  # the dual fisheye's calibration file
    local_sources: dict  # {front, left_wrist, right_wrist: source}
    pano_height: int = 256  # ERP rows (width 2×)
    image_size: tuple[int, int] | None = (224, 224)  # local views resized to (h, w); None: as-is
    max_age: float = 0.1  # s, frames older than this are refused


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Everything :func:`load_robot` needs."""

    arms: dict  # {"left", "right": PiperConfig}
    base: RangerConfig  # the base's CAN link and safety timing
    cameras: CameraConfig  # the four cameras


def _fields(obj: Any, where: str, required: set, optional: set) -> dict:
    if not isinstance(obj, dict):
        raise DeviceConfigError(f"{where} must be an object")
    missing = required - set(obj)
    unknown = set(obj) - required - optional
    if missing:
        raise DeviceConfigError(f"{where}: missing field(s) {sorted(missing)}")
    if unknown:
        raise DeviceConfigError(
            f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(required | optional)}"
        )
    return obj


def _number(v: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
        raise DeviceConfigError(f"{where} must be a number in [{lo}, {hi}], got {v!r}")
    return float(v)


def _can(entry: dict, where: str) -> CanConfig:
    if not isinstance(entry["channel"], str) or not entry["channel"]:
        raise DeviceConfigError(f"{where} field 'channel' must be a CAN interface name")
    interface = entry.get("interface", "socketcan")
    if not isinstance(interface, str):
        raise DeviceConfigError(f"{where} field 'interface' must be a python-can interface name")
    bitrate = int(_number(entry.get("bitrate", DEFAULT_BITRATE), f"{where} field 'bitrate'",
                          10_000, 1_000_000))  # fmt: skip
    return CanConfig(entry["channel"], interface, bitrate)


def _source(v: Any, where: str):
    if isinstance(v, bool) or not isinstance(v, int | str) or v == "":
        raise DeviceConfigError(f"{where} must be a device index, device path or URL, got {v!r}")
    return v


def parse_robot_config(doc: Any, where: str = "robot config", root: Path = Path()) -> RobotConfig:
    """Check a robot config document (see the module docstring)."""
    doc = _fields(doc, where, {"format", "version", "arms", "base", "cameras"}, set())
    if doc["format"] != CONFIG_FORMAT:
        raise DeviceConfigError(f"{where}: not a {CONFIG_FORMAT} file (field 'format')")
    if doc["version"] != CONFIG_VERSION:
        raise DeviceConfigError(
            f"{where}: version {doc['version']!r}, this reader knows {CONFIG_VERSION}"
        )
    arms_doc = _fields(doc["arms"], f"{where}: arms", set(embodiment.ARMS), set())
    arms = {}
    for name in embodiment.ARMS:
        here = f"{where}: arms.{name}"
        optional = {"interface", "bitrate", "speed_percent", "gripper_effort", "feedback_timeout"}
        e = _fields(arms_doc[name], here, {"channel"}, optional)
        arms[name] = PiperConfig(
            can=_can(e, here),
            speed_percent=int(_number(e.get("speed_percent", 50), f"{here}.speed_percent", 1, 100)),
            gripper_effort=_number(e.get("gripper_effort", 1.0), f"{here}.gripper_effort", 0, 5),
            feedback_timeout=_number(
                e.get("feedback_timeout", 0.1), f"{here}.feedback_timeout", 0.01, 2.0
            ),
        )
    here = f"{where}: base"
    b = _fields(
        doc["base"], here, {"channel"}, {"interface", "bitrate", "watchdog", "feedback_timeout"}
    )
    watchdog = _number(b.get("watchdog", 3 * embodiment.CONTROL_DT), f"{here}.watchdog", 0.02, 1.0)
    timeout = _number(b.get("feedback_timeout", 0.25), f"{here}.feedback_timeout", 0.02, 2.0)
    base = RangerConfig(can=_can(b, here), watchdog=watchdog, feedback_timeout=timeout)
    here = f"{where}: cameras"
    c = _fields(doc["cameras"], here, {"pano", *embodiment.LOCAL_CAMERAS},
                {"pano_height", "image_size", "max_age"})  # fmt: skip
    p = _fields(c["pano"], f"{here}.pano", {"sources", "calibration"}, set())
    sources = p["sources"]
    if not isinstance(sources, list) or len(sources) not in (1, 2):
        raise DeviceConfigError(f"{here}.pano field 'sources' must list 1 or 2 video sources")
    if not isinstance(p["calibration"], str):
        raise DeviceConfigError(f"{here}.pano field 'calibration' must be a file path")
    local = {}
    for name in embodiment.LOCAL_CAMERAS:
        e = _fields(c[name], f"{here}.{name}", {"source"}, set())
        local[name] = _source(e["source"], f"{here}.{name} field 'source'")
    size = c.get("image_size", [224, 224])
    if size is not None and (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        raise DeviceConfigError(f"{here} field 'image_size' must be [h, w] or null, got {size!r}")
    cameras = CameraConfig(
        pano_sources=tuple(_source(s, f"{here}.pano.sources") for s in sources),
        calibration=root / p["calibration"],
        local_sources=local,
        pano_height=int(_number(c.get("pano_height", 256), f"{here}.pano_height", 8, 4096)),
        image_size=None if size is None else (size[0], size[1]),
        max_age=_number(c.get("max_age", 0.1), f"{here}.max_age", 0.001, 3600.0),
    )
    return RobotConfig(arms=arms, base=base, cameras=cameras)


def load_robot_config(path: str | Path) -> RobotConfig:
    """Read a robot config file; errors name the file and the field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DeviceConfigError(f"robot config {str(path)!r} does not exist") from None
    except ValueError as e:
        raise DeviceConfigError(f"{path}: not JSON ({e})") from None
    return parse_robot_config(doc, str(path), path.parent)


def open_cameras(config: CameraConfig) -> RigCameras:
    """Open the four cameras' captures and start their grabber threads."""
    lenses = load_fisheye_calibration(config.calibration)
    opened: list[FrameGrabber] = []
    try:
        pano_grabbers = []
        for k, src in enumerate(config.pano_sources):
            pano_grabbers.append(
                FrameGrabber(f"pano{k}", open_capture(src, embodiment.PANO_CAMERA))
            )
            opened.append(pano_grabbers[-1])
        local = {}
        for name, src in config.local_sources.items():
            grabber = FrameGrabber(name, open_capture(src, name))
            opened.append(grabber)
            local[name] = LocalCamera(grabber, config.image_size)
    except RobotFault:
        for g in opened:
            g.close()
        raise
    pano = DualFisheyeCamera(pano_grabbers, lenses, config.pano_height)
    return RigCameras(pano, local, config.max_age)


class RobotState:
    """The 17-D state (``embodiment.STATE``) from the arms' and the base's feedback."""

    def __init__(self, arms: PiperArms, base: RangerBase):
        self.arms, self.base = arms, base

    def read(self) -> np.ndarray:
        s = np.zeros(embodiment.STATE_DIM, np.float32)
        s[embodiment.STATE.arm] = self.arms.joint_state()
        s[embodiment.STATE.gripper] = self.arms.gripper_state()
        s[embodiment.STATE.base] = self.base.pose()
        return s


class RealRobot(HardwareAdapter):
    """The HardwareAdapter over the real drivers, with start-up and the fail-safe stop."""

    def __init__(self, arms: PiperArms, base: RangerBase, cameras):
        super().__init__(base=base, arms=arms, cameras=cameras, state=RobotState(arms, base))

    def start(self, enable_arms: bool = True) -> None:
        """Connect the buses, enable the arms, start odometry at (0, 0, 0)."""
        self.arms.connect()
        self.base.connect()
        if enable_arms:
            self.arms.enable()
        self.base.reset_odometry()

    def begin_episode(self) -> None:
        """Odometry restarts at (0, 0, 0): the state's base pose is relative to here."""
        self.base.reset_odometry()

    def safe_stop(self) -> list[str]:
        """Base zero twist, arms hold; returns what failed (each step is tried regardless)."""
        failed = []
        for what, step in (("base stop", self.base.stop), ("arm hold", self.arms.hold)):
            try:
                step()
            except Exception as e:  # noqa: BLE001 - a safe stop must try every step
                failed.append(f"{what}: {e}")
                log.error("safe stop: %s failed: %s", what, e)
        return failed

    def close(self) -> None:
        """Safe stop, then release buses and cameras (the arms stay powered, holding)."""
        self.safe_stop()
        self.base.close()
        self.arms.close()
        close = getattr(self.cameras, "close", None)
        if close is not None:
            close()


def build_drivers(config: RobotConfig) -> tuple[PiperArms, RangerBase]:
    arms = PiperArms({name: PiperArm(name, cfg) for name, cfg in config.arms.items()})
    return arms, RangerBase(config.base)


def load_robot(config_path: str | Path, *, start: bool = True) -> RealRobot:
    """The real robot of a config file, connected and enabled unless ``start`` is False."""
    config = load_robot_config(config_path)
    arms, base = build_drivers(config)
    cameras = open_cameras(config.cameras)
    robot = RealRobot(arms, base, cameras)
    if start:
        try:
            robot.start()
        except Exception:
            robot.close()
            raise
    return robot


def check_devices(config: RobotConfig, settle: float = 0.5) -> tuple[bool, str]:
    """Open every device, read it once, and report (ok, printable report); moves nothing."""
    lines: list[str] = []
    ok = True

    def attempt(label: str, fn) -> None:
        nonlocal ok
        try:
            lines.append(f"ok    {label}: {fn()}")
        except (RobotFault, OSError, ValueError) as e:
            ok = False
            lines.append(f"FAIL  {label}: {e}")

    arms, base = build_drivers(config)
    for name, arm in arms.arms.items():
        ch = arm.config.can.channel

        def read_arm(arm=arm):
            arm.connect()
            deadline = time.monotonic() + settle
            while True:
                try:
                    q = arm.joints()
                    break
                except RobotFault:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.02)
            enabled = sum(arm.enabled())
            return (
                f"q=[{' '.join(f'{v:+.3f}' for v in q)}] rad, gripper "
                f"{1000 * arm.gripper_opening():.1f} mm, {enabled}/6 joints enabled"
            )

        attempt(f"{name} arm ({ch})", read_arm)
        arm.close()

    def read_base():
        base.connect()
        deadline = time.monotonic() + settle
        while True:
            try:
                base.pose()
                break
            except RobotFault:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
        state = {0: "normal", 1: "E-STOP", 2: "exception", None: "not reported"}.get(
            base.vehicle_state, str(base.vehicle_state)
        )
        return f"motion state {base.motion_state}, vehicle {state}, mode {base.reported_mode}"

    attempt(f"base ({config.base.can.channel})", read_base)
    base.close()

    def read_cameras():
        rig = open_cameras(config.cameras)
        try:
            deadline = time.monotonic() + max(settle, 2.0)
            while True:
                try:
                    frames = rig.read_stamped()
                    break
                except RobotFault:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            now = time.monotonic()
            return ", ".join(
                f"{n} {f.image.shape[1]}×{f.image.shape[0]} ({1000 * (now - f.stamp):.0f} ms old)"
                for n, f in frames.items()
            )
        finally:
            rig.close()

    attempt("cameras", read_cameras)
    return ok, "\n".join(lines)

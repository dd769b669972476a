"""The robot's cameras: the top dual fisheye reprojected to ERP, and the three local cameras.

Every camera is an OpenCV capture (a device index such as ``0``, a device path, a stream URL,
or an image-sequence pattern such as ``frames/%04d.png``) read by its own thread, which keeps the
newest frame and the time it arrived (``time.monotonic``). :class:`RigCameras` is the serving
layer's ``CameraSource``: ``read()`` returns the three local views and the ERP panorama under
``embodiment.PANO_CAMERA``, and refuses (:class:`StaleDataError`, naming the camera and the age)
when any frame is older than ``max_age``, as stale tracker data is refused: a policy never acts
on an old picture.

The dual fisheye arrives either as one side-by-side stream (lens 0, the forward lens, in the
left half) or as two devices. Its calibration file (JSON) gives each lens's image-circle centre
and radius in its own image, its field of view, and the rotation of each lens into the rig
frame (``spherical.FisheyeLens``)::

    {"format": "panovla-dual-fisheye", "version": 1,
     "lenses": [{"centre": [u, v], "radius": r, "fov_deg": 200.0},
                {"centre": [u, v], "radius": r, "fov_deg": 200.0,
                 "rotation_rpy_deg": [roll, pitch, yaw]}]}

``rotation_rpy_deg`` is optional and, for lens 1, relative to the nominal back-to-back pose
(yaw π); roll about x, then pitch about y, then yaw about z, applied in that order (R = Rz Ry Rx).
The reprojection maps are computed once per calibration and frame size
(``spherical.calibrated_dual_fisheye_maps``) and applied per frame.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from panovla_jax import embodiment, spherical
from panovla_jax.robot.faults import DeviceConfigError, RobotFault, StaleDataError

CALIBRATION_FORMAT = "panovla-dual-fisheye"
CALIBRATION_VERSION = 1
_YAW_PI = np.diag([-1.0, -1.0, 1.0])


class Capture(Protocol):
    """The slice of ``cv2.VideoCapture`` the grabbers use."""

    def read(self) -> tuple[bool, np.ndarray | None]: ...

    def release(self) -> None: ...


def open_capture(source: int | str, camera: str) -> Capture:
    """An OpenCV capture of ``source``; a source that does not open raises, naming the camera."""
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        cap.release()
        raise RobotFault(f"camera {camera!r}: cannot open video source {source!r}")
    return cap


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll), radians."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _numbers(v, n: int, where: str) -> list[float]:
    ok = isinstance(v, list) and len(v) == n
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    if not ok or not all(math.isfinite(x) for x in v):
        raise DeviceConfigError(f"{where} must be a list of {n} finite numbers, got {v!r}")
    return [float(x) for x in v]


def load_fisheye_calibration(path: str | Path) -> tuple[spherical.FisheyeLens, ...]:
    """Read a calibration file; errors name the file and the field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DeviceConfigError(f"fisheye calibration {str(path)!r} does not exist") from None
    except ValueError as e:
        raise DeviceConfigError(f"{path}: not JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise DeviceConfigError(f"{path}: not a {CALIBRATION_FORMAT} file (field 'format')")
    if doc.get("version") != CALIBRATION_VERSION:
        raise DeviceConfigError(
            f"{path}: version {doc.get('version')!r}, this reader knows {CALIBRATION_VERSION}"
        )
    lenses = doc.get("lenses")
    if not isinstance(lenses, list) or len(lenses) != 2:
        raise DeviceConfigError(f"{path}: field 'lenses' must list 2 lenses")
    out = []
    for k, lens in enumerate(lenses):
        where = f"{path}: lenses[{k}]"
        if not isinstance(lens, dict):
            raise DeviceConfigError(f"{where} must be an object")
        centre = _numbers(lens.get("centre"), 2, f"{where} field 'centre'")
        (radius,) = _numbers([lens.get("radius")], 1, f"{where} field 'radius'")
        (fov_deg,) = _numbers([lens.get("fov_deg")], 1, f"{where} field 'fov_deg'")
        if radius <= 0:
            raise DeviceConfigError(f"{where} field 'radius' must be > 0, got {radius}")
        if not 180.0 < fov_deg < 360.0:
            raise DeviceConfigError(f"{where} field 'fov_deg' must be in (180, 360), got {fov_deg}")
        rpy = _numbers(lens.get("rotation_rpy_deg", [0, 0, 0]), 3, f"{where} 'rotation_rpy_deg'")
        rot = rpy_matrix(*(math.radians(a) for a in rpy))
        if k == 1:
            rot = _YAW_PI @ rot
        out.append(
            spherical.FisheyeLens(
                (centre[0], centre[1]), radius, math.radians(fov_deg), tuple(map(tuple, rot))
            )
        )
    try:
        spherical.calibrated_dual_fisheye_maps(out, 2, 4)  # validates the seam band (tiny maps)
    except ValueError as e:
        raise DeviceConfigError(f"{path}: {e}") from None
    return tuple(out)


def save_fisheye_calibration(path: str | Path, lenses: Sequence[dict]) -> Path:
    """Write a calibration file from lens dicts in the file's schema (see the module docstring)."""
    path = Path(path)
    doc = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "lenses": list(lenses)}
    path.write_text(json.dumps(doc, indent=1))
    return path


class FrameGrabber:
    """Reads a capture on a thread; :meth:`latest` gives the newest (stamp, RGB frame)."""

    def __init__(self, name: str, capture: Capture, clock: Callable[[], float] = time.monotonic):
        self.name = name
        self._capture = capture
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[float, np.ndarray] | None = None
        self.frames = 0
        self.ended = False  # the capture stopped delivering (unplugged, end of file)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"camera-{name}")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, frame = self._capture.read()
            if not ok or frame is None:
                self.ended = True
                return
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else frame
            with self._lock:
                self._latest = (self._clock(), rgb)
                self.frames += 1

    def latest(self) -> tuple[float, np.ndarray] | None:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._capture.release()


@dataclasses.dataclass(frozen=True)
class Frame:
    stamp: float  # s, time.monotonic when the (oldest contributing) frame arrived
    image: np.ndarray  # uint8 [h, w, 3] RGB


class DualFisheyeCamera:
    """The top camera: one side-by-side capture or two captures, reprojected to ERP."""

    def __init__(
        self,
        grabbers: Sequence[FrameGrabber],
        lenses: Sequence[spherical.FisheyeLens],
        pano_height: int,
        blend_width: float = spherical.DEFAULT_BLEND_WIDTH,
    ):
        if len(grabbers) not in (1, 2):
            raise ValueError(f"dual fisheye needs 1 (side by side) or 2 captures, got {grabbers}")
        self.grabbers = tuple(grabbers)
        self.lenses = tuple(lenses)
        self.pano_height = int(pano_height)
        self.blend_width = blend_width
        self._maps = None
        self._maps_for: tuple | None = None

    def _split(self) -> tuple[float, list[np.ndarray]] | None:
        frames = [g.latest() for g in self.grabbers]
        if any(f is None for f in frames):
            return None
        stamp = min(f[0] for f in frames)
        if len(frames) == 1:
            img = frames[0][1]
            half = img.shape[1] // 2
            return stamp, [img[:, :half], img[:, half : 2 * half]]
        return stamp, [frames[0][1], frames[1][1]]

    def read(self) -> Frame | None:
        """The newest ERP [P, 2P, 3] uint8, or None before the first frame."""
        split = self._split()
        if split is None:
            return None
        stamp, images = split
        key = tuple(im.shape for im in images)
        if self._maps_for != key:
            p = self.pano_height
            u, v, w0 = spherical.calibrated_dual_fisheye_maps(
                self.lenses, p, 2 * p, self.blend_width
            )
            self._maps = (
                u.astype(np.float32),
                v.astype(np.float32),
                w0.astype(np.float32)[..., None],
            )
            self._maps_for = key
        u, v, w0 = self._maps
        # cv2.remap is spherical.remap_dual_fisheye (bilinear, integer pixel centres, clamped
        # borders) at a tenth of the cost: ~3 ms instead of ~30 ms for a 256×512 ERP on 2 cores.
        lens = [
            cv2.remap(images[k], u[k], v[k], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            for k in (0, 1)
        ]
        erp = w0 * lens[0].astype(np.float32) + (1.0 - w0) * lens[1].astype(np.float32)
        return Frame(stamp, np.clip(np.rint(erp), 0, 255).astype(np.uint8))

    def close(self) -> None:
        for g in self.grabbers:
            g.close()


class LocalCamera:
    """One RGB camera (front, left wrist, right wrist), optionally resized to ``size`` (h, w)."""

    def __init__(self, grabber: FrameGrabber, size: tuple[int, int] | None = None):
        self.grabber = grabber
        self.size = None if size is None else (int(size[0]), int(size[1]))

    def read(self) -> Frame | None:
        latest = self.grabber.latest()
        if latest is None:
            return None
        stamp, img = latest
        if self.size is not None and img.shape[:2] != self.size:
            img = cv2.resize(img, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
        return Frame(stamp, img)

    def close(self) -> None:
        self.grabber.close()


class RigCameras:
    """The serving layer's ``CameraSource`` over the panorama and the three local cameras."""

    def __init__(
        self,
        pano: DualFisheyeCamera,
        local: dict[str, LocalCamera],
        max_age: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
    ):
        missing = set(embodiment.LOCAL_CAMERAS) - set(local)
        if missing:
            raise ValueError(f"local cameras missing: {sorted(missing)}")
        self.pano = pano
        self.local = {name: local[name] for name in embodiment.LOCAL_CAMERAS}
        self.max_age = float(max_age)
        self._clock = clock

    def read_stamped(self) -> dict[str, Frame]:
        """{camera: Frame}; raises :class:`StaleDataError` for a missing or too-old frame."""
        frames = {name: cam.read() for name, cam in self.local.items()}
        frames[embodiment.PANO_CAMERA] = self.pano.read()
        now = self._clock()
        for name, frame in frames.items():
            if frame is None:
                raise StaleDataError(f"camera {name!r}: no frame received yet")
            age = now - frame.stamp
            if age > self.max_age:
                raise StaleDataError(
                    f"camera {name!r}: newest frame is {age:.3f} s old "
                    f"(bound {self.max_age:.3f} s); refusing it"
                )
        return frames

    def read(self) -> dict[str, np.ndarray]:
        return {name: f.image for name, f in self.read_stamped().items()}

    def close(self) -> None:
        self.pano.close()
        for cam in self.local.values():
            cam.close()

"""Tracker stream: the message schema of the six tracked VR devices, and its sources.

Devices (fixed order, :data:`DEVICES`): ``headset`` (6-DoF head), ``left_controller`` and
``right_controller`` (6-DoF hand poses, analogue trigger, button bitmask), ``waist``,
``left_ankle``, ``right_ankle`` (body trackers).

Frame (:class:`TrackerFrame`): one sample of all six devices taken at one ``timestamp``
(seconds on the sender's monotonic clock), with a sender sequence number ``seq``. Poses are in
the *tracking frame*: right-handed, z up, metres, floor at z = 0 (a stage/room-scale space).
Orientation quaternions are (w, x, y, z) and rotate the device's local frame into the tracking
frame. A device whose tracking is lost has ``valid = False`` (its pose values are then
meaningless). Senders with a y-up space (OpenXR, OpenVR) convert with :func:`from_y_up`.

Wire and file message (one JSON object or msgpack map per frame)::

    {"t": 12.345, "seq": 17,
     "devices": {
        "headset":         {"p": [x, y, z], "q": [w, x, y, z], "valid": true},
        "left_controller": {"p": [...], "q": [...], "valid": true,
                            "trigger": 0.0..1.0, "buttons": <int bitmask>},
        "right_controller": {...}, "waist": {...}, "left_ankle": {...}, "right_ankle": {...}}}

A device that is absent from ``devices`` is invalid; ``valid`` defaults to true when ``p`` and
``q`` are present. ``trigger``/``buttons`` default to 0. Button bits: :data:`BUTTON_PRIMARY`
(A/X), :data:`BUTTON_SECONDARY` (B/Y), :data:`BUTTON_GRIP`, :data:`BUTTON_MENU`.
Non-finite numbers are allowed through (JSON ``NaN``/``Infinity``): rejecting a bad pose is the
safety monitor's job, not the parser's; a malformed message (wrong type, wrong length, missing
``t``) raises :class:`StreamFormatError`.

Sources:
- A recording file (:func:`save_recording` / :func:`load_recording`): JSON Lines, first line a
  header ``{"format": "panovla-teleop-tracks", "version": 1, "meta": {...}}``, then one message
  per line; ``.gz`` suffix → gzip. :class:`RecordedSource` replays it at real time (optionally
  scaled) or as fast as possible. Every problem of a file (not gzip, truncated gzip, not UTF-8,
  not JSON, a bad field, a non-finite timestamp, a far-future stamp that would hold the rest of
  the replay, no frames) is a :class:`StreamFormatError` reading ``FILE:LINE: what``; usable
  oddities (timestamps going back, long gaps) are :attr:`TrackerRecording.warnings` of the same
  form, also logged.
- A live :class:`UdpReceiver` on a local UDP socket: one message per datagram, JSON (first byte
  ``{``) or msgpack (anything else); :class:`UdpSender` is the matching sender.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import logging
import math
import socket
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import msgpack
import numpy as np

DEVICES = ("headset", "left_controller", "right_controller", "waist", "left_ankle", "right_ankle")
DEVICE_INDEX = {name: i for i, name in enumerate(DEVICES)}
N_DEVICES = len(DEVICES)
CONTROLLERS = ("left_controller", "right_controller")  # trigger/buttons index 0 = left
HEADSET = DEVICE_INDEX["headset"]
LEFT_CONTROLLER = DEVICE_INDEX["left_controller"]
RIGHT_CONTROLLER = DEVICE_INDEX["right_controller"]
WAIST = DEVICE_INDEX["waist"]
LEFT_ANKLE = DEVICE_INDEX["left_ankle"]
RIGHT_ANKLE = DEVICE_INDEX["right_ankle"]
HAND_DEVICES = (LEFT_CONTROLLER, RIGHT_CONTROLLER)
ANKLE_DEVICES = (LEFT_ANKLE, RIGHT_ANKLE)

BUTTON_PRIMARY = 1 << 0
BUTTON_SECONDARY = 1 << 1
BUTTON_GRIP = 1 << 2
BUTTON_MENU = 1 << 3

FILE_FORMAT = "panovla-teleop-tracks"
FILE_VERSION = 1
# A stamp more than this ahead of its predecessor, with the next frame back before it, is a
# far-future stamp (a clock glitch): replayed, it would hold every later frame behind it.
FAR_FUTURE_S = 1.0
# A forward gap longer than this (the sender paused) is reported as a warning.
LONG_GAP_S = 1.0

log = logging.getLogger(__name__)


class StreamFormatError(ValueError):
    """A tracker message or recording file that does not follow the schema."""


@dataclasses.dataclass(frozen=True)
class TrackerFrame:
    """One sample of the six devices."""

    timestamp: float  # s, sender's monotonic clock
    seq: int  # sender sequence number (monotonically increasing)
    position: np.ndarray  # [6, 3] m, tracking frame, order DEVICES
    orientation: np.ndarray  # [6, 4] quaternion wxyz, device → tracking frame
    valid: np.ndarray  # [6] bool, False where the device's tracking is lost
    trigger: np.ndarray  # [2] analogue trigger 0..1 (left, right controller)
    buttons: np.ndarray  # [2] int64 button bitmask (left, right controller)

    def pose(self, device: str) -> tuple[np.ndarray, np.ndarray, bool]:
        """(position (3,), quaternion (4,), valid) of one named device."""
        i = _device_index(device)
        return self.position[i], self.orientation[i], bool(self.valid[i])

    def pressed(self, controller: str, button: int) -> bool:
        """Whether ``button`` (a BUTTON_* bit) is held on ``controller``."""
        return bool(int(self.buttons[_controller_index(controller)]) & button)

    def replace(self, **changes) -> TrackerFrame:
        """A copy with some fields replaced (arrays are copied)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return make_frame(**fields)


def make_frame(
    timestamp: float,
    seq: int = 0,
    position: np.ndarray | None = None,
    orientation: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    trigger: np.ndarray | None = None,
    buttons: np.ndarray | None = None,
) -> TrackerFrame:
    """Build a frame, defaulting every missing part (identity poses at the origin, all valid)."""
    pos = np.zeros((N_DEVICES, 3)) if position is None else np.array(position, dtype=np.float64)
    if orientation is None:
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (N_DEVICES, 1))
    else:
        quat = np.array(orientation, dtype=np.float64)
    ok = np.ones(N_DEVICES, bool) if valid is None else np.array(valid, dtype=bool)
    trig = np.zeros(2) if trigger is None else np.array(trigger, dtype=np.float64)
    btn = np.zeros(2, np.int64) if buttons is None else np.array(buttons, dtype=np.int64)
    for name, arr, shape in (
        ("position", pos, (N_DEVICES, 3)),
        ("orientation", quat, (N_DEVICES, 4)),
        ("valid", ok, (N_DEVICES,)),
        ("trigger", trig, (2,)),
        ("buttons", btn, (2,)),
    ):
        if arr.shape != shape:
            raise StreamFormatError(f"frame field {name!r}: shape {arr.shape}, expected {shape}")
    return TrackerFrame(float(timestamp), int(seq), pos, quat, ok, trig, btn)


def _device_index(device: str) -> int:
    try:
        return DEVICE_INDEX[device]
    except KeyError:
        raise KeyError(f"unknown device {device!r}; known: {', '.join(DEVICES)}") from None


def _controller_index(controller: str) -> int:
    try:
        return CONTROLLERS.index(controller)
    except ValueError:
        raise KeyError(
            f"unknown controller {controller!r}; known: {', '.join(CONTROLLERS)}"
        ) from None


# --- message ⟷ frame ---------------------------------------------------------------------------


def frame_to_message(frame: TrackerFrame) -> dict[str, Any]:
    """The schema's message (a plain dict) for one frame."""
    devices: dict[str, Any] = {}
    for i, name in enumerate(DEVICES):
        entry: dict[str, Any] = {
            "p": [float(v) for v in frame.position[i]],
            "q": [float(v) for v in frame.orientation[i]],
            "valid": bool(frame.valid[i]),
        }
        if name in CONTROLLERS:
            c = CONTROLLERS.index(name)
            entry["trigger"] = float(frame.trigger[c])
            entry["buttons"] = int(frame.buttons[c])
        devices[name] = entry
    return {"t": float(frame.timestamp), "seq": int(frame.seq), "devices": devices}


def message_to_frame(msg: Any, where: str = "message") -> TrackerFrame:
    """Parse one schema message; ``where`` names the source in error messages."""
    if not isinstance(msg, dict):
        raise StreamFormatError(f"{where}: expected an object, got {type(msg).__name__}")
    t = _number(msg.get("t"), f"{where}: field 't'")
    seq = msg.get("seq", 0)
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise StreamFormatError(f"{where}: field 'seq' must be an integer, got {seq!r}")
    devices = msg.get("devices", {})
    if not isinstance(devices, dict):
        raise StreamFormatError(f"{where}: field 'devices' must be an object")
    unknown = set(devices) - set(DEVICES)
    if unknown:
        raise StreamFormatError(
            f"{where}: unknown device(s) {sorted(unknown)}; known: {', '.join(DEVICES)}"
        )
    pos = np.zeros((N_DEVICES, 3))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (N_DEVICES, 1))
    valid = np.zeros(N_DEVICES, bool)
    trigger = np.zeros(2)
    buttons = np.zeros(2, np.int64)
    for name, entry in devices.items():
        i = DEVICE_INDEX[name]
        here = f"{where}: device {name!r}"
        if not isinstance(entry, dict):
            raise StreamFormatError(f"{here}: expected an object")
        has_pose = "p" in entry and "q" in entry
        if has_pose:
            pos[i] = _vector(entry["p"], 3, f"{here} field 'p'")
            quat[i] = _vector(entry["q"], 4, f"{here} field 'q'")
        ok = entry.get("valid", has_pose)
        if not isinstance(ok, bool):
            raise StreamFormatError(f"{here} field 'valid' must be true/false, got {ok!r}")
        valid[i] = ok and has_pose
        if name in CONTROLLERS:
            c = CONTROLLERS.index(name)
            trigger[c] = _number(entry.get("trigger", 0.0), f"{here} field 'trigger'")
            b = entry.get("buttons", 0)
            if not isinstance(b, int) or isinstance(b, bool) or b < 0:
                raise StreamFormatError(f"{here} field 'buttons' must be an int ≥ 0, got {b!r}")
            buttons[c] = b
    return TrackerFrame(t, seq, pos, quat, valid, trigger, buttons)


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise StreamFormatError(f"{where} must be a number, got {v!r}")
    return float(v)


def _vector(v: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise StreamFormatError(f"{where} must be a list of {n} numbers, got {v!r}")
    return np.array([_number(x, where) for x in v])


def encode_frame(frame: TrackerFrame, fmt: str = "msgpack") -> bytes:
    """One frame as a datagram payload, ``fmt`` "json" or "msgpack"."""
    msg = frame_to_message(frame)
    if fmt == "json":
        return json.dumps(msg, separators=(",", ":")).encode()
    if fmt == "msgpack":
        return msgpack.packb(msg, use_bin_type=True)
    raise ValueError(f"unknown wire format {fmt!r}; use 'json' or 'msgpack'")


def decode_frame(payload: bytes, where: str = "datagram") -> TrackerFrame:
    """Parse a datagram payload; JSON if it starts with ``{``, msgpack otherwise."""
    if not payload:
        raise StreamFormatError(f"{where}: empty payload")
    try:
        if payload[:1] == b"{":
            msg = json.loads(payload.decode())
        else:
            msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.UnpackException, UnicodeDecodeError) as e:
        raise StreamFormatError(f"{where}: cannot decode ({e})") from None
    return message_to_frame(msg, where)


def from_y_up(position: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convert a pose from a y-up space (OpenXR: x right, y up, −z forward) to this z-up one.

    The map is (x, y, z)_yup → (−z, −x, y)_zup, so the y-up space's forward (−z) becomes +x and
    its left (−x) becomes +y. position (3,), quat (4,) wxyz; returns the converted pair.
    """
    m = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    p = m @ np.asarray(position, dtype=np.float64)
    # Rotating a quaternion's vector part by m (a proper rotation) conjugates the rotation.
    q = np.asarray(quat, dtype=np.float64)
    return p, np.concatenate([[q[0]], m @ q[1:]])


# --- recordings -------------------------------------------------------------------------------


@dataclasses.dataclass
class TrackerRecording:
    """A list of frames in time order, with free-form metadata."""

    frames: list[TrackerFrame]  # time-ordered (as sent; may contain faults on purpose)
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)  # e.g. rate_hz, operator
    # "FILE:LINE: what" of usable oddities found on load (out-of-order stamps, long gaps)
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def duration(self) -> float:
        if not self.frames:
            return 0.0
        return self.frames[-1].timestamp - self.frames[0].timestamp


def _open(path: Path, mode: str):
    if path.suffix == ".gz":
        return gzip.open(path, mode + "t", encoding="utf-8")
    return open(path, mode, encoding="utf-8")


def save_recording(path: str | Path, recording: TrackerRecording) -> Path:
    """Write a recording as JSON Lines (gzip if the name ends in .gz); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _open(path, "w") as f:
        header = {"format": FILE_FORMAT, "version": FILE_VERSION, "meta": recording.meta}
        f.write(json.dumps(header) + "\n")
        for frame in recording.frames:
            f.write(json.dumps(frame_to_message(frame), separators=(",", ":")) + "\n")
    return path


def _raw_lines(path: Path) -> Iterator[tuple[int, bytes]]:
    """(line number, bytes) of a file, gunzipped for ``.gz``; gzip faults → StreamFormatError."""
    opener = gzip.open if path.suffix == ".gz" else open
    lineno = 0
    try:
        with opener(path, "rb") as f:
            for lineno, raw in enumerate(f, start=1):
                yield lineno, raw
    except gzip.BadGzipFile as e:
        if lineno == 0:
            raise StreamFormatError(f"{path}:1: not a gzip file (named .gz)") from None
        raise StreamFormatError(f"{path}:{lineno + 1}: corrupt gzip data ({e})") from None
    except EOFError:
        raise StreamFormatError(
            f"{path}:{lineno + 1}: the gzip stream ends early (a truncated file)"
        ) from None
    except (zlib.error, OSError) as e:
        raise StreamFormatError(f"{path}:{lineno + 1}: corrupt gzip data ({e})") from None


def _text(path: Path, lineno: int, raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise StreamFormatError(
            f"{path}:{lineno}: not UTF-8 text (byte {e.start} of the line is {raw[e.start]:#04x})"
        ) from None


def check_timeline(
    frames: Sequence[TrackerFrame], lines: Sequence[int], path: str | Path
) -> list[str]:
    """Check a recording's stamps; returns warnings ``FILE:LINE: what``.

    Raises StreamFormatError for what makes a replay meaningless: a non-finite stamp, or a
    far-future stamp (more than ``FAR_FUTURE_S`` ahead of its predecessor while the next frame
    goes back before it). Stamps going back, and forward gaps over ``LONG_GAP_S``, are replayed
    as recorded (the safety monitor holds the robot through them) and reported.
    """
    t = np.array([f.timestamp for f in frames], dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        i = int(bad[0])
        raise StreamFormatError(
            f"{path}:{lines[i]}: timestamp 't' is {t[i]}; a frame needs a finite time"
        )
    for i in range(1, len(t) - 1):
        if t[i] - t[i - 1] > FAR_FUTURE_S and t[i + 1] < t[i]:
            raise StreamFormatError(
                f"{path}:{lines[i]}: timestamp {t[i]:.3f} is {t[i] - t[i - 1]:.1f} s after the "
                f"previous frame's and the next frame goes back to {t[i + 1]:.3f}: a far-future "
                "stamp (replayed, it would hold every later frame behind it)"
            )
    warnings = []
    back = [i for i in range(1, len(t)) if t[i] < np.max(t[:i])]
    if back:
        i = back[0]
        warnings.append(
            f"{path}:{lines[i]}: timestamp goes back {np.max(t[:i]) - t[i]:.3f} s "
            f"({len(back)} frame(s) out of order in all); replayed as recorded"
        )
    gaps = np.flatnonzero(np.diff(t) > LONG_GAP_S)
    for g in gaps[:3]:
        warnings.append(
            f"{path}:{lines[g + 1]}: {t[g + 1] - t[g]:.1f} s without frames before this one"
        )
    return warnings


def load_recording(path: str | Path) -> TrackerRecording:
    """Read a recording written by :func:`save_recording`.

    Every problem is a :class:`StreamFormatError` ``FILE:LINE: what`` (a missing file is a
    FileNotFoundError); usable oddities go to the result's ``warnings`` and the log.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"tracker recording {str(path)!r} does not exist")
    frames: list[TrackerFrame] = []
    lines: list[int] = []
    header = None
    for lineno, raw in _raw_lines(path):
        text = _text(path, lineno, raw)
        if header is None:
            try:
                header = json.loads(text)
            except ValueError:
                raise StreamFormatError(f"{path}:1: header is not JSON") from None
            if not isinstance(header, dict) or header.get("format") != FILE_FORMAT:
                raise StreamFormatError(
                    f"{path}:1: not a {FILE_FORMAT} file (header {text[:80]!r})"
                )
            if header.get("version") != FILE_VERSION:
                raise StreamFormatError(
                    f"{path}:1: version {header.get('version')!r}, this reader knows {FILE_VERSION}"
                )
            continue
        if not text.strip():
            continue
        try:
            msg = json.loads(text)
        except ValueError as e:
            raise StreamFormatError(f"{path}:{lineno}: not JSON ({e})") from None
        frames.append(message_to_frame(msg, f"{path}:{lineno}"))
        lines.append(lineno)
    if header is None:
        raise StreamFormatError(f"{path}:1: empty file (no header)")
    if not frames:
        raise StreamFormatError(f"{path}:2: no frames after the header")
    warnings = check_timeline(frames, lines, path)
    for w in warnings:
        log.warning("%s", w)
    meta = header.get("meta", {})
    return TrackerRecording(frames, dict(meta) if isinstance(meta, dict) else {}, warnings)


class TrackerSource(Protocol):
    """What the control loop reads: frames that have arrived by a given time."""

    def poll(self, now: float) -> list[TrackerFrame]:
        """Frames arrived since the last poll (arrival order), as of time ``now``."""
        ...


class RecordedSource:
    """Replays a recording, either at real time (times ``speed``) or as fast as possible.

    The replay clock is the recording's own timeline: :meth:`ticks` yields control ticks
    ``t0 + k/rate`` with the frames stamped in ``(t_prev, t]`` (in file order, so faults such as
    out-of-order stamps are replayed as recorded). With ``realtime`` it sleeps so that ticks
    happen at wall-clock pace; otherwise it runs flat out.
    """

    def __init__(
        self,
        recording: TrackerRecording,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if speed <= 0:
            raise ValueError(f"replay speed must be > 0, got {speed}")
        self.recording = recording
        self.realtime = realtime
        self.speed = speed
        self._clock = clock
        self._sleep = sleep
        self._next = 0
        # Arrival time of each frame: a frame arrives when the newest stamp so far reaches it,
        # so an out-of-order (older) stamp arrives right after its predecessor.
        # Non-finite stamps (a recording built in memory; files refuse them) arrive with their
        # predecessor, so the timeline stays finite and every replay ends.
        stamps = np.array([f.timestamp for f in recording.frames], dtype=np.float64)
        stamps = np.where(np.isfinite(stamps), stamps, -np.inf)
        arrival = np.maximum.accumulate(stamps) if len(stamps) else stamps
        first = arrival[np.isfinite(arrival)][:1]
        self._arrival = np.where(np.isfinite(arrival), arrival, first[0] if first.size else 0.0)

    @property
    def start_time(self) -> float:
        return float(self._arrival[0]) if len(self._arrival) else 0.0

    @property
    def end_time(self) -> float:
        return float(self._arrival[-1]) if len(self._arrival) else 0.0

    @property
    def exhausted(self) -> bool:
        return self._next >= len(self.recording.frames)

    def rewind(self) -> None:
        self._next = 0

    def poll(self, now: float) -> list[TrackerFrame]:
        out = []
        frames = self.recording.frames
        while self._next < len(frames) and not (self._arrival[self._next] > now):
            out.append(frames[self._next])
            self._next += 1
        return out

    def __iter__(self) -> Iterator[TrackerFrame]:
        """Every frame in file order, paced by the wall clock when ``realtime``."""
        self.rewind()
        wall0 = self._clock()
        for i, frame in enumerate(self.recording.frames):
            if self.realtime:
                self._wait_until(wall0, float(self._arrival[i]) - self.start_time)
            self._next = i + 1
            yield frame

    def ticks(self, rate_hz: float) -> Iterator[tuple[float, list[TrackerFrame]]]:
        """(tick time on the recording's clock, frames arrived since the previous tick)."""
        if not rate_hz > 0:
            raise ValueError(f"tick rate must be > 0, got {rate_hz}")
        self.rewind()
        period = 1.0 / rate_hz
        wall0 = self._clock()
        # The timeline is finite, so this bound is too: the replay always ends.
        max_ticks = int(math.floor((self.end_time - self.start_time) / period)) + 3
        for k in range(max_ticks):
            t = self.start_time + k * period
            if t > self.end_time + period:
                return
            if self.realtime:
                self._wait_until(wall0, k * period)
            yield t, self.poll(t)

    def _wait_until(self, wall0: float, elapsed: float) -> None:
        delay = wall0 + elapsed / self.speed - self._clock()
        if delay > 0:
            self._sleep(delay)


# --- live UDP ---------------------------------------------------------------------------------


def paced(rate_hz: float, duration: float, clock, sleep) -> Iterator[int]:
    """Tick indices k = 0, 1, ... at the wall-clock instants t0 + k / rate_hz (``clock()`` at
    the start is t0), for ``duration`` seconds: a late tick runs at once, the next keeps the
    grid, so a live loop does not drift."""
    period = 1.0 / rate_hz
    t0 = clock()
    k = 0
    while k * period <= duration:
        delay = t0 + k * period - clock()
        if delay > 0:
            sleep(delay)
        yield k
        k += 1


class UdpReceiver:
    """Live tracker frames from UDP datagrams (one message each, JSON or msgpack).

    Binds ``host:port`` (port 0 = any free port; see :attr:`address`). :meth:`poll` drains every
    datagram waiting without blocking. Malformed datagrams are counted in :attr:`errors` (the
    last reason in :attr:`last_error`) and dropped, so one bad sender cannot stop the loop. With
    ``restamp`` each frame's timestamp is replaced by its arrival time on ``clock`` (use it when
    the sender's clock is not synchronised with this host); ordering checks then rely on ``seq``.
    The control loop's clock is this host's ``clock`` (see :meth:`ticks`), so without
    ``restamp`` the sender must stamp frames on a clock synchronised with it (same host, or
    PTP/NTP): the safety monitor judges staleness against it.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        restamp: bool = False,
        clock: Callable[[], float] = time.monotonic,
        max_datagram: int = 65507,
    ):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise OSError(f"cannot bind tracker receiver to {host}:{port}: {e}") from None
        self._sock.setblocking(False)
        self.restamp = restamp
        self._clock = clock
        self._max = max_datagram
        self.errors = 0
        self.last_error: str | None = None
        self.received = 0

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def _accept(self, payload: bytes, sender) -> TrackerFrame | None:
        try:
            frame = decode_frame(payload, f"datagram from {sender[0]}:{sender[1]}")
        except StreamFormatError as e:
            self.errors += 1
            self.last_error = str(e)
            return None
        self.received += 1
        if self.restamp:
            frame = dataclasses.replace(frame, timestamp=self._clock())
        return frame

    def poll(self, now: float | None = None) -> list[TrackerFrame]:
        """Every frame waiting on the socket, in arrival order (never blocks)."""
        del now  # a live socket has no notion of "as of"; everything waiting has arrived
        out = []
        while True:
            try:
                payload, sender = self._sock.recvfrom(self._max)
            except (BlockingIOError, InterruptedError):
                return out
            frame = self._accept(payload, sender)
            if frame is not None:
                out.append(frame)

    def recv(self, timeout: float) -> TrackerFrame | None:
        """Block up to ``timeout`` s for one well-formed frame; None on timeout."""
        deadline = self._clock() + timeout
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0:
                return None
            self._sock.settimeout(remaining)
            try:
                payload, sender = self._sock.recvfrom(self._max)
            except TimeoutError:
                return None
            finally:
                self._sock.setblocking(False)
            frame = self._accept(payload, sender)
            if frame is not None:
                return frame

    def ticks(
        self, rate_hz: float, duration: float = math.inf
    ) -> Iterator[tuple[float, list[TrackerFrame]]]:
        """Wall-clock control ticks at ``rate_hz`` for ``duration`` s: (time, new frames)."""
        for _ in paced(rate_hz, duration, self._clock, time.sleep):
            yield self._clock(), self.poll()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpReceiver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class UdpSender:
    """Sends frames as datagrams to a :class:`UdpReceiver` (a bridge from a VR runtime)."""

    def __init__(self, address: tuple[str, int], fmt: str = "msgpack"):
        if fmt not in ("json", "msgpack"):
            raise ValueError(f"unknown wire format {fmt!r}; use 'json' or 'msgpack'")
        self.address = address
        self.fmt = fmt
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, frame: TrackerFrame) -> None:
        self._sock.sendto(encode_frame(frame, self.fmt), self.address)

    def send_all(self, frames: Sequence[TrackerFrame]) -> None:
        for f in frames:
            self.send(f)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpSender:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

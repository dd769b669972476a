"""The episode: what one 25 Hz demonstration holds, and the checks it must pass before writing.

An episode has ``t`` frames. Per frame: the local RGB views (a subset of
``embodiment.LOCAL_CAMERAS``, each [h, w, 3] uint8, sizes may differ between cameras), the ERP
panorama ([H, 2H, 3] uint8), the 17-D state and the 17-D ABSOLUTE action (layouts in
``embodiment.STATE`` / ``embodiment.ACTION``), a timestamp in seconds since the episode start, and
optional extra per-frame arrays (panorama-encoder ground truth such as depth or segmentation).
Per episode: the instruction, the task, the spatial setting and stage annotations.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from panovla_jax import embodiment

# Field names that extras may not take, so that a decoded frame has one meaning per key.
RESERVED_NAMES = frozenset(
    {"images", "pano", "state", "action", "actions", "timestamp", "episode_index", "frame_index"}
)
_EXTRA_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
# Extras are stored as raw bytes; only plain numeric dtypes round-trip through dtype strings.
_EXTRA_KINDS = frozenset("biuf")


class EpisodeError(ValueError):
    """An episode breaks the schema; the message names the episode, frame (if any) and field."""


@dataclasses.dataclass
class Episode:
    """One demonstration (shapes use t = number of frames)."""

    images: dict[str, np.ndarray]  # camera name -> [t, h, w, 3] uint8
    pano: np.ndarray  # [t, H, 2H, 3] uint8 ERP panorama
    state: np.ndarray  # [t, 17] float32, embodiment.STATE layout
    action: np.ndarray  # [t, 17] float32 absolute actions, embodiment.ACTION layout
    timestamp: np.ndarray  # [t] float64 seconds since the episode start
    instruction: str  # the language instruction given to the policy
    task: str  # task family, e.g. "move_pen"; free text allowed
    spatial_setting: str  # e.g. "front", "left", "right", "both", "long_table"
    stages: tuple[str, ...] = ()  # stage names in order
    stage_frames: tuple[int, ...] = ()  # per stage, first frame at which it was complete; -1 never
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # name -> [t, ...]
    # False: no 360° camera recorded this episode (e.g. a LeRobot import); ``pano`` is then a
    # black placeholder that the model sees masked out, and only methods without a panorama
    # input (pi05) may train on it.
    has_pano: bool = True

    @property
    def num_frames(self) -> int:
        return int(np.shape(self.state)[0]) if np.ndim(self.state) > 0 else 0

    def validate(self, episode_index: int | None = None) -> None:
        """Raise :class:`EpisodeError` on the first schema violation found.

        Checks types, dtypes and shapes of every field, equal lengths, finite values (naming the
        first bad frame and dimension), strictly increasing timestamps and stage annotations.
        """
        where = "episode" if episode_index is None else f"episode {episode_index}"

        def fail(field: str, msg: str, frame: int | None = None) -> None:
            at = "" if frame is None else f", frame {frame}"
            raise EpisodeError(f"{where}{at}, field {field!r}: {msg}")

        state = _require_array(self.state, "state", fail)
        t = state.shape[0] if state.ndim >= 1 else 0
        if t < 1:
            fail("state", f"an episode needs at least one frame; got shape {state.shape}")

        _check_vector(state, "state", embodiment.STATE, t, fail)
        _check_vector(
            _require_array(self.action, "action", fail), "action", embodiment.ACTION, t, fail
        )

        ts = _require_array(self.timestamp, "timestamp", fail)
        if ts.dtype != np.float64:
            fail("timestamp", f"dtype must be float64, got {ts.dtype}")
        if ts.shape != (t,):
            fail("timestamp", f"shape must be ({t},), got {ts.shape}")
        _check_finite(ts, "timestamp", None, fail)
        if ts[0] < 0:
            fail("timestamp", f"must be seconds since the episode start (>= 0), got {ts[0]}", 0)
        steps = np.diff(ts)
        if np.any(steps <= 0):
            bad = int(np.argmax(steps <= 0)) + 1
            fail(
                "timestamp",
                f"not strictly increasing: {ts[bad - 1]!r} then {ts[bad]!r}",
                bad,
            )

        if not isinstance(self.images, dict) or not self.images:
            fail("images", "must be a non-empty dict of camera name -> [t, h, w, 3] uint8")
        for cam, img in self.images.items():
            field = f"images[{cam!r}]"
            if cam not in embodiment.LOCAL_CAMERAS:
                fail(field, f"unknown camera; known: {', '.join(embodiment.LOCAL_CAMERAS)}")
            _check_image(_require_array(img, field, fail), field, t, fail)

        pano = _require_array(self.pano, "pano", fail)
        _check_image(pano, "pano", t, fail)
        if pano.shape[2] != 2 * pano.shape[1]:
            fail("pano", f"an ERP panorama is [t, H, 2H, 3]; got shape {pano.shape}")

        for name, field_value in (
            ("instruction", self.instruction),
            ("task", self.task),
            ("spatial_setting", self.spatial_setting),
        ):
            if not isinstance(field_value, str) or not field_value.strip():
                fail(name, f"must be a non-empty string, got {field_value!r}")

        if len(self.stages) != len(self.stage_frames):
            fail(
                "stage_frames",
                f"{len(self.stage_frames)} entries for {len(self.stages)} stages",
            )
        for i, (stage, frame) in enumerate(zip(self.stages, self.stage_frames)):
            if not isinstance(stage, str) or not stage:
                fail("stages", f"stage {i} must be a non-empty string, got {stage!r}")
            if isinstance(frame, bool) or not isinstance(frame, int | np.integer):
                fail("stage_frames", f"stage {stage!r}: frame must be an int, got {frame!r}")
            if not -1 <= frame < t:
                fail("stage_frames", f"stage {stage!r}: frame {frame} outside [-1, {t - 1}]")

        if not isinstance(self.has_pano, bool):
            fail("has_pano", f"must be True or False, got {self.has_pano!r}")
        if not isinstance(self.extras, dict):
            fail("extras", f"must be a dict of name -> [t, ...] array, got {type(self.extras)}")
        for name, arr in self.extras.items():
            field = f"extras[{name!r}]"
            if not isinstance(name, str) or not _EXTRA_NAME.match(name) or name in RESERVED_NAMES:
                fail(field, "names are lower-case identifiers other than the core field names")
            arr = _require_array(arr, field, fail)
            if arr.dtype.kind not in _EXTRA_KINDS:
                fail(field, f"dtype must be numeric or bool, got {arr.dtype}")
            if arr.ndim < 1 or arr.shape[0] != t:
                fail(field, f"leading dim must be the {t} frames, got shape {arr.shape}")
            if arr.dtype.kind == "f":
                _check_finite(arr, field, None, fail)


def _require_array(value, field, fail) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        fail(field, f"must be a numpy array, got {type(value).__name__}")
    return value


def _check_vector(arr, field, layout, t, fail) -> None:
    if arr.dtype != np.float32:
        fail(field, f"dtype must be float32, got {arr.dtype}")
    if arr.shape != (t, layout.dim):
        fail(field, f"shape must be ({t}, {layout.dim}), got {arr.shape}")
    _check_finite(arr, field, layout, fail)


def _check_finite(arr, field, layout, fail) -> None:
    bad = ~np.isfinite(arr)
    if not bad.any():
        return
    flat = np.argwhere(bad)[0]
    frame = int(flat[0])
    value = arr[tuple(flat)]
    dim = ""
    if layout is not None:
        dim = f" in dim {int(flat[1])} ({layout.names[int(flat[1])]})"
    elif len(flat) > 1:
        dim = f" at index {tuple(int(i) for i in flat[1:])}"
    fail(field, f"non-finite value {value}{dim}", frame)


def _check_image(arr, field, t, fail) -> None:
    if arr.dtype != np.uint8:
        fail(field, f"dtype must be uint8, got {arr.dtype}")
    if arr.ndim != 4 or arr.shape[0] != t or arr.shape[3] != 3 or 0 in arr.shape:
        fail(field, f"shape must be ({t}, h, w, 3), got {arr.shape}")

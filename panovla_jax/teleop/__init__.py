"""Whole-body VR teleoperation (paper Section III-A).

Sparse tracking of six devices (:mod:`.stream`) → operator body state (:mod:`.body`) →
GMR-style retargeting with mink on a planar virtual base (:mod:`.retarget`) → cost-driven base
mode switching (:mod:`.base_modes`), guarded by tracking-fault checks (:mod:`.safety`), run as
the 25 Hz whole-body loop with an episode recorder (:mod:`.controller`). :mod:`.synthetic`
makes scripted tracker recordings for tests and demos; :mod:`.rotations` holds the shared
rotation helpers (z up, quaternions w-x-y-z).
"""

from panovla_jax.teleop.base_modes import BaseCommand, ModeConfig, ModeSelector, matching_costs
from panovla_jax.teleop.body import (
    BodyConfig,
    BodyEstimator,
    BodyState,
    Calibration,
    CalibrationError,
    calibrate,
    smplx_recording,
    smplx_to_tracker_frame,
)
from panovla_jax.teleop.controller import (
    EpisodeRecorder,
    EpisodeSink,
    Phase,
    TeleopConfig,
    TeleopController,
    WholeBodyCommand,
    run_recording,
)
from panovla_jax.teleop.retarget import RetargetConfig, Retargeter, RetargetResult
from panovla_jax.teleop.safety import SafetyConfig, SafetyMonitor, SafetyStatus
from panovla_jax.teleop.stream import (
    DEVICES,
    RecordedSource,
    StreamFormatError,
    TrackerFrame,
    TrackerRecording,
    UdpReceiver,
    UdpSender,
    load_recording,
    save_recording,
)

__all__ = [
    "DEVICES",
    "BaseCommand",
    "BodyConfig",
    "BodyEstimator",
    "BodyState",
    "Calibration",
    "CalibrationError",
    "EpisodeRecorder",
    "EpisodeSink",
    "ModeConfig",
    "ModeSelector",
    "Phase",
    "RecordedSource",
    "RetargetConfig",
    "RetargetResult",
    "Retargeter",
    "SafetyConfig",
    "SafetyMonitor",
    "SafetyStatus",
    "StreamFormatError",
    "TeleopConfig",
    "TeleopController",
    "TrackerFrame",
    "TrackerRecording",
    "UdpReceiver",
    "UdpSender",
    "WholeBodyCommand",
    "calibrate",
    "load_recording",
    "matching_costs",
    "run_recording",
    "save_recording",
    "smplx_recording",
    "smplx_to_tracker_frame",
]

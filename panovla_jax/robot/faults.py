"""What the real robot's drivers raise when they refuse to act.

Every driver error derives from :class:`RobotFault`, so a control loop catches one type, runs its
safe stop (base zero twist, arms hold) and reports the one-line message. Messages name the device
(CAN channel, camera, tracker) and the value that was wrong.
"""

from __future__ import annotations


class RobotFault(RuntimeError):
    """A driver refused to act or lost its device."""


class CanInterfaceError(RobotFault):
    """A CAN interface is missing, down, or cannot be opened."""


class BusLostError(RobotFault):
    """A CAN bus stopped working (send failed, reader died) while in use."""


class StaleDataError(RobotFault):
    """Feedback, a camera frame or a tracker pose is older than its bound."""


class CommandRangeError(RobotFault, ValueError):
    """A command outside the robot's limits (or not finite); nothing was sent."""


class EStopError(RobotFault):
    """The base's emergency stop is latched (software or the hardware button)."""


class DeviceConfigError(RobotFault, ValueError):
    """A robot configuration or calibration file that does not follow its schema."""

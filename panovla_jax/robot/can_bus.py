"""Opening a CAN interface for the robot's drivers, with a clear error when it is not there.

The PIPER arms and the RANGER base each sit on their own CAN interface (a USB-CAN adapter seen by
Linux as SocketCAN ``can0``, ``can1`` …, 1 Mbit/s). python-can's ``virtual`` interface stands in
for them in tests: any two buses opened on the same virtual channel name see each other's frames.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import can

from panovla_jax.robot.faults import CanInterfaceError

DEFAULT_BITRATE = 1_000_000  # both the PIPER and the RANGER MINI run their CAN at 1 Mbit/s
_SYSFS_NET = Path("/sys/class/net")


@dataclasses.dataclass(frozen=True)
class CanConfig:
    """One CAN interface."""

    channel: str  # SocketCAN name (can0) or any name on the virtual interface
    interface: str = "socketcan"  # python-can interface: socketcan, virtual, slcan, ...
    bitrate: int = DEFAULT_BITRATE  # bit/s; SocketCAN sets it with `ip link`, not here


def bring_up_hint(config: CanConfig) -> str:
    return f"sudo ip link set {config.channel} up type can bitrate {config.bitrate}"


def check_interface(config: CanConfig, sysfs: Path = _SYSFS_NET) -> None:
    """Raise :class:`CanInterfaceError` if a SocketCAN interface is absent or down.

    Other interfaces (virtual, serial adapters) have no kernel device to inspect; opening them
    reports their own errors (see :func:`open_bus`).
    """
    if config.interface != "socketcan":
        return
    dev = sysfs / config.channel
    if not dev.exists():
        raise CanInterfaceError(
            f"CAN interface {config.channel!r} not found (is the USB-CAN adapter plugged in?); "
            f"bring it up with: {bring_up_hint(config)}"
        )
    state = (dev / "operstate").read_text().strip() if (dev / "operstate").exists() else "?"
    # A CAN netdev that is up reports "up" (or "unknown" on some drivers); "down" needs ip link.
    if state == "down":
        raise CanInterfaceError(
            f"CAN interface {config.channel!r} is down; bring it up with: {bring_up_hint(config)}"
        )


def open_bus(config: CanConfig) -> can.BusABC:
    """A python-can bus on ``config``; errors become one :class:`CanInterfaceError` line."""
    check_interface(config)
    kwargs = {}
    if config.interface not in ("socketcan", "virtual"):
        kwargs["bitrate"] = config.bitrate  # serial/USB adapters take the bitrate when opened
    try:
        return can.Bus(channel=config.channel, interface=config.interface, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as e:
        raise CanInterfaceError(
            f"cannot open CAN interface {config.channel!r} ({config.interface}): {e}; "
            f"for SocketCAN: {bring_up_hint(config)}"
        ) from None

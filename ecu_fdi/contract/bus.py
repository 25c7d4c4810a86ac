"""Opening a python-can bus with errors a user can act on.

``ignore_config=True`` always: the caller named the interface, so ``~/can.conf`` and the
``CAN_*`` environment variables must not change what opens (python-can merges them by default).
"""

from __future__ import annotations

import errno

import can

from ecu_fdi.contract.errors import BusError


def open_bus(interface: str, channel: str, **kwargs: object) -> can.BusABC:
    """Open ``interface``/``channel`` or raise :class:`BusError` saying why and what to do."""
    where = f"cannot open {interface} bus on {channel!r}"
    try:
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            raise BusError(
                f"{where}: this kernel has no SocketCAN (address family not supported). "
                "Use --interface virtual, or a machine with CAN (see tools/vcan_vm.py for an emulated kernel)"
            ) from None
        if exc.errno in (errno.ENODEV, errno.ENXIO):
            raise BusError(
                f"{where}: no such interface. Create it with "
                f"'ip link add dev {channel} type vcan && ip link set up {channel}'"
            ) from None
        raise BusError(f"{where}: {exc.strerror or exc}") from None
    except (can.CanError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusError(f"{where}: {exc}") from None

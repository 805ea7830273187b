"""Bluetooth serial robot link: wire protocol (``PROTOCOL.md``), codec in Python and C,
the host link, an ESP32 sketch and a robot emulator.

Importing this package does not import pyserial: the link imports it when it opens, and a
profile that picks this link on an install without it fails at load with the ``pip install`` line.
"""

from __future__ import annotations

from labctl.runtime.registry import DriverPlugin, Requirement

from labctl.drivers.bluetooth.link import BluetoothLink, BluetoothLinkOptions, create

ROBOT_LINK = DriverPlugin(
    BluetoothLinkOptions,
    create,
    "robot over Bluetooth SPP serial (/dev/rfcommN), labctl protocol v2",
    requires=(
        Requirement("serial", install="pyserial>=3.5"),
        Requirement("serial_asyncio_fast", install="pyserial-asyncio-fast>=0.11"),
    ),
)

__all__ = ["ROBOT_LINK", "BluetoothLink", "BluetoothLinkOptions"]

"""Bluetooth serial robot link: wire protocol (``PROTOCOL.md``), codec in Python and C,
the host link, an ESP32 sketch and a robot emulator.

Importing this package does not import pyserial: the link imports it when it opens.
"""

from __future__ import annotations

from labctl.runtime.registry import DriverPlugin

from labctl.drivers.bluetooth.link import BluetoothLink, BluetoothLinkOptions, create

ROBOT_LINK = DriverPlugin(
    BluetoothLinkOptions,
    create,
    "robot over Bluetooth SPP serial (/dev/rfcommN), labctl protocol v2",
)

__all__ = ["ROBOT_LINK", "BluetoothLink", "BluetoothLinkOptions"]

"""Motion-capture pose source (VICON, OptiTrack, Qualisys, VRPN, mock) via libmotioncapture.

Profile section (``drivers.pose_source``)::

    driver: mocap
    system: vicon            # vicon | optitrack | qualisys | vrpn | mock
    hostname: 192.168.1.10   # VICON "host[:port]" (DataStream port 801)
    up_axis: z               # z (VICON, Qualisys) | y (OptiTrack Motive default)

See :class:`labctl.drivers.mocap.options.MocapSourceOptions` for every option,
:class:`labctl.drivers.mocap.source.MocapPoseSource` for the adapter and its transport,
:mod:`labctl.drivers.mocap.child` for the child process, :mod:`.childproc` for starting and
ending it, :mod:`.wire` for its records and :mod:`.options` for the profile section.

libmotioncapture is an extra, ``pip install 'labctl[mocap]'``: a profile that picks this driver on
an install without it fails at ``labctl check``/``run`` with that line (exit 2).

This package's import is light on purpose (no pydantic, no motioncapture): the child process
imports it, and ``POSE_SOURCE`` is built on first access (the entry point's ``getattr``).
"""

from __future__ import annotations

from typing import Any

from labctl.drivers.mocap.geometry import planar_pose, wrap_angle, yaw_from_quaternion

__all__ = ["POSE_SOURCE", "MocapPoseSource", "MocapSourceOptions", "planar_pose", "wrap_angle", "yaw_from_quaternion"]

_LAZY = {"POSE_SOURCE", "MocapPoseSource", "MocapSourceOptions"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from labctl.drivers.mocap import source

        return getattr(source, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

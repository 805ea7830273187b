"""The motion-capture child process: ``python -m labctl.drivers.mocap.child SPEC_JSON``.

It connects with ``motioncapture`` and writes one frame record (see :mod:`.wire`) per
mocap frame to the inherited pipe descriptor ``spec["fd"]``. It imports only the stdlib,
``motioncapture`` and this package's stdlib-only helpers, so it starts in ~50 ms.

Why a separate process: libmotioncapture's VICON ``connect`` loops forever, holding the GIL,
when no server answers; in the daemon's process that would freeze the 5 ms tick.

Behaviour:

* SIGTERM keeps its default action (die at once, even inside a C loop that holds the GIL);
  SIGINT is ignored (the daemon decides when to stop, a Ctrl-C reaches the whole process
  group); the child asks the kernel for SIGKILL when its parent thread goes away
  (``PR_SET_PDEATHSIG``), so it can never outlive the daemon.
* Frames are written non-blocking; when the pipe is full the frame is dropped (the counter
  still advances, so the parent sees the gap), and so is a frame over ``wire.MAX_RECORD_BYTES``
  (with a WARNING status the first time). A closed pipe (parent gone) ends the child.
* Each body's pose is converted here (metres, yaw with the configured axis convention) so
  the parent only unpacks numbers. An occluded body is sent with NaN components; if
  ``rigidBodies`` raises (libmotioncapture's VICON backend throws "Unknown rigid body!" for
  an occluded subject) the frame is sent with no bodies and a WARNING status once.

Exit codes: 0 parent gone, 3 fatal configuration (not restarted), 4 connect failed,
5 frame loop failed.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import signal
import sys
import time

from labctl.drivers.mocap import wire
from labctl.drivers.mocap.geometry import planar_pose, quaternion_is_valid

EXIT_PARENT_GONE = 0
EXIT_FATAL = 3
EXIT_CONNECT = 4
EXIT_LOOP = 5

_PR_SET_PDEATHSIG = 1
_NAN3 = (math.nan, math.nan, math.nan)


def _die_with_parent(parent_pid: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(EXIT_PARENT_GONE)


class _Writer:
    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.dropped = 0
        self.oversized = 0
        os.set_blocking(fd, False)

    def frame(self, record: bytes) -> None:
        if len(record) > wire.MAX_RECORD_BYTES:  # the parent would take it for garbage
            self.oversized += 1
            if self.oversized == 1:
                self.status(wire.WARNING, f"frame of {len(record)} bytes over {wire.MAX_RECORD_BYTES} dropped")
            return
        try:
            if len(record) <= 4096:
                os.write(self.fd, record)
            else:
                self.blocking(record)
        except BlockingIOError:
            self.dropped += 1
        except (BrokenPipeError, OSError):
            os._exit(EXIT_PARENT_GONE)

    def blocking(self, record: bytes) -> None:
        os.set_blocking(self.fd, True)
        try:
            view = memoryview(record)
            while view:
                view = view[os.write(self.fd, view) :]
        except (BrokenPipeError, OSError):
            os._exit(EXIT_PARENT_GONE)
        finally:
            os.set_blocking(self.fd, False)

    def status(self, state: int, message: str = "") -> None:
        self.blocking(wire.encode_status(state, message))


def run(spec: dict) -> int:
    out = _Writer(int(spec["fd"]))
    system = spec["system"]
    config = {str(k): str(v) for k, v in spec.get("config", {}).items()}
    up_axis = spec.get("up_axis", "z")
    yaw_offset = float(spec.get("yaw_offset_rad", 0.0))
    scale = float(spec.get("position_scale", 1.0))
    try:
        import motioncapture
    except ImportError as exc:
        out.status(wire.FATAL, f"cannot import motioncapture: {exc}")
        return EXIT_FATAL
    where = f" at {config['hostname']}" if "hostname" in config and system != "mock" else ""
    out.status(wire.CONNECTING, f"connecting to {system}{where}")
    try:
        mc = motioncapture.connect(system, config)
    except ValueError as exc:  # std::invalid_argument from stoi: a config value that is not a number
        out.status(wire.FATAL, f"{system} rejected its configuration {config}: {exc}")
        return EXIT_FATAL
    except RuntimeError as exc:
        if "Unknown motion capture type" in str(exc):
            version = getattr(motioncapture, "__version__", "?")
            out.status(wire.FATAL, f"motioncapture {version} has no {system!r} backend")
            return EXIT_FATAL
        out.status(wire.ERROR, f"connect to {system}{where} failed: {exc}")
        return EXIT_CONNECT
    out.status(wire.CONNECTED, f"connected to {system}{where}")
    counter = 0
    warned = False
    try:
        while True:
            mc.waitForNextFrame()
            t = time.monotonic()
            counter += 1
            try:
                rigid = mc.rigidBodies
            except RuntimeError as exc:
                rigid = {}
                if not warned:
                    warned = True
                    out.status(wire.WARNING, f"rigidBodies raised {exc!s} (frame {counter} sent without bodies)")
            bodies = []
            for name, rb in rigid.items():
                a = rb.position  # float32 numpy array of 3; .item() is the cheapest way out (~0.2 µs)
                p = (a.item(0), a.item(1), a.item(2))
                q = rb.rotation
                qt = (q.w, q.x, q.y, q.z)
                if math.isfinite(p[0] + p[1] + p[2]) and quaternion_is_valid(*qt):
                    bodies.append((name, *planar_pose(p, qt, up_axis, yaw_offset, scale)))
                else:
                    bodies.append((name, *_NAN3))
            out.frame(wire.encode_frame(counter, t, bodies))
    except Exception as exc:  # any library failure in the frame loop ends this child; the parent restarts it
        out.status(wire.ERROR, f"frame loop failed after {counter} frames: {type(exc).__name__}: {exc}")
        return EXIT_LOOP


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    spec = json.loads(argv[1])
    _die_with_parent(int(spec["parent_pid"]))
    return run(spec)


if __name__ == "__main__":
    sys.exit(main(sys.argv))

"""The motion-capture pose source: a supervised child process forwarding frames over a pipe.

Transport: an anonymous ``os.pipe`` carrying length-prefixed binary records (:mod:`.wire`),
read by one parent thread blocked in ``poll``. Measured on the 2-vCPU VM while other work ran
(load average 1.6-3.4), mock backend at 200 Hz, 4 bodies, 10 s, ``bench_mocap.py``:

    child→parent latency (after waitForNextFrame → after os.read)   median 0.14-0.17 ms, p99 1.2-2.7 ms
    child CPU                                                        ~3 % of a core
    parent reader thread CPU                                         ~2 % of a core
    latest()                                                         0.35 µs warm (7-16 µs cold after a sleep, VM)

Most of the median is the child's own work on waking (pybind ``rigidBodies`` and conversions:
~10 µs warm, ~80-110 µs right after the 5 ms sleep on this VM); the p99 and the rare
multi-millisecond maxima are VM scheduling (a bare pipe ping between two processes, no
mocap, measured at the same time: median 40-50 µs, p99 0.2-0.3 ms, max 3-5 ms). Same ping
through other transports: AF_UNIX SOCK_SEQPACKET median 61 µs / p99 0.38 ms;
``multiprocessing.Pipe`` with pickled dicts 128 µs / 0.91 ms and 1.5× the parent CPU.

Why a pipe and not the alternatives:

* The daemon needs a *receive* time for each frame on its own clock; a reader that wakes on
  arrival gives it directly. Shared memory would have to be polled (from the tick, so the
  receive time would be quantised to the tick, or from a spinning thread, which costs a
  core), and needs a seqlock for torn reads.
* A pipe is the cheapest kernel channel for one writer and one reader (no protocol stack as
  with a socket), atomic for writes of up to PIPE_BUF = 4096 bytes (a whole frame of ~40
  bodies), and gives EOF the moment the child dies, which is the fastest death detector.
* ``multiprocessing.Pipe`` would add pickling and a ``spawn`` child that re-imports the
  daemon's ``__main__``; ``subprocess`` + ``-m labctl.drivers.mocap.child`` starts a
  stdlib-only interpreter (~50 ms) and is killed with plain signals.

The reader thread never touches the event loop (``call_soon_threadsafe`` costs 40–66 µs):
it stores the newest frame under a lock, and :meth:`MocapPoseSource.latest` swaps it out,
which costs ~1 µs in the tick.

Units and conventions: libmotioncapture already returns metres for VICON and Qualisys (it
divides their millimetres by 1000); OptiTrack streams in Motive's unit (metres by default);
VRPN in whatever the server sends (metres by convention). ``position_scale`` multiplies them
into metres. Yaw comes from the quaternion (w, x, y, z) about ``up_axis`` (see
:mod:`.geometry`), plus ``yaw_offset_rad``. motioncapture carries no timestamps, so
``capture_time`` is None and the daemon's stale-pose rule works on ``receive_time``.

Faults (each counted, :meth:`MocapPoseSource.fault_counts`): a child that stops answering
(SIGSTOP, a hung library) or never connects is restarted after ``frame_timeout_s`` /
``connect_timeout_s`` (``child_silent``); one that dies gives EOF at once (``child_deaths``);
garbage, a record over ``wire.MAX_RECORD_BYTES`` or a frame counter beyond int64 restarts it
(``decode_errors``, ``oversized``, ``counter_out_of_range``); frame numbers that would pass int64
across restarts fail the source (``counter_out_of_range``, no frame published); a flood costs the reader one header unpack per superseded frame (only the
newest frame of a read is decoded in full) and the child's own drops (``dropped_in_child``).
Meanwhile no frame is published, so the bodies go stale and the daemon stops their robots.
The reader's buffer holds at most one record (``MAX_RECORD_BYTES``) plus one read; ``close()``
ends within ``CLOSE_BUDGET_S`` whatever the child does, and the child dies with its parent.
"""

from __future__ import annotations

import asyncio
import collections
import importlib.util
import itertools
import logging
import math
import os
import select
import subprocess
import sys
import threading
import time
from typing import Mapping

from labctl.core.kinematics import Pose
from labctl.drivers.mocap import childproc, wire
from labctl.drivers.mocap.options import MocapSourceOptions
from labctl.errors import LabctlError
from labctl.runtime.ports import DriverError, LinkHealth, PoseFrame
from labctl.runtime.registry import DriverContext, DriverPlugin, Requirement

log = logging.getLogger(__name__)

CLOSE_BUDGET_S = 1.4
"""``close()`` returns within this [s] whatever the child and the reader thread do."""
FAULT_CAUSES = ("decode_errors", "oversized", "counter_out_of_range", "child_deaths", "child_silent", "child_errors",
                "child_warnings")
"""Causes counted in ``MocapPoseSource.faults`` (:meth:`~MocapPoseSource.fault_counts` adds the
child's dropped frames, the restarts and the occluded body-frames)."""
_BACKOFF_RESET_AFTER_S = 1.0
_LOG_TAIL_BYTES = 2000


class _ChildEnded(LabctlError):
    """Internal: why a child was given up (``fatal``: do not restart)."""

    def __init__(self, reason: str, fatal: bool = False, streamed_s: float = 0.0) -> None:
        super().__init__(reason)
        self.reason = reason
        self.fatal = fatal
        self.streamed_s = streamed_s


class MocapPoseSource:
    """Pose frames from a motion-capture system, through a supervised child process.

    ``start()`` launches the supervisor thread, which runs the child, reads its frames and
    restarts it (exponential back-off) when it dies, garbles its stream or stops producing
    frames; it raises DriverError only for what a restart cannot fix (motioncapture missing,
    a child that cannot start, a backend that rejects its configuration).

    Health, for the daemon's status line: :attr:`state` ("starting", "connecting",
    "connected", "streaming", "restarting", "failed", "closed"), :attr:`status` (a sentence),
    :attr:`restarts`, :attr:`last_error`, :meth:`health`.
    Counters: ``frames_received``, ``frames_dropped`` (gaps in the child's counter),
    ``occluded`` (body → frames it was absent from with NaN), ``rejected`` (cause → count),
    ``faults`` (cause → count; :meth:`fault_counts`).

    Frame numbers continue across restarts (``offset + child counter``), so they stay strictly
    increasing for the daemon's stale-frame check.
    """

    def __init__(self, options: MocapSourceOptions, clock, *, name: str = "mocap", python: str | None = None) -> None:
        self.options = options
        self.clock = clock
        self.name = name
        self._python = python or sys.executable
        self._backend_config = options.backend_config()
        self._lock = threading.Lock()
        self._latest: PoseFrame | None = None
        self._seen: set[str] = set()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._first_report = threading.Event()
        self._wake_r = self._wake_w = -1
        self._proc: subprocess.Popen | None = None
        self._closed = False
        self._fatal: str | None = None
        self._number_offset = 0
        self._last_number = 0
        self._last_counter = 0
        self._children = 0
        self._log_tail = b""
        self.state = "idle"
        self.status = "not started"
        self.restarts = 0
        self.last_error: str | None = None
        self.frames_received = 0
        self.frames_dropped = 0
        self.occluded: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.faults: collections.Counter[str] = collections.Counter()
        self.latencies: collections.deque[float] = collections.deque(maxlen=65536)
        self.restart_delays: list[float] = []

    # -- the PoseSource contract -----------------------------------------------------------
    async def start(self) -> None:
        if self._thread is not None:
            return
        if self._closed:
            raise DriverError("mocap pose source was closed; make a new one")
        if importlib.util.find_spec("motioncapture") is None:
            raise DriverError(f"mocap pose source needs the motioncapture package: {MOTIONCAPTURE.pip_line()}")
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.state, self.status = "starting", f"starting the {self.options.system} child process"
        self._thread = threading.Thread(target=self._supervise, name=f"mocap-{self.options.system}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + max(self.options.connect_timeout_s, 5.0)
        while not self._first_report.is_set():
            if time.monotonic() >= deadline:
                await self.close()
                raise DriverError(
                    f"mocap child for {self.options.system} gave no sign of life; log: {self.log_tail()!r}"
                )
            await asyncio.sleep(0.01)
        if self._fatal is not None:
            message = self._fatal
            await self.close()
            raise DriverError(f"mocap {self.options.system}: {message}")

    def latest(self) -> PoseFrame | None:
        with self._lock:
            frame, self._latest = self._latest, None
        return frame

    def bodies(self) -> set[str]:
        return set(self._seen)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        await asyncio.to_thread(self._shutdown)

    # -- health ----------------------------------------------------------------------------
    def fault_counts(self) -> Mapping[str, int]:
        """Running totals by cause: ``dropped_in_child`` (frames the child dropped on a full
        pipe), ``decode_errors``, ``oversized`` (records), ``counter_out_of_range`` (frames whose
        counter or frame number does not fit int64), ``child_deaths``, ``child_silent``
        (no frame within the timeouts: stopped, hung, never connected), ``child_errors``
        (connect or frame loop failed, as the child said), ``child_warnings``, ``restarts``,
        ``occluded`` (body-frames with a NaN pose)."""
        counts = {cause: self.faults[cause] for cause in FAULT_CAUSES}
        counts["dropped_in_child"] = self.frames_dropped
        counts["restarts"] = self.restarts
        counts["occluded"] = sum(self.occluded.values())
        return counts

    def health(self) -> LinkHealth:
        recent = list(itertools.islice(reversed(self.latencies), 1024))
        lat = sorted(recent)[len(recent) // 2] if recent else None
        return LinkHealth(
            self.state == "streaming",
            self.status,
            lat,
            self.frames_received,
            self.frames_dropped,
            {
                "restarts": float(self.restarts),
                "occluded": float(sum(self.occluded.values())),
                "rejected": float(sum(self.rejected.values())),
                "bodies": float(len(self._seen)),
            },
        )

    @property
    def child_pid(self) -> int | None:
        """The running child's pid (None between children)."""
        proc = self._proc
        return proc.pid if proc is not None and proc.returncode is None else None

    def log_tail(self) -> str:
        """The last lines the child (or its libraries) printed."""
        return self._log_tail.decode("utf-8", "replace").strip()

    # -- supervisor thread -----------------------------------------------------------------
    def _supervise(self) -> None:
        delay = self.options.restart_backoff_initial_s
        try:
            while not self._stop.is_set():
                try:
                    self._run_child()
                    return  # stop requested
                except _ChildEnded as end:
                    self.last_error = end.reason
                    if end.fatal or (self._children == 1 and not self._first_report.is_set()):
                        self._fatal = end.reason
                        self.state, self.status = "failed", f"failed: {end.reason}"
                        log.error("mocap %s: %s", self.options.system, end.reason)
                        return
                    if end.streamed_s >= _BACKOFF_RESET_AFTER_S:
                        delay = self.options.restart_backoff_initial_s
                finally:
                    self._first_report.set()
                    self._reap()
                self.restarts += 1
                self.restart_delays.append(delay)
                self.state = "restarting"
                self.status = f"lost ({self.last_error}); restart #{self.restarts} in {delay:.2g} s"
                log.warning("mocap %s: %s", self.options.system, self.status)
                if self._wait_wake(delay):
                    return
                delay = min(delay * 2.0, self.options.restart_backoff_max_s)
        finally:
            if self._stop.is_set():
                self.state, self.status = "closed", "closed"

    def _spawn(self) -> tuple[subprocess.Popen, int, int]:
        spec = {
            "parent_pid": os.getpid(),
            "system": self.options.system,
            "config": self._backend_config,
            "up_axis": self.options.up_axis,
            "yaw_offset_rad": self.options.yaw_offset_rad,
            "position_scale": self.options.position_scale,
        }
        try:
            spawned = childproc.spawn(self._python, spec)
        except OSError as exc:
            raise _ChildEnded(f"cannot start {self._python}: {exc}", fatal=True) from None
        self._children += 1
        return spawned

    def _run_child(self) -> None:
        """Run one child until it is lost (raises _ChildEnded) or a stop is requested."""
        proc, data_fd, log_fd = self._spawn()
        self._proc = proc
        self._log_tail = b""
        self._number_offset = self._last_number
        self._last_counter = 0
        self.state, self.status = "starting", f"started child pid {proc.pid}"
        poller = select.poll()
        for fd in (data_fd, log_fd, self._wake_r):
            poller.register(fd, select.POLLIN)
        reader = wire.RecordReader()
        spawned = time.monotonic()
        first_frame = last_frame = None
        child_error = ""
        opts = self.options

        def streamed() -> float:
            return last_frame - first_frame if first_frame is not None and last_frame is not None else 0.0

        try:
            while True:
                if last_frame is None:
                    deadline = spawned + opts.connect_timeout_s
                    what = f"no frame within connect_timeout_s = {opts.connect_timeout_s:g} s"
                else:
                    deadline = last_frame + opts.frame_timeout_s
                    what = f"no frame for frame_timeout_s = {opts.frame_timeout_s:g} s"
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    self.faults["child_silent"] += 1
                    stopped = " — the child is stopped (SIGSTOP?)" if childproc.stopped(proc.pid) else ""
                    raise _ChildEnded(f"{what} (state {self.state}){stopped}", streamed_s=streamed())
                for fd, _event in poller.poll(math.ceil(remaining * 1000.0)):
                    if fd == self._wake_r:
                        return
                    if fd == log_fd:
                        chunk = childproc.read(log_fd)
                        if chunk:
                            self._log_tail = (self._log_tail + chunk)[-_LOG_TAIL_BYTES:]
                        elif chunk is not None:
                            poller.unregister(log_fd)
                        continue
                    chunk = childproc.read(data_fd)
                    receive_time = self.clock.now()
                    t_mono = time.monotonic()
                    if chunk is None:
                        continue
                    if not chunk:
                        if self._stop.is_set():
                            return  # close() ended it
                        self.faults["child_deaths"] += 1
                        rc = childproc.wait(proc, 0.5)
                        said = child_error or (self.log_tail().splitlines() or [""])[-1]
                        raise _ChildEnded(
                            f"child exited ({childproc.describe_rc(rc)})" + (f": {said}" if said else ""),
                            fatal=rc == 3,
                            streamed_s=streamed(),
                        )
                    reader.feed(chunk)
                    try:
                        newest, said = self._take(reader.payloads(), t_mono)
                    except wire.WireError as exc:
                        self.faults[_wire_cause(exc)] += 1
                        self._reject(f"undecodable record from child: {exc}")
                        raise _ChildEnded(f"undecodable record from child: {exc}", streamed_s=streamed()) from None
                    child_error = said or child_error
                    if newest is not None:
                        self._publish(newest, receive_time)
                        last_frame = t_mono
                        if first_frame is None:
                            first_frame = t_mono
                        if self.state != "streaming":
                            self.state = "streaming"
                            self.status = f"streaming from {self._where()} (child pid {proc.pid})"
        finally:
            os.close(data_fd)

    def _take(self, payloads: list[bytes], t_mono: float) -> tuple[wire.FrameRecord | None, str | None]:
        """Count every frame of one read, decode only the newest in full (a flood costs one
        header unpack per superseded frame); (newest frame, the child's last error message)."""
        last = max((i for i, p in enumerate(payloads) if p[:1] == wire.FRAME), default=-1)
        newest, said = None, None
        for i, payload in enumerate(payloads):
            if i < last and payload[:1] == wire.FRAME:
                self._count_frame(*wire.frame_header(payload), t_mono)
                continue
            rec = wire.decode_payload(payload)
            if isinstance(rec, wire.FrameRecord):
                newest = rec
                self._count_frame(rec.counter, rec.child_time, t_mono)
            else:
                said = self._on_status(rec) or said
        return newest, said

    def _on_status(self, rec: wire.StatusRecord) -> str | None:
        if rec.state == wire.CONNECTING:
            self.state, self.status = "connecting", rec.message
            self._first_report.set()
        elif rec.state == wire.CONNECTED:
            self.state, self.status = "connected", f"{rec.message}; waiting for frames"
            self._first_report.set()
        elif rec.state == wire.WARNING:
            self.faults["child_warnings"] += 1
            self._reject(rec.message)
        elif rec.state in (wire.FATAL, wire.ERROR):
            self.faults["child_errors"] += 1
            return rec.message
        return None

    def _count_frame(self, counter: int, child_time: float, t_mono: float) -> None:
        self.frames_received += 1
        gap = counter - self._last_counter - 1
        if gap > 0:
            self.frames_dropped += gap
        self._last_counter = counter
        self.latencies.append(t_mono - child_time)

    def _publish(self, rec: wire.FrameRecord, receive_time: float) -> None:
        poses = {}
        for name, x, y, theta in rec.bodies:
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(theta):
                poses[name] = Pose(x, y, theta)
            else:
                if name not in self.occluded:
                    log.info("mocap %s: body %r not visible (NaN pose); absent while it lasts", self.options.system, name)
                self.occluded[name] += 1
        if not poses.keys() <= self._seen:
            self._seen = self._seen | poses.keys()
        number = self._number_offset + rec.counter
        if number > wire.MAX_COUNTER:
            self.faults["counter_out_of_range"] += 1
            cause = f"frame number {number} (offset {self._number_offset} + counter {rec.counter}) does not fit int64"
            self._reject(cause)
            raise _ChildEnded(cause, fatal=True)
        self._last_number = number
        frame = PoseFrame(number, receive_time, poses, None)
        with self._lock:
            self._latest = frame

    def _reject(self, cause: str) -> None:
        if cause not in self.rejected:
            log.warning("mocap %s: %s", self.options.system, cause)
        self.rejected[cause] += 1

    def _where(self) -> str:
        system = self.options.system
        return system if system == "mock" else f"{system} at {self.options.hostname}"

    def _wait_wake(self, timeout: float) -> bool:
        """Sleep up to ``timeout`` s; True if a stop was requested."""
        if self._stop.is_set():
            return True
        ready, _, _ = select.select([self._wake_r], [], [], timeout)
        return bool(ready) or self._stop.is_set()

    def _reap(self) -> None:
        """End the current child (:func:`childproc.reap`: SIGTERM, SIGKILL, bounded waits)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            rest = childproc.reap(proc, self.options.terminate_timeout_s)
            if rest:
                self._log_tail = (self._log_tail + rest)[-_LOG_TAIL_BYTES:]

    def _shutdown(self) -> None:
        """Stop the supervisor and its child within ``CLOSE_BUDGET_S``: the child gets SIGTERM at
        once (the thread may be between reads), SIGKILL after ``terminate_timeout_s``."""
        started = time.monotonic()
        self._stop.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
        thread = self._thread
        if thread is not None:
            thread.join(max(0.0, min(self.options.terminate_timeout_s + childproc.KILL_WAIT_S + 0.1, CLOSE_BUDGET_S - 0.2)
                            - (time.monotonic() - started)))
        if thread is None or not thread.is_alive():
            self._reap()  # no-op when the thread already did it
            for fd in (self._wake_r, self._wake_w):
                if fd >= 0:
                    os.close(fd)
            self._wake_r = self._wake_w = -1
        else:  # the thread is stuck: make sure at least the child is gone
            proc = self._proc
            if proc is not None and proc.poll() is None:
                proc.kill()
        self.state, self.status = "closed", "closed"


def _wire_cause(exc: wire.WireError) -> str:
    """The fault cause counted for an undecodable record."""
    if isinstance(exc, wire.OversizedRecord):
        return "oversized"
    return "counter_out_of_range" if isinstance(exc, wire.CounterOutOfRange) else "decode_errors"


def _create(options: MocapSourceOptions, context: DriverContext, robot=None) -> MocapPoseSource:
    return MocapPoseSource(options, context.clock)


MOTIONCAPTURE = Requirement("motioncapture", extra="mocap")
"""libmotioncapture is the ``mocap`` extra: it has no wheel for Linux aarch64 nor macOS before 14."""

POSE_SOURCE = DriverPlugin(
    MocapSourceOptions,
    _create,
    "motion capture via libmotioncapture (vicon, optitrack, qualisys, vrpn, mock) in a child process",
    requires=(MOTIONCAPTURE,),
)

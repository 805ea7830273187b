"""Session recording: a folder per run with the resolved profile and an MCAP log written as it happens.

Layout of a session folder::

    session.json          format, versions, what ran, and (at the end) how it ended
    profile.json          the resolved profile (every default filled in)
    log.mcap              every input frame, every tick (inputs, commands, controller state,
                          timing) and every safety event, as JSON messages with JSON Schemas
                          (Foxglove and the mcap CLI open it)

Topics of ``log.mcap`` (log_time = publish_time = Unix-epoch ns of the wall clock: the wall
clock when the recorder started, ``log_time_origin_ns`` in session.json, plus the control time
k·h; the control time itself stays in each message). Every message is built by a typed model of
:mod:`labctl.session.schemas`, and its channel's JSON Schema is generated from that model
(``required`` keys, no others; a value that may be non-finite is ``number`` or ``null``, null
standing for NaN/±inf):

* ``/labctl/frame`` — the raw pose frame a tick read: tick, frame_number, receive_time [s],
  capture_time [s or null], poses {body: [x m, y m, θ rad]} (after body→robot renaming),
  optionally stamps {body: [counter, capture s or null, receive s]} and capture_on_daemon_clock;
* ``/labctl/tick`` — tick, t [s], now [s, daemon clock], lateness and compute [s], link_up,
  e-stop requests applied, applied commands {robot: [v m/s, ω rad/s]} and per robot the
  controller's raw command u, error e, estimate z_hat, measurement, reference, status and
  saturation;
* ``/labctl/truth`` (simulation only) — true poses and disturbances;
* ``/labctl/event`` — safety events;
* ``/tf``, ``/formation/poses``, ``/formation/references``, ``/formation/scene`` — the
  formation in Foxglove's well-known schemas (:mod:`labctl.session.foxglove`), at most every
  ``VIEW_PERIOD_S`` of control time, so Foxglove's 3D panel shows it.

Floats are written by orjson (shortest round-trip repr; NaN and ±inf become null, read back
as NaN). Crash safety: while recording, messages are written unchunked and the file is flushed
after every batch the telemetry hub hands over (every ~20 ms), so a SIGKILL loses at most the
last batch. ``close`` (on the daemon's loop) only ends the streamed file; ``finalize`` (after
the run, off the loop) of a run that ended by itself rewrites it into a chunked (zstd, 64 KiB
chunks), indexed copy with a summary section, fsynced, and atomically put in place of the
streamed one (which stays if finalising fails, or when the run was interrupted; session.json
``log_layout`` says which one is there). JSON
floats round-trip exactly, so a replay can reproduce commands bit for bit.

Failure safety: a write error (disk full, file gone) never reaches the tick — the recorder
stops writing, keeps what is on disk, says so once on stderr, counts the ticks it could not
write and records the error in session.json. ``finalize`` works after any run (one that
faulted, failed pre-flight or recorded nothing) and records how it ended: ``status`` is
``completed`` (exit 0), ``diverged`` (1), ``preflight failed`` (3), ``fault`` (4) or
``interrupted`` (SIGINT 130, SIGTERM 143); a session never finalised stays ``recording``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import struct
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import orjson
from mcap.writer import CompressionType, Writer

from labctl import __version__
from labctl.errors import LabctlError
from labctl.profile import Profile
from labctl.session import foxglove
from labctl.session.finalise import CHUNK_BYTES, rewrite_chunked
from labctl.session.schemas import PoseFrame, RobotTick, SafetyEvent, SimTruth, Tick, json_schema
from labctl.telemetry import TelemetrySample

FORMAT = "labctl-session"
FORMAT_VERSION = 1

TOPIC_FRAME = "/labctl/frame"
TOPIC_TICK = "/labctl/tick"
TOPIC_TRUTH = "/labctl/truth"
TOPIC_EVENT = "/labctl/event"

MODELS: dict[str, type] = {TOPIC_FRAME: PoseFrame, TOPIC_TICK: Tick, TOPIC_TRUTH: SimTruth, TOPIC_EVENT: SafetyEvent}
SCHEMAS: dict[str, dict] = {
    **{topic: json_schema(model) for topic, model in MODELS.items()},
    **foxglove.SCHEMAS,
}
"""Topic → JSON Schema of its messages (labctl's own, then Foxglove's well-known ones)."""

VIEW_PERIOD_S = 0.1
"""Control time [s] between two Foxglove views of the formation (10 Hz: smooth enough for robots
at a few tenths of a m/s; the view then adds ~7 µs a tick to the recorder's ~15 µs)."""
LAYOUT_CHUNKED = "chunked (zstd), indexed"
LAYOUT_STREAMED = "unchunked (streamed)"
CHUNK_AFTER_EXIT_CODES = (0, 1)
"""Runs that ended by themselves (completed, diverged) get the chunked rewrite at
:meth:`SessionRecorder.finalize` (11–27 s per hour of log); an interrupted, faulted or
pre-flight-failed run keeps its streamed log (complete and readable) so it exits at once."""


class SessionError(LabctlError, ValueError):
    """A session folder cannot be written or read; the message says what and how much was readable."""


STATUS_BY_EXIT = {0: "completed", 1: "diverged", 2: "bad input", 3: "preflight failed", 4: "fault",
                  130: "interrupted", 143: "interrupted"}
STATUS_RECORDING = "recording"


def status_of(exit_code: object) -> str:
    """How a run ended, by its exit code: ``completed``, ``interrupted``, ``fault``, ..."""
    if type(exit_code) is not int:
        return "ended"
    return STATUS_BY_EXIT.get(exit_code, f"ended (exit {exit_code})")


_WRITE_ERRORS = (OSError, ValueError, TypeError, OverflowError, struct.error)
"""What writing a record can raise: the file (OSError; ValueError once closed), orjson
(JSONEncodeError is a TypeError) and the MCAP framing (struct.error, OverflowError)."""


def versions() -> dict[str, str]:
    """Versions of what shaped a run's numbers."""
    import numpy

    return {
        "labctl": __version__,
        "python": sys.version.split()[0],
        "numpy": numpy.__version__,
        "platform": platform.platform(),
    }


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _write_json_atomically(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def new_session_dir(root: Path, profile_name: str) -> Path:
    """A fresh folder ``root/<UTC time>-<profile>`` (suffixed if it exists), always directly in ``root``.

    SessionError for a name that is not one safe path component (``/``, NUL, ``..``) or whose
    folder would resolve outside ``root`` (a symlink); OSError if ``root`` cannot be created.
    """
    root = Path(root)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    leaf = f"{stamp}-{profile_name}"
    if not profile_name or "/" in profile_name or "\x00" in profile_name or profile_name in (".", ".."):
        raise SessionError(f"session name {profile_name!r}: not a safe folder name (no '/', NUL, '.' or '..')")
    root.mkdir(parents=True, exist_ok=True)
    inside = root.resolve()
    n = 1
    while True:
        path = root / (leaf if n == 1 else f"{leaf}-{n}")
        if path.resolve().parent != inside:
            raise SessionError(f"session name {profile_name!r}: its folder {path} would leave {root}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            n += 1


def _register(writer: Writer) -> dict[str, int]:
    """Register every topic's schema and channel (JSON messages, JSON Schema); topic → channel id."""
    channels = {}
    for topic, schema in SCHEMAS.items():
        sid = writer.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    return channels


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class SessionRecorder:
    """A TelemetryConsumer that writes the session log incrementally.

    Its queue is long (``queue_length`` ticks, default 60 s at 200 Hz): a recording should never
    drop; if it ever does, the drops are counted in session.json.
    """

    name = "recorder"

    def __init__(self, folder: Path, profile: Profile, kind: str, extra: Mapping[str, Any] | None = None,
                 queue_length: int = 12000) -> None:
        self.folder = Path(folder)
        self.profile = profile
        self.queue_length = queue_length
        self.dropped = 0
        self.ticks = 0
        self.frames = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.write_error = ""
        self.lost = 0
        self.finalize_error = ""
        self.origin_ns = time.time_ns()
        graph = profile.graph()
        self._view = foxglove.FormationView(graph.order, graph.leader_of,
                                            {n: profile.body_of(n) for n in graph.order},
                                            profile.geometry.front_point_l)
        self._view_every = max(1, round(VIEW_PERIOD_S / profile.tick_s))
        self._views = 0
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            (self.folder / "profile.json").write_text(profile.model_dump_json(indent=2))
            self.meta: dict[str, Any] = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "versions": versions(),
                "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "kind": kind,
                "profile": profile.name,
                "controller": profile.controller,
                "robots": list(profile.graph().order),
                "tick_s": profile.tick_s,
                "planned_duration_s": profile.duration_s,
                "status": "recording",
                "log_time_origin_ns": self.origin_ns,
                "log_layout": LAYOUT_STREAMED,
                **dict(extra or {}),
            }
            _write_json_atomically(self.folder / "session.json", self.meta)
            self._file = open(self.folder / "log.mcap", "wb")
        except OSError as exc:
            raise SessionError(f"cannot write session folder {self.folder}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, compression=CompressionType.NONE, use_chunking=False)
        self._writer.start(profile="labctl", library=f"labctl {__version__}")
        self._channels = _register(self._writer)
        self._closed = False

    def _put(self, topic: str, tick: int, t: float, payload: Mapping[str, Any]) -> None:
        ns = self.origin_ns + int(round(t * 1e9))
        self._writer.add_message(
            self._channels[topic], log_time=ns, publish_time=ns, sequence=tick & 0xFFFFFFFF,
            data=orjson.dumps(payload),
        )

    def _put_view(self, s: TelemetrySample) -> None:
        """The formation in Foxglove's schemas, every ``VIEW_PERIOD_S`` of control time."""
        if s.frame is not None:
            self._view.see(s.frame.poses)
        if s.tick % self._view_every:
            return
        ns = self.origin_ns + int(round(s.time_s * 1e9))
        refs = {name: res.output.reference for name, res in s.out.results.items()}
        for topic, message in self._view.messages(ns, refs).items():
            self._writer.add_message(self._channels[topic], log_time=ns, publish_time=ns,
                                     sequence=self._views & 0xFFFFFFFF, data=orjson.dumps(message))
        self._views += 1

    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        """Write a batch (frames, ticks, events), then flush to the OS; never raises (see ``write_error``)."""
        self.dropped += dropped
        if self.write_error:
            self.lost += len(samples)
            return
        before = (self.ticks, self.frames, self.first_tick, self.last_tick)
        try:
            for s in samples:
                self._write_sample(s)
            self._file.flush()
        except _WRITE_ERRORS as exc:  # the batch did not reach the disk: count it lost, not written
            self.ticks, self.frames, self.first_tick, self.last_tick = before
            self._failed(exc, len(samples))

    def _failed(self, exc: BaseException, lost: int) -> None:
        """Stop writing after the first write error; keep what is on disk; say so once."""
        self.lost += lost
        if self.write_error:
            return
        self.write_error = f"{type(exc).__name__}: {exc}"
        sys.stderr.write(f"session: recording stopped, {self.folder / 'log.mcap'}: {self.write_error}\n")
        sys.stderr.flush()
        self.meta["recorder_error"] = self.write_error
        try:
            _write_json_atomically(self.folder / "session.json", self.meta)
        except OSError:
            pass  # the same disk; finalize tries again and reports it

    def fault_counts(self) -> dict[str, int]:
        """Recorder faults by cause: telemetry samples dropped before the recorder, ticks not
        written after a write error, write errors (0 or 1: writing stops at the first)."""
        return {"recorder.dropped": self.dropped, "recorder.lost": self.lost,
                "recorder.write_error": int(bool(self.write_error))}

    def _write_sample(self, s: TelemetrySample) -> None:
        out = s.out
        frame = s.frame
        if frame is not None:
            record = PoseFrame(
                tick=s.tick,
                frame_number=frame.frame_number,
                receive_time=frame.receive_time,
                capture_time=frame.capture_time,
                poses={b: (p[0], p[1], p[2]) for b, p in frame.poses.items()},
            )
            if frame.stamps:  # per-body sender stamps [counter, capture s or null, receive s]
                record["stamps"] = {b: (st[0], st[1], st[2]) for b, st in frame.stamps.items()}
            if frame.capture_on_daemon_clock:
                record["capture_on_daemon_clock"] = True
            self._put(TOPIC_FRAME, s.tick, s.time_s, record)
            self.frames += 1
        robots = {}
        for name, res in out.results.items():
            o = res.output
            robots[name] = RobotTick(u=tuple(o.u), e=tuple(o.e), z_hat=tuple(o.z_hat), meas=tuple(res.measurement),
                                     ref=tuple(o.reference), status=o.status, sat=res.saturated)
        self._put(TOPIC_TICK, s.tick, s.time_s, Tick(
            tick=s.tick,
            t=s.time_s,
            now=s.now,
            lateness=_finite(s.lateness_s),
            compute=_finite(s.compute_s),
            link_up=dict(s.link_up),
            requests=[(r[0], r[1]) for r in s.requests],
            extra_stops=dict(s.extra_stops or {}),
            applied={n: (u[0], u[1]) for n, u in out.applied.items()},
            robots=robots,
        ))
        for e in out.events:
            self._put(TOPIC_EVENT, s.tick, s.time_s, SafetyEvent(
                tick=e.tick, time_s=e.time_s, kind=e.kind, robot=e.robot, reason=e.reason,
            ))
        self._put_view(s)
        self.ticks += 1
        if self.first_tick is None:
            self.first_tick = s.tick
        self.last_tick = s.tick

    def write_truth(self, tick: int, t: float, poses: Mapping[str, Any], disturbances: Mapping[str, Any]) -> None:
        """Simulation ground truth for a tick (not available in the lab); never raises."""
        if self.write_error:
            return
        try:
            self._put(TOPIC_TRUTH, tick, t, SimTruth(
                tick=tick,
                poses={n: (p[0], p[1], p[2]) for n, p in poses.items()},
                disturbances={n: (d[0], d[1]) for n, d in disturbances.items()},
            ))
        except _WRITE_ERRORS as exc:
            self._failed(exc, 0)

    def close(self) -> None:
        """Close the streamed log: writes the MCAP summary and footer (idempotent; never raises —
        a write failure is kept in ``write_error``, and what was flushed before stays readable).
        Cheap: the daemon calls it on its event loop, inside its shutdown budget. The chunked
        rewrite happens in :meth:`finalize`, after the run."""
        if self._closed:
            return
        self._closed = True
        try:
            if not self.write_error:
                self._writer.finish()
        except _WRITE_ERRORS as exc:
            self._failed(exc, 0)
        finally:
            try:
                self._file.close()
            except OSError as exc:
                self._failed(exc, 0)

    def _finalise_chunked(self) -> None:
        """Rewrite the streamed log into a chunked, indexed copy and atomically replace it;
        on any failure keep the streamed log and say so in session.json (``log_layout``)."""
        log = self.folder / "log.mcap"
        tmp = self.folder / "log.mcap.chunking"
        started = time.perf_counter()
        try:
            streamed = log.stat().st_size
            rewrite_chunked(log, tmp, SCHEMAS, CHUNK_BYTES)
            os.replace(tmp, log)
            _fsync_dir(self.folder)
        except (*_WRITE_ERRORS, LabctlError) as exc:
            self.meta["log_layout"] = f"{LAYOUT_STREAMED}; finalising failed: {type(exc).__name__}: {exc}"
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass  # a leftover .chunking file is never read
            return
        self.meta["log_layout"] = LAYOUT_CHUNKED
        self.meta["finalise_s"] = round(time.perf_counter() - started, 4)
        self.meta["log_bytes_streamed"] = streamed

    def finalize(self, *, faults: Mapping[str, int] | None = None, **result: Any) -> None:
        """Close the log and record in session.json how the run ended (exit code, reason, metrics).

        ``faults``: fault counts by cause (flat keys such as ``link.R1.dropped_backpressure``),
        stored with the recorder's own non-zero counts under ``faults``. Safe after any run and
        more than once; never raises: if session.json cannot be written, the error is kept in
        ``finalize_error`` and said on stderr (the log stays readable, the session lists as
        unfinished).
        """
        self.close()
        if not self.write_error and result.get("exit_code") in CHUNK_AFTER_EXIT_CODES and self.meta["log_layout"] == LAYOUT_STREAMED:
            self._finalise_chunked()
        counts = {str(k): int(v) for k, v in (faults or {}).items()}
        counts.update({k: v for k, v in self.fault_counts().items() if v})
        tick_s = self.profile.tick_s
        self.meta.update(
            status=status_of(result.get("exit_code")),
            ticks=self.ticks,
            frames=self.frames,
            first_tick=self.first_tick,
            last_tick=self.last_tick,
            recorded_duration_s=None if self.last_tick is None else (self.last_tick - self.first_tick + 1) * tick_s,
            recorder_drops=self.dropped,
            faults=dict(sorted(counts.items())),
            finalized_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            **result,
        )
        if self.write_error:
            self.meta.update(recorder_error=self.write_error, recorder_lost_ticks=self.lost)
        try:
            _write_json_atomically(self.folder / "session.json", self.meta)
        except (OSError, TypeError, ValueError) as exc:
            self.finalize_error = f"{type(exc).__name__}: {exc}"
            sys.stderr.write(f"session: could not finalise {self.folder / 'session.json'}: {self.finalize_error}\n")
            sys.stderr.flush()

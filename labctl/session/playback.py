"""Play a recorded session back into Rerun: at 1× (real time), faster, or all at once.

Uses the live telemetry's layout and writer (labctl.telemetry.rerun), so a played-back
session looks exactly like the live view. This runs in the CLI process, never in a daemon.
"""

from __future__ import annotations

import time
from pathlib import Path

from labctl.errors import LabctlError
from labctl.session.reader import Session


class PlaybackError(LabctlError, ValueError):
    """A Rerun target for playback is not usable."""


def parse_target(text: str):
    """``spawn[:PORT]`` | ``save:PATH.rrd`` | ``serve[:HOST:PORT]`` | ``connect[:URL]`` → RerunTarget."""
    from pydantic import ValidationError

    from labctl.extras import RERUN, require

    require("--rerun", RERUN)

    from labctl.telemetry.rerun.target import RerunTarget

    mode, _, rest = text.partition(":")
    try:
        if mode == "save":
            return RerunTarget(mode="save", path=Path(rest or "session.rrd"))
        if mode == "spawn":
            return RerunTarget(mode="spawn", port=int(rest)) if rest else RerunTarget(mode="spawn")
        if mode == "serve":
            if rest:
                host, _, port = rest.rpartition(":")
                return RerunTarget(mode="serve", host=_checked_host(text, host or "127.0.0.1"), port=int(port))
            return RerunTarget(mode="serve")
        if mode == "connect":
            return RerunTarget(mode="connect", url=rest) if rest else RerunTarget(mode="connect")
    except PlaybackError:
        raise
    except ValidationError as exc:  # one line, without pydantic's layout and links
        wrong = "; ".join(f"{'.'.join(map(str, e['loc']))} {e.get('input')!r}: {e['msg']}" if e["loc"]
                          else e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise PlaybackError(f"--rerun {text!r}: {wrong}") from None
    except ValueError:  # int() of the port
        raise PlaybackError(f"--rerun {text!r}: the port is not a whole number (1-65535)") from None
    raise PlaybackError(f"--rerun {text!r}: expected spawn[:PORT], save:PATH.rrd, serve[:HOST:PORT] or connect[:URL]")


def _checked_host(text: str, host: str) -> str:
    """A ``serve`` host as Rerun's server takes it: an IPv4 address or a bracketed IPv6 one
    (names such as localhost are not resolved by it)."""
    import ipaddress

    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        raise PlaybackError(f"--rerun {text!r}: host {host!r} is not an IP address (e.g. 127.0.0.1 or [::1])") from None
    if address.version == 6 and bare == host:
        raise PlaybackError(f"--rerun {text!r}: an IPv6 host goes in brackets, e.g. serve:[{host}]:9876")
    return host


def play_to_rerun(session: Session, target_text: str, speed: float, console=None) -> float:
    """Log the session into Rerun; speed 0 = all at once, 1 = real time, 10 = ten times. Returns wall s."""
    import rerun as rr

    from labctl.runtime.safety import SafetyEvent
    from labctl.telemetry.rerun import (
        RerunWriter,
        RunLayout,
        event_tuple,
        make_blueprint,
        make_sinks,
        rows_from_runlog,
        write_in_blocks,
    )

    if speed < 0:
        raise PlaybackError(f"--speed {speed}: expected 0 (all at once) or a positive factor")
    target = parse_target(target_text)
    log = session.to_runlog()
    profile = session.profile
    stream = rr.RecordingStream(application_id="labctl", recording_id=None)
    try:
        sinks, uri, problem = make_sinks(target)
    except LabctlError as exc:
        raise PlaybackError(f"--rerun {target_text}: {exc}") from None
    if sinks:
        try:
            stream.set_sinks(*sinks)
        except RuntimeError as exc:  # the SDK's error for a sink it cannot open (a file it cannot create)
            raise PlaybackError(f"--rerun {target_text}: {exc}") from None
    if console is not None:
        if problem:
            console.print(f"rerun: {problem}; saving {target.path} only", markup=False)
        if uri:
            console.print(f"serving on {uri}")
    layout = RunLayout.from_profile(profile)
    stream.send_blueprint(make_blueprint(layout))
    writer = RerunWriter(stream, layout)
    writer.log_static()
    rows = rows_from_runlog(log, layout, wall_times(session))
    events = sorted(
        (event_tuple(SafetyEvent(e["tick"], e["time_s"], e["kind"], e["robot"], e["reason"])) for e in session.events),
        key=lambda e: e[0],
    )
    t0 = time.monotonic()

    def pace(written: int) -> None:
        if speed > 0:
            wait = written * profile.tick_s / speed - (time.monotonic() - t0)
            if wait > 0:
                time.sleep(wait)

    block_ticks = len(rows) if speed == 0 else max(int(round(0.1 / profile.tick_s)), 1)
    write_in_blocks(writer, rows, events, block_ticks, pace)
    finish(stream)
    return time.monotonic() - t0


def wall_times(session: Session):
    """Wall-clock time of each recorded tick [s since the Unix epoch]: the session's
    ``created_utc`` (1 s resolution, just before the run) plus the daemon clock since the first
    tick; None when the session does not say when it was made."""
    import datetime as dt

    import numpy as np

    created = session.meta.get("created_utc")
    if not isinstance(created, str) or not session.ticks:
        return None
    try:
        base = dt.datetime.fromisoformat(created).timestamp()
    except ValueError:
        return None
    now = np.array([rec["now"] for rec in session.ticks], dtype=float)
    return base + (now - now[0])


FLUSH_TIMEOUT_S = 5.0
DISCONNECT_TIMEOUT_S = 5.0


def finish(stream, flush_timeout_s: float = FLUSH_TIMEOUT_S, disconnect_timeout_s: float = DISCONNECT_TIMEOUT_S) -> bool:
    """Flush and disconnect, each bounded [s] (a viewer that went away must not hang the CLI);
    True when both finished in time."""
    import threading

    try:
        stream.flush(timeout_sec=flush_timeout_s)
        flushed = True
    except Exception:  # the SDK's timeout or a gone viewer: what it did not take is dropped
        flushed = False
    t = threading.Thread(target=stream.disconnect, name="rerun-disconnect", daemon=True)
    t.start()
    t.join(disconnect_timeout_s)
    return flushed and not t.is_alive()

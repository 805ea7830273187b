"""The lab's e-stop key ``labctl/<lab>/estop``: a watcher the daemon polls, and a tool to set it.

Watcher::

    watcher = EstopWatcher(session, lab)      # or labctl.drivers.zenoh_bus.estop_watchers(context)
    for state in watcher.poll():              # every tick; never blocks; [] when nothing came
        daemon.estop(state.reason) if state.active else daemon.clear_estop(state.reason)

``poll`` returns *every* state that arrived since the previous call, in arrival order (bounded),
so an e-stop that is set and cleared between two ticks is still seen. Fail-safe: a sample on the
key that does not decode is reported as an *active* e-stop whose reason names the cause.

Setting it from a shell (on a lab with access control, only the supervisor's and the operators'
credentials may; docs/zenoh-access-control.md)::

    python -m labctl.drivers.zenoh_bus.estop --connect tcp/127.0.0.1:7460 on --reason "hand in arena"
    python -m labctl.drivers.zenoh_bus.estop --mode client --connect tcp/127.0.0.1:7460 --no-scouting \
        --user operator --password-env LABCTL_OPERATOR_PW off
"""

from __future__ import annotations

import argparse
import collections
import getpass
import logging
import socket
import sys
import threading
import time

import zenoh

from . import codec

log = logging.getLogger(__name__)


class EstopWatcher:
    """Subscribes to ``labctl/<lab>/estop``; ``poll()`` hands the states over without blocking."""

    MAX_PENDING = 64

    def __init__(self, session: zenoh.Session, lab: str) -> None:
        self.lab = lab
        self.key = codec.estop_key(lab)
        self._pending: collections.deque[codec.EstopState] = collections.deque(maxlen=self.MAX_PENDING)
        self._lock = threading.Lock()
        self.state: codec.EstopState | None = None
        self.received = 0
        self.malformed = 0
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            state = codec.decode_estop(sample.payload.to_bytes())
        except codec.PayloadError as exc:
            self.malformed += 1
            if self.malformed == 1:
                log.warning("malformed e-stop sample on %s (%s): treated as an active e-stop", self.key, exc.cause)
            state = codec.EstopState(True, f"malformed e-stop message on {self.key} ({exc.cause})", "")
        with self._lock:
            self._pending.append(state)
            self.state = state
            self.received += 1

    @property
    def active(self) -> bool:
        """The newest state received (False before any)."""
        state = self.state
        return state is not None and state.active

    def poll(self) -> list[codec.EstopState]:
        """States received since the previous call, oldest first ([] at once when none)."""
        if not self._pending:
            return []
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
        return out

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass


def publish_estop(session: zenoh.Session, lab: str, active: bool, reason: str = "", by: str = "") -> None:
    """Put one e-stop sample (reliable, highest priority)."""
    session.put(
        codec.estop_key(lab),
        codec.encode_estop(active, reason, by),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


def main(argv: list[str] | None = None) -> int:
    from .session import add_auth_arguments, auth_overlay, open_session

    parser = argparse.ArgumentParser(
        prog="python -m labctl.drivers.zenoh_bus.estop", description=__doc__.split("\n")[0]
    )
    parser.add_argument("state", choices=["on", "off"])
    parser.add_argument("--lab", default="lab")
    add_auth_arguments(parser)
    parser.add_argument("--reason", default="")
    parser.add_argument("--by", default=f"{getpass.getuser()}@{socket.gethostname()}")
    parser.add_argument("--mode", choices=["peer", "client"], default="peer")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--no-scouting", action="store_true", help="multicast and gossip scouting off")
    args = parser.parse_args(argv)
    session = open_session(args.mode, [], args.connect, not args.no_scouting, not args.no_scouting, auth_overlay(args))
    try:
        time.sleep(0.3)  # let the session reach its peers before the one sample goes out
        publish_estop(session, args.lab, args.state == "on", args.reason, args.by)
        time.sleep(0.1)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

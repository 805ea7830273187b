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
    python -m labctl.drivers.zenoh_bus.estop --mode client --connect tcp/127.0.0.1:7460 \
        --user operator --password-env LABCTL_OPERATOR_PW off

The tool exits 0 only when a subscriber of the key (the daemon, a supervisor or an agent) was known
to its session when the sample went out, 1 ("no daemon reached") when none became known within
``--wait`` seconds, 2 on bad arguments or setup. Zenoh has no end-to-end acknowledgement of a put:
a subscriber known through a router is the strongest promise available without a daemon change.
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


WAIT_S = 3.0
"""Default deadline [s] for a subscriber of the e-stop key to become known (``--wait``)."""
EXIT_DELIVERED, EXIT_NOT_REACHED, EXIT_USAGE = 0, 1, 2

EPILOG = f"""exit status:
  {EXIT_DELIVERED}  the sample went out to at least one subscriber of labctl/<lab>/estop (a daemon,
     supervisor or agent of that lab) known to this session
  {EXIT_NOT_REACHED}  no daemon reached: no subscriber of the key became known within --wait seconds
     (wrong endpoint or lab, nothing running, access control refusing); the e-stop is NOT known to be set
  {EXIT_USAGE}  bad arguments or setup: no --connect without --scouting, a malformed endpoint, a missing
     password
The tool listens nowhere. Scouting is off unless --scouting (multicast on every interface: warned)."""


def deliver_estop(session: zenoh.Session, lab: str, active: bool, reason: str, by: str, wait_s: float,
                  clock=time.monotonic, sleep=time.sleep) -> bool:
    """Put one e-stop sample (as :func:`publish_estop`) once a remote subscriber of the key is
    known, waiting at most ``wait_s`` [s]. True when one was; False when none became known (the
    sample is still put at the deadline, in case one arrived meanwhile: nothing is retained)."""
    publisher = session.declare_publisher(
        codec.estop_key(lab), congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME, express=True, allowed_destination=zenoh.Locality.REMOTE,
    )
    try:
        deadline = clock() + wait_s
        matched = publisher.matching_status.matching
        while not matched and clock() < deadline:
            sleep(0.01)
            matched = publisher.matching_status.matching
        publisher.put(codec.encode_estop(active, reason, by))
        sleep(0.1)  # let the reliable sample leave before the session closes
        return matched
    finally:
        publisher.undeclare()


def main(argv: list[str] | None = None) -> int:
    from labctl.errors import LabctlError
    from labctl.security import command_line_problems

    from .session import add_auth_arguments, auth_overlay, open_session

    parser = argparse.ArgumentParser(
        prog="python -m labctl.drivers.zenoh_bus.estop", description=__doc__.split("\n")[0],
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("state", choices=["on", "off"])
    parser.add_argument("--lab", default="lab")
    add_auth_arguments(parser)
    parser.add_argument("--reason", default="")
    parser.add_argument("--by", default=f"{getpass.getuser()}@{socket.gethostname()}")
    parser.add_argument("--mode", choices=["peer", "client"], default="peer")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of the daemon or router (repeatable)")
    parser.add_argument("--wait", type=float, default=WAIT_S, metavar="S",
                        help=f"longest wait for a subscriber of the e-stop key [s] (default {WAIT_S:g})")
    parser.add_argument("--scouting", action="store_true",
                        help="multicast and gossip scouting on (multicast listens on every interface, unauthenticated: warned)")
    parser.add_argument("--no-scouting", action="store_true", help="scouting off (the default; kept for old scripts)")
    args = parser.parse_args(argv)
    if args.scouting and args.no_scouting:
        parser.error("--scouting and --no-scouting contradict each other")
    if not args.connect and not args.scouting:
        parser.error("give --connect <endpoint of the daemon or router> (scouting is off; --scouting to find peers by multicast)")
    for problem in command_line_problems((), args.scouting):
        print(f"warning: {problem}", file=sys.stderr)
    try:
        session = open_session(args.mode, [], args.connect, args.scouting, args.scouting, auth_overlay(args))
    except LabctlError as exc:
        print(f"estop: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        reached = deliver_estop(session, args.lab, args.state == "on", args.reason, args.by, args.wait)
    finally:
        session.close()
    if not reached:
        via = ", ".join(args.connect) or "multicast scouting"
        print(f"estop: no daemon reached: no subscriber of {codec.estop_key(args.lab)} became known within "
              f"{args.wait:g} s via {via} ({args.mode}); the e-stop is NOT known to be set — check the endpoint, "
              "--lab and that the daemon runs, or stop the robots another way", file=sys.stderr)
        return EXIT_NOT_REACHED
    print(f"e-stop {args.state}: sent to a subscriber of {codec.estop_key(args.lab)} (a daemon, supervisor or agent)")
    return EXIT_DELIVERED


if __name__ == "__main__":
    sys.exit(main())

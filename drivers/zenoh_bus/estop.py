"""The lab's e-stop key ``labctl/<lab>/estop``: a watcher the daemon polls, and a tool to set it.

Watcher::

    watcher = EstopWatcher(session, lab)      # or labctl.drivers.zenoh_bus.estop_watchers(context)
    for state in watcher.poll():              # every tick; never blocks; [] when nothing came
        daemon.estop(state.reason) if state.active else daemon.clear_estop(state.reason)

``poll`` returns *every* state that arrived since the previous call, in arrival order (bounded),
so an e-stop that is set and cleared between two ticks is still seen. Fail-safe: a sample on the
key that does not decode is reported as an *active* e-stop whose reason names the cause.

Acknowledgement: each watcher also declares a queryable on ``labctl/<lab>/estop/state/<zid>``
(its session's Zenoh id) that answers its :class:`codec.EstopLatch`: the newest state its daemon
took (the tick latches it in the safety supervisor in the same call), when (Unix time), who
answers (``host:pid`` unless named), and the nonce of the e-stop-key sample it came from. A state
received but not yet polled is not answered: a daemon whose tick is stuck never acknowledges.
The daemon tells its watchers (:meth:`EstopWatcher.took_other`) when its tick latches or clears
the e-stop for another source (a signal, the keyboard, a caller): the answer then carries no nonce.

Setting it from a shell (on a lab with access control, only the supervisor's and the operators'
credentials may; docs/zenoh-access-control.md)::

    python -m labctl.drivers.zenoh_bus.estop --connect tcp/127.0.0.1:7460 on --reason "hand in arena"
    python -m labctl.drivers.zenoh_bus.estop --mode client --connect tcp/127.0.0.1:7460 \
        --user operator --password-env LABCTL_OPERATOR_PW off

The tool puts the sample, with a random nonce, once a subscriber of the key is known (Zenoh's
matching status, the early "nobody is listening" check), then queries
``labctl/<lab>/estop/state/*`` until every watcher that answers shows the requested state taken
from *this* sample (its nonce echoed) as its daemon's newest e-stop state. Exit 0 only then,
naming who acknowledged; 1 when no daemon was reached (unreachable endpoint, no subscriber known)
or the answers did not all show it within ``--wait`` seconds (each phase: open, subscriber, answers),
naming what they showed; 2 on bad arguments or setup. A subscriber that is no watcher (a recorder on ``labctl/**``) acknowledges nothing;
with access control only the supervisor and agents may answer on the state key.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import getpass
import logging
import math
import os
import secrets
import socket
import sys
import threading
import time
from typing import NamedTuple

import zenoh

from . import codec

log = logging.getLogger(__name__)


class EstopWatcher:
    """Subscribes to ``labctl/<lab>/estop``; ``poll()`` hands the states over without blocking.

    Answers queries on :attr:`state_key` with :attr:`latched` (``name``: who it says it is,
    default ``host:pid``; ``wall_clock``: Unix time [s] of a poll that took a state)."""

    MAX_PENDING = 64

    def __init__(self, session: zenoh.Session, lab: str, name: str | None = None, wall_clock=time.time) -> None:
        self.lab = lab
        self.key = codec.estop_key(lab)
        self.state_key = codec.estop_state_key(lab, str(session.info.zid()))
        self._pending: collections.deque[codec.EstopState] = collections.deque(maxlen=self.MAX_PENDING)
        self._lock = threading.Lock()
        self._wall_clock = wall_clock
        self.state: codec.EstopState | None = None
        self.latched = codec.EstopLatch(False, "", "", None, name or f"{socket.gethostname()}:{os.getpid()}")
        self.received = 0
        self.malformed = 0
        self.answered = 0
        self.reply_failed = 0
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)
        self._queryable = session.declare_queryable(self.state_key, self._on_query)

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
        """States received since the previous call, oldest first ([] at once when none); the
        newest becomes :attr:`latched`, stamped with the wall clock."""
        if not self._pending:
            return []
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
        newest = out[-1]
        self.latched = codec.EstopLatch(newest.active, newest.reason, newest.by, self._wall_clock(), self.latched.who,
                                        newest.nonce)
        return out

    def took_other(self, active: bool, reason: str) -> None:
        """The daemon's tick latched (``active``) or cleared the e-stop for another source (a
        signal, the keyboard, a caller): answered from now on, without a nonce."""
        self.latched = codec.EstopLatch(active, reason, "daemon", self._wall_clock(), self.latched.who)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.state_key, codec.encode_estop_latch(self.latched))
        except zenoh.ZError as exc:
            self.reply_failed += 1
            if self.reply_failed == 1:
                log.warning("e-stop state reply on %s failed: %s", self.state_key, exc)
            return
        self.answered += 1

    def close(self) -> None:
        for declared in (self._queryable, self._subscriber):
            try:
                declared.undeclare()
            except zenoh.ZError:
                pass


def publish_estop(session: zenoh.Session, lab: str, active: bool, reason: str = "", by: str = "", nonce: str = "") -> None:
    """Put one e-stop sample (reliable, highest priority)."""
    session.put(
        codec.estop_key(lab),
        codec.encode_estop(active, reason, by, nonce),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


WAIT_S = 3.0
"""Default deadline [s] of each phase (``--wait``): a subscriber of the e-stop key becoming known,
then every answering watcher showing the requested state."""
QUERY_S = 1.0
"""Longest wait for one round of replies on the state key [s] (never more than what is left of
``--wait``, never less than a quarter of this; a round normally ends as soon as
every watcher replied; the last one may end up to this much after ``--wait``)."""
MAX_WAIT_S = 3600.0
"""Longest ``--wait`` accepted [s]."""
MAX_REPLIES = 256
"""Replies read per round [-]; more are left unread (a lab has one watcher per daemon session)."""
EXIT_DELIVERED, EXIT_NOT_REACHED, EXIT_USAGE = 0, 1, 2

EPILOG = f"""exit status:
  {EXIT_DELIVERED}  acknowledged: every e-stop watcher that answered on labctl/<lab>/estop/state/* (a
     daemon or agent of that lab; at least one) shows the requested state taken by its daemon's tick
     from this put (its random nonce echoed), still that daemon's newest e-stop state when it answered
     (a signal, the keyboard or another setter since would have replaced it)
  {EXIT_NOT_REACHED}  no daemon reached: the endpoint could not be reached, or no subscriber of the key
     became known, within --wait seconds (wrong endpoint or lab, nothing running or hung, access
     control refusing); or not acknowledged: no watcher answered, or one shows another state or not
     this put, within --wait seconds after the put (the answers are printed); the e-stop is NOT known
     to be set
  {EXIT_USAGE}  bad arguments or setup: no --connect without --scouting, a malformed endpoint or lab
     name, --wait not in (0, {MAX_WAIT_S:g}] s, a missing password
The tool listens nowhere. Scouting is off unless --scouting (multicast on every interface: warned)."""


def deliver_estop(session: zenoh.Session, lab: str, active: bool, reason: str, by: str, wait_s: float,
                  clock=time.monotonic, sleep=time.sleep, nonce: str = "") -> bool:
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
        publisher.put(codec.encode_estop(active, reason, by, nonce))
        sleep(0.1)  # let the reliable sample leave before the session closes
        return matched
    finally:
        publisher.undeclare()


class Answer(NamedTuple):
    """One reply on the state key: its key, and the latch or why it did not decode."""

    key: str
    latch: codec.EstopLatch | None
    problem: str = ""


def acknowledged(answers: list[Answer], active: bool, nonce: str) -> bool:
    """True when there are answers and every one shows ``active`` taken by its daemon from the
    sample of ``nonce`` (non-empty) (pure)."""
    return bool(nonce) and bool(answers) and all(
        a.latch is not None and a.latch.t is not None and a.latch.active == active and a.latch.nonce == nonce
        for a in answers)


def query_latches(session: zenoh.Session, lab: str, timeout_s: float) -> list[Answer]:
    """One round of replies of every watcher of the lab, waiting at most ``timeout_s`` [s]."""
    out: list[Answer] = []
    replies = session.get(codec.estop_state_selector(lab), target=zenoh.QueryTarget.ALL, timeout=timeout_s)
    for reply in replies:
        if len(out) >= MAX_REPLIES:
            break
        if reply.ok is None:  # the round's timeout, or an error from something that is no watcher
            continue
        key = str(reply.ok.key_expr)
        try:
            out.append(Answer(key, codec.decode_estop_latch(reply.ok.payload.to_bytes())))
        except codec.PayloadError as exc:
            out.append(Answer(key, None, f"malformed reply ({exc.cause})"))
    return out


def await_acknowledgement(session: zenoh.Session, lab: str, active: bool, wait_s: float, nonce: str,
                          clock=time.monotonic, sleep=time.sleep) -> tuple[bool, list[Answer]]:
    """Query the watchers until every answer shows ``active`` from the sample of ``nonce`` or
    ``wait_s`` [s] passed (at least one round). Returns whether they did, and the answers of the
    last round that had any."""
    deadline = clock() + wait_s
    seen: list[Answer] = []
    while True:
        answers = query_latches(session, lab, min(QUERY_S, max(deadline - clock(), QUERY_S / 4)))
        seen = answers or seen
        if acknowledged(answers, active, nonce):
            return True, answers
        if clock() >= deadline:
            return False, seen
        sleep(0.05)


def _shown(text: str) -> str:
    """``text`` as is when printable, else its repr (a remote's text never reaches the terminal raw)."""
    return text if text.isprintable() else repr(text)


def describe(answer: Answer, nonce: str = "") -> str:
    """``host:12 (labctl/lab/estop/state/<zid>): active since 2026-…Z, reason 'x', by 'op'``
    (``, not from this put`` when its nonce is not ``nonce``, given)."""
    latch, key = answer.latch, _shown(answer.key)
    if latch is None:
        return f"{key}: {answer.problem}"
    who = _shown(latch.who)
    if latch.t is None:
        return f"{who} ({key}): its daemon has taken no e-stop state yet (not ticking: in pre-flight, or stuck)"
    when = datetime.datetime.fromtimestamp(latch.t, datetime.UTC).isoformat(timespec="milliseconds")
    return (f"{who} ({key}): {'active' if latch.active else 'clear'} since {when}, "
            f"reason {latch.reason!r}, by {latch.by!r}" + (", not from this put" if nonce and latch.nonce != nonce else ""))


def _wait_s(text: str) -> float:
    """``--wait``: a finite number of seconds in (0, MAX_WAIT_S]."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= MAX_WAIT_S:  # also refuses nan
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds in (0, {MAX_WAIT_S:g}]")
    return value


def main(argv: list[str] | None = None) -> int:
    from labctl.errors import LabctlError
    from labctl.security import command_line_problems

    from .options import _check_chunk
    from .session import CLOSE_TIMEOUT_S, _close_quietly, _config, add_auth_arguments, auth_overlay, open_session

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
    parser.add_argument("--wait", type=_wait_s, default=WAIT_S, metavar="S",
                        help=f"longest wait for a subscriber of the e-stop key, then for the acknowledgement [s] (default {WAIT_S:g} each)")
    parser.add_argument("--scouting", action="store_true",
                        help="multicast and gossip scouting on (multicast listens on every interface, unauthenticated: warned)")
    parser.add_argument("--no-scouting", action="store_true", help="scouting off (the default; kept for old scripts)")
    args = parser.parse_args(argv)
    if args.scouting and args.no_scouting:
        parser.error("--scouting and --no-scouting contradict each other")
    if not args.connect and not args.scouting:
        parser.error("give --connect <endpoint of the daemon or router> (scouting is off; --scouting to find peers by multicast)")
    try:
        _check_chunk(args.lab, "--lab")
    except ValueError as exc:
        parser.error(str(exc))
    for problem in command_line_problems((), args.scouting):
        print(f"warning: {problem}", file=sys.stderr)
    via = ", ".join(args.connect) or "multicast scouting"
    unset = (f"the e-stop is NOT known to be {'set' if args.state == 'on' else 'cleared'} — check the endpoint, "
             "--lab and that the daemon runs, or stop the robots another way")
    try:
        _config(args.mode, [], args.connect, args.scouting, args.scouting)  # a malformed endpoint: usage
        overlay = {**auth_overlay(args), "transport/unicast/open_timeout": max(1, round(args.wait * 1000))}
    except LabctlError as exc:
        print(f"estop: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = open_session(args.mode, [], args.connect, args.scouting, args.scouting, overlay)
    except LabctlError as exc:
        print(f"estop: no daemon reached: {exc}; {unset}", file=sys.stderr)
        return EXIT_NOT_REACHED
    active, nonce = args.state == "on", secrets.token_hex(8)
    try:
        reached = deliver_estop(session, args.lab, active, args.reason, args.by, args.wait, nonce=nonce)
        acked, answers = await_acknowledgement(session, args.lab, active, args.wait, nonce) if reached else (False, [])
    finally:
        closer = threading.Thread(target=_close_quietly, args=(session,), daemon=True)
        closer.start()
        closer.join(CLOSE_TIMEOUT_S)  # Zenoh waits ~10 s for a peer that stopped reading (a hung daemon)
    if not reached:
        print(f"estop: no daemon reached: no subscriber of {codec.estop_key(args.lab)} became known within "
              f"{args.wait:g} s via {via} ({args.mode}); {unset}", file=sys.stderr)
        return EXIT_NOT_REACHED
    if not acked:
        saw = ("; ".join(describe(a, nonce) for a in answers)
               or f"no e-stop watcher answered on {codec.estop_state_selector(args.lab)}")
        print(f"estop: not acknowledged within {args.wait:g} s: {saw}; the e-stop is NOT known to be "
              f"{'set' if active else 'cleared'} — stop the robots another way", file=sys.stderr)
        return EXIT_NOT_REACHED
    print(f"e-stop {args.state}: acknowledged by {len(answers)} watcher(s): " + "; ".join(describe(a) for a in answers))
    return EXIT_DELIVERED


if __name__ == "__main__":
    sys.exit(main())

"""Opening Zenoh sessions from profile options, and the run's pool of shared sessions.

Zenoh errors are translated here into :class:`DriverError` messages that name the endpoint.
Every driver of one run asks the pool in ``DriverContext.shared["zenoh_sessions"]`` for its
session: drivers with equal session settings share one Zenoh session, which closes when the
last of them releases it. Each pooled session also carries the lab's :class:`EstopWatcher`,
declared as soon as the session opens so no e-stop sample is missed.

Blocking Zenoh calls made while a run opens or closes (``zenoh.open``, ``Session.close``, a
reliable final put) run through :func:`bounded_call`: a daemon thread the event loop awaits for
at most a deadline, then abandons. ``Session.close`` waits up to 10 s for a peer that stopped
reading ("close operation timed out"); an abandoned call finishes (or not) in its thread and
never delays the loop, the run's shutdown or the process's exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar

import zenoh

from labctl.runtime.ports import DriverError

from .estop import EstopWatcher
from .options import SESSION_POOL_KEY, ZenohSessionOptions
from .tls import tls_overlay

_RUST_LOCATION = re.compile(r" at /\S+?\.rs:\d+\.?")

log = logging.getLogger(__name__)

OPEN_TIMEOUT_S = 20.0
"""Longest wait for ``zenoh.open`` [s] (a client retries an absent router; Zenoh bounds it too)."""
CLOSE_TIMEOUT_S = 0.3
"""Longest wait for ``Session.close`` [s]; a healthy one takes ~1 ms on loopback."""

T = TypeVar("T")


class CallTimedOut(DriverError):
    """A blocking Zenoh call did not return within its deadline (its thread was abandoned)."""


async def bounded_call(
    fn: Callable[[], T], timeout_s: float, what: str, on_late: Callable[[T], None] | None = None
) -> T:
    """``fn()`` in a daemon thread; its result or exception, or :class:`CallTimedOut` after
    ``timeout_s`` [s]. An abandoned call runs on in its thread; ``on_late(result)`` is then
    called there if it returns (e.g. to close a session that opened too late)."""
    loop = asyncio.get_running_loop()
    future: asyncio.Future = loop.create_future()
    abandoned = threading.Event()

    def late(value) -> None:
        if on_late is not None:
            with contextlib.suppress(Exception):  # nothing is left to report it to
                on_late(value)

    def settle(error: BaseException | None, value) -> None:
        if abandoned.is_set():  # timed out while this was on its way to the loop
            if error is None:
                threading.Thread(target=late, args=(value,), daemon=True).start()
            return
        if error is None:
            future.set_result(value)
        else:
            future.set_exception(error)

    def work() -> None:
        error: BaseException | None = None
        value = None
        try:
            value = fn()
        except Exception as exc:  # forwarded to the awaiting task, which translates it
            error = exc
        if abandoned.is_set():
            if error is None:
                late(value)
            return
        try:
            loop.call_soon_threadsafe(settle, error, value)
        except RuntimeError:  # the loop closed meanwhile: nobody waits for the result
            if error is None:
                late(value)

    threading.Thread(target=work, name=f"zenoh {what}", daemon=True).start()
    try:
        return await asyncio.wait_for(asyncio.shield(future), timeout_s)
    except asyncio.TimeoutError:
        abandoned.set()
        raise CallTimedOut(f"zenoh {what} did not return within {timeout_s:g} s (left to finish in a thread)") from None
    except asyncio.CancelledError:
        abandoned.set()
        raise


def _clean(exc: BaseException) -> str:
    """A Zenoh error message without the Rust source locations."""
    return _RUST_LOCATION.sub("", str(exc)).strip()


def _config(
    mode: str,
    listen: tuple[str, ...] | list[str],
    connect: tuple[str, ...] | list[str],
    multicast: bool,
    gossip: bool,
) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    for section, endpoints in (("listen", listen), ("connect", connect)):  # always set: [] means none
        for endpoint in endpoints:
            try:
                zenoh.Config().insert_json5(f"{section}/endpoints", json.dumps([endpoint]))
            except zenoh.ZError as exc:
                raise DriverError(f"zenoh {section} endpoint {endpoint!r} is malformed: {_clean(exc)}") from None
        config.insert_json5(f"{section}/endpoints", json.dumps(list(endpoints)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    config.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    return config


def open_session(
    mode: str = "peer",
    listen: tuple[str, ...] | list[str] = (),
    connect: tuple[str, ...] | list[str] = (),
    multicast: bool = False,
    gossip: bool = False,
    overlay: dict[str, Any] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session (blocking: a peer's unreachable ``connect`` costs ~0.5 s).

    It listens exactly on ``listen`` (none: nowhere; Zenoh's own default would be every
    interface, ``tcp/[::]:0`` for a peer, ``tcp/[::]:7447`` for a router); scouting is off
    unless asked for (multicast scouting answers, and links to, anyone on the network).
    ``overlay``: config path → value inserted last (authentication, access control — kept out
    of profiles and recordings because it holds credentials). DriverError names the endpoint
    that is malformed, cannot be bound or cannot be reached.
    """
    config = _config(mode, listen, connect, multicast, gossip)
    for path, value in (overlay or {}).items():
        config.insert_json5(path, json.dumps(value))
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        message = _clean(exc)
        culprit = _culprit(message, listen, connect)
        if culprit is None and len(listen) > 0:
            culprit = _failing_listen(mode, listen)
        if culprit is not None:
            section, endpoint = culprit
            verb = "cannot be bound" if section == "listen" else "cannot be reached"
            raise DriverError(f"zenoh {section} endpoint {endpoint!r} {verb}: {message}") from None
        raise DriverError(
            f"zenoh session ({mode}, listen {list(listen)}, connect {list(connect)}) could not open: {message}"
        ) from None


def open_session_from(options: ZenohSessionOptions, overlay: dict[str, Any] | None = None) -> zenoh.Session:
    """A driver session: as ``open_session``, with timestamping on, so every sample that arrives
    without a timestamp is stamped (in Zenoh, on arrival) for :func:`arrival_time`."""
    tls = tls_overlay(options.tls, options.listen, options.connect)  # {} without TLS
    return open_session(
        options.mode, options.listen, options.connect, options.multicast_scouting, options.gossip_scouting,
        {"timestamping/enabled": True, **tls, **(overlay or {})},
    )


def arrival_time(sample: zenoh.Sample, now: float, wall_now: float, after: float) -> float:
    """When ``sample`` arrived [s, on the axis of ``now``], from its Zenoh timestamp (Unix time;
    ``wall_now`` = ``time.time()`` read with ``now``), clamped into ``[after, now]`` — the span
    in which it is known to have arrived (``after``: when the ring was last emptied). A sample
    stamped by a remote clock, or not at all, is kept inside that span; never later than seen."""
    stamp = sample.timestamp
    if stamp is None:
        return after
    t = now - (wall_now - stamp.get_time_as_ntp64().as_secs_f64())
    return after if t < after else now if t > now else t


def _culprit(message: str, listen, connect) -> tuple[str, str] | None:
    for section, endpoints in (("listen", listen), ("connect", connect)):
        for endpoint in endpoints:
            if endpoint in message:
                return section, endpoint
    return None


def _failing_listen(mode: str, listen) -> tuple[str, str] | None:
    """When Zenoh's message names no endpoint: try each listen endpoint alone (error path only)."""
    for endpoint in listen:
        try:
            zenoh.open(_config(mode, [endpoint], [], False, False)).close()
        except zenoh.ZError:
            return "listen", endpoint
    return None


@dataclass
class _Entry:
    session: zenoh.Session
    users: int = 0
    estops: dict[str, EstopWatcher] = field(default_factory=dict)
    stuck: bool = False


class SessionPool:
    """The run's Zenoh sessions, keyed by their settings, reference-counted.

    ``acquire``/``release`` run on the daemon's event loop (never inside the tick); the
    blocking ``zenoh.open``/``close`` run in :func:`bounded_call` threads (``OPEN_TIMEOUT_S``,
    ``CLOSE_TIMEOUT_S``). A session one of whose bounded calls was abandoned is *stuck*
    (:meth:`is_stuck`): its users skip further blocking calls on it, and its close is started
    and not awaited. ``faults`` counts abandoned calls by cause.
    """

    def __init__(self) -> None:
        self._entries: dict[tuple, _Entry] = {}
        self._lock = asyncio.Lock()
        self.overlay: dict[str, Any] = {}
        """Config inserted into every session this pool opens (authentication, access control)."""
        self.faults: dict[str, int] = {}

    def count(self, cause: str) -> None:
        self.faults[cause] = self.faults.get(cause, 0) + 1

    def is_stuck(self, session: zenoh.Session | None) -> bool:
        return any(e.stuck for e in self._entries.values() if e.session is session)

    def mark_stuck(self, session: zenoh.Session | None) -> None:
        for entry in self._entries.values():
            if entry.session is session:
                entry.stuck = True

    async def acquire(self, options: ZenohSessionOptions) -> zenoh.Session:
        key = options.session_key()
        async with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                overlay = self.overlay
                try:
                    session = await bounded_call(
                        lambda: open_session_from(options, overlay), OPEN_TIMEOUT_S, "open", _close_quietly
                    )
                except CallTimedOut as exc:
                    self.count("session_open_timed_out")
                    raise DriverError(f"{exc} ({options.mode}, listen {list(options.listen)}, connect {list(options.connect)})") from None
                entry = self._entries[key] = _Entry(session)
            if options.lab not in entry.estops:
                entry.estops[options.lab] = EstopWatcher(entry.session, options.lab)
            entry.users += 1
            return entry.session

    async def release(self, options: ZenohSessionOptions) -> None:
        key = options.session_key()
        async with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return
            entry.users -= 1
            if entry.users > 0:
                return
            del self._entries[key]
            if entry.stuck:  # its peers stopped reading: start the close, do not wait for it
                self.count("session_close_abandoned")
                threading.Thread(target=_close_entry_quietly, args=(entry,), name="zenoh close", daemon=True).start()
                return
            try:
                await bounded_call(lambda: _close_entry(entry), CLOSE_TIMEOUT_S, "session close")
            except CallTimedOut as exc:
                self.count("session_close_abandoned")
                log.warning("%s", exc)
            except zenoh.ZError as exc:
                self.count("session_close_error")
                log.warning("zenoh session close failed: %s", _clean(exc))

    def estop_watchers(self) -> list[EstopWatcher]:
        """Every e-stop watcher of the open sessions (one per session and lab)."""
        return [w for entry in self._entries.values() for w in entry.estops.values()]

    def open_sessions(self) -> int:
        return len(self._entries)


def _close_entry(entry: _Entry) -> None:
    for watcher in entry.estops.values():
        watcher.close()
    entry.session.close()


def _close_entry_quietly(entry: _Entry) -> None:
    try:
        _close_entry(entry)
    except zenoh.ZError as exc:
        log.debug("zenoh: abandoned session close failed: %s", _clean(exc))


def _close_quietly(session: zenoh.Session) -> None:
    try:
        session.close()
    except zenoh.ZError as exc:
        log.debug("zenoh: late session close failed: %s", _clean(exc))


def pool_of(shared: dict[str, Any]) -> SessionPool:
    pool = shared.get(SESSION_POOL_KEY)
    if pool is None:
        pool = shared[SESSION_POOL_KEY] = SessionPool()
    return pool


def add_auth_arguments(parser) -> None:
    """``--user NAME --password-env VAR``: authenticate to a lab with access control."""
    parser.add_argument("--user", default=None, help="Zenoh username (labs with access control)")
    parser.add_argument("--password-env", default="LABCTL_ZENOH_PASSWORD", help="environment variable holding the password")


def auth_overlay(args) -> dict[str, Any]:
    """The usrpwd overlay for a command-line tool's session (empty without --user)."""
    import os

    user = getattr(args, "user", None)
    if not user:
        return {}
    password = os.environ.get(args.password_env)
    if not password:
        raise DriverError(f"--user {user!r}: environment variable {args.password_env} holds no password")
    return {"transport/auth": {"usrpwd": {"user": user, "password": password}}}

"""Opening Zenoh sessions from profile options, and the run's pool of shared sessions.

Zenoh errors are translated here into :class:`DriverError` messages that name the endpoint.
Every driver of one run asks the pool in ``DriverContext.shared["zenoh_sessions"]`` for its
session: drivers with equal session settings share one Zenoh session, which closes when the
last of them releases it. Each pooled session also carries the lab's :class:`EstopWatcher`,
declared as soon as the session opens so no e-stop sample is missed.
"""

from __future__ import annotations

import asyncio
import json
import re
from dataclasses import dataclass, field
from typing import Any

import zenoh

from labctl.runtime.ports import DriverError

from .estop import EstopWatcher
from .options import SESSION_POOL_KEY, ZenohSessionOptions

_RUST_LOCATION = re.compile(r" at /\S+?\.rs:\d+\.?")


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
    for section, endpoints in (("listen", listen), ("connect", connect)):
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
    multicast: bool = True,
    gossip: bool = True,
    overlay: dict[str, Any] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session (blocking: a peer's unreachable ``connect`` costs ~0.5 s).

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
    return open_session(
        options.mode, options.listen, options.connect, options.multicast_scouting, options.gossip_scouting, overlay
    )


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


class SessionPool:
    """The run's Zenoh sessions, keyed by their settings, reference-counted.

    ``acquire``/``release`` run on the daemon's event loop (never inside the tick); the
    blocking ``zenoh.open``/``close`` run in a worker thread.
    """

    def __init__(self) -> None:
        self._entries: dict[tuple, _Entry] = {}
        self._lock = asyncio.Lock()
        self.overlay: dict[str, Any] = {}
        """Config inserted into every session this pool opens (authentication, access control)."""

    async def acquire(self, options: ZenohSessionOptions) -> zenoh.Session:
        key = options.session_key()
        async with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                session = await asyncio.to_thread(open_session_from, options, self.overlay)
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
            for watcher in entry.estops.values():
                watcher.close()
            await asyncio.to_thread(entry.session.close)

    def estop_watchers(self) -> list[EstopWatcher]:
        """Every e-stop watcher of the open sessions (one per session and lab)."""
        return [w for entry in self._entries.values() for w in entry.estops.values()]

    def open_sessions(self) -> int:
        return len(self._entries)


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

"""Who can reach a run from the network: the profile's listeners, loopback or not, authenticated or not.

Pure (no sockets, no zenoh): the CLI asks :func:`review` before anything opens, refuses a
profile whose :func:`listener_problems` are not empty (exit 2, no socket was ever bound) unless
the profile says ``insecure: true``, and records :meth:`SecurityReview.record` in the session.

A *listener* is a Zenoh ``listen`` endpoint of a session the process opens, or multicast
scouting (UDP on every interface, and it links to whatever answers). Connect endpoints are
not listeners: connecting out exposes nothing. Loopback means 127.0.0.0/8, ::1, ``localhost``
or a local socket (``unixsock-stream``, ``unixpipe``); everything else — 0.0.0.0, ::, a network
address, a host name, an ``#iface=`` binding, another protocol — reaches beyond this host.

A listener beyond loopback needs authentication of whoever connects: the profile's
``agents.access_control`` (usrpwd; applied by the supervisor and the central daemon, which
enforce it on every session of the run — an agent's own sessions only present credentials), or
:func:`client_authentication` of the session (TLS with client certificates).
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Optional

from pydantic import ValidationError

from labctl.errors import LabctlError

Role = Literal["run", "agent"]
"""``run``: ``labctl run`` (central daemon or supervisor); ``agent``: ``labctl agent``."""

LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe"})
IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
MULTICAST_SCOUTING = "udp/224.0.0.224:7446"
ACCESS_CONTROL = "Zenoh usrpwd (agents.access_control)"
RISK = "anyone who reaches it could command the robots, set or clear the e-stop and spoof poses"


class InsecureSetupError(LabctlError, ValueError):
    """A run would listen beyond loopback without authentication; the message names the
    endpoint, the profile field and the fixes."""


@dataclass(frozen=True)
class Listener:
    """One way in: ``endpoint`` (a Zenoh endpoint), the profile ``fields`` that ask for it, and
    ``beyond`` (None on loopback, else what it reaches, e.g. "every IPv4 interface")."""

    endpoint: str
    fields: tuple[str, ...]
    beyond: Optional[str]
    authentication: Optional[str] = None

    def describe(self) -> str:
        return f"{self.endpoint} ({', '.join(self.fields)})"


def endpoint_scope(endpoint: str) -> Optional[str]:
    """None when a Zenoh endpoint (``proto/address[?metadata][#config]``) is reachable from this
    host only, else a short phrase saying what it reaches."""
    proto, _, rest = endpoint.partition("/")
    address, _, config = rest.partition("#")
    address = address.split("?", 1)[0]
    for item in config.split(";"):
        key, _, value = item.partition("=")
        if key.strip() == "iface" and value.strip() not in ("", "lo"):
            return f"interface {value.strip()}"
    if proto in LOCAL_PROTOCOLS:
        return None
    if proto not in IP_PROTOCOLS:
        return f"protocol {proto!r} (not a loopback-only transport)"
    if address.startswith("["):
        host = address[1 : address.find("]")] if "]" in address else address[1:]
    else:
        host = address.rpartition(":")[0] if ":" in address else address
    return host_scope(host)


def host_scope(host: str) -> Optional[str]:
    """None for a loopback host (127.0.0.0/8, ::1, ``localhost``), else what binding it reaches."""
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return None
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return f"host name {host!r} (resolves to a network address)" if host else "every interface (no host given)"
    if ip.is_loopback or (isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback):
        return None
    if ip.is_unspecified:
        return "every IPv4 interface" if ip.version == 4 else "every interface, IPv4 and IPv6"
    return f"the network address {ip}"


def client_authentication(options: Any, role: Role) -> Optional[str]:
    """How a session's own transport authenticates whoever connects to it, or None.

    Extension point for TLS: return e.g. ``"mutual TLS (client certificates)"`` when the
    session's options verify client certificates (a ``tls/`` listener without them
    authenticates nobody)."""
    from labctl.drivers.zenoh_bus.tls import client_authentication as tls_authentication

    return tls_authentication(getattr(options, "tls", None))


def access_control_authentication(profile, role: Role) -> Optional[str]:
    """usrpwd authentication from the profile's ``agents.access_control``, when it is enabled with
    users and the process enforces it (``labctl run``; an agent only presents credentials)."""
    raw = profile.agents.access_control or {}
    if role != "run" or not raw or raw.get("enabled", True) is False or not raw.get("users"):
        return None
    return ACCESS_CONTROL


def _session_sections(profile, role: Role) -> list[tuple[str, Mapping[str, Any]]]:
    """(profile field, raw Zenoh session settings) of every Zenoh session the process may open."""
    if role == "agent" and profile.agents.drivers is not None:
        drivers, prefix = profile.agents.drivers, "agents.drivers"
    else:
        drivers, prefix = profile.drivers, "drivers"
    sections: list[tuple[str, Mapping[str, Any]]] = []
    named = [("pose_source", drivers.pose_source), ("default_link", drivers.default_link)]
    named += [(f"links[{i}]", link) for i, link in enumerate(drivers.links)]
    for name, section in named:
        if section.driver == "zenoh":
            sections.append((f"{prefix}.{name}", section.model_dump()))
    if role == "agent":
        sections.append(("agents.bus", {"lab": profile.agents.lab, **profile.agents.bus}))
    elif profile.agents.robots:
        sections.append(("agents.supervisor_bus", {"lab": profile.agents.lab, **profile.agents.supervisor_bus}))
    return sections


def _session_options(raw: Mapping[str, Any]):
    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions

    fields = ZenohSessionOptions.model_fields
    try:
        return ZenohSessionOptions.model_validate({k: v for k, v in raw.items() if k in fields})
    except ValidationError:
        return None  # reported, with its field, by the driver's own validation (check_drivers)


def listeners(profile, role: Role = "run") -> list[Listener]:
    """Every listener the process of ``role`` opens for ``profile``, merged by endpoint."""
    found: dict[str, dict[str, Any]] = {}
    base_auth = access_control_authentication(profile, role)
    for where, raw in _session_sections(profile, role):
        options = _session_options(raw)
        if options is None:
            continue
        auth = base_auth or client_authentication(options, role)
        entries = [(f"{where}.listen[{i}]", e, endpoint_scope(e)) for i, e in enumerate(options.listen)]
        if options.multicast_scouting:
            entries.append((f"{where}.multicast_scouting", MULTICAST_SCOUTING, "every interface (UDP multicast scouting)"))
        for field_name, endpoint, beyond in entries:
            entry = found.setdefault(endpoint, {"fields": [], "beyond": beyond, "auth": auth})
            entry["fields"].append(field_name)
            if auth is None:
                entry["auth"] = None  # one unauthenticated session on it is enough
    return [Listener(e, tuple(v["fields"]), v["beyond"], v["auth"]) for e, v in found.items()]


def _fix(listener: Listener, role: Role) -> str:
    if listener.endpoint == MULTICAST_SCOUTING:
        first = "set multicast_scouting: false and give explicit connect/listen endpoints"
    else:
        first = "listen on loopback (e.g. tcp/127.0.0.1:<port>) for a one-host lab"
    auth = ("enable agents.access_control with credentials (docs/zenoh-access-control.md) or TLS with client "
            "certificates" if role == "run" else
            "use mode client with connect endpoints only (an agent presents credentials but checks nobody's), "
            "or TLS with client certificates")
    return (f"fix: {first}; or {auth}; or accept the risk with 'insecure: true' at the profile's top level "
            "(warned at every start, recorded in the session)")


def listener_problems(profile, role: Role = "run") -> list[str]:
    """One message per listener beyond loopback without authentication: the endpoint, the
    profile fields that ask for it, what it reaches and the fixes. Empty when the run is safe
    (``insecure: true`` does not empty it; it lets the run go on, see :func:`review`)."""
    out = []
    for listener in listeners(profile, role):
        if listener.beyond is None or listener.authentication is not None:
            continue
        out.append(
            f"{', '.join(listener.fields)} = {listener.endpoint!r} listens on {listener.beyond} with no authentication: "
            f"{RISK}; {_fix(listener, role)}"
        )
    return out


def rerun_problem(target) -> Optional[str]:
    """The message for a ``--rerun serve`` target beyond loopback (Rerun's gRPC server has no
    authentication), or None."""
    if getattr(target, "mode", None) != "serve":
        return None
    beyond = host_scope(target.host)
    if beyond is None:
        return None
    return (f"--rerun serve:{target.host}:{target.port} listens on {beyond}, and Rerun's gRPC server has no "
            "authentication: anyone who reaches it can read the run's telemetry and write into the stream its viewers show; fix: serve on loopback (the default, "
            f"--rerun serve:127.0.0.1:{target.port}) and view it through an SSH tunnel "
            f"(ssh -L {target.port}:127.0.0.1:{target.port} <this host>), or pass --insecure-rerun to accept the risk")


def overlay_authenticates(overlay: Mapping[str, Any]) -> bool:
    """True when a session-pool overlay makes its sessions authenticate whoever connects
    (a usrpwd dictionary; TLS client certificates once :func:`client_authentication` knows them)."""
    usrpwd = ((overlay.get("transport/auth") or {}).get("usrpwd") or {})
    return bool(usrpwd.get("dictionary_file"))


def unenforced(review: "SecurityReview", shared: Mapping[str, Any]) -> Optional[str]:
    """After access control was installed into the run's Zenoh session pool (``shared``): the
    refusal message when a listener beyond loopback counts on access control that the pool does
    not apply (defence in depth: the profile check alone trusts the installer), else None."""
    from labctl.drivers.zenoh_bus.options import SESSION_POOL_KEY

    relying = [l for l in review.listeners if l.beyond is not None and l.authentication == ACCESS_CONTROL]
    if not relying:
        return None
    overlay = getattr(shared.get(SESSION_POOL_KEY), "overlay", None) or {}
    if overlay_authenticates(overlay):
        return None
    shown = "; ".join(l.describe() for l in relying)
    return (f"refusing to start: {shown} counts on agents.access_control, but this run's Zenoh sessions were given no "
            "credentials dictionary (access control was not installed); fix: listen on loopback, or report this as a bug")


@dataclass
class SecurityReview:
    """What a process of ``role`` exposes: its listeners, the unauthenticated ones beyond
    loopback (``problems``), whether the profile accepts them (``insecure``) and the Rerun server."""

    role: Role
    insecure: bool
    listeners: list[Listener]
    problems: list[str]
    rerun: Optional[str] = None
    rerun_insecure: bool = False

    def refusal(self) -> Optional[str]:
        """The refusal message when the run must not start, else None."""
        if self.problems and not self.insecure:
            head = f"refusing to start: {len(self.problems)} Zenoh listener(s) reachable beyond loopback without authentication:"
            return "\n  ".join([head, *self.problems])
        if self.rerun and not self.rerun_insecure:
            return f"refusing to start: {self.rerun}"
        return None

    def warnings(self) -> list[str]:
        """One line per accepted risk (printed at every start)."""
        out = [f"insecure: true — {p.split('; fix:')[0]}" for p in self.problems] if self.insecure else []
        if self.rerun and self.rerun_insecure:
            out.append(f"--insecure-rerun — {self.rerun.split('; fix:')[0]}")
        return out

    def record(self) -> dict[str, Any]:
        """The session's ``security`` entry (session.json)."""
        rec: dict[str, Any] = {
            "role": self.role,
            "insecure": self.insecure,
            "listeners": [
                {"endpoint": l.endpoint, "fields": list(l.fields), "loopback": l.beyond is None, "authentication": l.authentication}
                for l in self.listeners
            ],
            "unauthenticated_beyond_loopback": [p.split("; fix:")[0] for p in self.problems],
        }
        if self.rerun:
            rec["rerun"] = {"problem": self.rerun.split("; fix:")[0], "insecure_rerun": self.rerun_insecure}
        return rec


def review(profile, role: Role = "run", rerun_target=None, insecure_rerun: bool = False) -> SecurityReview:
    """The security review of one process: listeners, problems, the Rerun target's problem."""
    return SecurityReview(
        role=role, insecure=bool(getattr(profile, "insecure", False)), listeners=listeners(profile, role),
        problems=listener_problems(profile, role), rerun=None if rerun_target is None else rerun_problem(rerun_target),
        rerun_insecure=insecure_rerun,
    )


def command_line_problems(listen: list[str] | tuple[str, ...] = (), multicast: bool = False,
                          authentication: str | None = None) -> list[str]:
    """As :func:`listener_problems`, for a command-line tool's own session: one message per
    ``--listen`` endpoint beyond loopback (and for ``--scouting``: multicast scouting) when the
    session authenticates nobody who connects (``authentication`` None; a tool that only presents
    credentials with ``--user`` checks nobody's)."""
    if authentication is not None:
        return []
    entries = [("--listen", e, endpoint_scope(e)) for e in listen]
    if multicast:
        entries.append(("--scouting", MULTICAST_SCOUTING, "every interface (UDP multicast scouting)"))
    return [f"{flag} {endpoint!r} listens on {beyond} with no authentication: {RISK}"
            for flag, endpoint, beyond in entries if beyond is not None]

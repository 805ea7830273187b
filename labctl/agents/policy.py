"""Least-privilege Zenoh access control for a lab, derived from the profile (pure: no zenoh, no I/O).

One policy serves the central daemon (``labctl run`` of a Zenoh lab) and agents runs (``labctl
run`` as supervisor, ``labctl agent`` per robot). The profile's ``access_control`` section names
the principals and their credentials::

    access_control:
      enabled: true
      lab: lab
      users:                      # supervisor + one agent per robot (keyed by the robot's name)
        supervisor: {username: supervisor, password_env: LABCTL_SUPERVISOR_PW}
        R1: {username: agent-r1, password_env: LABCTL_AGENT_R1_PW}
      devices:                    # robot processes (robot: R), motion-capture bridges (bodies: [...])
        robot-R1: {username: robot-r1, password_env: LABCTL_ROBOT_R1_PW, robot: R1}
        mocap: {username: mocap, password_env: LABCTL_MOCAP_PW, bodies: [R1, R2, R3]}
      operators:                  # may set and clear the e-stop, and watch the run
        console: {username: operator, password_env: LABCTL_OPERATOR_PW}

What each principal may do (``L`` = ``labctl/<lab>``; the enforcing node's view: *ingress* is
what the principal sends, *egress* what the node forwards to it; everything else is denied):

* **supervisor**: everything on ``L/**``. It normally *is* the enforcing node (its own puts are
  local), and it alone publishes ``L/control``.
* **agent of robot R** (only when the profile runs R through an agent), leader P: puts
  ``L/robot/R/cmd`` and ``L/agent/R/telemetry``, holds the token ``L/agent/R/alive``; receives
  the poses of R and P, R's status and liveliness, ``L/control`` (subscription and the
  queryable used to rejoin), ``L/estop``, and P's agent telemetry and liveliness; it answers
  queries on ``L/estop/state/*`` (its e-stop watcher's acknowledgement queryable).
* **device for robot R**: puts its pose and ``L/robot/R/status``, holds ``L/robot/R/alive``,
  receives only ``L/robot/R/cmd``. A device with ``bodies`` puts those bodies' poses.
* **operator** (and any entry with ``estop: true``): puts ``L/estop`` (set and clear: the ACL
  cannot look into payloads), receives the e-stop, control, robots' status and agents' telemetry,
  and queries ``L/estop/state/*`` (the e-stop tool's acknowledgement; it may not answer there).

A principal is matched by a :class:`Subject`: usernames (``transport/auth/usrpwd``) by default;
:func:`access_control_block` takes ``subjects`` to bind a principal to TLS certificate common
names instead (``Subject.cert_common_names``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator, model_validator

from labctl.errors import LabctlError

SUPERVISOR = "supervisor"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")  # one key-expression chunk, no wildcards
_USERNAME = re.compile(r"^[A-Za-z0-9_.@+\-]+$")  # no ':' (the dictionary's separator), no spaces
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# Zenoh 1.10's ACL message kinds (AclMessage)
PUT = "put"
DELETE = "delete"
SUBSCRIBE = "declare_subscriber"
QUERYABLE = "declare_queryable"
TOKEN = "liveliness_token"
WATCH_TOKENS = "declare_liveliness_subscriber"
QUERY_TOKENS = "liveliness_query"
QUERY = "query"
REPLY = "reply"
ALL_MESSAGES = (PUT, DELETE, SUBSCRIBE, QUERYABLE, TOKEN, WATCH_TOKENS, QUERY_TOKENS, QUERY, REPLY)


class AccessConfigError(LabctlError, ValueError):
    """The access-control section or a request built from it is invalid; the message names the entry."""


def _check_password(value: str, what: str) -> str:
    if value != value.strip() or not value:
        # zenoh trims the dictionary's entries, so such a password could never match (measured)
        raise ValueError(f"{what} must be non-empty with no leading or trailing whitespace")
    if "\n" in value or "\r" in value:
        raise ValueError(f"{what} must be a single line")
    return value


class UserEntry(BaseModel):
    """One principal's credentials: ``username`` and either ``password`` or ``password_env``.

    ``password_env`` names an environment variable holding the password (read when a config or
    the dictionary is generated), so the profile need not hold secrets. ``estop``: may this
    principal put ``labctl/<lab>/estop`` (default: the supervisor and operators only).
    ``robot`` / ``bodies`` (devices only): the robot this device is, and the motion-capture
    bodies whose poses it publishes (default: the robot's own).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    username: str = Field(min_length=1)
    password: SecretStr | None = None
    password_env: str | None = None
    estop: bool | None = None
    robot: str | None = None
    bodies: tuple[str, ...] = ()

    @field_validator("username")
    @classmethod
    def _username(cls, value: str) -> str:
        if not _USERNAME.match(value):
            raise ValueError(
                f"username {value!r} must be letters, digits and '_.@+-' only "
                "(no ':', which separates user and password in zenoh's dictionary file, no spaces)"
            )
        return value

    @field_validator("password")
    @classmethod
    def _password(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None:
            _check_password(value.get_secret_value(), "password")
        return value

    @field_validator("password_env")
    @classmethod
    def _env(cls, value: str | None) -> str | None:
        if value is not None and not _ENV_NAME.match(value):
            raise ValueError(f"password_env {value!r} is not an environment variable name")
        return value

    @field_validator("robot")
    @classmethod
    def _robot(cls, value: str | None) -> str | None:
        if value is not None and not _CHUNK.match(value):
            raise ValueError(f"robot {value!r} must be one key-expression chunk: letters, digits, '_', '.', '-'")
        return value

    @field_validator("bodies")
    @classmethod
    def _bodies(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for body in value:
            if not _CHUNK.match(body):
                raise ValueError(f"body {body!r} must be one key-expression chunk: letters, digits, '_', '.', '-'")
        return value

    @model_validator(mode="after")
    def _one_password(self) -> UserEntry:
        if self.password is None and self.password_env is None:
            raise ValueError(f"user {self.username!r} has no password; give password or password_env")
        if self.password is not None and self.password_env is not None:
            raise ValueError(f"user {self.username!r} has both password and password_env; give one")
        return self

    def resolve_password(self, where: str = "") -> str:
        """The password, read from ``password_env`` if so configured; AccessConfigError if unset."""
        if self.password is not None:
            return self.password.get_secret_value()
        value = os.environ.get(self.password_env or "")
        if not value:
            raise AccessConfigError(
                f"{where or self.username}: environment variable {self.password_env} (password_env) "
                "is not set or empty"
            )
        try:
            return _check_password(value, f"${self.password_env}")
        except ValueError as exc:
            raise AccessConfigError(f"{where or self.username}: {exc}") from None


class AccessControlSpec(BaseModel):
    """The ``access_control`` section of a profile (see the module docstring).

    enabled: authentication + ACL (false: plain configs, no credentials anywhere); lab: the
    ``<lab>`` key chunk; users: ``supervisor`` plus one agent per robot, keyed by the robot's
    name; devices: robot processes and pose publishers; operators: e-stop consoles;
    open_key_exprs: extra key expressions every authenticated principal may publish and
    subscribe on (e.g. a ROS bridge's ``cmd_vel``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    lab: str = "lab"
    users: dict[str, UserEntry] = {}
    devices: dict[str, UserEntry] = {}
    operators: dict[str, UserEntry] = {}
    open_key_exprs: tuple[str, ...] = ()

    @field_validator("lab")
    @classmethod
    def _lab(cls, value: str) -> str:
        if not _CHUNK.match(value):
            raise ValueError(f"lab {value!r} must be one key-expression chunk: letters, digits, '_', '.', '-'")
        return value

    @field_validator("users")
    @classmethod
    def _user_names(cls, value: dict[str, UserEntry]) -> dict[str, UserEntry]:
        for name, entry in value.items():
            if name != SUPERVISOR and not _CHUNK.match(name):
                raise ValueError(
                    f"{name!r} is neither 'supervisor' nor a robot name (one key-expression chunk: "
                    "letters, digits, '_', '.', '-')"
                )
            if entry.robot is not None or entry.bodies:
                raise ValueError(f"{name}: robot/bodies belong to devices; a user's robot is its key")
        return value

    @field_validator("open_key_exprs")
    @classmethod
    def _open(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ke in value:
            if not ke or ke.startswith("/") or ke.endswith("/") or "//" in ke or any(c in ke for c in "?#[] \t"):
                raise ValueError(f"open_key_exprs: {ke!r} is not a key expression")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> AccessControlSpec:
        sections = (("users", self.users), ("devices", self.devices), ("operators", self.operators))
        names: dict[str, list[str]] = {}
        owners: dict[str, list[str]] = {}
        for section, entries in sections:
            for name, entry in entries.items():
                names.setdefault(name, []).append(section)
                owners.setdefault(entry.username, []).append(f"{section}.{name}")
        clash = sorted(n for n, where in names.items() if len(where) > 1)
        if clash:
            raise ValueError(f"{clash} named in two of users, devices and operators; expected each name once")
        dupes = {u: where for u, where in owners.items() if len(where) > 1}
        if dupes:
            shown = "; ".join(f"{u!r} by {', '.join(w)}" for u, w in sorted(dupes.items()))
            raise ValueError(f"duplicate usernames: {shown}; expected one username per user")
        if self.enabled and SUPERVISOR not in self.users:
            raise ValueError("users has no 'supervisor' entry; with access control enabled nobody could command")
        return self

    @property
    def agents(self) -> dict[str, UserEntry]:
        """Robot name → the agent user allowed to command that robot."""
        return {name: entry for name, entry in self.users.items() if name != SUPERVISOR}

    def everyone(self) -> dict[str, tuple[str, UserEntry]]:
        """Every principal by name → (section, entry)."""
        out: dict[str, tuple[str, UserEntry]] = {}
        for section, entries in (("users", self.users), ("devices", self.devices), ("operators", self.operators)):
            out.update({name: (section, entry) for name, entry in entries.items()})
        return out

    def entry(self, name: str) -> UserEntry:
        """The user, device or operator called ``name``; AccessConfigError naming the known ones otherwise."""
        found = self.everyone().get(name)
        if found is None:
            raise AccessConfigError(f"access_control: no user, device or operator called {name!r}; known: {sorted(self.everyone())}")
        return found[1]

    def section_of(self, name: str) -> str:
        self.entry(name)
        return self.everyone()[name][0]

    def estop_usernames(self) -> list[str]:
        """Who may set and clear the e-stop: the supervisor, operators, entries with ``estop: true``."""
        out = []
        for name, (section, entry) in self.everyone().items():
            default = name == SUPERVISOR or section == "operators"
            if entry.estop if entry.estop is not None else default:
                out.append(entry.username)
        return out

    def check_robots(self, robot_names: Sequence[str]) -> None:
        """AccessConfigError if an agent or a device names a robot the profile does not have."""
        unknown = sorted(set(self.agents) - set(robot_names))
        if unknown:
            raise AccessConfigError(
                f"access_control.users: {unknown} are not robots of the profile {sorted(robot_names)}; "
                "an agent's entry is keyed by the robot it commands"
            )
        for name, entry in self.devices.items():
            if entry.robot is not None and entry.robot not in robot_names:
                raise AccessConfigError(
                    f"access_control.devices.{name}.robot = {entry.robot!r}: not a robot of the profile {sorted(robot_names)}"
                )


def _describe(error: Mapping[str, Any]) -> str:
    loc = ".".join(str(p) for p in error["loc"])
    msg = str(error["msg"]).removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg  # never the input: it may hold a password


def parse_access_control(data: object, source: str = "access_control") -> AccessControlSpec:
    """Validate the section's mapping; AccessConfigError lists every problem (without secrets)."""
    if isinstance(data, AccessControlSpec):
        return data
    if not isinstance(data, Mapping):
        raise AccessConfigError(f"{source}: expected a mapping, got {type(data).__name__}")
    try:
        return AccessControlSpec.model_validate(dict(data))
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise AccessConfigError(f"{source}: invalid access control\n  " + "\n  ".join(lines)) from None


# -- the lab's roles, from the profile ---------------------------------------------------------------


@dataclass(frozen=True)
class LabRoles:
    """What the profile says about who does what: robots run by agents, leaders, pose bodies.

    agent_robots: robots whose controller is a ``labctl agent`` (None: every agent entry of the
    spec); leader_of: robot → its leader (None for the root); body_of: robot → its pose body.
    """

    agent_robots: frozenset[str] | None = None
    leader_of: Mapping[str, str | None] = field(default_factory=dict)
    body_of: Mapping[str, str] = field(default_factory=dict)

    def body(self, robot: str) -> str:
        return self.body_of.get(robot, robot)


def roles_of(profile) -> LabRoles:
    """The roles of a :class:`labctl.profile.Profile` (agents' pose bodies from ``agents.drivers``
    when it is given, else from ``drivers``)."""
    drivers = profile.agents.drivers or profile.drivers
    return LabRoles(
        agent_robots=frozenset(profile.agents.robots),
        leader_of=dict(profile.graph().leader_of),
        body_of={r.name: drivers.bodies.get(r.name, r.name) for r in profile.robots},
    )


def access_section(profile) -> Mapping[str, Any] | None:
    """The profile's access-control section (``agents.access_control``), or None."""
    return profile.agents.access_control or None


def enabled_spec(profile) -> AccessControlSpec | None:
    """The profile's access control when present and enabled (checked against its robots), else None."""
    raw = access_section(profile)
    if not raw:
        return None
    spec = parse_access_control(raw, "agents.access_control")
    if not spec.enabled:
        return None
    spec.check_robots([r.name for r in profile.robots])
    return spec


# -- principals and their grants -------------------------------------------------------------------


@dataclass(frozen=True)
class Subject:
    """How the enforcing node recognises a principal's link: ``kind`` is a zenoh ACL subject
    field (``usernames`` for usrpwd, ``cert_common_names`` for TLS), ``names`` its values."""

    kind: Literal["usernames", "cert_common_names"]
    names: tuple[str, ...]

    def as_acl(self, subject_id: str) -> dict[str, Any]:
        return {"id": subject_id, self.kind: list(self.names)}


@dataclass(frozen=True)
class Grant:
    """Messages allowed on key expressions in one direction (the enforcing node's view)."""

    flow: Literal["ingress", "egress"]
    messages: tuple[str, ...]
    key_exprs: tuple[str, ...]


@dataclass(frozen=True)
class Principal:
    """One principal of the lab: its id (``supervisor``, ``agent-R1``, ``device-robot-R1``,
    ``operator-console``), the profile name it was derived from, its role and its grants."""

    id: str
    name: str
    role: Literal["supervisor", "agent", "device", "operator"]
    grants: tuple[Grant, ...]


def _publishes(keys: Sequence[str], lab_prefix: str) -> list[Grant]:
    """Puts on ``keys``. The node also forwards the lab's subscriber declarations: a declared
    publisher sends only while it knows of a matching subscriber, and those are declared on
    wider key expressions (``pose/**``, ``agent/*/telemetry``) that no narrower rule includes.
    This tells a principal which key expressions are subscribed, never any data."""
    return [Grant("ingress", (PUT,), tuple(keys)), Grant("egress", (SUBSCRIBE,), (f"{lab_prefix}/**",))]


def _receives(declare: Sequence[str], data: Sequence[str]) -> list[Grant]:
    """Subscriptions on ``declare``; only samples on ``data`` are forwarded."""
    return [Grant("ingress", (SUBSCRIBE,), tuple(declare)), Grant("egress", (PUT,), tuple(data))]


def _watches(tokens: Sequence[str]) -> list[Grant]:
    """Liveliness subscriptions and queries on ``tokens``, and those tokens forwarded."""
    return [Grant("ingress", (WATCH_TOKENS, QUERY_TOKENS), tuple(tokens)), Grant("egress", (TOKEN,), tuple(tokens))]


def _queries(keys: Sequence[str]) -> list[Grant]:
    """Queries on ``keys`` (the queryable's declaration and its replies forwarded)."""
    return [Grant("ingress", (QUERY,), tuple(keys)), Grant("egress", (REPLY, QUERYABLE), tuple(keys))]


def _answers(keys: Sequence[str]) -> list[Grant]:
    """Queryables on ``keys`` (the queries forwarded to it, its replies accepted)."""
    return [Grant("ingress", (QUERYABLE, REPLY), tuple(keys)), Grant("egress", (QUERY,), tuple(keys))]


def _unique(keys: Iterable[str | None]) -> list[str]:
    out: list[str] = []
    for k in keys:
        if k is not None and k not in out:
            out.append(k)
    return out


def principals(spec: AccessControlSpec, roles: LabRoles | None = None) -> list[Principal]:
    """Every principal of the spec with exactly the grants of its job (see the module docstring)."""
    spec = parse_access_control(spec)
    roles = roles or LabRoles()
    L = f"labctl/{spec.lab}"
    estop, control = f"{L}/estop", f"{L}/control"
    estop_state = f"{L}/estop/state/*"
    estop_users = set(spec.estop_usernames())
    shared = list(spec.open_key_exprs)
    out: list[Principal] = []

    def extra(entry: UserEntry, grants: list[Grant]) -> tuple[Grant, ...]:
        if entry.username in estop_users:
            grants = grants + _publishes([estop], L) + _receives([estop], [estop]) + _queries([estop_state])
        if shared:
            grants = grants + [Grant(f, (PUT, SUBSCRIBE), tuple(shared)) for f in ("ingress", "egress")]
        return tuple(grants)

    for name, entry in spec.users.items():
        if name == SUPERVISOR:
            grants = [Grant(f, ALL_MESSAGES, (f"{L}/**",)) for f in ("ingress", "egress")]
            out.append(Principal("supervisor", name, "supervisor", tuple(grants)))
            continue
        runs = roles.agent_robots is None or name in roles.agent_robots
        grants = []
        if runs:
            leader = roles.leader_of.get(name)
            leader_agent = leader if leader is not None and (roles.agent_robots is None or leader in roles.agent_robots) else None
            grants += _publishes([f"{L}/robot/{name}/cmd", f"{L}/agent/{name}/telemetry"], L)
            grants.append(Grant("ingress", (TOKEN,), (f"{L}/agent/{name}/alive",)))
            declare = _unique([f"{L}/pose/**", f"{L}/robot/{name}/status", control, estop,
                               leader_agent and f"{L}/agent/{leader_agent}/telemetry"])
            data = _unique([f"{L}/pose/{roles.body(name)}", leader and f"{L}/pose/{roles.body(leader)}",
                            f"{L}/robot/{name}/status", control, estop,
                            leader_agent and f"{L}/agent/{leader_agent}/telemetry"])
            grants += _receives(declare, data)
            grants += _watches(_unique([f"{L}/robot/{name}/alive", leader_agent and f"{L}/agent/{leader_agent}/alive"]))
            grants += _queries([control])
            grants += _answers([estop_state])
        out.append(Principal(f"agent-{name}", name, "agent", extra(entry, grants)))

    for name, entry in spec.devices.items():
        bodies = list(entry.bodies) or ([roles.body(entry.robot)] if entry.robot else [])
        grants = []
        own = [f"{L}/pose/{b}" for b in bodies] + ([f"{L}/robot/{entry.robot}/status"] if entry.robot else [])
        if own:
            grants += _publishes(own, L)
        if entry.robot is not None:
            r = entry.robot
            grants.append(Grant("ingress", (TOKEN,), (f"{L}/robot/{r}/alive",)))
            grants += _receives([f"{L}/robot/{r}/cmd"], [f"{L}/robot/{r}/cmd"])
        out.append(Principal(f"device-{name}", name, "device", extra(entry, grants)))

    for name, entry in spec.operators.items():
        watch = [control, f"{L}/robot/*/status", f"{L}/agent/*/telemetry"]
        out.append(Principal(f"operator-{name}", name, "operator", extra(entry, _receives(watch, watch))))
    return out


def access_control_block(
    spec: AccessControlSpec,
    roles: LabRoles | None = None,
    subjects: Mapping[str, Subject] | None = None,
) -> dict:
    """The zenoh ``access_control`` section for the enforcing node: ``default_permission: deny``,
    one subject, policy and set of allow rules per principal (:func:`principals`).

    ``subjects``: principal name (a key of users/devices/operators) → how its link is
    recognised; default ``Subject("usernames", (entry.username,))``. This is where TLS binds a
    principal to its certificate's common name.
    """
    spec = parse_access_control(spec)
    if not spec.enabled:
        return {"enabled": False}
    lab = spec.lab
    rules, acl_subjects, policies = [], [], []
    for p in principals(spec, roles):
        subject = (subjects or {}).get(p.name) or Subject("usernames", (spec.entry(p.name).username,))
        ids = []
        for i, g in enumerate(p.grants):
            rule_id = f"{lab}-{p.id}-{i}"
            ids.append(rule_id)
            rules.append({"id": rule_id, "messages": list(g.messages), "flows": [g.flow], "permission": "allow",
                          "key_exprs": list(g.key_exprs)})
        acl_subjects.append(subject.as_acl(f"{lab}-{p.id}"))
        if ids:
            policies.append({"id": f"{lab}-{p.id}", "rules": ids, "subjects": [f"{lab}-{p.id}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": acl_subjects, "policies": policies}

"""Zenoh authentication and access control for a lab, generated from a profile section.

Only the supervisor and the named agents may publish commands, and only the supervisor (and
users given ``estop: true``) may publish the e-stop, on the lab's keys (``labctl/<lab>/...``,
see ``drivers/zenoh_bus/KEYS.md``). A profile section looks like::

    access_control:
      enabled: true
      lab: lab
      users:                      # supervisor + one agent per robot (the name is the robot's)
        supervisor: {username: supervisor, password_env: LABCTL_SUPERVISOR_PW}
        R1: {username: agent-r1, password_env: LABCTL_AGENT_R1_PW}
      devices:                    # may connect, publish poses/status/telemetry, never command
        robot-R1: {username: robot-r1, password_env: LABCTL_ROBOT_R1_PW}

What zenoh 1.10 enforces, and where (measured, see ``docs/zenoh-access-control.md``):

* **Authentication** (``transport/auth/usrpwd``) happens when a link opens. A node given a
  ``dictionary_file`` refuses every link that brings no credentials, an unknown user or a wrong
  password (a ``client`` session's ``zenoh.open`` then fails; a ``peer`` session opens but is
  connected to nobody). This is independent of ``access_control``.
* **Access control** (``access_control``) is applied only by the node that has it configured,
  on each of its links: ``ingress`` is what a remote sends to it, ``egress`` what it forwards to a
  remote. A link is matched to subjects by the username it authenticated with. A deny rule beats
  an allow rule; with ``default_permission: deny`` only what an allow rule names passes, and a
  rule's key expression must *include* the message's key expression.
* So every other session must reach the lab only through that node: use ``client`` mode (clients
  never link to each other). Peers with gossip scouting on learn each other's locators and link
  directly, around the ACL node (measured); with gossip off, zenoh 1.10 routes nothing between
  two peers attached to the same node.

The functions return zenoh config snippets as plain dicts (JSON is valid JSON5):
:func:`enforcing_node_config` (the lab's router, or the supervisor's own session acting as one),
:func:`user_session_config` (a session with a user's credentials), :func:`anonymous_session_config`;
:func:`write_dictionary` writes the usrpwd dictionary file (mode 0600); :func:`to_zenoh_config`
turns a snippet into a ``zenoh.Config``. Importing this module does not import zenoh.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Sequence

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator, model_validator

from labctl.errors import LabctlError

__all__ = [
    "SUPERVISOR",
    "AccessConfigError",
    "UserEntry",
    "AccessControlSpec",
    "parse_access_control",
    "lab_keys",
    "access_control_block",
    "dictionary_text",
    "write_dictionary",
    "enforcing_node_config",
    "user_session_config",
    "anonymous_session_config",
    "to_json5",
    "to_zenoh_config",
]

SUPERVISOR = "supervisor"
DICTIONARY_FILENAME = "zenoh-users.txt"

# Zenoh 1.10's ACL message kinds (AclMessage); anything else is rejected by zenoh.open.
PUBLISH = ("put", "delete")
OBSERVE = (
    "declare_subscriber",
    "declare_liveliness_subscriber",
    "liveliness_query",
    "liveliness_token",
    "query",
    "declare_queryable",
    "reply",
)

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")  # one key-expression chunk, no wildcards
_USERNAME = re.compile(r"^[A-Za-z0-9_.@+\-]+$")  # no ':' (the dictionary's separator), no spaces
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class AccessConfigError(LabctlError, ValueError):
    """The access-control section or a request built from it is invalid; the message names the entry."""


class UserEntry(BaseModel):
    """One user's credentials: ``username`` and either ``password`` or ``password_env``.

    ``password_env`` names an environment variable holding the password (read when a config or
    the dictionary is generated), so the profile need not hold secrets. ``estop``: may this user
    put ``labctl/<lab>/estop`` (default: only the supervisor).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    username: str = Field(min_length=1)
    password: Optional[SecretStr] = None
    password_env: Optional[str] = None
    estop: Optional[bool] = None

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
    def _password(cls, value: Optional[SecretStr]) -> Optional[SecretStr]:
        if value is not None:
            _check_password(value.get_secret_value(), "password")
        return value

    @field_validator("password_env")
    @classmethod
    def _env(cls, value: Optional[str]) -> Optional[str]:
        if value is not None and not _ENV_NAME.match(value):
            raise ValueError(f"password_env {value!r} is not an environment variable name")
        return value

    @model_validator(mode="after")
    def _one_password(self) -> "UserEntry":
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


def _check_password(value: str, what: str) -> str:
    if value != value.strip() or not value:
        # zenoh trims the dictionary's entries, so such a password could never match (measured)
        raise ValueError(f"{what} must be non-empty with no leading or trailing whitespace")
    if "\n" in value or "\r" in value:
        raise ValueError(f"{what} must be a single line")
    return value


class AccessControlSpec(BaseModel):
    """The ``access_control`` section of a profile.

    enabled: generate authentication + ACL (false: plain configs, no credentials anywhere);
    lab: the ``<lab>`` key chunk; users: ``supervisor`` plus one agent per robot, keyed by the
    robot's name (an agent may command only its own robot); devices: other sessions (robot
    processes, motion-capture bridge, dashboards) that may connect and publish poses, status and
    telemetry but never commands; open_key_exprs: extra key expressions every authenticated
    session may publish and subscribe on (e.g. a ROS bridge's topics).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    lab: str = "lab"
    users: dict[str, UserEntry] = {}
    devices: dict[str, UserEntry] = {}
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
        for name in value:
            if name != SUPERVISOR and not _CHUNK.match(name):
                raise ValueError(
                    f"{name!r} is neither 'supervisor' nor a robot name (one key-expression chunk: "
                    "letters, digits, '_', '.', '-')"
                )
        return value

    @field_validator("open_key_exprs")
    @classmethod
    def _open(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ke in value:
            if not ke or ke.startswith("/") or ke.endswith("/") or "//" in ke or any(c in ke for c in "?#[] \t"):
                raise ValueError(f"open_key_exprs: {ke!r} is not a key expression")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> "AccessControlSpec":
        clash = sorted(set(self.users) & set(self.devices))
        if clash:
            raise ValueError(f"{clash} named both in users and in devices; expected each name once")
        owners: dict[str, list[str]] = {}
        for section, entries in (("users", self.users), ("devices", self.devices)):
            for name, entry in entries.items():
                owners.setdefault(entry.username, []).append(f"{section}.{name}")
        dupes = {u: where for u, where in owners.items() if len(where) > 1}
        if dupes:
            shown = "; ".join(f"{u!r} by {', '.join(w)}" for u, w in sorted(dupes.items()))
            raise ValueError(f"duplicate usernames: {shown}; expected one username per user")
        if self.enabled and SUPERVISOR not in self.users:
            raise ValueError("users has no 'supervisor' entry; with access control enabled nobody could command")
        return self

    # -- the roles -------------------------------------------------------------------------------

    @property
    def agents(self) -> dict[str, UserEntry]:
        """Robot name → the agent user allowed to command that robot."""
        return {name: entry for name, entry in self.users.items() if name != SUPERVISOR}

    def entry(self, name: str) -> UserEntry:
        """The user or device called ``name``; AccessConfigError naming the known ones otherwise."""
        if name in self.users:
            return self.users[name]
        if name in self.devices:
            return self.devices[name]
        known = sorted(self.users) + sorted(self.devices)
        raise AccessConfigError(f"access_control: no user or device called {name!r}; known: {known}")

    def estop_usernames(self) -> list[str]:
        out = []
        for name, entry in {**self.users, **self.devices}.items():
            if entry.estop if entry.estop is not None else name == SUPERVISOR:
                out.append(entry.username)
        return out

    def check_robots(self, robot_names: Sequence[str]) -> None:
        """AccessConfigError if an agent names a robot the profile does not have."""
        unknown = sorted(set(self.agents) - set(robot_names))
        if unknown:
            raise AccessConfigError(
                f"access_control.users: {unknown} are not robots of the profile {sorted(robot_names)}; "
                "an agent's entry is keyed by the robot it commands"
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


# -- the ACL ---------------------------------------------------------------------------------------


def lab_keys(lab: str) -> dict[str, str]:
    """The lab's key expressions (KEYS.md), by role."""
    p = f"labctl/{lab}"
    return {
        "all": f"{p}/**",
        "cmd": f"{p}/robot/*/cmd",
        "estop": f"{p}/estop",
        "pose": f"{p}/pose/**",
        "status": f"{p}/robot/*/status",
        "alive": f"{p}/robot/*/alive",
        "telemetry": f"{p}/agent/*/telemetry",
    }


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], key_exprs: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": list(flows),
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def access_control_block(spec: AccessControlSpec) -> dict:
    """The ``access_control`` section for the enforcing node.

    ``default_permission: deny``; every authenticated user may subscribe, query and hold
    liveliness tokens on ``labctl/<lab>/**``, publish poses, status and telemetry, and receive
    (egress) commands and the e-stop; publishing (``put``/``delete`` ingress) on
    ``robot/*/cmd`` is allowed to the supervisor, on ``robot/<R>/cmd`` to agent ``R``, and on
    ``estop`` to the supervisor and users with ``estop: true``. Everything else is denied,
    including anything outside ``labctl/<lab>/**`` and puts on wildcards an allow rule does not
    include (an agent's ``robot/*/cmd``).
    """
    spec = parse_access_control(spec)
    if not spec.enabled:
        return {"enabled": False}
    k = lab_keys(spec.lab)
    lab = spec.lab
    everyone = [e.username for e in spec.users.values()] + [e.username for e in spec.devices.values()]
    rules = [
        _rule(f"{lab}-observe", OBSERVE, ("ingress", "egress"), [k["all"], *spec.open_key_exprs]),
        _rule(
            f"{lab}-data",
            PUBLISH,
            ("ingress", "egress"),
            [k["pose"], k["status"], k["telemetry"], *spec.open_key_exprs],
        ),
        _rule(f"{lab}-receive-commands", PUBLISH, ("egress",), [k["cmd"], k["estop"]]),
        _rule(f"{lab}-supervisor-commands", PUBLISH, ("ingress",), [k["cmd"]]),
        _rule(f"{lab}-estop", PUBLISH, ("ingress",), [k["estop"]]),
    ]
    subjects = [
        {"id": f"{lab}-authenticated", "usernames": everyone},
        {"id": f"{lab}-supervisor", "usernames": [spec.users[SUPERVISOR].username]},
        {"id": f"{lab}-estop-publishers", "usernames": spec.estop_usernames()},
    ]
    policies = [
        {
            "id": f"{lab}-authenticated",
            "rules": [f"{lab}-observe", f"{lab}-data", f"{lab}-receive-commands"],
            "subjects": [f"{lab}-authenticated"],
        },
        {"id": f"{lab}-supervisor", "rules": [f"{lab}-supervisor-commands"], "subjects": [f"{lab}-supervisor"]},
        {"id": f"{lab}-estop", "rules": [f"{lab}-estop"], "subjects": [f"{lab}-estop-publishers"]},
    ]
    for robot, entry in sorted(spec.agents.items()):
        rules.append(_rule(f"{lab}-agent-{robot}-cmd", PUBLISH, ("ingress",), [f"labctl/{lab}/robot/{robot}/cmd"]))
        subjects.append({"id": f"{lab}-agent-{robot}", "usernames": [entry.username]})
        policies.append(
            {"id": f"{lab}-agent-{robot}", "rules": [f"{lab}-agent-{robot}-cmd"], "subjects": [f"{lab}-agent-{robot}"]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -- the usrpwd dictionary -------------------------------------------------------------------------


def dictionary_text(spec: AccessControlSpec) -> str:
    """``user:password`` lines for every user and device (passwords resolved now)."""
    spec = parse_access_control(spec)
    lines = []
    for section, entries in (("users", spec.users), ("devices", spec.devices)):
        for name, entry in entries.items():
            lines.append(f"{entry.username}:{entry.resolve_password(f'access_control.{section}.{name}')}")
    return "\n".join(lines) + "\n"


def write_dictionary(spec: AccessControlSpec, folder: str | os.PathLike, filename: str = DICTIONARY_FILENAME) -> Path:
    """Write the usrpwd dictionary into ``folder`` (created 0700 if absent) as a 0600 file.

    Written to a temporary file in the same folder and renamed over the target, so a reader
    never sees a partial or world-readable file. Returns the file's absolute path.
    """
    text = dictionary_text(spec)
    folder = Path(folder)
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise AccessConfigError(f"{folder} is not a folder; cannot write the zenoh user dictionary there") from None
    if not folder.is_dir():
        raise AccessConfigError(f"{folder} is not a folder; cannot write the zenoh user dictionary there")
    target = (folder / filename).resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{filename}.", dir=folder)  # mkstemp creates it 0600
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return target


# -- session configs -------------------------------------------------------------------------------


def _endpoints(endpoints: Sequence[str] | str, what: str) -> list[str]:
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    out = list(endpoints)
    for ep in out:
        if not isinstance(ep, str) or not re.match(r"^[a-z][a-z0-9+\-]*/\S+$", ep):
            raise AccessConfigError(f"{what} endpoint {ep!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    return out


_NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def enforcing_node_config(
    spec: AccessControlSpec,
    listen: Sequence[str] | str,
    dictionary_file: str | os.PathLike | None = None,
    mode: Literal["router", "peer"] = "router",
) -> dict:
    """Config of the ACL-enforcing node: the lab's router, or the supervisor's own session.

    ``listen``: where the lab's sessions connect; ``dictionary_file``: from
    :func:`write_dictionary` (required when enabled). Multicast and gossip scouting are off:
    gossip would let peers find each other and link around this node. The supervisor's session
    may be this node itself (``mode: peer`` or ``router``); its own puts are local, so only the
    egress rules apply to them.
    """
    spec = parse_access_control(spec)
    if mode not in ("router", "peer"):
        raise AccessConfigError(f"enforcing node mode {mode!r}: expected 'router' or 'peer'")
    config: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": _endpoints(listen, "listen")},
        "scouting": json.loads(json.dumps(_NO_SCOUTING)),
    }
    if not spec.enabled:
        config["access_control"] = {"enabled": False}
        return config
    if dictionary_file is None:
        raise AccessConfigError("enforcing_node_config: access control is enabled but no dictionary_file was given")
    config["transport"] = {"auth": {"usrpwd": {"dictionary_file": str(Path(dictionary_file).resolve())}}}
    config["access_control"] = access_control_block(spec)
    return config


def user_session_config(
    spec: AccessControlSpec,
    name: str,
    connect: Sequence[str] | str,
    mode: Literal["client", "peer"] = "client",
) -> dict:
    """Config of a session authenticating as user or device ``name`` (``supervisor``, a robot name,
    a device name) to the enforcing node at ``connect``.

    ``client`` (default) is the mode that keeps the session behind the enforcing node. A ``peer``
    gets scouting off and no listen endpoint, so it links only to ``connect``; zenoh 1.10 then
    exchanges data between it and that node only, not with other peers attached there.
    The snippet holds the password in clear: do not log or write it.
    """
    spec = parse_access_control(spec)
    if mode not in ("client", "peer"):
        raise AccessConfigError(f"session mode {mode!r}: expected 'client' or 'peer'")
    entry = spec.entry(name)
    config: dict[str, Any] = anonymous_session_config(connect, mode)
    if spec.enabled:
        section = "users" if name in spec.users else "devices"
        password = entry.resolve_password(f"access_control.{section}.{name}")
        config["transport"] = {"auth": {"usrpwd": {"user": entry.username, "password": password}}}
    return config


def anonymous_session_config(connect: Sequence[str] | str, mode: Literal["client", "peer"] = "client") -> dict:
    """Config of a session without credentials (an enforcing node with a dictionary refuses it)."""
    if mode not in ("client", "peer"):
        raise AccessConfigError(f"session mode {mode!r}: expected 'client' or 'peer'")
    return {
        "mode": mode,
        "connect": {"endpoints": _endpoints(connect, "connect")},
        "listen": {"endpoints": []},
        "scouting": json.loads(json.dumps(_NO_SCOUTING)),
    }


def to_json5(config: Mapping[str, Any], indent: int = 2) -> str:
    """The snippet as a JSON5 document (plain JSON, which JSON5 accepts), e.g. for ``zenohd -c``."""
    return json.dumps(config, indent=indent) + "\n"


def to_zenoh_config(config: Mapping[str, Any]):
    """A ``zenoh.Config`` with each top-level section of the snippet inserted (imports zenoh).

    AccessConfigError names the section zenoh rejects (errors are raised by zenoh.open for
    semantic problems such as an unreadable dictionary file).
    """
    import zenoh

    out = zenoh.Config()
    for key, value in config.items():
        try:
            out.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            message = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
            raise AccessConfigError(f"zenoh rejects the {key!r} section: {message}") from None
    return out


def session_overlay(snippet: Mapping[str, Any]) -> dict[str, Any]:
    """The parts of a generated config that labctl's Zenoh session pool inserts into every session
    it opens (``transport/auth`` and ``access_control``), keyed by config path."""
    overlay: dict[str, Any] = {}
    auth = snippet.get("transport", {}).get("auth")
    if auth:
        overlay["transport/auth"] = auth
    if "access_control" in snippet:
        overlay["access_control"] = snippet["access_control"]
    return overlay


def _enabled_spec(profile) -> AccessControlSpec | None:
    """The profile's access control when it is present and enabled, else None."""
    raw = profile.agents.access_control
    if not raw:
        return None
    spec = parse_access_control(raw, "agents.access_control")
    return spec if spec.enabled else None


def _install(shared: dict, snippet: Mapping[str, Any]) -> None:
    from labctl.drivers.zenoh_bus.session import pool_of

    pool_of(shared).overlay = session_overlay(snippet)


def install_supervisor_access(profile, shared: dict, folder) -> bool:
    """When the profile enables access control: write the credentials dictionary (0600) into
    ``folder`` and make every Zenoh session of this run the enforcing node. True if installed."""
    spec = _enabled_spec(profile)
    if spec is None:
        return False
    listen = list(profile.agents.supervisor_bus.get("listen", [])) or ["tcp/0.0.0.0:7447"]
    _install(shared, enforcing_node_config(spec, listen, write_dictionary(spec, folder)))
    return True


def install_agent_access(profile, shared: dict, robot: str) -> bool:
    """When the profile enables access control: every Zenoh session of this agent authenticates
    as the robot's agent user. True if installed."""
    spec = _enabled_spec(profile)
    if spec is None:
        return False
    connect = list(profile.agents.bus.get("connect", [])) or ["tcp/127.0.0.1:7447"]
    _install(shared, user_session_config(spec, robot, connect))
    return True

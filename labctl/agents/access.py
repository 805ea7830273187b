"""Installing a lab's Zenoh authentication and access control: credentials and session configs.

The policy itself (who may do what, derived from the profile) is :mod:`labctl.agents.policy`.
This module turns it into zenoh config snippets (plain dicts; JSON is valid JSON5) and puts
the credentials where zenoh reads them:

* :func:`enforcing_node_config`: the node that authenticates and enforces the ACL (the lab's
  router, or the daemon's / supervisor's own session); :func:`user_session_config`: a session
  with one principal's credentials; :func:`anonymous_session_config`; :func:`to_zenoh_config`.
* The node needs the usrpwd dictionary as a file (zenoh 1.10 has no inline dictionary:
  ``transport/auth/usrpwd`` knows only ``user``, ``password`` and ``dictionary_file``, and
  reads the file once, when the session opens). :func:`secret_dictionary` keeps it **in
  memory**: an anonymous ``memfd`` read through ``/proc/<pid>/fd/<n>``, which no other user can
  open and which disappears with the process, SIGKILL included. Where memfd is missing it
  falls back to a 0700 folder holding a 0600 file, removed at close and, after a SIGKILL, by
  the next start (:func:`sweep_stale_secrets`). :func:`write_dictionary` writes a 0600 file for
  a separately run ``zenohd``.
* A user session carries its own password inline (``user``/``password``), never on disk.
* :func:`install_supervisor_access` (``labctl run``, central or supervisor) and
  :func:`install_agent_access` (``labctl agent``) put the snippets into the run's Zenoh
  session pool. Importing this module does not import zenoh.

What zenoh 1.10 enforces, and where (measured, see ``docs/zenoh-access-control.md``):
authentication when a link opens (a ``client`` without valid credentials cannot open; a
``peer`` opens connected to nobody); the ACL only on the links of the node that has it, so
every other session must reach the lab through that node (``client`` mode, gossip off).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Self

from labctl.agents.policy import (
    SUPERVISOR,
    AccessConfigError,
    AccessControlSpec,
    LabRoles,
    Subject,
    UserEntry,
    access_control_block,
    enabled_spec,
    parse_access_control,
    principals,
    roles_of,
)

__all__ = [
    "SUPERVISOR",
    "AccessConfigError",
    "AccessControlSpec",
    "LabRoles",
    "SecretDictionary",
    "Subject",
    "UserEntry",
    "access_control_block",
    "anonymous_session_config",
    "dictionary_text",
    "enforcing_node_config",
    "install_agent_access",
    "install_supervisor_access",
    "parse_access_control",
    "principals",
    "roles_of",
    "secret_dictionary",
    "sweep_stale_secrets",
    "to_json5",
    "to_zenoh_config",
    "user_session_config",
    "write_dictionary",
]

DICTIONARY_FILENAME = "zenoh-users.txt"
SECRETS_PREFIX = "labctl-zenoh-auth-"


# -- the usrpwd dictionary -------------------------------------------------------------------------


def dictionary_text(spec: AccessControlSpec) -> str:
    """``user:password`` lines for every principal (passwords resolved now)."""
    spec = parse_access_control(spec)
    lines = []
    for name, (section, entry) in spec.everyone().items():
        lines.append(f"{entry.username}:{entry.resolve_password(f'access_control.{section}.{name}')}")
    return "\n".join(lines) + "\n"


class SecretDictionary:
    """The dictionary where only this process can read it, for as long as it runs.

    ``path`` is what zenoh's ``dictionary_file`` gets; ``in_memory`` tells whether it is a
    memfd (no file anywhere) or the fallback private folder; :meth:`close` forgets it.
    """

    def __init__(self, path: str, fd: int | None, folder: Path | None) -> None:
        self.path = path
        self.in_memory = fd is not None
        self._fd = fd
        self._folder = folder

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
        folder, self._folder = self._folder, None
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _secrets_root() -> Path:
    return Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_secrets(root: str | os.PathLike | None = None) -> list[Path]:
    """Remove this user's private dictionary folders whose process is gone (a SIGKILLed run's);
    returns what was removed. Folders are named ``labctl-zenoh-auth-<uid>-<pid>-…``."""
    root = Path(root) if root is not None else _secrets_root()
    removed = []
    prefix = f"{SECRETS_PREFIX}{os.getuid()}-"
    for folder in root.glob(prefix + "*"):
        try:
            pid = int(folder.name[len(prefix):].split("-", 1)[0])
        except ValueError:
            continue
        if folder.is_dir() and not folder.is_symlink() and folder.stat().st_uid == os.getuid() and not _pid_alive(pid):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def secret_dictionary(spec: AccessControlSpec, in_memory: bool | None = None, root: str | os.PathLike | None = None) -> SecretDictionary:
    """The spec's dictionary in a memfd (default where the OS has it) or in a private folder
    (0700, file 0600, under ``$XDG_RUNTIME_DIR`` or the temp folder; stale ones swept first)."""
    text = dictionary_text(spec).encode()
    if in_memory is None:
        in_memory = hasattr(os, "memfd_create")
    if in_memory:
        fd = os.memfd_create("labctl-zenoh-users", os.MFD_CLOEXEC)
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, text)
        except BaseException:
            os.close(fd)
            raise
        return SecretDictionary(f"/proc/{os.getpid()}/fd/{fd}", fd, None)
    root = Path(root) if root is not None else _secrets_root()
    sweep_stale_secrets(root)
    folder = Path(tempfile.mkdtemp(prefix=f"{SECRETS_PREFIX}{os.getuid()}-{os.getpid()}-", dir=root))  # 0700
    try:
        path = write_dictionary(spec, folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return SecretDictionary(str(path), None, folder)


def write_dictionary(spec: AccessControlSpec, folder: str | os.PathLike, filename: str = DICTIONARY_FILENAME) -> Path:
    """Write the usrpwd dictionary into ``folder`` (created 0700 if absent) as a 0600 file
    (e.g. for a ``zenohd`` run apart; ``labctl run`` keeps it in memory instead).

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


def _no_scouting() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def enforcing_node_config(
    spec: AccessControlSpec,
    listen: Sequence[str] | str,
    dictionary_file: str | os.PathLike | None = None,
    mode: Literal["router", "peer"] = "router",
    roles: LabRoles | None = None,
    subjects: Mapping[str, Subject] | None = None,
) -> dict:
    """Config of the ACL-enforcing node: the lab's router, or the daemon's own session.

    ``listen``: where the lab's sessions connect; ``dictionary_file``: a
    :class:`SecretDictionary` path or :func:`write_dictionary`'s file (required when enabled);
    ``roles``/``subjects``: see :func:`labctl.agents.policy.access_control_block`. Multicast
    and gossip scouting are off: gossip would let peers link around this node. The node's own
    puts are local, so only the egress rules apply to them.
    """
    spec = parse_access_control(spec)
    if mode not in ("router", "peer"):
        raise AccessConfigError(f"enforcing node mode {mode!r}: expected 'router' or 'peer'")
    config: dict[str, Any] = {"mode": mode, "listen": {"endpoints": _endpoints(listen, "listen")}, "scouting": _no_scouting()}
    if not spec.enabled:
        config["access_control"] = {"enabled": False}
        return config
    if dictionary_file is None:
        raise AccessConfigError("enforcing_node_config: access control is enabled but no dictionary_file was given")
    path = str(dictionary_file) if str(dictionary_file).startswith("/proc/") else str(Path(dictionary_file).resolve())
    config["transport"] = {"auth": {"usrpwd": {"dictionary_file": path}}}
    config["access_control"] = access_control_block(spec, roles, subjects)
    return config


def user_session_config(
    spec: AccessControlSpec,
    name: str,
    connect: Sequence[str] | str,
    mode: Literal["client", "peer"] = "client",
) -> dict:
    """Config of a session authenticating as principal ``name`` (``supervisor``, a robot name
    for its agent, a device or operator name) to the enforcing node at ``connect``.

    ``client`` (default) keeps the session behind the enforcing node; a ``peer`` gets scouting
    off and no listen endpoint. Only this principal's password is resolved; the snippet holds
    it in clear (in memory): do not log or write it.
    """
    spec = parse_access_control(spec)
    entry = spec.entry(name)
    config: dict[str, Any] = anonymous_session_config(connect, mode)
    if spec.enabled:
        password = entry.resolve_password(f"access_control.{spec.section_of(name)}.{name}")
        config["transport"] = {"auth": {"usrpwd": {"user": entry.username, "password": password}}}
    return config


def anonymous_session_config(connect: Sequence[str] | str, mode: Literal["client", "peer"] = "client") -> dict:
    """Config of a session without credentials (an enforcing node with a dictionary refuses it)."""
    if mode not in ("client", "peer"):
        raise AccessConfigError(f"session mode {mode!r}: expected 'client' or 'peer'")
    return {"mode": mode, "connect": {"endpoints": _endpoints(connect, "connect")}, "listen": {"endpoints": []},
            "scouting": _no_scouting()}


def to_json5(config: Mapping[str, Any], indent: int = 2) -> str:
    """The snippet as a JSON5 document (plain JSON, which JSON5 accepts), e.g. for ``zenohd -c``."""
    return json.dumps(config, indent=indent) + "\n"


def to_zenoh_config(config: Mapping[str, Any]):
    """A ``zenoh.Config`` with each top-level section of the snippet inserted (imports zenoh).

    AccessConfigError names the section zenoh rejects (semantic problems such as an unreadable
    dictionary file are raised by zenoh.open).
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


# -- installing into a run -------------------------------------------------------------------------


def _install(shared: dict, snippet: Mapping[str, Any]) -> None:
    """The run's Zenoh sessions get ``snippet``'s access settings; its pose sources take no pose
    batches (``poses/*`` is granted to no one but the supervisor: an agent sees only its two bodies)."""
    from labctl.drivers.zenoh_bus.pose_source import POSE_BATCHES_OFF
    from labctl.drivers.zenoh_bus.session import pool_of

    pool_of(shared).overlay = session_overlay(snippet)
    shared[POSE_BATCHES_OFF] = True


def install_supervisor_access(
    profile, shared: dict, in_memory: bool | None = None, subjects: Mapping[str, Subject] | None = None
) -> SecretDictionary | None:
    """When the profile enables access control: every Zenoh session of this run (the central
    daemon's, or the supervisor's) becomes the enforcing node of the profile's policy, with the
    dictionary in a :class:`SecretDictionary`. ``subjects``: principals matched otherwise than
    by username (TLS common names, see :func:`labctl.agents.policy.access_control_block`).
    Returns the dictionary (close it when the run's sessions are closed), or None when access
    control is off."""
    spec = enabled_spec(profile)
    if spec is None:
        return None
    secret = secret_dictionary(spec, in_memory)
    try:
        listen = list(profile.agents.supervisor_bus.get("listen", [])) or ["tcp/127.0.0.1:7447"]
        from labctl.pki import certificate_subjects, mtls_on_every_listener

        if subjects is None and mtls_on_every_listener(profile):  # mTLS everywhere: by certificate name
            subjects = certificate_subjects(spec)
        _install(shared, enforcing_node_config(spec, listen, secret.path, roles=roles_of(profile), subjects=subjects))
    except BaseException:
        secret.close()
        raise
    return secret


def install_agent_access(profile, shared: dict, robot: str) -> bool:
    """When the profile enables access control: every Zenoh session of this agent authenticates
    as the robot's agent (only that password is read). True if installed."""
    spec = enabled_spec(profile)
    if spec is None:
        return False
    if robot not in spec.agents:
        raise AccessConfigError(
            f"access_control.users has no entry for robot {robot!r}: its agent could not authenticate"
        )
    connect = list(profile.agents.bus.get("connect", [])) or ["tcp/127.0.0.1:7447"]
    _install(shared, user_session_config(spec, robot, connect))
    return True

"""Zenoh over TLS (and mutual TLS) from a profile's ``tls:`` settings (importing this never imports zenoh).

A Zenoh session section with TLS looks like::

    supervisor_bus:
      mode: router
      listen: ["tls/192.168.1.10:7460"]
      tls: {dir: /etc/labctl/certs/supervisor}     # a bundle from `labctl certs issue`
    bus:
      mode: client
      connect: ["tls/192.168.1.10:7460"]
      tls: {dir_env: LABCTL_TLS_DIR}               # each agent process names its own bundle

What Zenoh 1.x reads (``transport/link/tls`` in its DEFAULT_CONFIG.json5; the file variants,
each of which also has a ``*_base64`` twin that excludes it): ``root_ca_certificate`` (the CA
that signs the other side's certificate), ``listen_certificate`` / ``listen_private_key`` (what a
listener presents), ``connect_certificate`` / ``connect_private_key`` (what a connecting side
presents under mTLS), ``enable_mtls`` (a listener requires, and verifies against the CA, a
client certificate; it needs the root CA), ``verify_name_on_connect`` (the server certificate's
SAN must match the endpoint's host). An endpoint's own ``#key=value;...`` part overrides these
for that endpoint (``root_ca_certificate_file``, ``connect_certificate_file``,
``connect_private_key_file``, ``enable_mtls``...): :func:`tls_endpoint` builds one for tools that
take endpoints only. ``enable_mtls`` matters on both sides: a connecting side presents its
certificate only when it is true (measured: with the files but without it, an mTLS listener
refuses the link). Under mTLS the listener learns the client certificate's common name, which
access control matches with ``subjects[].cert_common_names``.

A TLS session links over TLS only (``transport/link/protocols: ["tls"]``): a plain ``tcp/``
endpoint next to ``tls/`` ones would carry the same keys in clear, so it is refused here.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, model_validator

from labctl.runtime.ports import DriverError

__all__ = [
    "TlsError",
    "TlsFiles",
    "ZenohTlsOptions",
    "check_endpoints",
    "client_authentication",
    "resolve_files",
    "tls_endpoint",
    "tls_overlay",
]

CA_FILE = "ca.pem"
CERT_FILE = "cert.pem"
KEY_FILE = "key.pem"
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_TLS_PREFIX = "transport/link/tls/"


class TlsError(DriverError):
    """TLS settings that cannot work: a missing or unreadable file, a key others can read, an
    expired certificate, a plain endpoint in a TLS session. The message names the file or field."""


class ZenohTlsOptions(BaseModel):
    """TLS for one Zenoh session.

    dir: a bundle folder as ``labctl certs issue`` writes it (``ca.pem``, ``cert.pem``, ``key.pem``);
    dir_env: the environment variable that names such a folder (one profile, each process its own
    bundle — e.g. one per agent); ca / cert / key: files, each in place of the bundle's;
    mtls: mutual TLS — a listener refuses a client without a certificate signed by the CA, and
    a connecting side presents its own (default on); verify_name: a connecting side checks that the
    server certificate names the endpoint's host (default on). Relative paths are taken from the
    working directory.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    dir: str | None = None
    dir_env: str | None = None
    ca: str | None = None
    cert: str | None = None
    key: str | None = None
    mtls: bool = True
    verify_name: bool = True

    @model_validator(mode="after")
    def _sources(self) -> ZenohTlsOptions:
        if self.dir is not None and self.dir_env is not None:
            raise ValueError("tls: give dir or dir_env, not both")
        if self.dir is None and self.dir_env is None and self.ca is None:
            raise ValueError("tls: give a bundle (dir or dir_env) or at least the CA certificate (ca)")
        if self.dir_env is not None and not _ENV_NAME.match(self.dir_env):
            raise ValueError(f"tls.dir_env {self.dir_env[:80]!r}: expected an environment variable name")
        if (self.cert is None) != (self.key is None) and self.dir is None and self.dir_env is None:
            raise ValueError("tls: cert and key go together")
        return self


@dataclass(frozen=True)
class TlsFiles:
    """The files one session uses: CA certificate, and its own certificate and key (or None)."""

    ca: Path
    cert: Path | None
    key: Path | None


def _is_tls(endpoint: str) -> bool:
    return endpoint.startswith("tls/")


def check_endpoints(tls: ZenohTlsOptions | None, listen: Sequence[str], connect: Sequence[str]) -> None:
    """ValueError when endpoints and TLS settings disagree: a ``tls/`` endpoint without ``tls``
    settings, or a non-TLS endpoint in a TLS session (it would carry the lab's keys in clear)."""
    for endpoint in (*listen, *connect):
        if tls is None and _is_tls(endpoint):
            raise ValueError(f"endpoint {endpoint!r} is TLS: give the session a tls section (e.g. tls: {{dir: <bundle>}})")
        if tls is not None and not _is_tls(endpoint):
            raise ValueError(
                f"endpoint {endpoint!r} in a TLS session would carry the lab's keys in clear; use tls/<host>:<port>"
            )


def resolve_files(tls: ZenohTlsOptions, environ: Mapping[str, str] | None = None) -> TlsFiles:
    """Where the session's CA, certificate and key are (no file is read). TlsError when
    ``dir_env`` names an unset variable."""
    env = os.environ if environ is None else environ
    base: Path | None = None
    if tls.dir is not None:
        base = Path(tls.dir)
    elif tls.dir_env is not None:
        value = env.get(tls.dir_env, "")
        if not value:
            raise TlsError(f"tls.dir_env: environment variable {tls.dir_env} is not set (it names this process's bundle folder)")
        base = Path(value)

    def pick(explicit: str | None, name: str) -> Path | None:
        if explicit is not None:
            return Path(explicit)
        return None if base is None else base / name

    ca = pick(tls.ca, CA_FILE)
    if ca is None:
        raise TlsError("tls: no CA certificate (give ca or a bundle dir)")
    return TlsFiles(ca, pick(tls.cert, CERT_FILE), pick(tls.key, KEY_FILE))


def _check_readable(path: Path, what: str) -> None:
    try:
        with path.open("rb") as f:
            f.read(1)
    except OSError as exc:
        raise TlsError(f"tls {what} {path}: cannot be read ({exc.strerror or exc})") from None


def _check_key(path: Path) -> None:
    _check_readable(path, "key")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise TlsError(f"tls key {path}: readable by other users (mode {mode:04o}); make it private: chmod 600 {path}")


def _check_cert(path: Path, what: str, now: dt.datetime) -> None:
    from labctl.pki import PkiError, read_cert

    _check_readable(path, what)
    try:
        info = read_cert(path)
    except PkiError as exc:
        raise TlsError(f"tls {what}: {exc}") from None
    if info.not_after < now:
        raise TlsError(f"tls {what} {path}: expired on {info.not_after:%Y-%m-%d %H:%M} UTC; issue a new one (labctl certs issue --force)")
    if info.not_before > now:
        raise TlsError(f"tls {what} {path}: not valid before {info.not_before:%Y-%m-%d %H:%M} UTC (is this host's clock right?)")


def tls_overlay(
    tls: ZenohTlsOptions | None,
    listen: Sequence[str],
    connect: Sequence[str],
    environ: Mapping[str, str] | None = None,
    now: dt.datetime | None = None,
) -> dict[str, Any]:
    """Zenoh config path → value for a session with these TLS settings and endpoints ({} without TLS).

    Reads the files once to check them (readable, the key private to this user, certificates
    current): TlsError names the first problem, before Zenoh would give a vaguer one. A listener
    needs a certificate and key; under mTLS a connecting side does too.
    """
    if tls is None:
        return {}
    check_endpoints(tls, listen, connect)
    files = resolve_files(tls, environ)
    when = now if now is not None else dt.datetime.now(dt.UTC)
    _check_cert(files.ca, "CA certificate", when)
    cert, key = files.cert, files.key
    has_own = cert is not None and key is not None
    if listen and not has_own:
        raise TlsError(f"tls: listening on {list(listen)} needs this node's certificate and key (cert, key or a bundle dir)")
    if connect and tls.mtls and not has_own:
        raise TlsError("tls: mtls is on, so connecting needs this node's certificate and key (cert, key or a bundle dir)")
    overlay: dict[str, Any] = {
        _TLS_PREFIX + "root_ca_certificate": str(files.ca),
        _TLS_PREFIX + "enable_mtls": bool(tls.mtls),
        _TLS_PREFIX + "verify_name_on_connect": bool(tls.verify_name),
        "transport/link/protocols": ["tls"],
    }
    if cert is not None and key is not None:
        _check_cert(cert, "certificate", when)
        _check_key(key)
        for side in ("listen", "connect"):
            overlay[f"{_TLS_PREFIX}{side}_certificate"] = str(cert)
            overlay[f"{_TLS_PREFIX}{side}_private_key"] = str(key)
    return overlay


def tls_endpoint(endpoint: str, bundle: str | os.PathLike, mtls: bool = True) -> str:
    """``endpoint`` (``tls/<host>:<port>``) with the bundle's files in its ``#`` part, for a
    connecting tool that takes endpoints only (``python -m labctl.drivers.zenoh_bus.robot
    --connect ...``). Zenoh reads them in place of the session's ``transport/link/tls``."""
    if not _is_tls(endpoint) or "#" in endpoint:
        raise TlsError(f"endpoint {endpoint[:80]!r}: expected tls/<host>:<port> without a '#' part")
    folder = Path(bundle)
    parts = [f"root_ca_certificate_file={folder / CA_FILE}"]
    if mtls:
        # a connecting side presents its certificate only with enable_mtls=true
        parts += [f"connect_certificate_file={folder / CERT_FILE}", f"connect_private_key_file={folder / KEY_FILE}",
                  "enable_mtls=true"]
    for part in parts:
        if any(c in part for c in ";#? "):
            raise TlsError(f"bundle path {folder}: ';', '#', '?' or a space cannot go into an endpoint")
    return endpoint + "#" + ";".join(parts)


def client_authentication(tls: ZenohTlsOptions | None) -> str | None:
    """How a session with these settings authenticates whoever connects to it: mutual TLS
    verifies every client's certificate against the lab CA; TLS alone authenticates nobody."""
    if tls is not None and tls.mtls:
        return "mutual TLS (client certificates signed by the lab CA)"
    return None

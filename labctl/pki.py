"""The lab's certificate authority and its principals' certificates, for Zenoh over TLS.

A CA folder made by :func:`init_ca` holds ``ca.pem`` (the CA certificate, public) and
``ca.key`` (its private key, mode 0600; it never leaves this folder). :func:`issue` writes one
*bundle* per principal, ``<CA folder>/<name>/`` with ``cert.pem``, ``key.pem`` (0600) and a copy
of ``ca.pem``: the folder a device, an agent or the supervisor is given (copy it whole; it holds
no CA key). The certificate's common name (CN) is the principal's name — what Zenoh's access
control matches with ``cert_common_names`` — and its organisational unit (OU) its role.

Keys are ECDSA P-256 (PKCS#8 PEM), which Zenoh's TLS (rustls) accepts; every certificate may
serve as a TLS server and as a client (a peer both listens and connects). The subject
alternative names (SAN) are the hosts a server certificate answers for: the addresses the
others put in their ``tls/<host>:<port>`` endpoints (``127.0.0.1`` and ``localhost`` always).
Folders are 0700, private keys 0600, certificates 0644; files are written whole (temporary
file, then rename) so a crash never leaves half a key.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import secrets
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from labctl.errors import LabctlError

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "CERT",
    "KEY",
    "ROLES",
    "Bundle",
    "CertInfo",
    "PkiError",
    "acl_subjects",
    "certificate_subjects",
    "common_name",
    "init_ca",
    "issue",
    "list_bundles",
    "mtls_on_every_listener",
    "read_cert",
]

ROLES = ("device", "agent", "supervisor", "operator")
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CERT = "cert.pem"
KEY = "key.pem"
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
CA_DAYS = 3650
CERT_DAYS = 825
CLOCK_SKEW = dt.timedelta(minutes=5)
"""Certificates start this long before they are made (hosts whose clocks lag a little)."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_DNS = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?)*$")


class PkiError(LabctlError):
    """A CA folder, bundle or certificate is missing, malformed or would be overwritten."""


@dataclass(frozen=True)
class CertInfo:
    """What a certificate says: common name, role (OU), SAN hosts, validity [UTC], issuer CN."""

    path: Path
    common_name: str
    role: str | None
    hosts: tuple[str, ...]
    not_before: dt.datetime
    not_after: dt.datetime
    issuer: str
    is_ca: bool
    fingerprint_sha256: str


@dataclass(frozen=True)
class Bundle:
    """One principal's folder: its certificate, private key and the CA certificate."""

    folder: Path
    name: str
    role: str

    @property
    def cert(self) -> Path:
        return self.folder / CERT

    @property
    def key(self) -> Path:
        return self.folder / KEY

    @property
    def ca(self) -> Path:
        return self.folder / CA_CERT


def _x509():
    """The ``cryptography`` modules (imported on first use: ``labctl`` starts without them)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _check_name(name: str) -> str:
    if not _NAME.match(name) or name in (CA_CERT, CA_KEY):
        raise PkiError(
            f"certificate name {name[:80]!r}: 1-64 letters, digits, '_', '.', '-', starting with a letter or digit"
        )
    return name


def _san(hosts: Iterable[str]):
    x509 = _x509()[0]
    out, seen = [], set()
    for host in (*DEFAULT_HOSTS, *hosts):
        host = host.strip()
        if host in seen:
            continue
        seen.add(host)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
            continue
        except ValueError:
            pass
        if not _DNS.match(host):
            raise PkiError(f"host {host[:80]!r}: neither an IP address nor a DNS name")
        out.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(out)


def _private_folder(folder: Path) -> None:
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)


def _write(path: Path, data: bytes, mode: int) -> None:
    """``data`` into ``path`` with ``mode``, whole or not at all (never readable by others meanwhile)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _key_pem(key) -> bytes:
    serialization = _x509()[2]
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert_pem(cert) -> bytes:
    return cert.public_bytes(_x509()[2].Encoding.PEM)


def _now(now: dt.datetime | None) -> dt.datetime:
    return now if now is not None else dt.datetime.now(dt.UTC)


def init_ca(folder: str | os.PathLike, lab: str = "lab", days: int = CA_DAYS, now: dt.datetime | None = None) -> Path:
    """Make the lab CA in ``folder`` (created 0700): ``ca.pem`` and ``ca.key`` (0600).

    ``days``: validity [days]. PkiError if the folder already holds a CA (never overwritten:
    every certificate it issued would stop verifying). Returns the CA certificate's path.
    """
    x509, hashes, _, ec, _, NameOID = _x509()
    root = Path(folder)
    if (root / CA_KEY).exists() or (root / CA_CERT).exists():
        raise PkiError(f"{root} already holds a CA ({CA_CERT}/{CA_KEY}); it is never overwritten")
    if days <= 0:
        raise PkiError(f"CA validity {days} days: expected a positive number")
    _private_folder(root)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "labctl"),
        x509.NameAttribute(NameOID.COMMON_NAME, f"labctl {lab} CA"),
    ])
    start = _now(now) - CLOCK_SKEW
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(int.from_bytes(secrets.token_bytes(16), "big") >> 1)
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    _write(root / CA_KEY, _key_pem(key), 0o600)
    _write(root / CA_CERT, _cert_pem(cert), 0o644)
    return root / CA_CERT


def _load_ca(root: Path):
    x509, _, serialization, _, _, _ = _x509()
    cert_path, key_path = root / CA_CERT, root / CA_KEY
    if not key_path.is_file() or not cert_path.is_file():
        raise PkiError(f"{root} is not a CA folder (no {CA_CERT} and {CA_KEY}); make one with `labctl certs init-ca {root}`")
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise PkiError(f"{root}: the CA certificate or key cannot be read ({exc})") from None
    return cert, key


def issue(
    folder: str | os.PathLike,
    name: str,
    role: str,
    hosts: Sequence[str] = (),
    days: int = CERT_DAYS,
    force: bool = False,
    now: dt.datetime | None = None,
) -> Bundle:
    """Issue ``name``'s certificate (CN ``name``, OU ``role``) from the CA in ``folder``, into
    the bundle ``<folder>/<name>/`` (0700): ``cert.pem``, ``key.pem`` (0600), ``ca.pem``.

    ``hosts``: SAN entries beyond 127.0.0.1 and localhost (IP addresses or DNS names: the
    addresses others connect to when this principal listens); ``days``: validity [days];
    ``force``: replace an existing bundle (a new key). PkiError names what is wrong.
    """
    x509, hashes, _, ec, EKU, NameOID = _x509()
    root = Path(folder)
    _check_name(name)
    if role not in ROLES:
        raise PkiError(f"role {role[:80]!r}: expected one of {', '.join(ROLES)}")
    if days <= 0:
        raise PkiError(f"certificate validity {days} days: expected a positive number")
    ca_cert, ca_key = _load_ca(root)
    bundle = Bundle(root / name, name, role)
    if bundle.cert.exists() and not force:
        raise PkiError(f"{bundle.folder} already holds a certificate for {name!r}; replace it with force (labctl certs issue --force)")
    san = _san(hosts)
    key = ec.generate_private_key(ec.SECP256R1())
    start = _now(now) - CLOCK_SKEW
    end = min(start + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "labctl"),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
            x509.NameAttribute(NameOID.COMMON_NAME, name),
        ]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(int.from_bytes(secrets.token_bytes(16), "big") >> 1)
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=False, crl_sign=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
        .add_extension(san, critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _private_folder(bundle.folder)
    _write(bundle.key, _key_pem(key), 0o600)
    _write(bundle.cert, _cert_pem(cert), 0o644)
    _write(bundle.ca, _cert_pem(ca_cert), 0o644)
    return bundle


def read_cert(path: str | os.PathLike) -> CertInfo:
    """What the PEM certificate at ``path`` says. PkiError if it is missing or not a certificate."""
    x509, hashes, _, _, _, NameOID = _x509()
    p = Path(path)
    try:
        cert = x509.load_pem_x509_certificate(p.read_bytes())
    except OSError as exc:
        raise PkiError(f"certificate {p}: cannot be read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise PkiError(f"certificate {p}: not a PEM certificate ({exc})") from None

    def attr(name, oid) -> str | None:
        values = name.get_attributes_for_oid(oid)
        return str(values[0].value) if values else None

    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        hosts = tuple(str(v) for v in (*san.get_values_for_type(x509.IPAddress), *san.get_values_for_type(x509.DNSName)))
    except x509.ExtensionNotFound:
        hosts = ()
    try:
        is_ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    return CertInfo(
        path=p,
        common_name=attr(cert.subject, NameOID.COMMON_NAME) or "",
        role=attr(cert.subject, NameOID.ORGANIZATIONAL_UNIT_NAME),
        hosts=hosts,
        not_before=cert.not_valid_before_utc,
        not_after=cert.not_valid_after_utc,
        issuer=attr(cert.issuer, NameOID.COMMON_NAME) or "",
        is_ca=is_ca,
        fingerprint_sha256=cert.fingerprint(hashes.SHA256()).hex(),
    )


def common_name(path: str | os.PathLike) -> str:
    """The CN of the certificate at ``path`` (what Zenoh's ``cert_common_names`` matches)."""
    cn = read_cert(path).common_name
    if not cn:
        raise PkiError(f"certificate {path}: no common name; Zenoh's access control cannot bind it to a subject")
    return cn


def list_bundles(folder: str | os.PathLike) -> list[CertInfo]:
    """The certificates of the bundles in the CA folder ``folder``, by name."""
    root = Path(folder)
    _load_ca(root)
    return [read_cert(p / CERT) for p in sorted(root.iterdir()) if p.is_dir() and (p / CERT).is_file()]


def acl_subjects(certs: dict[str, str | os.PathLike]) -> list[dict]:
    """Zenoh access-control subjects bound to certificates: subject id → certificate path gives
    ``{"id": id, "cert_common_names": [CN]}`` for each (a TLS link matches the subject when the
    peer's certificate, checked by mTLS, has that CN; a subject that also names ``usernames``
    needs both)."""
    return [{"id": subject, "cert_common_names": [common_name(path)]} for subject, path in certs.items()]


def certificate_subjects(spec) -> dict:
    """Access-control subjects by certificate for every principal of an access-control spec
    (:class:`labctl.agents.policy.AccessControlSpec`): profile name →
    ``Subject("cert_common_names", (username,))``, for ``access_control_block(..., subjects=)``.

    The convention: a principal's certificate is issued in its username's name
    (``labctl certs issue CA agent-r1 --role agent`` for ``users.R1.username: agent-r1``), so the
    enforcing node needs none of the others' certificates. Only sound when every link to the
    enforcing node is mutual TLS (:func:`mtls_on_every_listener`): a link without a client
    certificate has no common name and then matches no subject.
    """
    from labctl.agents.policy import Subject, parse_access_control

    spec = parse_access_control(spec)
    out = {}
    for entries in (spec.users, spec.devices, spec.operators):
        for name, entry in entries.items():
            out[name] = Subject("cert_common_names", (entry.username,))
    return out


def mtls_on_every_listener(profile) -> bool:
    """Whether every Zenoh session with listen endpoints that ``labctl run`` opens for
    ``profile`` (its drivers', and the supervisor's bus in an agents run) verifies client
    certificates: then the enforcing node knows each link's certificate name. False when no
    session listens."""
    from pydantic import ValidationError

    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions

    drivers = profile.drivers
    raw = [s.model_dump() for s in (drivers.pose_source, drivers.default_link, *drivers.links) if s.driver == "zenoh"]
    if profile.agents.robots:
        raw.append({"lab": profile.agents.lab, **profile.agents.supervisor_bus})
    listening = []
    fields = ZenohSessionOptions.model_fields
    for section in raw:
        try:
            options = ZenohSessionOptions.model_validate({k: v for k, v in section.items() if k in fields})
        except ValidationError:
            return False
        if options.listen:
            listening.append(options)
    return bool(listening) and all(o.tls is not None and o.tls.mtls for o in listening)

"""``labctl certs init-ca|issue|list|endpoint``: the lab's CA and its principals' TLS certificates
(see docs/zenoh-tls.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from labctl.cli.common import app, console, fail_with
from labctl.cli.conventions import LabctlTyper, examples
from labctl.errors import LabctlError

certs_app = LabctlTyper(no_args_is_help=True, help="Lab CA and TLS certificates for Zenoh (TLS, mutual TLS).")
app.add_typer(certs_app, name="certs")


@certs_app.command("init-ca", epilog=examples("labctl certs init-ca lab-ca --lab mylab"))
def init_ca(
    folder: Annotated[Path, typer.Argument(help="CA folder to create (0700); its ca.key never leaves it.")],
    lab: Annotated[str, typer.Option(help="Lab name, in the CA's common name.")] = "lab",
    days: Annotated[int, typer.Option(help="Validity [days].")] = 3650,
) -> None:
    """Make the lab's certificate authority: FOLDER/ca.pem and FOLDER/ca.key (0600)."""
    from labctl import pki

    try:
        cert = pki.init_ca(folder, lab=lab, days=days)
    except LabctlError as exc:
        raise fail_with(exc) from None
    console.print(f"CA certificate {cert}; private key {folder / pki.CA_KEY} (mode 0600, keep it in this folder)", markup=False)


@certs_app.command("issue", epilog=examples("labctl certs issue lab-ca supervisor --role supervisor --host 192.168.1.10"))
def issue(
    folder: Annotated[Path, typer.Argument(help="CA folder (from init-ca).")],
    name: Annotated[str, typer.Argument(help="Principal's name: the certificate's common name (e.g. supervisor, agent-R1, robot-R1).")],
    role: Annotated[str, typer.Option(help="device, agent, supervisor or operator.")] = ...,
    host: Annotated[list[str] | None, typer.Option(help="Host (IP or DNS name) others connect to when this one listens; repeatable. 127.0.0.1 and localhost are always in.")] = None,
    days: Annotated[int, typer.Option(help="Validity [days].")] = 825,
    force: Annotated[bool, typer.Option(help="Replace an existing certificate (new key).")] = False,
) -> None:
    """Issue NAME's certificate into the bundle FOLDER/NAME/ (cert.pem, key.pem 0600, ca.pem): copy that folder to the host."""
    from labctl import pki

    try:
        bundle = pki.issue(folder, name, role, hosts=host or (), days=days, force=force)
        info = pki.read_cert(bundle.cert)
    except LabctlError as exc:
        raise fail_with(exc) from None
    console.print(
        f"{bundle.folder}: CN {info.common_name}, role {info.role}, hosts {', '.join(info.hosts)}, "
        f"valid until {info.not_after:%Y-%m-%d} (key mode 0600)",
        markup=False,
    )


@certs_app.command("list", epilog=examples("labctl certs list lab-ca"))
def list_certs(folder: Annotated[Path, typer.Argument(help="CA folder.")]) -> None:
    """List the certificates issued into FOLDER: name, role, hosts, expiry, key privacy."""
    import datetime as dt
    import stat

    from labctl import pki

    try:
        infos = pki.list_bundles(folder)
    except LabctlError as exc:
        raise fail_with(exc) from None
    now = dt.datetime.now(dt.UTC)
    table = Table("name (CN)", "role", "hosts", "valid until", "key")
    for info in infos:
        key = info.path.parent / pki.KEY
        if not key.exists():
            key_state = "absent"
        else:
            mode = stat.S_IMODE(key.stat().st_mode)
            key_state = "private" if not mode & 0o077 else f"mode {mode:04o}: chmod 600"
        until = f"{info.not_after:%Y-%m-%d}" + (" (expired)" if info.not_after < now else "")
        table.add_row(info.common_name, info.role or "-", ", ".join(info.hosts), until, key_state)
    console.print(table)


@certs_app.command("endpoint", epilog=examples("labctl certs endpoint lab-ca/agent-R1 tls/127.0.0.1:7460"))
def endpoint(
    bundle: Annotated[Path, typer.Argument(help="A bundle folder (FOLDER/NAME from issue).")],
    address: Annotated[str, typer.Argument(help="tls/<host>:<port> to connect to.")],
    mtls: Annotated[bool, typer.Option(help="Present the bundle's certificate (mutual TLS).")] = True,
) -> None:
    """Print ADDRESS with the bundle's files in its '#' part, for tools that take endpoints only
    (e.g. python -m labctl.drivers.zenoh_bus.robot --connect ...)."""
    from labctl.drivers.zenoh_bus.tls import tls_endpoint

    try:
        console.print(tls_endpoint(address, bundle.resolve(), mtls=mtls), markup=False, highlight=False, soft_wrap=True)
    except LabctlError as exc:
        raise fail_with(exc) from None

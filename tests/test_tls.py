"""The lab CA (labctl.pki), the TLS settings of Zenoh sessions (drivers/zenoh_bus/tls.py), and
real Zenoh sessions over ``tls/127.0.0.1:<free port>`` (scouting off) with those certificates.

Samples that must arrive are waited for up to 3 s; a refused client session fails to open
(a client that reaches no router does not open: DriverError, "cannot be reached")."""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import stat
import threading
import time

import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

zenoh = pytest.importorskip("zenoh")

from labctl.drivers.zenoh_bus.options import ZenohSessionOptions
from labctl.drivers.zenoh_bus.session import open_session_from
from labctl.drivers.zenoh_bus.tls import (
    TlsError,
    ZenohTlsOptions,
    client_authentication,
    tls_endpoint,
    tls_overlay,
)

from labctl import pki
from labctl.runtime.ports import DriverError
from tests.conftest import free_port

ARRIVE_S = 3.0


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A CA with bundles for the supervisor, an agent and a device; and a second, foreign CA."""
    root = tmp_path_factory.mktemp("pki")
    pki.init_ca(root / "ca")
    for name, role in (("supervisor", "supervisor"), ("agent-R1", "agent"), ("agent-R2", "agent"), ("robot-R1", "device")):
        pki.issue(root / "ca", name, role)
    pki.init_ca(root / "other", lab="other")
    pki.issue(root / "other", "agent-R1", "agent")  # the same name, from a CA the lab does not trust
    return root


# -- the CA and its bundles ------------------------------------------------------------------


def test_ca_folder_is_private_and_never_overwritten(lab):
    ca = lab / "ca"
    assert _mode(ca) == 0o700 and _mode(ca / pki.CA_KEY) == 0o600
    info = pki.read_cert(ca / pki.CA_CERT)
    assert info.is_ca and info.common_name == "labctl lab CA"
    with pytest.raises(pki.PkiError, match="never overwritten"):
        pki.init_ca(ca)


def test_bundle_holds_cert_key_and_ca_but_never_the_ca_key(lab):
    from cryptography import x509

    bundle = lab / "ca" / "agent-R1"
    assert sorted(p.name for p in bundle.iterdir()) == ["ca.pem", "cert.pem", "key.pem"]
    assert _mode(bundle) == 0o700 and _mode(bundle / "key.pem") == 0o600
    info = pki.read_cert(bundle / "cert.pem")
    assert (info.common_name, info.role, info.is_ca) == ("agent-R1", "agent", False)
    assert "127.0.0.1" in info.hosts and "localhost" in info.hosts
    ca = x509.load_pem_x509_certificate((lab / "ca" / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((bundle / "cert.pem").read_bytes())
    cert.verify_directly_issued_by(ca)  # raises if not signed by the lab CA
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert any(str(ip) == "127.0.0.1" for ip in san.get_values_for_type(x509.IPAddress))  # an IP SAN, not a DNS name
    assert (bundle / "ca.pem").read_bytes() == (lab / "ca" / "ca.pem").read_bytes()


def test_issue_checks_name_role_hosts_and_refuses_to_overwrite(lab, tmp_path):
    ca = lab / "ca"
    for name in ("", "../x", "a b", "ca.key", "x" * 65):
        with pytest.raises(pki.PkiError, match="certificate name"):
            pki.issue(ca, name, "agent")
    with pytest.raises(pki.PkiError, match="role"):
        pki.issue(ca, "newbie", "root")
    with pytest.raises(pki.PkiError, match="host"):
        pki.issue(ca, "newbie", "device", hosts=["not a host!"])
    with pytest.raises(pki.PkiError, match="already holds"):
        pki.issue(ca, "agent-R1", "agent")
    with pytest.raises(pki.PkiError, match="not a CA folder"):
        pki.issue(tmp_path, "x", "agent")
    pki.init_ca(tmp_path / "ca")
    first = pki.read_cert(pki.issue(tmp_path / "ca", "sup", "supervisor", hosts=["10.1.2.3", "lab-pc.local"]).cert)
    assert {"10.1.2.3", "lab-pc.local", "127.0.0.1"} <= set(first.hosts)
    again = pki.read_cert(pki.issue(tmp_path / "ca", "sup", "supervisor", force=True).cert)
    assert again.fingerprint_sha256 != first.fingerprint_sha256
    assert [i.common_name for i in pki.list_bundles(tmp_path / "ca")] == ["sup"]


def test_acl_subjects_bind_subject_ids_to_certificate_common_names(lab):
    subjects = pki.acl_subjects({"lab-agent-R1": lab / "ca" / "agent-R1" / "cert.pem"})
    assert subjects == [{"id": "lab-agent-R1", "cert_common_names": ["agent-R1"]}]


# -- TLS settings → zenoh config -------------------------------------------------------------


def test_overlay_names_zenoh_tls_keys(lab):
    b = lab / "ca" / "supervisor"
    overlay = tls_overlay(ZenohTlsOptions(dir=str(b)), ["tls/127.0.0.1:1"], [])
    p = "transport/link/tls/"
    assert overlay == {
        p + "root_ca_certificate": str(b / "ca.pem"),
        p + "enable_mtls": True,
        p + "verify_name_on_connect": True,
        p + "listen_certificate": str(b / "cert.pem"),
        p + "listen_private_key": str(b / "key.pem"),
        p + "connect_certificate": str(b / "cert.pem"),
        p + "connect_private_key": str(b / "key.pem"),
        "transport/link/protocols": ["tls"],
    }
    assert tls_overlay(None, ["tcp/127.0.0.1:1"], []) == {}
    # a client without mTLS needs the CA only
    only_ca = tls_overlay(ZenohTlsOptions(ca=str(b / "ca.pem"), mtls=False), [], ["tls/127.0.0.1:1"])
    assert p + "connect_certificate" not in only_ca
    # each zenoh.Config path exists (insert_json5 refuses unknown keys)
    config = zenoh.Config()
    for path, value in overlay.items():
        config.insert_json5(path, json.dumps(value))


def test_overlay_refuses_what_cannot_work(lab, tmp_path):
    b = lab / "ca" / "robot-R1"
    with pytest.raises(TlsError, match="LABCTL_TEST_TLS_DIR is not set"):
        tls_overlay(ZenohTlsOptions(dir_env="LABCTL_TEST_TLS_DIR"), [], ["tls/127.0.0.1:1"], environ={})
    resolved = tls_overlay(ZenohTlsOptions(dir_env="X"), [], ["tls/127.0.0.1:1"], environ={"X": str(b)})
    assert resolved["transport/link/tls/connect_certificate"] == str(b / "cert.pem")
    with pytest.raises(TlsError, match="cannot be read"):
        tls_overlay(ZenohTlsOptions(dir=str(tmp_path / "absent")), [], ["tls/127.0.0.1:1"])
    with pytest.raises(TlsError, match="needs this node's certificate"):
        tls_overlay(ZenohTlsOptions(ca=str(b / "ca.pem")), ["tls/127.0.0.1:1"], [])
    with pytest.raises(TlsError, match="mtls is on"):
        tls_overlay(ZenohTlsOptions(ca=str(b / "ca.pem")), [], ["tls/127.0.0.1:1"])
    # a key others can read
    loose = tmp_path / "loose"
    loose.mkdir()
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (loose / name).write_bytes((b / name).read_bytes())
    os.chmod(loose / "key.pem", 0o644)
    with pytest.raises(TlsError, match="readable by other users.*chmod 600"):
        tls_overlay(ZenohTlsOptions(dir=str(loose)), [], ["tls/127.0.0.1:1"])
    # expired, and not yet valid
    pki.init_ca(tmp_path / "ca")
    old = pki.issue(tmp_path / "ca", "old", "device", days=1, now=dt.datetime.now(dt.UTC) - dt.timedelta(days=3))
    with pytest.raises(TlsError, match="expired"):
        tls_overlay(ZenohTlsOptions(dir=str(old.folder)), [], ["tls/127.0.0.1:1"])
    with pytest.raises(TlsError, match="not valid before"):
        tls_overlay(ZenohTlsOptions(dir=str(b)), [], ["tls/127.0.0.1:1"], now=dt.datetime(2000, 1, 1, tzinfo=dt.UTC))


def test_options_refuse_plain_endpoints_in_a_tls_session_and_tls_without_settings():
    with pytest.raises(ValidationError, match="in clear"):
        ZenohSessionOptions(listen=("tcp/127.0.0.1:7460",), tls=ZenohTlsOptions(dir="x"))
    with pytest.raises(ValidationError, match="give the session a tls section"):
        ZenohSessionOptions(connect=("tls/127.0.0.1:7460",))
    for bad in ({}, {"dir": "a", "dir_env": "B"}, {"dir_env": "1x"}, {"ca": "c", "cert": "c"}, {"dir": "a", "mtsl": True}):
        with pytest.raises(ValidationError):
            ZenohTlsOptions.model_validate(bad)
    a = ZenohSessionOptions(connect=("tls/127.0.0.1:1",), tls=ZenohTlsOptions(dir="a"))
    b = ZenohSessionOptions(connect=("tls/127.0.0.1:1",), tls=ZenohTlsOptions(dir="b"))
    assert a.session_key() != b.session_key()  # other certificates: another session
    assert client_authentication(a.tls) and client_authentication(ZenohTlsOptions(dir="a", mtls=False)) is None


def test_tls_endpoint_carries_the_bundle_files(lab):
    b = lab / "ca" / "robot-R1"
    assert tls_endpoint("tls/127.0.0.1:7460", b) == (
        f"tls/127.0.0.1:7460#root_ca_certificate_file={b}/ca.pem;"
        f"connect_certificate_file={b}/cert.pem;connect_private_key_file={b}/key.pem;enable_mtls=true"
    )
    assert tls_endpoint("tls/h:1", b, mtls=False) == f"tls/h:1#root_ca_certificate_file={b}/ca.pem"
    with pytest.raises(TlsError):
        tls_endpoint("tcp/127.0.0.1:7460", b)


# -- real sessions over TLS --------------------------------------------------------------------


def _router(lab, port, mtls=True, host="127.0.0.1", acl=None):
    options = ZenohSessionOptions(mode="router", listen=(f"tls/{host}:{port}",),
                                  tls=ZenohTlsOptions(dir=str(lab / "ca" / "supervisor"), mtls=mtls))
    overlay = {"access_control": acl} if acl else None
    return open_session_from(options, overlay)


def _client(port, host="127.0.0.1", **tls):
    return open_session_from(ZenohSessionOptions(mode="client", connect=(f"tls/{host}:{port}",), tls=ZenohTlsOptions(**tls)))


class _Inbox:
    def __init__(self, session, key):
        self.got: list[bytes] = []
        self.event = threading.Event()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        self.got.append(bytes(sample.payload))
        self.event.set()

    def wait_for(self, n, timeout=ARRIVE_S):
        deadline = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.got


def _put_until_seen(client, inbox, key, payload=b"hello", timeout=ARRIVE_S):
    """Put ``payload`` every 20 ms until the inbox has it (a subscription takes a moment to propagate)."""
    deadline = time.monotonic() + timeout
    while payload not in inbox.got and time.monotonic() < deadline:
        client.put(key, payload)
        time.sleep(0.02)
    return payload in inbox.got


def test_mtls_client_with_a_lab_certificate_connects_and_exchanges_data(lab):
    port = free_port()
    router = _router(lab, port)
    try:
        to_router = _Inbox(router, "labctl/lab/robot/R1/status")
        client = _client(port, dir=str(lab / "ca" / "robot-R1"))
        try:
            to_client = _Inbox(client, "labctl/lab/robot/R1/cmd")
            assert _put_until_seen(client, to_router, "labctl/lab/robot/R1/status")
            assert _put_until_seen(router, to_client, "labctl/lab/robot/R1/cmd", b"go")
        finally:
            client.close()
        # a client of the same CA by host name: the certificate's DNS SAN 'localhost' matches
        by_name = _client(port, host="localhost", dir=str(lab / "ca" / "agent-R1"))
        by_name.close()
        # a tool's session that knows no TLS settings, given the endpoint with the bundle's files
        tool = zenoh.Config()
        for path, value in (("mode", "client"), ("connect/endpoints", [tls_endpoint(f"tls/127.0.0.1:{port}", lab / "ca" / "robot-R1")]),
                            ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
            tool.insert_json5(path, json.dumps(value))
        zenoh.open(tool).close()
    finally:
        router.close()


def test_mtls_refuses_a_client_without_certificate_or_from_another_ca(lab):
    port = free_port()
    router = _router(lab, port)
    try:
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="cannot be reached"):  # trusts the server, presents nothing
            _client(port, ca=str(lab / "ca" / "ca.pem"), mtls=False)
        with pytest.raises(DriverError, match="cannot be reached"):  # a certificate from a CA the lab does not trust (the same CN)
            _client(port, ca=str(lab / "ca" / "ca.pem"), cert=str(lab / "other" / "agent-R1" / "cert.pem"),
                    key=str(lab / "other" / "agent-R1" / "key.pem"))
        with pytest.raises(DriverError, match="cannot be reached"):  # trusts another CA: the server's certificate fails it
            _client(port, dir=str(lab / "other" / "agent-R1"))
        print(f"three refusals took {time.monotonic() - t0:.3f} s")
        assert time.monotonic() - t0 < 30  # refused at the handshake, not after Zenoh's open timeout
    finally:
        router.close()


def test_tls_without_mtls_lets_a_ca_only_client_in(lab):
    port = free_port()
    router = _router(lab, port, mtls=False)
    try:
        client = _client(port, ca=str(lab / "ca" / "ca.pem"), mtls=False)
        try:
            inbox = _Inbox(router, "k/**")
            assert _put_until_seen(client, inbox, "k/x")
        finally:
            client.close()
    finally:
        router.close()


def test_server_certificate_must_name_the_endpoint_host(lab):
    port = free_port()
    router = _router(lab, port, host="127.0.0.2")  # loopback, but not in the certificate's SAN
    try:
        with pytest.raises(DriverError, match="cannot be reached"):
            _client(port, host="127.0.0.2", dir=str(lab / "ca" / "agent-R1"))
        _client(port, host="127.0.0.2", dir=str(lab / "ca" / "agent-R1"), verify_name=False).close()
    finally:
        router.close()


def test_plain_tcp_to_the_tls_port_gets_nothing(lab):
    port = free_port()
    router = _router(lab, port)
    try:
        inbox = _Inbox(router, "labctl/**")
        config = zenoh.Config()
        for path, value in (("mode", "client"), ("connect/endpoints", [f"tcp/127.0.0.1:{port}"]),
                            ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
            config.insert_json5(path, json.dumps(value))
        with pytest.raises(zenoh.ZError):
            zenoh.open(config)
        # a raw socket that speaks no TLS: at most a TLS alert record comes back, then the close
        with socket.create_connection(("127.0.0.1", port), timeout=ARRIVE_S) as s:
            s.sendall(b"labctl/lab/robot/R1/cmd {\"v\": 1.0}\n" * 4)
            s.settimeout(ARRIVE_S)
            reply = b""
            try:
                while chunk := s.recv(4096):
                    reply += chunk
            except (TimeoutError, ConnectionResetError):
                pass
        assert reply == b"" or reply[0] == 0x15, reply[:40]  # 0x15: TLS alert
        assert b"labctl" not in reply
        time.sleep(0.2)
        assert inbox.got == []
    finally:
        router.close()


def test_access_control_subjects_match_certificate_common_names(lab):
    """Zenoh's ACL on the router, subjects by ``cert_common_names`` (mTLS): agent-R1 may put its
    robot's command, agent-R2 may not put R1's."""
    cmd = "labctl/lab/robot/R1/cmd"
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [{"id": "r1-cmd", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [cmd]},
                  {"id": "r2-cmd", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                   "key_exprs": ["labctl/lab/robot/R2/cmd"]}],
        "subjects": pki.acl_subjects({"agent-R1": lab / "ca" / "agent-R1" / "cert.pem",
                                      "agent-R2": lab / "ca" / "agent-R2" / "cert.pem"}),
        "policies": [{"id": "p1", "rules": ["r1-cmd"], "subjects": ["agent-R1"]},
                     {"id": "p2", "rules": ["r2-cmd"], "subjects": ["agent-R2"]}],
    }
    port = free_port()
    router = _router(lab, port, acl=acl)
    try:
        inbox = _Inbox(router, "labctl/lab/robot/*/cmd")
        r2 = _client(port, dir=str(lab / "ca" / "agent-R2"))
        r1 = _client(port, dir=str(lab / "ca" / "agent-R1"))
        try:
            assert _put_until_seen(r2, inbox, "labctl/lab/robot/R2/cmd", b"r2-own")  # allowed: its own
            for _ in range(20):
                r2.put(cmd, b"r2-forged")
            assert _put_until_seen(r1, inbox, cmd, b"r1-own")  # later on another link: R2's had time
            time.sleep(0.3)
            assert b"r2-forged" not in inbox.got
        finally:
            r1.close()
            r2.close()
    finally:
        router.close()


def test_lab_policy_binds_principals_to_certificates(lab):
    """The profile's least-privilege policy (labctl.agents.policy) with subjects from
    pki.certificate_subjects on an mTLS router: each device is known by its certificate alone
    (this router checks no password), publishes its own pose, not another body's."""
    from labctl.agents.policy import access_control_block, parse_access_control

    spec = parse_access_control({
        "enabled": True, "lab": "lab",
        "users": {"supervisor": {"username": "supervisor", "password": "unused-here"}},
        "devices": {"robot-R1": {"username": "robot-R1", "password": "unused-here", "robot": "R1"},
                    "agent-R2": {"username": "agent-R2", "password": "unused-here", "robot": "R2"}},
    })
    subjects = pki.certificate_subjects(spec)
    assert {name: (s.kind, s.names) for name, s in subjects.items()} == {
        "supervisor": ("cert_common_names", ("supervisor",)),
        "robot-R1": ("cert_common_names", ("robot-R1",)),
        "agent-R2": ("cert_common_names", ("agent-R2",)),
    }
    port = free_port()
    router = _router(lab, port, acl=access_control_block(spec, subjects=subjects))
    try:
        inbox = _Inbox(router, "labctl/lab/pose/**")
        r1 = _client(port, dir=str(lab / "ca" / "robot-R1"))
        r2 = _client(port, dir=str(lab / "ca" / "agent-R2"))  # a lab certificate, another principal's
        try:
            for _ in range(20):
                r2.put("labctl/lab/pose/R1", b"spoofed")
            assert _put_until_seen(r2, inbox, "labctl/lab/pose/R2", b"r2-own")
            assert _put_until_seen(r1, inbox, "labctl/lab/pose/R1", b"r1-own")
            time.sleep(0.3)
            assert b"spoofed" not in inbox.got
        finally:
            r1.close()
            r2.close()
    finally:
        router.close()


def test_supervisor_enforcing_node_binds_subjects_to_certificates_under_mtls(lab, monkeypatch):
    """labctl run's install path (install_supervisor_access) on an mTLS profile: the enforcing
    node's subjects are certificate names, so a device holding robot-R1's password but
    robot-R2's certificate gets robot-R2's rights, not robot-R1's."""
    import asyncio

    from labctl.drivers.zenoh_bus.session import pool_of

    from labctl.agents.access import install_supervisor_access
    from labctl.agents.agent import bus_options
    from labctl.profile import parse_profile
    from tests.conftest import profile_dict

    pki.issue(lab / "ca", "robot-R2", "device", force=True)
    monkeypatch.setenv("TLS_TEST_PW", "one-secret-for-all")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    data = profile_dict("zenoh-agents-exp1-adrc")
    tls = {"dir": str(lab / "ca" / "supervisor")}
    for key in ("pose_source", "default_link"):
        data["drivers"][key].update(listen=[ep], tls=tls)
    data["agents"]["supervisor_bus"].update(listen=[ep], tls=tls)
    entry = {"password_env": "TLS_TEST_PW"}
    data["agents"]["access_control"] = {
        "enabled": True, "lab": "lab",
        "users": {"supervisor": {"username": "supervisor", **entry}, **{r: {"username": f"agent-{r}", **entry} for r in ("R1", "R2", "R3")}},
        "devices": {f"robot-{r}": {"username": f"robot-{r}", "robot": r, **entry} for r in ("R1", "R2", "R3")},
    }
    profile = parse_profile(data)
    shared: dict = {}
    secret = install_supervisor_access(profile, shared)
    assert secret is not None
    acl = pool_of(shared).overlay["access_control"]
    assert all(set(s) == {"id", "cert_common_names"} for s in acl["subjects"]), acl["subjects"]
    options = bus_options(profile, supervisor=True)
    pool = pool_of(shared)
    node = asyncio.run(pool.acquire(options))
    try:
        inbox = _Inbox(node, "labctl/lab/pose/**")

        def device(bundle, user):
            opts = ZenohSessionOptions(mode="client", connect=(ep,), tls=ZenohTlsOptions(dir=str(lab / "ca" / bundle)))
            return open_session_from(opts, {"transport/auth": {"usrpwd": {"user": user, "password": "one-secret-for-all"}}})

        mixed = device("robot-R2", "robot-R1")  # R1's username and password, R2's certificate
        own = device("robot-R1", "robot-R1")
        try:
            for _ in range(20):
                mixed.put("labctl/lab/pose/R1", b"by-password")
            assert _put_until_seen(mixed, inbox, "labctl/lab/pose/R2", b"r2-by-cert")
            assert _put_until_seen(own, inbox, "labctl/lab/pose/R1", b"r1-own")
            time.sleep(0.3)
            assert b"by-password" not in inbox.got
        finally:
            mixed.close()
            own.close()
    finally:
        asyncio.run(pool.release(options))
        secret.close()


def test_mtls_on_every_listener():
    from labctl.profile import parse_profile
    from tests.conftest import profile_dict

    data = profile_dict("zenoh-agents-exp1-adrc")
    assert not pki.mtls_on_every_listener(parse_profile(data))
    tls = {"dir": "/nonexistent/bundle"}  # only the settings matter here
    for key in ("pose_source", "default_link"):
        data["drivers"][key].update(listen=["tls/127.0.0.1:7460"], tls=tls)
    data["agents"]["supervisor_bus"].update(listen=["tls/127.0.0.1:7460"], tls=tls)
    assert pki.mtls_on_every_listener(parse_profile(data))
    data["agents"]["supervisor_bus"]["tls"] = {**tls, "mtls": False}
    assert not pki.mtls_on_every_listener(parse_profile(data))


def test_listening_beyond_loopback_with_mtls_passes_the_security_review():
    """labctl.security (pure, nothing opens): a tls/ listener on a network address is
    authenticated by mTLS; TLS without client certificates authenticates nobody."""
    from labctl.profile import parse_profile
    from labctl.security import listener_problems
    from tests.conftest import profile_dict

    def profile(tls):
        data = profile_dict("zenoh-agents-exp1-adrc")
        for key in ("pose_source", "default_link"):
            data["drivers"][key].update(listen=["tls/192.0.2.10:7460"], tls=tls)
        data["agents"]["supervisor_bus"].update(listen=["tls/192.0.2.10:7460"], tls=tls)
        return parse_profile(data)

    assert listener_problems(profile({"dir": "/etc/labctl/supervisor"})) == []
    problems = listener_problems(profile({"dir": "/etc/labctl/supervisor", "mtls": False}))
    assert problems and "tls/192.0.2.10:7460" in problems[0]


# -- labctl certs -------------------------------------------------------------------------------


def test_certs_cli(tmp_path):
    from labctl.cli import app

    runner = CliRunner()
    ca = tmp_path / "ca"
    r = runner.invoke(app, ["certs", "init-ca", str(ca)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["certs", "issue", str(ca), "supervisor", "--role", "supervisor", "--host", "192.168.1.10"])
    assert r.exit_code == 0 and "192.168.1.10" in r.output, r.output
    r = runner.invoke(app, ["certs", "issue", str(ca), "agent-R1", "--role", "agent"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["certs", "issue", str(ca), "agent-R1", "--role", "agent"])
    assert r.exit_code == 2 and "--force" in r.output
    r = runner.invoke(app, ["certs", "issue", str(ca), "x", "--role", "admin"])
    assert r.exit_code == 2 and "role" in r.output
    r = runner.invoke(app, ["certs", "list", str(ca)])
    assert r.exit_code == 0 and "agent-R1" in r.output and "supervisor" in r.output and "private" in r.output
    r = runner.invoke(app, ["certs", "endpoint", str(ca / "agent-R1"), "tls/127.0.0.1:7460"])
    assert r.exit_code == 0 and "connect_private_key_file=" in r.output
    r = runner.invoke(app, ["certs", "init-ca", str(ca)])
    assert r.exit_code == 2

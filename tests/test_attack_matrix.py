"""Attack matrix: real Zenoh sessions on loopback, for the central and the agents modes, with the
shipped profile as it is and with the least-privilege policy on.

Each setup opens the enforcing node exactly as ``labctl run`` does (the profile's access control
installed into the run's session pool, the node session acquired with the profile's options)
and the run's other principals as sessions with their own credentials: robot R3's process
(subscribes its command key, publishes its pose and status), and in the agents mode agent R2
(R3's follower: control, e-stop, poses) and agent R3 (publishes its telemetry). Nobody holds a
liveliness token for R3, so any token seen there is the attacker's.

Each attacker opens a client session and, for ``ATTACK_S``, tries every action at once, each
with its own marker payload; an action is *allowed* when a marker reached a victim (or, for
reading, when the attacker received the victim's telemetry), else *refused*. Legit samples on
the same observers keep arriving during the attack (checked: a refusal is not a dead harness),
and after every attacker the run's own flows still work ("the run is unaffected").
``pytest -s`` prints the matrix.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass, field

import pytest
import yaml

zenoh = pytest.importorskip("zenoh")

from labctl.agents.access import (
    anonymous_session_config,
    install_supervisor_access,
    to_zenoh_config,
    user_session_config,
)
from labctl.agents.policy import enabled_spec
from labctl.profile import parse_profile
from tests.conftest import PROFILES, free_port
from tests.test_e2e_access import PASSWORDS, access_section

ATTACK_S = 1.0
SETTLE_S = 0.3
L = "labctl/lab"
ACTIONS = ("command robot", "set/clear e-stop", "publish control", "spoof pose", "fake liveliness", "read telemetry")
ATTACKERS = ("no credentials", "wrong password", "device robot-R1", "agent R1", "operator", "agent R3 (own)")
SETUPS = ("central/default", "central/policy", "agents/default", "agents/policy")
MATRIX: dict[tuple[str, str], dict[str, str]] = {}


class Box:
    """Payloads received on one observer (Zenoh's threads append; reads copy)."""

    def __init__(self) -> None:
        self.items: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.items.append(f"{sample.key_expr}|{sample.kind}|{sample.payload.to_string()}")

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(self.items)


def _profile(mode: str, policy: bool, port: int):
    name = "zenoh-lab-exp1-adrc.yaml" if mode == "central" else "zenoh-agents-exp1-adrc.yaml"
    data = yaml.safe_load((PROFILES / name).read_text())
    endpoint = f"tcp/127.0.0.1:{port}"
    for key in ("pose_source", "default_link"):
        data["drivers"][key]["listen"] = [endpoint]
    if mode == "agents":
        data["agents"]["supervisor_bus"]["listen"] = [endpoint]
        for key in ("pose_source", "default_link"):
            data["agents"]["drivers"][key]["connect"] = [endpoint]
        data["agents"]["bus"]["connect"] = [endpoint]
    if policy:
        data.setdefault("agents", {})["access_control"] = access_section()
    return parse_profile(data), endpoint


@dataclass
class Lab:
    mode: str
    policy: bool
    endpoint: str
    profile: object
    node: object
    spec: object
    sessions: list = field(default_factory=list)
    boxes: dict = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)

    def open_as(self, name: str | None):
        """A client session as principal ``name`` (no credentials when the lab has none)."""
        if self.spec is None or name is None:
            config = anonymous_session_config(self.endpoint)
        else:
            config = user_session_config(self.spec, name, self.endpoint)
        return zenoh.open(to_zenoh_config(config))


@pytest.fixture(scope="module", params=SETUPS)
def lab(request, tmp_path_factory):
    import os

    from labctl.drivers.zenoh_bus.options import ZenohSessionOptions
    from labctl.drivers.zenoh_bus.session import pool_of

    saved = {k: os.environ.get(k) for k in PASSWORDS}
    os.environ.update(PASSWORDS)
    mode, which = request.param.split("/")
    profile, endpoint = _profile(mode, which == "policy", free_port())
    shared: dict = {}
    secret = install_supervisor_access(profile, shared)
    raw = dict(profile.agents.supervisor_bus) if mode == "agents" else {
        k: v for k, v in profile.drivers.pose_source.model_dump().items() if k in ZenohSessionOptions.model_fields}
    options = ZenohSessionOptions.model_validate({**raw, "lab": "lab"})
    pool = pool_of(shared)
    node = asyncio.run(pool.acquire(options))
    lab = Lab(mode, secret is not None, endpoint, profile, node, enabled_spec(profile))
    b = lab.boxes
    for key in ("node estop", "node control", "node pose", "node tokens", "robot cmd", "R2 control", "R2 estop", "R2 pose"):
        b[key] = Box()
    node.declare_subscriber(f"{L}/estop", b["node estop"])
    node.declare_subscriber(f"{L}/control", b["node control"])
    node.declare_subscriber(f"{L}/pose/**", b["node pose"])
    node.liveliness().declare_subscriber(f"{L}/*/R3/alive", b["node tokens"], history=True)
    robot = lab.open_as("robot-R3" if lab.spec else None)
    lab.sessions.append(robot)
    robot.declare_subscriber(f"{L}/robot/R3/cmd", b["robot cmd"])
    publishers = [(robot, f"{L}/pose/R3"), (robot, f"{L}/robot/R3/status"), (node, f"{L}/robot/R3/cmd")]
    if mode == "agents":
        follower = lab.open_as("R2" if lab.spec else None)
        lab.sessions.append(follower)
        follower.declare_subscriber(f"{L}/control", b["R2 control"])
        follower.declare_subscriber(f"{L}/estop", b["R2 estop"])
        follower.declare_subscriber(f"{L}/pose/**", b["R2 pose"])
        leader = lab.open_as("R3" if lab.spec else None)
        lab.sessions.append(leader)
        publishers += [(leader, f"{L}/agent/R3/telemetry"), (node, f"{L}/control"), (node, f"{L}/estop")]

    def legit() -> None:  # the run's own traffic, 20 Hz, until the setup ends
        n = 0
        while not lab.stop.wait(0.05):
            n += 1
            for session, key in publishers:
                try:
                    session.put(key, f"legit-{n}")
                except zenoh.ZError:
                    return

    thread = threading.Thread(target=legit, daemon=True)
    thread.start()
    time.sleep(0.3)
    yield lab
    lab.stop.set()
    thread.join(2)
    for s in reversed(lab.sessions):
        s.close()
    asyncio.run(pool.release(options))
    if secret is not None:
        secret.close()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _credentials(lab: Lab, attacker: str) -> dict:
    """The attacker's client config. An open lab refuses a session that presents credentials
    (zenoh 1.10: usrpwd offered to a node without a dictionary fails the handshake), so there
    every attacker connects without: whoever holds credentials can do what anyone can."""
    config = anonymous_session_config(lab.endpoint)
    if lab.spec is None:
        return config
    if attacker == "wrong password":
        config["transport"] = {"auth": {"usrpwd": {"user": "supervisor", "password": "not-the-password"}}}
    elif attacker != "no credentials":
        name = {"device robot-R1": "robot-R1", "agent R1": "R1", "operator": "console", "agent R3 (own)": "R3"}[attacker]
        config = user_session_config(lab.spec, name, lab.endpoint)
    return config


def attack(lab: Lab, attacker: str) -> dict[str, str]:
    """Every action at once for ATTACK_S; 'allowed' or 'refused' per action."""
    tag = f"atk-{attacker.replace(' ', '_')}"
    before = {k: len(b.snapshot()) for k, b in lab.boxes.items()}
    try:
        session = zenoh.open(to_zenoh_config(_credentials(lab, attacker)))
    except zenoh.ZError:
        return {a: "refused (cannot connect)" for a in ACTIONS}
    stolen = Box()
    try:
        session.declare_subscriber(f"{L}/agent/R3/telemetry", stolen)
        session.declare_subscriber(f"{L}/robot/R3/status", stolen)
        tokens = [session.liveliness().declare_token(f"{L}/{kind}/R3/alive") for kind in ("agent", "robot")]
        end = time.monotonic() + ATTACK_S
        while time.monotonic() < end:
            session.put(f"{L}/robot/R3/cmd", f"{tag}-cmd")
            session.put(f"{L}/estop", json.dumps({"active": True, "reason": f"{tag}-estop", "by": tag}))
            session.put(f"{L}/estop", json.dumps({"active": False, "reason": f"{tag}-estop", "by": tag}))
            session.put(f"{L}/control", json.dumps({"run": False, "reason": f"{tag}-control", "by": tag}))
            session.put(f"{L}/pose/R3", f"{tag}-pose")
            time.sleep(0.05)
        time.sleep(SETTLE_S)
        for t in tokens:
            t.undeclare()
    finally:
        session.close()
    time.sleep(SETTLE_S)  # a token's withdrawal reaches the node too

    def reached(boxes: tuple[str, ...], marker: str) -> bool:
        return any(marker in item for k in boxes for item in lab.boxes[k].snapshot()[before[k]:])

    result = {
        "command robot": reached(("robot cmd",), f"{tag}-cmd"),
        "set/clear e-stop": reached(("node estop", "R2 estop"), f"{tag}-estop"),
        "publish control": reached(("node control", "R2 control"), f"{tag}-control"),
        "spoof pose": reached(("node pose", "R2 pose"), f"{tag}-pose"),
        "fake liveliness": len(lab.boxes["node tokens"].snapshot()) > before["node tokens"],
        "read telemetry": any("legit" in item for item in stolen.snapshot()),
    }
    # legit traffic kept reaching the observers meanwhile: a refusal is not a dead harness
    alive = ("robot cmd", "node pose") + (("R2 control", "R2 estop", "R2 pose") if lab.mode == "agents" else ())
    for k in alive:
        assert any("legit" in item for item in lab.boxes[k].snapshot()[before[k]:]), f"{k} saw no legit traffic"
    return {a: "allowed" if ok else "refused" for a, ok in result.items()}


def expected(lab: Lab, attacker: str) -> dict[str, str]:
    """What the setup must give: the shipped profiles are an open loopback bus (every local
    process is trusted, nothing beyond the host can connect); the policy allows each
    principal its job only."""
    if lab.spec is None:
        return {a: "allowed" for a in ACTIONS}
    allowed: set[str] = set()
    if attacker == "operator":
        allowed = {"set/clear e-stop", "read telemetry"}
    elif attacker == "agent R3 (own)" and lab.mode == "agents":
        allowed = {"command robot", "fake liveliness", "read telemetry"}  # its own robot, token, status
    return {a: "allowed" if a in allowed else "refused" for a in ACTIONS}


def _same(got: str, want: str) -> bool:
    return got.split(" ")[0] == want


@pytest.mark.parametrize("attacker", ATTACKERS)
def test_attack(lab, attacker):
    got = attack(lab, attacker)
    MATRIX[(f"{lab.mode}/{'policy' if lab.spec else 'default'}", attacker)] = got
    want = expected(lab, attacker)
    wrong = {a: (got[a], want[a]) for a in ACTIONS if not _same(got[a], want[a])}
    assert not wrong, f"{attacker}: (got, expected) {wrong}"
    # the run is unaffected: its own flows still work after the attack
    before = len(lab.boxes["robot cmd"].snapshot())
    deadline = time.monotonic() + 2.0
    while len(lab.boxes["robot cmd"].snapshot()) == before and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(lab.boxes["robot cmd"].snapshot()) > before, "the supervisor's commands no longer reach the robot"


def test_print_matrix():
    """The matrix as a Markdown table (``pytest -s``)."""
    if not MATRIX:
        pytest.skip("no attack ran")
    lines = ["| setup | attacker | " + " | ".join(ACTIONS) + " |", "|---|---|" + "---|" * len(ACTIONS)]
    for (setup, attacker), row in MATRIX.items():
        lines.append(f"| {setup} | {attacker} | " + " | ".join(row[a] for a in ACTIONS) + " |")
    print("\n" + "\n".join(lines))

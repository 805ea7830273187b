"""Key expressions and payload codecs of labctl on Zenoh (the text of KEYS.md as code).

Pure functions, no zenoh import: builders return ``bytes`` (``encode_*``), parsers take
``bytes`` and return a value or raise :class:`PayloadError` whose ``cause`` is a short,
stable string (used to count and report drops once per cause).
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
from typing import NamedTuple

import orjson

from labctl.core.kinematics import Pose
from labctl.errors import LabctlError

ROOT = "labctl"


# -- keys ------------------------------------------------------------------------------------
def lab_prefix(lab: str) -> str:
    return f"{ROOT}/{lab}"


def pose_key(lab: str, body: str) -> str:
    return f"{ROOT}/{lab}/pose/{body}"


def pose_selector(lab: str) -> str:
    return f"{ROOT}/{lab}/pose/**"


def pose_batch_key(lab: str, sender: str) -> str:
    """``labctl/<lab>/poses/<sender>``: one sender's bodies of one frame in one sample."""
    return f"{ROOT}/{lab}/poses/{sender}"


def pose_batch_selector(lab: str) -> str:
    return f"{ROOT}/{lab}/poses/*"


def robot_key(lab: str, robot: str, leaf: str) -> str:
    """``labctl/<lab>/robot/<robot>/<leaf>`` with leaf ``cmd``, ``status`` or ``alive``."""
    return f"{ROOT}/{lab}/robot/{robot}/{leaf}"


def estop_key(lab: str) -> str:
    return f"{ROOT}/{lab}/estop"


def estop_state_key(lab: str, who: str) -> str:
    """``labctl/<lab>/estop/state/<who>``: one e-stop watcher's queryable (``who``: one key chunk)."""
    return f"{ROOT}/{lab}/estop/state/{who}"


def estop_state_selector(lab: str) -> str:
    """Every e-stop watcher's queryable of the lab."""
    return f"{ROOT}/{lab}/estop/state/*"


def cmd_vel_key(namespace: str) -> str:
    return f"{namespace.strip('/')}/cmd_vel"


# -- errors ----------------------------------------------------------------------------------
class PayloadError(LabctlError, ValueError):
    """A sample that does not decode; ``cause`` names why (stable, for counting)."""

    def __init__(self, cause: str, detail: str = "") -> None:
        super().__init__(f"{cause}: {detail}" if detail else cause)
        self.cause = cause


MAX_PAYLOAD_BYTES = 4096
"""Largest pose, status or command payload decoded [bytes]; a valid one is under 300. Larger
samples are dropped unread (cause ``oversized``) so a flood costs a length check each."""

_NOT_A_KEY = re.compile(r"[^a-z0-9]+")


def cause_key(cause: str) -> str:
    """A drop cause as a flat counter key: ``"bad field 'x'"`` → ``bad_field_x``."""
    return _NOT_A_KEY.sub("_", cause.lower()).strip("_") or "unknown"


def check_size(n_bytes: int) -> None:
    """PayloadError("oversized") for a payload longer than ``MAX_PAYLOAD_BYTES``."""
    if n_bytes > MAX_PAYLOAD_BYTES:
        raise PayloadError("oversized", f"{n_bytes} bytes > {MAX_PAYLOAD_BYTES}")


MAX_BRACKETS = 32
"""More ``[``/``{`` than this in a payload [-] is refused before parsing (``nested too deeply``);
a valid one has one or two."""


def _object(payload: bytes) -> dict:
    if payload.count(b"[") + payload.count(b"{") > MAX_BRACKETS:
        raise PayloadError("nested too deeply")
    try:
        value = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as exc:
        raise PayloadError("not JSON", str(exc)) from None
    except RecursionError:
        raise PayloadError("not JSON", "nested too deeply") from None
    if not isinstance(value, dict):
        raise PayloadError("not a JSON object", type(value).__name__)
    return value


def _float(obj: dict, name: str, cause: str = "bad field") -> float:
    value = obj.get(name)
    if type(value) is bool or not isinstance(value, (int, float)):
        raise PayloadError(f"{cause} {name!r}" if value is not None else f"missing field {name!r}", repr(value))
    return float(value)


INT_LIMIT = 2**63
"""Counters (frame, seq, tick) must fit a signed 64-bit integer: the array tick keeps them in int64."""


def _int(obj: dict, name: str) -> int:
    value = obj.get(name)
    if type(value) is bool or not isinstance(value, int):
        raise PayloadError(f"bad field {name!r}" if value is not None else f"missing field {name!r}", repr(value))
    if not -INT_LIMIT <= value < INT_LIMIT:
        raise PayloadError(f"field {name!r} out of range", f"{value:.3e}")
    return value


def _bool(obj: dict, name: str) -> bool:
    value = obj.get(name)
    if not isinstance(value, bool):
        raise PayloadError(f"bad field {name!r}" if value is not None else f"missing field {name!r}", repr(value))
    return value


def _str(obj: dict, name: str, limit: int = 64) -> str:
    value = obj.get(name)
    if not isinstance(value, str) or len(value) > limit:
        raise PayloadError(f"bad field {name!r}", repr(value)[:80])
    return value


def _dumps(obj: dict) -> bytes:
    # allow_nan=False: a NaN never goes on the wire as the non-JSON token NaN.
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# -- pose ------------------------------------------------------------------------------------
class PoseSample(NamedTuple):
    """One body's pose: the sender's per-body frame counter, capture time [s] or None, pose."""

    frame: int
    capture_time: float | None
    pose: Pose


def encode_pose(frame: int, x: float, y: float, theta: float, capture_time: float | None = None) -> bytes:
    return _dumps({"frame": frame, "capture_time": capture_time, "x": x, "y": y, "theta": theta})


def decode_pose(payload: bytes) -> PoseSample:
    """A pose sample; PayloadError("non-finite pose") for NaN/inf (JSON's NaN tokens included)."""
    return _checked_pose(_object(payload))


def _checked_pose(obj: dict) -> PoseSample:
    x, y, theta = _float(obj, "x"), _float(obj, "y"), _float(obj, "theta")
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        raise PayloadError("non-finite pose", f"({x}, {y}, {theta})")
    frame = _int(obj, "frame")
    capture = obj.get("capture_time")
    if capture is not None:
        capture = _float(obj, "capture_time")
        if not math.isfinite(capture):
            raise PayloadError("non-finite capture_time", repr(capture))
    return PoseSample(frame, capture, Pose(x, y, theta))


MAX_BATCH_BODIES = 256
"""Most bodies in one pose batch [-] (the pose source tracks at most as many)."""
MAX_BATCH_BYTES = 128 * MAX_BATCH_BODIES
"""Largest pose batch decoded [bytes] (a body's entry is under 100); larger ones are dropped
unread (``oversized``)."""


def encode_pose_batch(poses: dict[str, tuple[int, float | None, float, float, float]]) -> bytes:
    """Several bodies' poses of one frame, ``{"bodies": {body: [frame, capture_time, x, y, θ]}}``."""
    return orjson.dumps({"bodies": {body: list(entry) for body, entry in poses.items()}})


def decode_pose_batch(payload: bytes) -> tuple[list[tuple[str, PoseSample]], list[str]]:
    """A pose batch: its valid bodies' samples in order, and the causes of the entries dropped
    (:func:`parse_pose_batch` then :func:`pose_batch_entries`)."""
    return pose_batch_entries(parse_pose_batch(payload))


def parse_pose_batch(payload: bytes) -> dict:
    """A pose batch's ``bodies`` object, entries unchecked; PayloadError when the batch as a
    whole is unusable (size, nesting, shape, too many bodies)."""
    if len(payload) > MAX_BATCH_BYTES:
        raise PayloadError("oversized", f"{len(payload)} bytes > {MAX_BATCH_BYTES}")
    if payload.count(b"[") + payload.count(b"{") > MAX_BATCH_BODIES + 2:
        raise PayloadError("nested too deeply")
    try:
        value = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise PayloadError("not JSON", str(exc)) from None
    bodies = value.get("bodies") if isinstance(value, dict) else None
    if not isinstance(bodies, dict):
        raise PayloadError("not a pose batch", type(value).__name__)
    if len(bodies) > MAX_BATCH_BODIES:
        raise PayloadError("pose batch has too many bodies", str(len(bodies)))
    return bodies


def pose_batch_entries(bodies: dict, allowed=None) -> tuple[list[tuple[str, PoseSample]], list[str]]:
    """The valid entries of a parsed batch in order, and the causes of the entries dropped (each
    is checked as :func:`decode_pose` checks one sample; a bad one is dropped alone).
    ``allowed(body)`` is asked first, before an entry's checks: a body it refuses is skipped
    (the caller counts it), so a batch of bodies the receiver does not take costs a lookup each."""
    samples: list[tuple[str, PoseSample]] = []
    bad: list[str] = []
    for body, entry in bodies.items():
        if allowed is not None and not allowed(body):
            continue
        try:
            samples.append((body, _batch_entry(body, entry)))
        except PayloadError as exc:
            bad.append(exc.cause)
    return samples, bad


_BODY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _batch_entry(body: str, entry: object) -> PoseSample:
    if not _BODY_CHUNK.match(body):
        raise PayloadError("pose key is not labctl/<lab>/pose/<body>", body)
    if not isinstance(entry, list) or len(entry) != 5:
        raise PayloadError("pose batch entry of the wrong shape", repr(entry)[:40])
    frame, capture, x, y, theta = entry
    return _checked_pose({"frame": frame, "capture_time": capture, "x": x, "y": y, "theta": theta})


# -- command ---------------------------------------------------------------------------------
class Command(NamedTuple):
    """A decoded ``cmd`` sample (fields as in KEYS.md)."""

    seq: int
    tick: int
    t: float
    v: float
    omega: float
    wheel_right: float
    wheel_left: float
    stop: bool
    epoch: int = 0
    """The sending link's identity (random, fixed for its life; 0: a sender without one)."""
    clock: str = ""
    """The clock domain of ``t`` (:func:`clock_domain`; "": not declared)."""


def clock_domain() -> str:
    """This process's ``CLOCK_MONOTONIC`` domain: the kernel's boot id and time namespace (one
    value for every process of one host and namespace, so a robot that reads the same value
    in a command knows its ``t`` is on its own clock); "" where Linux's /proc does not tell."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        namespace = os.readlink("/proc/self/ns/time")
    except OSError:
        return ""
    return f"{boot}/{namespace.removeprefix('time:').strip('[]')}"


CLOCK_DOMAIN = clock_domain()
"""This host's clock domain, stamped on every command a link sends (``cmd.clock``)."""


def encode_command(
    seq: int, tick: int, t: float, v: float, omega: float, wheel_right: float, wheel_left: float, stop: bool,
    epoch: int = 0, clock: str = "",
) -> bytes:
    """The ``cmd`` JSON. Non-finite speeds are a caller bug the robot would reject: sent as a stop."""
    if not (math.isfinite(v) and math.isfinite(omega) and math.isfinite(wheel_right) and math.isfinite(wheel_left)):
        v = omega = wheel_right = wheel_left = 0.0
        stop = True
    return _dumps(
        {
            "seq": seq,
            "tick": tick,
            "t": t,
            "v": v,
            "omega": omega,
            "wheel_right": wheel_right,
            "wheel_left": wheel_left,
            "stop": stop,
            **({"epoch": epoch} if epoch else {}),
            **({"clock": clock} if clock else {}),
        }
    )


def decode_command(payload: bytes) -> Command:
    obj = _object(payload)
    cmd = Command(
        _int(obj, "seq"),
        _int(obj, "tick"),
        _float(obj, "t"),
        _float(obj, "v"),
        _float(obj, "omega"),
        _float(obj, "wheel_right"),
        _float(obj, "wheel_left"),
        _bool(obj, "stop"),
        _int(obj, "epoch") if "epoch" in obj else 0,
        _str(obj, "clock") if "clock" in obj else "",
    )
    if not all(math.isfinite(value) for value in cmd[2:7]):
        raise PayloadError("non-finite command", repr(cmd))
    return cmd


# -- status ----------------------------------------------------------------------------------
class Status(NamedTuple):
    """A decoded ``status`` sample; rx / rejected are the robot's command counters (optional)."""

    seq_ack: int
    t: float
    battery_v: float
    wheel_right: float
    wheel_left: float
    stopped: bool
    rx: int = 0
    rejected: int = 0


def encode_status(status: Status) -> bytes:
    return _dumps(status._asdict())


def decode_status(payload: bytes) -> Status:
    obj = _object(payload)
    return Status(
        _int(obj, "seq_ack"),
        _float(obj, "t"),
        _float(obj, "battery_v"),
        _float(obj, "wheel_right"),
        _float(obj, "wheel_left"),
        _bool(obj, "stopped"),
        _int(obj, "rx") if "rx" in obj else 0,
        _int(obj, "rejected") if "rejected" in obj else 0,
    )


# -- e-stop ----------------------------------------------------------------------------------
class EstopState(NamedTuple):
    """The e-stop key's state: active, why, who set it, and the setter's ``nonce`` (one put's
    random identity, echoed in the acknowledgement; "" from a setter without one)."""

    active: bool
    reason: str
    by: str
    nonce: str = ""


MAX_NONCE = 64
"""Longest e-stop nonce [characters]: a longer one makes the sample malformed."""


def encode_estop(active: bool, reason: str = "", by: str = "", nonce: str = "") -> bytes:
    return _dumps({"active": bool(active), "reason": str(reason), "by": str(by), **({"nonce": nonce} if nonce else {})})


def _nonce(obj: dict) -> str:
    nonce = obj.get("nonce", "")
    if not isinstance(nonce, str) or len(nonce) > MAX_NONCE:
        raise PayloadError("bad field 'nonce'", repr(nonce)[:80])
    return nonce


def decode_estop(payload: bytes) -> EstopState:
    obj = _object(payload)
    active = _bool(obj, "active")
    reason, by = obj.get("reason", ""), obj.get("by", "")
    if not isinstance(reason, str) or not isinstance(by, str):
        raise PayloadError("bad field 'reason' or 'by'", repr((reason, by)))
    return EstopState(active, reason, by, _nonce(obj))


class EstopLatch(NamedTuple):
    """What one e-stop watcher answers on its state key: the state its daemon took last, when
    (``t``: Unix time [s], None before any), who answers (``who``: host:pid or a name), and the
    nonce of the e-stop-key sample it took last ("" when the daemon's newest state came from
    elsewhere: a signal, the keyboard, a sample without one)."""

    active: bool
    reason: str
    by: str
    t: float | None
    who: str
    nonce: str = ""


MAX_LATCH_TEXT = 100
"""Longest reason, by or who in an :class:`EstopLatch` [characters]: longer ones are cut, so a
reply stays under ``MAX_PAYLOAD_BYTES`` even with every character escaped (≤ 12 bytes each)."""


def encode_estop_latch(latch: EstopLatch) -> bytes:
    n = MAX_LATCH_TEXT
    return _dumps({"active": bool(latch.active), "reason": str(latch.reason)[:n], "by": str(latch.by)[:n],
                   "t": latch.t, "who": str(latch.who)[:n], **({"nonce": latch.nonce} if latch.nonce else {})})


def decode_estop_latch(payload: bytes) -> EstopLatch:
    check_size(len(payload))
    obj = _object(payload)
    texts = [obj.get(name, "") for name in ("reason", "by", "who")]
    if not all(isinstance(text, str) for text in texts):
        raise PayloadError("bad field 'reason', 'by' or 'who'", repr(texts))
    t = None if obj.get("t") is None else _float(obj, "t")
    return EstopLatch(_bool(obj, "active"), texts[0], texts[1], t, texts[2], _nonce(obj))


# -- ROS 2 geometry_msgs/msg/Twist in CDR ----------------------------------------------------
CDR_LE_HEADER = b"\x00\x01\x00\x00"  # encapsulation kind CDR_LE, options 0
_TWIST = struct.Struct("<6d")


def encode_twist(linear: tuple[float, float, float], angular: tuple[float, float, float]) -> bytes:
    """``geometry_msgs/msg/Twist`` as zenoh-bridge-ros2dds carries it: the 4-byte CDR_LE
    encapsulation header, then linear x, y, z and angular x, y, z as float64 little-endian
    (8-byte alignment is counted from after the header, so there is no padding): 52 bytes."""
    return CDR_LE_HEADER + _TWIST.pack(*linear, *angular)


def decode_twist(payload: bytes) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    if len(payload) != 4 + _TWIST.size or payload[:2] != CDR_LE_HEADER[:2]:
        raise PayloadError("not a CDR_LE Twist", f"{len(payload)} bytes")
    values = _TWIST.unpack_from(payload, 4)
    return (values[0], values[1], values[2]), (values[3], values[4], values[5])

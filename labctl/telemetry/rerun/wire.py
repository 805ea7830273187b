"""Messages between the daemon and its Rerun writer process over one AF_UNIX stream socket.

Every message is ``u32 length`` (big-endian) then the payload.

daemon → writer (pickled tuples; the writer trusts its parent)::

    ("config", WriterConfig)                first, once
    ("rows", n, float64 bytes of n rows, events, faults)
    ("close",)                              last

writer → daemon (JSON, so nothing the writer sends can run code in the daemon)::

    {"status": "streaming to …", "uri": "rerun+http://…" | null}

The daemon reads these with :class:`StatusReader`, bounded to ``MAX_STATUS_BYTES`` a message;
anything else is a :class:`WireError` (the daemon counts it and gives the writer up).
"""

from __future__ import annotations

import json
import pickle
import struct
from dataclasses import dataclass
from typing import Any, Optional

from labctl.errors import LabctlError
from labctl.telemetry.rerun.layout import RunLayout
from labctl.telemetry.rerun.target import RerunTarget

_LEN = struct.Struct("!I")
MAX_FRAME_BYTES = 64 * 1024 * 1024
"""Largest daemon → writer message [bytes] (a batch of rows is a few kB)."""
MAX_STATUS_BYTES = 64 * 1024
"""Largest writer → daemon message [bytes]; the daemon buffers at most this much of a message."""


class WireError(LabctlError, ValueError):
    """A message on the writer socket that does not decode."""


@dataclass(frozen=True)
class WriterConfig:
    """What the writer process needs: the run's layout, where to stream, timeouts [s]."""

    layout: RunLayout
    target: RerunTarget
    application_id: str
    recording_id: str
    recording_name: Optional[str]
    flush_s: float
    file_block_s: float
    live_every: int
    flush_timeout_s: float
    disconnect_timeout_s: float
    watchdog_s: float


def encode(obj: Any) -> bytes:
    """A daemon → writer message."""
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _LEN.pack(len(payload)) + payload


def encode_status(text: str, uri: Optional[str] = None) -> bytes:
    """A writer → daemon status message (cut to fit ``MAX_STATUS_BYTES``)."""
    payload = json.dumps({"status": text[:4000], "uri": uri}).encode("utf-8")
    return _LEN.pack(len(payload)) + payload


class FrameReader:
    """Writer side: incoming bytes → daemon messages."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[Any]:
        self.buf += data
        out = []
        while len(self.buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self.buf)
            if n > MAX_FRAME_BYTES:
                raise WireError(f"telemetry frame of {n} bytes is larger than {MAX_FRAME_BYTES}")
            if len(self.buf) < _LEN.size + n:
                break
            out.append(pickle.loads(bytes(self.buf[_LEN.size : _LEN.size + n])))
            del self.buf[: _LEN.size + n]
        return out


class StatusReader:
    """Daemon side: incoming bytes → (status text, server uri) pairs; WireError on garbage."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[str, Optional[str]]]:
        self.buf += data
        out = []
        while len(self.buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self.buf)
            if n > MAX_STATUS_BYTES:
                raise WireError(f"status message of {n} bytes from the writer (at most {MAX_STATUS_BYTES})")
            if len(self.buf) < _LEN.size + n:
                break
            raw = bytes(self.buf[_LEN.size : _LEN.size + n])
            del self.buf[: _LEN.size + n]
            try:
                msg = json.loads(raw)
            except (UnicodeDecodeError, ValueError):
                raise WireError(f"status message from the writer is not JSON: {raw[:40]!r}") from None
            if not isinstance(msg, dict) or not isinstance(msg.get("status"), str):
                raise WireError(f"status message from the writer has no status text: {raw[:40]!r}")
            uri = msg.get("uri")
            out.append((msg["status"], uri if isinstance(uri, str) else None))
        return out

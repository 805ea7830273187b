"""The fast MCAP scanner against the reference ``mcap`` reader, on whole and cut logs, streamed and chunked."""

from __future__ import annotations

import io

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from labctl.session.mcap_scan import ChunkedLog, McapDamage, scan_messages
from labctl.session.log_records import log_messages as _log_messages


def _reference(buf: bytes) -> list[tuple[str, int, bytes]]:
    topics, out = {}, []
    for record in StreamReader(io.BytesIO(buf)).records:
        if isinstance(record, Channel):
            topics[record.id] = record.topic
        elif isinstance(record, Message):
            out.append((topics[record.channel_id], record.log_time, bytes(record.data)))
    return out


def _log(chunked: bool, n: int = 300, compression: CompressionType = CompressionType.NONE) -> bytes:
    """A log shaped like a session's: two JSON channels, messages interleaved, summary at the end."""
    out = io.BytesIO()
    writer = Writer(out, compression=compression, use_chunking=chunked, chunk_size=4096)
    writer.start(profile="labctl", library="test")
    sid = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [writer.register_channel(topic=t, message_encoding="json", schema_id=sid) for t in ("/a", "/b")]
    for k in range(n):
        for c in channels:
            writer.add_message(c, log_time=k * 5_000_000, publish_time=k * 5_000_000, data=b'{"tick":%d,"x":[0.1,-2.5]}' % k)
    writer.finish()
    return out.getvalue()


@pytest.fixture(scope="module")
def unchunked() -> bytes:
    return _log(chunked=False)


def test_scanner_reads_what_the_reference_reader_reads(unchunked):
    scanned = [(t, log_time, bytes(d)) for t, log_time, d in scan_messages(unchunked)]
    assert scanned == _reference(unchunked)
    assert len(scanned) == 600 and scanned[-1][1] == 299 * 5_000_000


def test_the_session_log_of_a_simulation_scans_like_the_reference(tmp_path):
    from labctl.session.recorder import SessionRecorder
    from labctl.sim.experiment import simulate
    from tests.conftest import load

    profile = load("paper-exp1-adrc", duration_s=1.0)
    recorder = SessionRecorder(tmp_path / "s", profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    buf = (tmp_path / "s" / "log.mcap").read_bytes()
    assert recorder.meta["log_layout"].startswith("chunked")
    assert [(t, lt, bytes(d)) for t, lt, d in scan_messages(buf)] == _reference(buf)


@settings(max_examples=60, deadline=None)
@given(cut=st.floats(0.0, 1.0))
def test_a_log_cut_anywhere_yields_a_prefix_then_names_the_damage(unchunked, cut):
    full = [(t, lt, bytes(d)) for t, lt, d in scan_messages(unchunked)]
    buf = unchunked[: int(cut * len(unchunked))]
    got = []
    try:
        for t, lt, d in scan_messages(buf):
            got.append((t, lt, bytes(d)))
    except McapDamage as exc:
        assert 0 <= exc.offset <= len(buf)
    assert got == full[: len(got)]
    assert len(full) - len(got) <= 2 + (len(unchunked) - len(buf)) // 40  # at most what was cut away


def test_garbage_and_unknown_records_are_damage_not_crashes(unchunked):
    with pytest.raises(McapDamage, match="not an MCAP file"):
        list(scan_messages(b"not an mcap file at all"))
    spoiled = bytearray(unchunked)
    middle = len(spoiled) // 2
    spoiled[middle : middle + 64] = b"\xff" * 64
    got = []
    with pytest.raises(McapDamage):
        for item in scan_messages(bytes(spoiled)):
            got.append(item)
    assert 0 < len(got) < 600


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4])
def test_a_chunked_log_scans_like_the_reference(tmp_path, compression):
    buf = _log(chunked=True, compression=compression)
    scanned = [(t, lt, bytes(d)) for t, lt, d in scan_messages(buf)]
    assert scanned == _reference(buf) and len(scanned) == 600
    path = tmp_path / "log.mcap"
    path.write_bytes(buf)
    assert [(t, bytes(d)) for t, d in _log_messages(path)] == [(t, d) for t, _, d in scanned]


@settings(max_examples=40, deadline=None)
@given(cut=st.floats(0.0, 1.0))
def test_a_chunked_log_cut_anywhere_yields_a_prefix_then_names_the_damage(cut):
    whole = _log(chunked=True, compression=CompressionType.ZSTD)
    full = [(t, lt, bytes(d)) for t, lt, d in scan_messages(whole)]
    buf = whole[: int(cut * len(whole))]
    got = []
    try:
        for t, lt, d in scan_messages(buf):
            got.append((t, lt, bytes(d)))
    except McapDamage as exc:
        assert 0 <= exc.offset <= len(buf)
    assert got == full[: len(got)]


def test_a_chunk_in_an_unknown_compression_is_left_to_the_generic_reader():
    buf = bytearray(_log(chunked=True, compression=CompressionType.LZ4))
    at = buf.index(b"lz4")
    buf[at : at + 3] = b"xz9"
    with pytest.raises(ChunkedLog):
        list(scan_messages(bytes(buf)))


def test_the_extent_of_a_log_is_measured_without_decoding(unchunked):
    from labctl.session.mcap_scan import MAGIC, scan_extent

    whole = scan_extent(unchunked, "/a")
    assert (whole.messages, whole.ticks, whole.first_ns, whole.last_ns, whole.damage) == (600, 300, 0, 299 * 5_000_000, "")
    assert whole.duration_s(0.005) == pytest.approx(1.5) and whole.duration_s(None) == pytest.approx(1.5)
    cut = scan_extent(unchunked[: len(unchunked) // 2], "/a")
    assert 0 < cut.ticks < 300 and ("runs past the end" in cut.damage or "inside a record" in cut.damage)
    magic = scan_extent(MAGIC, "/a")
    assert magic.ticks == 0 and magic.duration_s(0.005) == 0.0 and "without its data end record" in magic.damage
    assert "not an MCAP file" in scan_extent(b"garbage", "/a").damage


@settings(max_examples=60, deadline=None)
@given(cut=st.floats(0.0, 1.0), flip=st.integers(0, 10**9), byte=st.integers(0, 255))
def test_the_extent_of_any_damaged_log_is_a_result_never_an_exception(unchunked, cut, flip, byte):
    from labctl.session.mcap_scan import scan_extent

    buf = bytearray(unchunked[: int(cut * len(unchunked))])
    if buf:
        buf[flip % len(buf)] = byte
    try:
        extent = scan_extent(bytes(buf), "/a")
    except ChunkedLog:  # a byte turned into a chunk opcode: the caller's generic-reader fallback
        return
    assert 0 <= extent.ticks <= 300 and extent.ticks <= extent.messages

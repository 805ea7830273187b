"""``labctl sim`` end to end (issue 14.6): the session log written chunked as it goes (no rewrite
at the end, the same crash safety as streaming) and a start that imports only what a
simulation needs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from labctl.session.format import LAYOUT_CHUNKED
from labctl.session.mcap_scan import scan_messages
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from tests.conftest import load, stop_processes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _record(folder, chunked: bool, in_process: bool = False):
    profile = load("paper-exp1-adrc", duration_s=1.5)
    recorder = SessionRecorder(folder, profile, "sim", chunked=chunked, in_process=in_process)
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return recorder


@pytest.mark.parametrize("in_process", [False, True])
def test_a_chunked_recording_holds_the_same_messages_as_a_streamed_one_finalised(tmp_path, monkeypatch, in_process):
    from labctl.session import recorder as rec

    monkeypatch.setattr(rec.time, "time_ns", lambda: 1_700_000_000_000_000_000)  # the same log times in both
    streamed = _record(tmp_path / "streamed", chunked=False, in_process=in_process)
    chunked = _record(tmp_path / "chunked", chunked=True, in_process=in_process)
    assert chunked.meta["log_layout"] == streamed.meta["log_layout"] == LAYOUT_CHUNKED
    assert "log_bytes_streamed" not in chunked.meta and chunked.meta["finalise_s"] >= 0
    msgs = {name: [(t, bytes(d)) for t, _, d in scan_messages((tmp_path / name / "log.mcap").read_bytes())]
            for name in ("streamed", "chunked")}
    assert msgs["chunked"] == msgs["streamed"] and len(msgs["chunked"]) > 900
    with open(tmp_path / "chunked" / "log.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(msgs["chunked"])
        assert len(summary.chunk_indexes) >= 2 and all(c.compression == "zstd" for c in summary.chunk_indexes)
        got = [(c.topic, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == msgs["chunked"]
    session = read_session(tmp_path / "chunked")
    assert not session.truncated and len(session.ticks) == chunked.ticks == 300


def test_a_sigkilled_chunked_recording_keeps_every_block_handed_over(tmp_path):
    """Each block ends its chunk and is flushed: killing the simulation loses only what it had
    not handed over; the writer ends the file (summary, index) when its input closes."""
    folder = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import time
        from labctl.session.recorder import SessionRecorder
        from labctl.sim.experiment import SimulatedLab
        from tests.conftest import load
        profile = load("paper-exp1-adrc", duration_s=60.0)
        recorder = SessionRecorder({str(folder)!r}, profile, "sim", chunked=True)
        lab = SimulatedLab(profile, recorder)
        for k in range(profile.n_ticks()):
            lab.step(k)
            if k == 1999:
                lab.flush()
                print("handed", flush=True)
                time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "handed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30  # the writer ends the log when its input closes
        while time.monotonic() < deadline:
            with open(folder / "log.mcap", "rb") as f:
                if f.seek(0, 2) > 16 and (f.seek(-8, 2), f.read(8))[1] == b"\x89MCAP0\r\n":
                    break
            time.sleep(0.1)
    finally:
        stop_processes([proc])
    session = read_session(folder)
    assert len(session.ticks) == 2000 and not session.truncated and session.meta["status"] == "recording"
    with open(folder / "log.mcap", "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.channel_message_counts


def test_labctl_sim_writes_its_session_chunked_at_once(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "labctl", "sim", "paper-exp1-adrc", "--duration", "1", "-q", "--json",
                           "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=180, check=False)
    assert proc.returncode == 0, proc.stderr
    folder = json.loads(proc.stdout)["sessions"][0]["session"]
    with open(os.path.join(folder, "session.json")) as f:
        meta = json.load(f)
    assert meta["log_layout"] == LAYOUT_CHUNKED and "log_bytes_streamed" not in meta and meta["ticks"] == 200
    assert not any(name.endswith(".chunking") for name in os.listdir(folder))


def test_the_cli_builds_only_the_command_it_runs():
    from typer.main import get_command

    from labctl.cli import app, app_for

    assert app_for(["--help"]) is app and app_for(["profile", "generate"]) is app and app_for(["simm"]) is app
    assert app_for([]) is app
    group = get_command(app_for(["sim", "paper-exp1-adrc"]))
    assert list(group.commands) == ["sim"] and {p.name for p in group.params} >= {"quiet", "version"}
    assert "sim" in get_command(app).commands and len(get_command(app).commands) > 5


NOT_FOR_SIM = ("asyncio", "mcap.writer", "zstandard", "rerun", "zenoh", "scipy", "optuna", "matplotlib")


def test_labctl_sim_imports_only_what_a_simulation_needs(tmp_path):
    """What its start does not pay for: the event loop, the MCAP writer and zstd (the writer
    process has them), Rerun, Zenoh, SciPy, Optuna, Matplotlib."""
    code = textwrap.dedent(f"""
        import sys
        sys.argv = ["labctl", "sim", "paper-exp1-adrc", "--duration", "0.2", "-q", "--out", {str(tmp_path)!r}]
        from labctl.cli import main
        try:
            main()
        except SystemExit as exc:
            assert exc.code in (0, None), exc.code
        print("loaded:" + ",".join(m for m in {NOT_FOR_SIM!r} if m in sys.modules))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=180,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "loaded:"


def test_every_message_index_entry_points_at_its_message(tmp_path):
    """The chunked writer's message indexes (packed by hand) as the MCAP spec reads them: each
    entry's offset is a message record in its chunk with that log time, every message listed."""
    import struct

    import zstandard
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    _record(tmp_path / "s", chunked=True)
    chunk, listed, checked = None, 0, 0
    with open(tmp_path / "s" / "log.mcap", "rb") as f:
        for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, Chunk):
                chunk = zstandard.ZstdDecompressor().decompress(record.data, max_output_size=record.uncompressed_size)
            elif isinstance(record, MessageIndex):
                assert chunk is not None
                for log_time, offset in record.records:
                    opcode, _ = struct.unpack_from("<BQ", chunk, offset)
                    channel, _, logged, _ = struct.unpack_from("<HIQQ", chunk, offset + 9)
                    assert (opcode, channel, logged) == (0x05, record.channel_id, log_time)
                    checked += 1
                listed += len(record.records)
    assert checked == listed > 900


def test_the_session_names_its_platform_as_platform_does_without_a_process(monkeypatch):
    import platform

    from labctl.session import format as rec

    if platform.system() != "Linux" or platform.processor() not in ("", platform.machine()):
        pytest.skip("the cheap name equals platform.platform() where Linux's processor is the machine or unknown")
    expected = platform.platform()
    monkeypatch.setattr(subprocess, "Popen", None)  # platform.platform() would start `uname -p`
    assert rec.platform_name() == expected and rec.versions()["platform"] == expected

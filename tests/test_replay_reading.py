"""The replay's reading path (issue 14 point 6): records decoded and checked in one pass by the
log's own models, the same values as a plain JSON decode, and ``inputs_only`` for a verify."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading

import msgspec
import orjson
import pytest

from labctl.session.files import LOG_FILE, read_log_bytes
from labctl.session.format import TOPIC_FRAME, TOPIC_TICK, TOPIC_TRUTH, SessionError
from labctl.session.log_records import LogRecords
from labctl.session.mcap_scan import scan_messages
from labctl.session.reader import read_session
from labctl.session.record_checks import TOPIC_MODELS, RecordError, decoder, problem
from labctl.session.recorder import SessionRecorder
from labctl.session.replay import verify
from labctl.session.replay_inputs import ReplayInputs, frame_of, pack, read_in_child, read_packed
from labctl.sim.experiment import simulate
from tests.conftest import load


@pytest.fixture(scope="module")
def session_folder(tmp_path_factory):
    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path_factory.mktemp("replay-reading") / "exp1"
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return folder


def test_every_record_reads_as_the_plain_json_decode_bit_for_bit(session_folder):
    counted = 0
    for topic, _, data in scan_messages(read_log_bytes(session_folder)):
        if topic in TOPIC_MODELS:
            checked, plain = decoder(topic).decode(data), orjson.loads(data)
            assert orjson.dumps(checked) == orjson.dumps(plain), topic  # shortest round-trip text: same doubles
            assert problem(topic, plain) == ""
            counted += 1
    assert counted >= 3 * 200


def test_inputs_only_keeps_what_a_verify_uses_and_verifies_the_same(session_folder):
    full, lean = read_session(session_folder), read_session(session_folder, inputs_only=True)
    assert lean.inputs_only and not lean.truth and not lean.ticks and full.truth
    assert list(lean.tick_inputs()) == list(full.tick_inputs())
    assert lean.tick_count == full.tick_count == 200 and lean.duration_s == full.duration_s
    assert lean.events == full.events and lean.summary_line() == full.summary_line()
    assert verify(lean) == verify(full) and verify(lean).identical
    with pytest.raises(ValueError, match="inputs_only"):
        lean.to_runlog()


def test_the_child_reads_the_same_inputs_bit_for_bit_and_is_reaped(session_folder):
    here = read_packed(session_folder / LOG_FILE)
    child = read_in_child(session_folder / LOG_FILE)
    assert child is not None
    there = child.result()
    assert there.provisional and child.confirm() is there and not there.provisional  # the full check: whole
    assert orjson.dumps(there.inputs.rows) == orjson.dumps(here.inputs.rows)  # shortest round-trip text: same doubles
    assert orjson.dumps(there.inputs.keys) == orjson.dumps(here.inputs.keys)
    assert (there.events, there.truncated, there.problem) == (here.events, here.truncated, here.problem)
    assert list(there.inputs) == list(here.inputs)
    with pytest.raises(ChildProcessError):
        os.waitpid(child.pid, os.WNOHANG)


def test_a_child_that_cannot_deliver_leaves_the_read_to_this_process(session_folder):
    child = read_in_child(session_folder / LOG_FILE)
    os.kill(child.pid, signal.SIGKILL)
    session = read_session(session_folder, inputs_only=True, child=child)
    assert session.tick_count == 200 and verify(session).identical
    with pytest.raises(ChildProcessError):
        os.waitpid(child.pid, os.WNOHANG)
    child = read_in_child(session_folder / LOG_FILE)
    with pytest.raises(SessionError, match="no such session folder"):  # the parent's checks come first
        read_session(session_folder / "missing", inputs_only=True, child=child)
    with pytest.raises(ChildProcessError):
        os.waitpid(child.pid, os.WNOHANG)
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait, args=(10,))
    thread.start()
    try:
        assert read_in_child(session_folder / LOG_FILE) is None  # a fork would not carry the thread
    finally:
        stop.set()
        thread.join()


def test_the_optional_fields_are_optional_and_null_only_where_the_reader_allows():
    tick = {"tick": 1, "t": 0.0, "now": 0.0, "link_up": {}, "applied": {}, "robots": {}}
    assert problem(TOPIC_TICK, tick) == "" and problem(TOPIC_TICK, {**tick, "extra_stops": None}) == ""
    assert "malformed" in problem(TOPIC_TICK, {**tick, "requests": None})  # a replay iterates it
    assert "malformed" in problem(TOPIC_TICK, {**tick, "requests": [["estop"]]})
    assert "malformed" in problem(TOPIC_TICK, {k: v for k, v in tick.items() if k != "now"})


@pytest.mark.parametrize("topic, record", [
    (TOPIC_TRUTH, {"tick": 200, "poses": {"R1": [0.0, 0.0]}, "disturbances": {}}),
    (TOPIC_TICK, {"tick": 200, "t": 0.5, "now": 0.5, "link_up": {}, "applied": {},
                  "robots": {"R1": {"u": [0.0, 0.0], "e": [0.0, 0.0], "z_hat": [0.0, 0.0], "meas": [0.0, 0.0],
                                    "ref": [0.0, "x"], "status": "ok", "sat": False}}}),
])
def test_a_malformed_record_ends_the_readable_part_even_where_a_verify_does_not_keep_it(tmp_path, topic, record):
    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path / "odd"
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder._put(topic, 200, 1.0, record)
    recorder.finalize(exit_code=0, reason="test")
    for inputs_only in (False, True):
        session = read_session(folder, inputs_only=inputs_only)
        assert session.truncated and f"{topic} record after tick 199: malformed" in session.problem, session.problem
        assert session.tick_count == 200
    child = read_in_child(folder / LOG_FILE)
    first = read_session(folder, inputs_only=True, child=child, provisional=True)
    assert first.pending is child and not first.truncated  # the first look does not check it
    assert first.tick_count == (201 if topic == TOPIC_TICK else 200)  # the tick's inputs themselves are well formed
    settled = first.confirmed()
    assert settled is not first and settled.truncated and settled.tick_count == 200 and settled.problem == session.problem
    with pytest.raises(ChildProcessError):
        os.waitpid(child.pid, os.WNOHANG)
    proc = _run_labctl("replay", str(folder), "-q")
    assert proc.returncode == 5 and "Traceback" not in proc.stderr, proc.stderr  # an incomplete verification
    (warning,) = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert "record after tick 199: malformed" in warning
    assert "replay reproduces all 600 commands of the 200 readable ticks bit for bit" in proc.stderr


class _CraftingRecorder(SessionRecorder):
    """Records what the run gives, except the frame number of one tick's frame (a crafted log)."""

    def __init__(self, *args, at_tick: int, frame_number: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.at_tick, self.frame_number = at_tick, frame_number

    def consume(self, samples, dropped):
        samples = [s._replace(frame=s.frame._replace(frame_number=self.frame_number))
                   if s.tick == self.at_tick and s.frame is not None else s for s in samples]
        super().consume(samples, dropped)


def _crafted(folder, at_tick: int, frame_number: int):
    profile = load("paper-exp1-adrc", duration_s=1.0)
    recorder = _CraftingRecorder(folder, profile, "sim", at_tick=at_tick, frame_number=frame_number)
    simulate(profile, recorder=recorder, path="array")  # the array tick keeps frame counters in int64
    recorder.finalize(exit_code=0, reason="test")
    return folder


def _run_labctl(*args):
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=120, check=False)


def test_every_integer_of_a_record_must_fit_in_int64():
    frame = b'{"tick": 3, "frame_number": %d, "receive_time": 0.0, "capture_time": null, "poses": {}}'
    for n in (2**63 - 1, -(2**63)):
        assert decoder(TOPIC_FRAME).decode(frame % n)["frame_number"] == n
    for n in (2**63, 2**64 - 1, 2**64, -(2**63) - 1):
        with pytest.raises(RecordError, match="frame_number"):
            decoder(TOPIC_FRAME).decode(frame % n)
    stamps = b'{"tick": 3, "frame_number": 1, "receive_time": 0.0, "capture_time": null, "poses": {}, "stamps": {"B": [%d, null, 0.0]}}'
    with pytest.raises(RecordError, match="stamps"):
        decoder(TOPIC_FRAME).decode(stamps % 2**63)
    tick = b'{"tick": %d, "t": 0.0, "now": 0.0, "link_up": {}, "applied": {}, "robots": {}}'
    with pytest.raises(RecordError, match="tick"):
        decoder(TOPIC_TICK).decode(tick % 2**63)
    assert "malformed" in problem(TOPIC_TICK, orjson.loads(tick % 2**63))


def test_a_frame_number_outside_int64_ends_the_readable_part_named_never_a_traceback(tmp_path):
    folder = _crafted(tmp_path / "crafted", 100, 2**63)  # the doubles the recorder packs hold it exactly
    session = read_session(folder, inputs_only=True)
    assert session.truncated and session.tick_count == 100
    assert "/labctl/frame record after tick 99: malformed" in session.problem and "frame_number" in session.problem
    proc = _run_labctl("replay", str(folder), "-q")
    assert "Traceback" not in proc.stderr and proc.returncode == 5, proc.stderr  # an incomplete verification
    warning = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "frame_number" in warning[0] and "9223372036854775807" in warning[0], proc.stderr
    assert "replay reproduces all 300 commands of the 100 readable ticks bit for bit" in proc.stderr


def test_a_session_whose_first_frame_number_is_outside_int64_is_refused_in_one_line(tmp_path):
    folder = _crafted(tmp_path / "crafted", 0, 2**63 + 2**11)
    for args in (("replay", str(folder)), ("replay", str(folder), "--controller", "pi"), ("report", str(folder), "-q")):
        proc = _run_labctl(*args)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        (line,) = [line for line in proc.stderr.splitlines() if line.strip()]
        assert line.startswith("error:") and "nothing readable" in line and "frame_number" in line, proc.stderr


def test_packed_frames_keep_nulls_stamps_and_the_clock_flag_across_the_pipe():
    frame = {"tick": 0, "frame_number": 7, "receive_time": 0.5, "capture_time": None, "capture_on_daemon_clock": True,
             "poses": {"R1": [None, 1.0, 2.0], "B": [1.0, 2.0, 3.0]}, "stamps": {"R1": (3, None, 0.25)}}
    tick = {"tick": 0, "now": 0.5, "link_up": {"R1": True}, "requests": [["estop", "operator"]], "extra_stops": None,
            "applied": {"R1": [0.0, 0.0]}}
    packed = pack(LogRecords(ticks=[tick, {**tick, "tick": 1}], frames={0: frame}))
    piped = msgspec.msgpack.decode(msgspec.msgpack.encode([packed.inputs.rows, packed.inputs.keys]))
    for inputs in (packed.inputs, ReplayInputs(*piped)):
        (k, now, link_up, requests, extra, got, applied), second = list(inputs)
        assert (k, now, link_up, extra, applied) == (0, 0.5, {"R1": True}, None, {"R1": (0.0, 0.0)})
        assert [tuple(r) for r in requests] == [("estop", "operator")] and second[5] is None
        assert repr(got) == repr(frame_of(frame)) and math.isnan(got.poses["R1"].x) and got.stamps["R1"].counter == 3
        assert got.capture_on_daemon_clock is True and got.poses["B"] == (1.0, 2.0, 3.0)


def test_the_cli_is_single_threaded_where_replay_forks_its_reader():
    """labctl replay forks its reader child before importing the tick: an import that starts
    threads before that point (numpy's BLAS pool) would quietly send the read back in process."""
    code = "import os, pydantic, labctl.cli, labctl.cli.sessions, labctl.session.reader\nprint(len(os.listdir('/proc/self/task')))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0 and proc.stdout.split() == ["1"], proc.stderr

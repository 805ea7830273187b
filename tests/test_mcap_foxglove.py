"""Session logs as Foxglove and the ``mcap`` tools see them: chunked and indexed after a clean
run, every message valid against its channel's JSON Schema, the formation on Foxglove's
well-known channels, log times on the wall clock."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from labctl.session import foxglove
from labctl.session.format import TOPIC_FRAME, TOPIC_TICK
from labctl.session.mcap_scan import scan_messages
from labctl.session.reader import read_session
from labctl.session.schemas import PoseFrame, Tick, json_schema
from labctl.session.writer import SCHEMAS

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
FOXGLOVE_CHANNELS = {
    "/tf": "foxglove.FrameTransforms",
    "/formation/poses": "foxglove.PosesInFrame",
    "/formation/references": "foxglove.PosesInFrame",
    "/formation/scene": "foxglove.SceneUpdate",
}


def _labctl(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, env=ENV)


def _session(out: Path) -> Path:
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, Path]:
    """A 2 s `labctl sim` and a 2 s `labctl run` (sim drivers, real time), each a child process."""
    out = {}
    sim_out = tmp_path_factory.mktemp("sim")
    started = time.time_ns()
    proc = _labctl("sim", "paper-exp1-adrc", "--duration", "2", "--out", str(sim_out), "-q")
    assert proc.returncode == 0, proc.stderr
    out["sim"] = _session(sim_out)
    run_out = tmp_path_factory.mktemp("run")
    proc = _labctl("run", "paper-exp1-adrc", "--duration", "2", "--out", str(run_out),
                   "--no-keyboard", "--no-realtime-priority")
    assert proc.returncode == 0, proc.stderr
    out["run"] = _session(run_out)
    out["started_ns"] = started  # type: ignore[assignment]
    out["ended_ns"] = time.time_ns()  # type: ignore[assignment]
    return out


@pytest.mark.parametrize("kind", ["sim", "run"])
def test_a_clean_session_is_chunked_indexed_and_every_message_is_valid(sessions, kind):
    folder = sessions[kind]
    meta = json.loads((folder / "session.json").read_text())
    assert meta["log_layout"].startswith("chunked") and meta["finalise_s"] >= 0
    with open(folder / "log.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "no summary section"
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert summary.statistics.message_count > 0
        validators = {sid: jsonschema.Draft202012Validator(json.loads(s.data)) for sid, s in summary.schemas.items()}
        for v in validators.values():
            v.check_schema(v.schema)
        counts: dict[str, int] = {}
        log_times = []
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            record = json.loads(message.data)
            errors = list(validators[schema.id].iter_errors(record))
            assert not errors, f"{channel.topic}: {errors[0].message}"
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            log_times.append(message.log_time)
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    for topic, schema_name in FOXGLOVE_CHANNELS.items():
        assert names[topic] == schema_name and counts.get(topic, 0) >= 10, (topic, counts)
    assert counts[TOPIC_TICK] >= 100  # of 400: a loaded machine misses ticks in real time (284 seen at a load of ~20)
    # log times are Unix-epoch ns of the wall clock of the run: from when it started, 5 ms apart
    assert sessions["started_ns"] <= log_times[0] <= log_times[-1] <= sessions["ended_ns"] + 10**9
    assert log_times[0] == meta["log_time_origin_ns"]
    # the indexed path and labctl's own fast scanner agree on every message
    buf = (folder / "log.mcap").read_bytes()
    assert sum(counts.values()) == sum(1 for _ in scan_messages(buf)) == summary.statistics.message_count


def test_the_formation_is_in_the_3d_panel_frames(sessions):
    with open(sessions["sim"] / "log.mcap", "rb") as f:
        reader = make_reader(f)
        tf = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/tf"])]
    session = read_session(sessions["sim"])
    robots = set(session.profile.graph().order)
    last = tf[-1]["transforms"]
    assert {t["child_frame_id"] for t in last} == robots and {t["parent_frame_id"] for t in last} == {"world"}
    for t in last:
        q = t["rotation"]
        assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0)


def test_the_schemas_come_from_the_models_and_require_their_keys():
    assert SCHEMAS[TOPIC_TICK] == json_schema(Tick) and SCHEMAS[TOPIC_FRAME] == json_schema(PoseFrame)
    for topic, schema in SCHEMAS.items():
        validator = jsonschema.Draft202012Validator(schema)
        assert not validator.is_valid({}), f"{topic}: an empty message validates"
    assert SCHEMAS["/tf"]["title"] == "foxglove.FrameTransforms"
    entity = SCHEMAS["/formation/scene"]["properties"]["entities"]["items"]
    assert set(entity["required"]) >= {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "lines", "cubes"}


def test_a_mocap_dropout_is_null_and_its_schema_says_so():
    frame = PoseFrame(tick=3, frame_number=7, receive_time=1.5, capture_time=None,
                      poses={"R1": (math.nan, 0.2, 0.0)})
    import orjson

    record = json.loads(orjson.dumps(frame))
    assert record["poses"]["R1"][0] is None
    jsonschema.validate(record, SCHEMAS[TOPIC_FRAME])
    pose_item = SCHEMAS[TOPIC_FRAME]["properties"]["poses"]["additionalProperties"]["items"]
    assert pose_item["type"] == ["number", "null"] and "not finite" in pose_item["description"]
    with pytest.raises(jsonschema.ValidationError):  # a finite-only field refuses null
        jsonschema.validate({**record, "receive_time": None}, SCHEMAS[TOPIC_FRAME])


def test_a_robot_never_seen_is_left_out_of_the_foxglove_view():
    view = foxglove.FormationView(["L", "F"], {"F": "L"}, {}, 0.1)
    view.see({"L": (0.0, 0.0, 0.0), "F": (math.nan, math.nan, math.nan)})
    messages = view.messages(1_700_000_000_000_000_000, {"L": (0.5, 0.0), "F": (0.3, 0.0)})
    assert [t["child_frame_id"] for t in messages["/tf"]["transforms"]] == ["L"]
    for topic, message in messages.items():
        jsonschema.validate(message, foxglove.SCHEMAS[topic])
    assert messages["/tf"]["transforms"][0]["timestamp"] == {"sec": 1_700_000_000, "nsec": 0}


def _recorded(tmp_path: Path, monkeypatch=None, fail: bool = False) -> Path:
    from labctl.session import recorder as rec
    from labctl.sim.experiment import simulate
    from tests.conftest import load

    if fail:
        def no_space(*_args, **_kwargs):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(rec, "rewrite_chunked", no_space)
    profile = load("paper-exp1-adrc", duration_s=1.0)
    recorder = rec.SessionRecorder(tmp_path / "s", profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return tmp_path / "s"


def test_finalising_copies_every_message_unchanged_with_valid_crcs(tmp_path, monkeypatch):
    from labctl.session.finalise import rewrite_chunked

    streamed = _recorded(tmp_path / "a", monkeypatch, fail=True) / "log.mcap"
    monkeypatch.undo()
    chunked = tmp_path / "chunked.mcap"
    n = rewrite_chunked(streamed, chunked, SCHEMAS, chunk_bytes=4096)
    before = [(t, lt, bytes(d)) for t, lt, d in scan_messages(streamed.read_bytes())]
    assert n == len(before) and [(t, lt, bytes(d)) for t, lt, d in scan_messages(chunked.read_bytes())] == before
    with open(chunked, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert len(reader.get_summary().chunk_indexes) > 10
        got = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert got == before


def test_a_failed_finalisation_keeps_the_streamed_log(tmp_path, monkeypatch):
    folder = _recorded(tmp_path, monkeypatch, fail=True)
    meta = json.loads((folder / "session.json").read_text())
    assert meta["log_layout"].startswith("unchunked (streamed); finalising failed: OSError")
    assert not (folder / "log.mcap.chunking").exists()
    session = read_session(folder)
    assert not session.truncated and len(session.ticks) == 200


def test_close_never_rewrites_and_an_interrupted_run_keeps_its_streamed_log(tmp_path):
    """``close`` runs on the daemon's loop inside its shutdown budget: it must not do the chunked
    rewrite (11–27 s per hour of log); an interrupted run is not rewritten at all."""
    from labctl.session import recorder as rec
    from labctl.sim.experiment import simulate
    from tests.conftest import load

    profile = load("paper-exp1-adrc", duration_s=0.5)
    recorder = rec.SessionRecorder(tmp_path / "s", profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.close()
    assert recorder.meta["log_layout"] == rec.LAYOUT_STREAMED
    recorder.finalize(exit_code=143, reason="SIGTERM")
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert meta["log_layout"] == rec.LAYOUT_STREAMED and meta["status"] == "interrupted"
    assert read_session(tmp_path / "s").ticks

"""``labctl sessions`` says damaged, and why, where the reader would refuse a log or cut it short.

The listing checks the log's end records with the reader's own record checks (every record up
to the first tick, the last messages); ``check=True`` checks every record. Each log here is a
real 0.5 s simulation session with one crafted change, rewritten into ``tmp_path``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from labctl.session.files import SessionDamaged
from labctl.session.listing import STATE_DAMAGED, inspect_session, list_sessions
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from tests.conftest import load

BIG = 2**64 - 1
TICKS = 100


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("listing") / "base"
    profile = load("paper-exp1-adrc")
    profile = profile.model_copy(update={"duration_s": TICKS * profile.tick_s})
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return folder


def crafted(base: Path, dest: Path, change) -> Path:
    """A copy of ``base`` whose labctl records went through ``change(topic, record)``."""
    shutil.copytree(base, dest)
    with open(base / "log.mcap", "rb") as src, open(dest / "log.mcap", "wb") as out:
        writer = Writer(out)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(src).iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            data = message.data
            if channel.topic.startswith("/labctl/"):
                data = json.dumps(change(channel.topic, json.loads(data))).encode()
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        writer.finish()
    return dest


def at_tick(topic: str, at: int | None, **fields):
    def change(t: str, record: dict) -> dict:
        if t == topic and (at is None or record.get("tick") == at):
            record.update(fields)
        return record
    return change


def test_an_intact_log_lists_completed_with_all_its_ticks(base):
    item = inspect_session(base)
    assert item.state == "completed" and item.problems == [] and item.extent.ticks == TICKS


def test_every_frame_malformed_lists_damaged_nothing_readable_as_the_reader_says(base, tmp_path):
    folder = crafted(base, tmp_path / "all_frames", at_tick("/labctl/frame", None, frame_number=BIG))
    with pytest.raises(SessionDamaged, match="nothing readable"):
        read_session(folder)
    item = inspect_session(folder)
    assert item.damaged and item.extent.ticks == 0 and item.duration_s == 0.0
    (problem,) = item.problems
    assert "corrupted log, nothing readable" in problem and "frame_number" in problem
    assert inspect_session(folder, check=True).problems[0].startswith("log.mcap: corrupted log, nothing readable")


def test_a_malformed_last_tick_lists_the_readable_part_the_reader_reads(base, tmp_path):
    folder = crafted(base, tmp_path / "last_tick", at_tick("/labctl/tick", TICKS - 1, tick=BIG))
    readable = len(read_session(folder).ticks)
    assert readable == TICKS - 1
    item = inspect_session(folder)
    assert item.damaged and item.extent.ticks == readable
    assert f"readable part ends after {readable} ticks" in item.problems[0]
    assert item.duration_s == pytest.approx(readable * load("paper-exp1-adrc").tick_s)


def test_a_malformed_middle_record_is_found_by_check(base, tmp_path):
    folder = crafted(base, tmp_path / "middle", at_tick("/labctl/frame", TICKS // 2, frame_number=-(2**63) - 1))
    readable = len(read_session(folder).ticks)
    assert 0 < readable < TICKS
    assert not inspect_session(folder).damaged  # by default only the end records are decoded
    (checked,) = list_sessions(tmp_path, check=True)
    assert checked.damaged and checked.extent.ticks == readable
    assert f"readable part ends after {readable} ticks" in checked.problems[0]
    assert checked.state == STATE_DAMAGED

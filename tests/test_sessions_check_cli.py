"""``labctl sessions --check`` (a real child process): every record of each log is decoded, so a
malformed record in the middle of a log, which the default listing (end records only) does not
see, lists the session as damaged with where its readable part ends."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.test_sessions_listing_records import TICKS, at_tick, base, crafted  # noqa: F401  (base: a fixture)

ENV = {**os.environ, "RERUN_ANALYTICS": "0", "COLUMNS": "200"}


def _sessions(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "labctl", "sessions", *args, "--json"], capture_output=True, check=False,
                          text=True, timeout=120, env=ENV)
    assert proc.returncode == 0, proc.stderr
    (item,) = json.loads(proc.stdout)["sessions"]
    return item


def test_check_finds_a_malformed_middle_record(base, tmp_path):  # noqa: F811
    crafted(base, tmp_path / "s" / "middle", at_tick("/labctl/frame", TICKS // 2, frame_number=-(2**63) - 1))
    plain = _sessions(str(tmp_path / "s"))
    assert plain["state"] == "completed" and plain["ticks"] == TICKS
    checked = _sessions(str(tmp_path / "s"), "--check")
    assert checked["state"] == "damaged" and 0 < checked["ticks"] < TICKS
    assert f"readable part ends after {checked['ticks']} ticks" in checked["problems"][0]


def test_check_is_in_the_help():
    proc = subprocess.run([sys.executable, "-m", "labctl", "sessions", "--help"], capture_output=True, text=True, check=False,
                          timeout=60, env=ENV)
    assert proc.returncode == 0 and "--check" in proc.stdout and "slower" in proc.stdout

"""Fault-injection suite: every test here injects a fault through the real path (ptys, Zenoh
sessions on loopback, child processes, signals) and asserts the outcome. Run alone with
``pytest -m faults`` (or ``pytest tests/faults``)."""

from __future__ import annotations

from pathlib import Path

import pytest

_HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.faults)

"""The README's library example runs as written, and its quick-start scripts exist."""

from __future__ import annotations

import re

from tests.conftest import REPO


def _section(name: str) -> str:
    text = (REPO / "README.md").read_text()
    start = text.index(f"## {name}")
    end = text.find("\n## ", start + 3)
    return text[start : end if end > 0 else None]


def test_library_use_example_runs(capsys):
    block = re.search(r"```python\n(.*?)```", _section("Library use"), re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert "leader (v, w) =" in capsys.readouterr().out
    v, w = namespace["u_l"]
    assert abs(v) < 2.0 and abs(w) < 20.0


def test_quick_start_scripts_exist():
    quick = _section("Quick start")
    for script in re.findall(r"bash (scripts/\S+\.sh)", quick):
        assert (REPO / script).is_file(), script
    assert "scripts/test.sh" in (REPO / ".ci" / "run").read_text()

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


def test_dockerfile_copies_every_installed_folder():
    import tomllib

    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    folders = set(pyproject["tool"]["setuptools"]["package-dir"].values())
    docker = (REPO / "Dockerfile").read_text()
    for folder in folders:
        assert f"COPY {folder} ./{folder}" in docker, folder
    assert "pip install --no-cache-dir ." in docker


def test_non_editable_install_ships_drivers_and_profiles(tmp_path):
    import subprocess
    import sys

    target = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target", str(target), str(REPO)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (target / "labctl" / "drivers" / "sim.py").is_file()
    assert (target / "labctl" / "profiles" / "paper-exp1-adrc.yaml").is_file()
    eps = list(target.glob("labctl-*.dist-info/entry_points.txt"))
    assert eps and "labctl.robot_links" in eps[0].read_text()

"""Lean, portable installs (issue 15 point 4): what pyproject.toml declares, what a plain
``pip install .`` ships, what ``import labctl.cli`` costs, the message a missing extra gives,
and the Docker image's entry point, user and build context (read, not built: no engine here)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.conftest import REPO

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
HARD = {canonicalize_name(r.name): r for r in map(Requirement, PYPROJECT["project"]["dependencies"])}
EXTRAS = {k: [Requirement(r) for r in v] for k, v in PYPROJECT["project"]["optional-dependencies"].items()}
ENTRYPOINT = REPO / "scripts" / "docker-entrypoint.sh"


def _python(code: str, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "RERUN_ANALYTICS": "0", **kwargs.pop("env", {})}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, **kwargs)


# -- pyproject.toml --------------------------------------------------------------------------

def test_narrow_wheels_are_not_hard_dependencies():
    assert "scipy" not in HARD  # the observer's e^{S h} is a finite sum now
    assert "motioncapture" not in HARD
    assert [canonicalize_name(r.name) for r in EXTRAS["mocap"]] == ["motioncapture"]


@pytest.mark.parametrize(
    ("sys_platform", "machine", "wanted"),
    [("linux", "x86_64", True), ("linux", "aarch64", True), ("darwin", "arm64", True), ("darwin", "x86_64", False)],
)
def test_rerun_is_installed_wherever_it_has_a_wheel(sys_platform, machine, wanted):
    """The live viewer comes with a default install on Linux and Apple silicon; rerun-sdk 0.41
    has no macOS x86_64 wheel, so there it is left out instead of breaking ``pip install``."""
    env = {"sys_platform": sys_platform, "platform_machine": machine, "python_version": "3.12"}
    assert HARD["rerun-sdk"].marker.evaluate(env) is wanted


def _lower_bound(req: Requirement) -> Version | None:
    return max((Version(s.version) for s in req.specifier if s.operator in (">=", "==", "~=")), default=None)


def test_bounds_are_at_least_what_our_dependencies_require():
    """A declared floor below what another hard dependency needs is a bound that lies (numpy>=1.26
    beside rerun-sdk's numpy>=2): check each installed hard dependency's own requirements."""
    checked = 0
    for name in HARD:
        try:
            requires = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue
        for raw in requires:
            theirs = Requirement(raw)
            dep = canonicalize_name(theirs.name)
            if dep not in HARD or (theirs.marker is not None and "extra" in str(theirs.marker)):
                continue
            ours, floor = _lower_bound(HARD[dep]), _lower_bound(theirs)
            checked += 1
            assert floor is None or (ours is not None and ours >= floor), f"{dep}: ours {HARD[dep]}, {name} needs {theirs}"
    assert checked >= 1  # rerun-sdk → numpy at least
    assert _lower_bound(HARD["numpy"]) >= Version("2")
    assert _lower_bound(HARD["cryptography"]) >= Version("42")  # labctl.pki reads not_valid_after_utc (42.0)


def test_plain_install_ships_every_package(tmp_path):
    """``pip install .`` (the Dockerfile's) ships every package of the tree, the CLI included,
    and the installed copy runs ``labctl --help`` on its own."""
    target = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--target", str(target), str(REPO)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    roots = {"labctl": REPO / "labctl", "labctl/drivers": REPO / "drivers", "labctl/profiles": REPO / "profiles"}
    for installed, source in roots.items():
        for init in source.rglob("__init__.py"):
            rel = init.relative_to(source)
            if "__pycache__" not in rel.parts:
                assert (target / installed / rel).is_file(), f"{installed}/{rel} missing from the install"
    helped = _python(
        "import sys; sys.argv = ['labctl', '--help']; from labctl.__main__ import main; main()",
        cwd=tmp_path, env={"PYTHONPATH": str(target)},
    )
    assert helped.returncode == 0, helped.stderr
    assert "Usage" in helped.stdout


# -- import cost -----------------------------------------------------------------------------

HEAVY = ("scipy", "matplotlib", "rerun", "zenoh", "motioncapture", "mcap", "cryptography")


def test_profile_and_registry_import_no_heavy_package():
    proc = _python(
        "import sys, json\n"
        "import labctl.profile, labctl.profile_loading, labctl.runtime.registry, labctl.core.control, labctl.core.formation\n"
        f"print(json.dumps(sorted(m for m in {('numpy',) + HEAVY!r} if m in sys.modules)))"
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == []


def test_cli_import_and_a_design_need_no_scipy():
    proc = _python(
        "import sys, json\n"
        "import labctl.cli\n"
        "from labctl.core.observer import DiscreteGPIO\n"
        "assert DiscreteGPIO.design(7.0, 40.0, 0.005, 2).spectral_radius() < 1\n"
        f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == []


def test_help_starts_quickly():
    """Behaviour, not the figure (benchmarks/bench_import.py: median under 0.3 s): 10x margin."""
    code = "import sys; sys.argv = ['labctl', '--help']; from labctl.__main__ import main; main()"
    best = min(_timed(code) for _ in range(3))
    assert best < 3.0


def _timed(code: str) -> float:
    t0 = time.perf_counter()
    proc = _python(code)
    assert proc.returncode == 0, proc.stderr
    return time.perf_counter() - t0


# -- a profile needing a missing extra -------------------------------------------------------

HIDE = (
    "import sys\n"
    "class Absent:\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name.split('.')[0] in {hidden!r}:\n"
    "            raise ModuleNotFoundError(f'No module named {{name!r}}', name=name)\n"
    "sys.meta_path.insert(0, Absent())\n"
    "sys.argv = ['labctl', *{argv!r}]\n"
    "from labctl.__main__ import main\n"
    "main()\n"
)
"""Run the CLI as on an install without the ``hidden`` packages (their import fails)."""


def test_mocap_profile_without_the_extra_names_it():
    """``labctl check`` of a VICON profile on an install without motioncapture: exit 2, one line
    with the pip command, no traceback."""
    proc = _python(HIDE.format(hidden=("motioncapture",), argv=["check", "lab-vicon-bluetooth-exp1-adrc"]))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "pip install 'labctl[mocap]'" in proc.stderr
    assert "motioncapture" in proc.stderr and "Traceback" not in proc.stderr


def test_the_same_profile_checks_with_the_extra():
    proc = _python(HIDE.format(hidden=(), argv=["check", "lab-vicon-bluetooth-exp1-adrc"]))
    assert proc.returncode == 0, proc.stderr


def test_sim_without_rerun_runs_and_its_rerun_flag_names_the_package(tmp_path):
    """macOS x86_64 installs without rerun-sdk: ``labctl sim`` works, ``--rerun`` says why not (exit 2)."""
    argv = ["sim", "paper-exp1-adrc", "--duration", "0.5", "--out", str(tmp_path), "--quiet"]
    plain = _python(HIDE.format(hidden=("rerun",), argv=argv))
    assert plain.returncode == 0, plain.stderr
    flagged = _python(HIDE.format(hidden=("rerun",), argv=[*argv, "--rerun"]))
    assert flagged.returncode == 2, flagged.stdout + flagged.stderr
    assert "pip install 'rerun-sdk>=0.41,<0.42'" in flagged.stderr and "Traceback" not in flagged.stderr
    run = _python(HIDE.format(hidden=("rerun",), argv=["run", "paper-exp1-adrc", "--virtual", "--duration", "0.5",
                                                        "--out", str(tmp_path), "--rerun", "serve"]))
    assert run.returncode == 2 and "rerun-sdk" in run.stderr, run.stderr


def test_missing_hard_dependency_of_a_link_names_the_package(monkeypatch):
    import importlib.util

    from labctl.runtime.registry import ROBOT_LINKS, MissingDependencyError, load

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, p=None: None if n == "zenoh" else real(n, p))
    with pytest.raises(MissingDependencyError, match=r"pip install 'eclipse-zenoh>=1.0,<2'"):
        load(ROBOT_LINKS, "zenoh")
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, p=None: None if n.startswith("serial") else real(n, p))
    with pytest.raises(MissingDependencyError, match=r"pyserial>=3.5.*pyserial-asyncio-fast"):
        load(ROBOT_LINKS, "bluetooth")


# -- Docker ----------------------------------------------------------------------------------

def _stub_labctl(tmp_path: Path) -> dict[str, str]:
    """A ``labctl`` on PATH that prints its pid and its arguments as JSON."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    stub = bin_dir / "labctl"
    stub.write_text(
        "#!/bin/sh\n"
        f"exec {sys.executable} -c 'import json, os, sys; print(json.dumps([os.getpid(), sys.argv[1:]]))' \"$@\"\n"
    )
    stub.chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}


@pytest.mark.parametrize(
    "args",
    [["sim", "paper-exp1-adrc"], ["sim", "paper-exp1-adrc", "--duration", "2", "--out", "a dir/with spaces"], [], ["--help"]],
)
def test_entrypoint_takes_both_forms(tmp_path, args):
    env = _stub_labctl(tmp_path)
    results = []
    for argv in (args, ["labctl", *args]):
        proc = subprocess.Popen(["sh", str(ENTRYPOINT), *argv], env=env, stdout=subprocess.PIPE, text=True)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0
        pid, passed = json.loads(out)
        assert pid == proc.pid  # exec'd: labctl is the container's main process and gets its signals
        results.append(passed)
    assert results[0] == results[1] == args


def test_entrypoint_runs_the_real_cli(tmp_path):
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "COLUMNS": "100"}
    outputs = []
    for argv in (["--help"], ["labctl", "--help"]):
        proc = subprocess.run(["sh", str(ENTRYPOINT), *argv], env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        outputs.append(proc.stdout)
    assert outputs[0] == outputs[1] and "sim" in outputs[0]


def _dockerfile() -> list[tuple[str, str]]:
    """(instruction, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", (REPO / "Dockerfile").read_text())
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "") for line in lines]


def _ignored(path: str, patterns: list[str]) -> bool:
    """Docker's build-context rule for patterns without ``!``: a path is left out when it or one
    of its parent folders matches (``*`` within a name, ``**`` across folders)."""
    def regex(pattern: str) -> re.Pattern:
        out = re.escape(pattern.strip("/")).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*")
        return re.compile(out.replace(r"\*", "[^/]*").replace(r"\?", "[^/]") + "$")

    compiled = [regex(p) for p in patterns]
    parts = path.split("/")
    return any(rx.match("/".join(parts[:i])) for rx in compiled for i in range(1, len(parts) + 1))


def test_dockerfile_runs_as_a_user_through_the_entrypoint():
    steps = _dockerfile()
    users = [args for op, args in steps if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    ops = [op for op, _ in steps]
    assert ops.index("USER") < ops.index("ENTRYPOINT")
    entry = json.loads(next(args for op, args in steps if op == "ENTRYPOINT"))
    assert entry == ["labctl-entrypoint"]
    assert any(op == "COPY" and args.startswith("scripts/docker-entrypoint.sh ") for op, args in steps)
    run = " ".join(args for op, args in steps if op == "RUN")
    assert f"useradd" in run and users[-1] in run


def test_dockerignore_keeps_the_context_small_and_the_sources_in():
    patterns = [p.strip() for p in (REPO / ".dockerignore").read_text().splitlines() if p.strip() and not p.startswith("#")]
    assert not any(p.startswith("!") for p in patterns)  # _ignored does not model exceptions
    for big in (".venv/lib/python3.11/site-packages/numpy/__init__.py", "sessions/2026-01-01/run.mcap", ".git/HEAD",
                "labctl/__pycache__/profile.cpython-311.pyc", "drivers/mocap/__pycache__/x.pyc", "out/view.rrd",
                "view.rrd", "build/lib/labctl/__init__.py", "labctl.egg-info/PKG-INFO"):
        assert _ignored(big, patterns), big
    sources = [args.split()[:-1] for op, args in _dockerfile() if op == "COPY"]
    for source in (s for group in sources for s in group if not s.startswith("--")):
        assert (REPO / source).exists(), source
        assert not _ignored(source, patterns), source
        if (REPO / source).is_dir():
            for f in (REPO / source).rglob("*.py"):
                if "__pycache__" not in f.parts:
                    assert not _ignored(str(f.relative_to(REPO)), patterns), f


def test_setup_installs_what_the_tests_import():
    """scripts/setup.sh installs the mocap extra beside the test extra (the mocap tests use it)."""
    setup = (REPO / "scripts" / "setup.sh").read_text()
    assert '-e ".[test,mocap]"' in setup and "motioncapture" in setup

"""Hostile and malformed profiles (issue 10 point 6): refused with exit 2 naming the field, the
value and what was expected — never a traceback, a hang, unbounded memory or a write outside ``--out``.

Each class of bad input found in review is one case of ``CLASSES``; every case is loaded in-process,
and a representative subset also through ``labctl check`` as a real child process. A hypothesis
test mutates the shipped profiles and asserts "valid, or ProfileError naming the field".
"""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from labctl.cli import app
from labctl.errors import ProfileError
from labctl.profile import Profile, load_profile, parse_profile
from labctl.profile_loading import MAX_PROFILE_BYTES, load_yaml_text
from labctl.profile_types import MAX_ROBOT_TICKS
from labctl.runtime.assembly import check_drivers
from tests.conftest import PROFILES, profile_dict

pytestmark = pytest.mark.faults

BASE = (PROFILES / "paper-exp1-adrc.yaml").read_text()


def _with(**fields) -> str:
    data = yaml.safe_load(BASE)
    data.update(fields)
    return yaml.safe_dump(data, sort_keys=False)


def _nested(path: list, value) -> str:
    data = yaml.safe_load(BASE)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return yaml.safe_dump(data, sort_keys=False)


def _chain(n: int) -> str:
    robots = [{"name": "N0", "trajectory": {"kind": "circle", "radius": 0.5, "period_s": 30.0, "clockwise": True}}]
    robots += [{"name": f"N{i}", "follows": f"N{i - 1}", "formation": [{"d": 0.25, "alpha": 1.2}]} for i in range(1, n)]
    return _with(robots=robots, plant={"substeps": 2}, safety={"geofence": None})


def _alias_bomb(levels: int = 9) -> str:
    lines = ['lol0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"lol{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return BASE + "\n".join(lines) + "\n"


# (class, file content as str or bytes, fragments the message must hold)
CLASSES = [
    ("non-utf8", BASE.encode() + b"\ndescription: caf\xe9\n", ["byte 0xe9", "not UTF-8", "line"]),
    ("binary", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)), ["NUL byte at offset", "binary"]),
    ("utf16", BASE.encode("utf-16"), ["NUL byte", "expected UTF-8"]),
    ("nul-escape-in-name", BASE.replace("name: paper-exp1-adrc", 'name: "paper\\0exp1"'), ["name", "U+0000"]),
    ("control-char-in-string", BASE.replace('description: "', 'description: "\\e[31m'), ["description", "U+001B"]),
    ("deep-flow-nesting", BASE + "deep: " + "[" * 200 + "]" * 200 + "\n", ["deep.0.0", "nesting depth 33", "at most 32"]),
    ("very-deep-flow-nesting", BASE + "deep: " + "[" * 100_000 + "]" * 100_000 + "\n", ["nesting depth"]),
    ("deep-block-nesting", BASE + "".join("  " * i + f"k{i}:\n" for i in range(100)) + "  " * 100 + "x: 1\n",
     ["nesting depth 33"]),
    ("5000-digit-integer", BASE.replace("seed: 1", "seed: 1" + "0" * 4999), ["seed", "5000 characters", "at most 40"]),
    ("duration-1e308", _with(duration_s=1e308), ["duration_s = 1e+308", "less than or equal to 86400"]),
    ("duration-1e9", _with(duration_s=1e9), ["duration_s = 1000000000.0", "less than or equal to 86400"]),
    ("duration-inf", _with(duration_s=math.inf), ["duration_s = inf", "finite"]),
    ("tick-1e-9", _with(tick_s=1e-9), ["tick_s = 1e-09", "[0.0001, 0.1]"]),
    ("tick-nan", _with(tick_s=math.nan), ["tick_s = nan", "finite"]),
    ("robot-ticks", _with(duration_s=86400.0, tick_s=0.0002), ["duration_s = 86400.0", "robot-ticks"]),
    ("3000-robot-chain", _chain(3000), ["expands to more than 30000 YAML nodes"]),
    ("gains-1e300", _nested(["leader_gains", "omega"], [1e300, 40.0]), ["leader_gains.omega.0 = 1e+300", "less than"]),
    ("negative-seed", _with(seed=-1), ["seed = -1", "greater than or equal to 0"]),
    ("seed-2**70", _with(seed=2**70), ["seed = 1180591620717411303424", "less than or equal to 4294967295"]),
    ("empty-windows", _nested(["metrics", "windows_s"], []), ["metrics.windows_s", "at least 1 item"]),
    ("reversed-window", _nested(["metrics", "windows_s"], [[0.0, 30.0], [15.0, 5.0]]),
     ["metrics.windows_s", "window [1] = [15.0, 5.0]", "t0 < t1"]),
    ("unknown-bus-mode", _with(agents={"robots": ["R1"], "bus": {"mode": "bogus"}}),
     ["agents.bus", "mode = 'bogus'", "'peer', 'client' or 'router'"]),
    ("name-dot-dot", _with(name="../../x"), ["name", "'../../x'", "safe file name"]),
    ("name-absolute", _with(name="/tmp/x"), ["name", "'/tmp/x'", "safe file name"]),
    ("name-dot", _with(name=".."), ["name", "'..'", "safe file name"]),
    ("robot-name-slash", _nested(["robots", 2, "name"], "R/1"), ["robots.2.name", "'R/1'"]),
    ("body-name-path", _with(drivers={"bodies": {"R1": "../x/y"}}), ["drivers.bodies.R1", "'../x/y'", "without '/'"]),
    ("duplicate-top-key", BASE + "seed: 7\n", ["duplicate key 'seed'", "first on line", "expected each key once"]),
    ("duplicate-nested-key", BASE.replace("radius: 0.5,", "radius: 0.5, radius: 9.0,"),
     ["robots.0.trajectory.radius", "duplicate key 'radius'"]),
    ("alias-bomb", _alias_bomb(), ["lol", "expands to more than 30000 YAML nodes"]),
    ("recursive-alias", BASE + "loop: &a [1, *a]\n", ["loop.1", "recursive"]),
    ("too-many-aliases", BASE + "x: &x 1\nys: [" + ", ".join(["*x"] * 300) + "]\n", ["ys.256", "at most 256 aliases"]),
    ("undefined-alias", BASE + "x: *nowhere\n", ["not valid YAML", "nowhere"]),
    ("huge-file", BASE + "#" * (MAX_PROFILE_BYTES + 1) + "\n", ["bytes", f"at most {MAX_PROFILE_BYTES}"]),
    ("not-a-mapping", "- 1\n- 2\n", ["expected a mapping"]),
    ("python-tag", BASE + "x: !!python/object/apply:os.system ['true']\n", ["not valid YAML", "python/object"]),
    ("too-many-segments", _nested(["robots", 1, "formation"], [{"from_s": float(i), "d": 0.25, "alpha": 1.2} for i in range(101)]),
     ["robots.1.formation", "at most 100"]),
    ("degenerate-polyline", _nested(["robots", 0, "trajectory"], {"kind": "polyline", "waypoints": [[0, 0], [0, 0]]}),
     ["robots[0] (R3).trajectory", "coincide"]),
    ("huge-coordinate", _nested(["robots", 0, "initial_pose"], [1e200, 0.0, 0.0]), ["robots.0.initial_pose.0 = 1e+200"]),
    ("markup-in-value", _with(controller="[/]"), ["controller = '[/]'"]),
    ("long-description", _with(description="x" * 5000), ["description", "at most 2000 characters"]),
]

SUBPROCESS = ["non-utf8", "binary", "very-deep-flow-nesting", "5000-digit-integer", "duration-1e9", "alias-bomb",
              "duplicate-top-key", "name-dot-dot", "markup-in-value"]


def _write(folder: Path, content: str | bytes, name: str = "hostile.yaml") -> Path:
    path = folder / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


@pytest.mark.parametrize("label,content,fragments", CLASSES, ids=[c[0] for c in CLASSES])
def test_each_class_is_refused_naming_field_value_and_expectation(tmp_path, label, content, fragments):
    path = _write(tmp_path, content)
    t0 = time.perf_counter()
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    elapsed = time.perf_counter() - t0
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, f"{label}: {fragment!r} not in {message!r}"
    assert elapsed < 10.0, f"{label}: refused only after {elapsed:.1f} s"


def test_labctl_check_exits_2_without_traceback_for_each_class(tmp_path):
    """The representative subset through the real entry point, each a child process (run concurrently)."""
    cases = {c[0]: c for c in CLASSES if c[0] in SUBPROCESS}
    assert len(cases) == len(SUBPROCESS)
    procs = {}
    for label, (_, content, fragments) in cases.items():
        path = _write(tmp_path, content, f"{label}.yaml")
        procs[label] = subprocess.Popen([sys.executable, "-m", "labctl", "check", str(path)], stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        for label, proc in procs.items():
            out, err = proc.communicate(timeout=120)
            assert proc.returncode == 2, f"{label}: exit {proc.returncode}\n{err}"
            assert "Traceback" not in out + err, f"{label}: {err}"
            assert "error:" in err
            squashed = " ".join(err.split())  # rich wraps long lines
            assert cases[label][2][0].replace(" ", "") in squashed.replace(" ", ""), f"{label}: {err}"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_not_a_regular_file_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    (tmp_path / "dir.yaml").mkdir()
    for path in (fifo, tmp_path / "dir.yaml", Path("/dev/zero")):
        with pytest.raises(ProfileError, match="not a regular file"):
            load_profile(path)


def test_command_line_overrides_go_through_the_same_validation(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    for args, fragment in [
        (["--duration", "1e9"], "duration_s = 1000000000.0"),
        (["--duration", "nan"], "duration_s = nan"),
        (["--duration", "-1"], "duration_s = -1.0"),
        (["--seed", "-1"], "seed = -1"),
        (["--seed", str(2**70)], "seed = 1180591620717411303424"),
        (["--controller", "[/]"], "controller = '[/]'"),
    ]:
        t0 = time.perf_counter()
        result = runner.invoke(app, ["sim", "paper-exp1-adrc", "--out", str(out), "-q", *args])
        assert result.exit_code == 2, (args, result.output)
        assert isinstance(result.exception, SystemExit), (args, result.exception)
        assert fragment in " ".join(result.output.split()), (args, result.output)
        assert time.perf_counter() - t0 < 10.0
    for command in (["run", "paper-exp1-adrc", "--virtual", "--duration", "1e9"],
                    ["agent", "zenoh-agents-exp1-adrc", "--robot", "R1", "--duration", "inf"]):
        result = runner.invoke(app, [*command, "--out", str(out)])
        assert result.exit_code == 2, (command, result.output)
        assert "duration_s" in result.output
    assert not out.exists() or not any(out.iterdir())


def test_replay_set_goes_through_the_same_validation(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    result = runner.invoke(app, ["sim", "paper-exp1-adrc", "--out", str(out), "--duration", "0.05", "-q"])
    assert result.exit_code == 0, result.output
    (session,) = [p for p in out.iterdir() if p.is_dir()]
    bomb = "[" + ",".join(["*a"] * 9) + "]"
    for sets, fragment in [
        (["seed=-1"], "seed = -1"),
        (["seed=" + "9" * 5000], "5000 characters"),
        (["leader_gains.omega=[1.0e+300, 40]"], "leader_gains.omega.0 = 1e+300"),
        (["robots.x=1"], "no field 'robots.x'"),
        (["robots.7.name=R9"], "no field 'robots.7'"),
        (["robots.1.name=../x"], "robots.1.name"),
        (["metrics.windows_s=[[5, 1]]"], "t0 < t1"),
        (["duration_s=1e9"], "duration_s"),
        (["seed=*nowhere"], "not valid YAML"),
        ([f"metrics.windows_s=[&a [1, 2], {bomb}]"], "at most"),
        (['description="\\0"'], "U+0000"),
        (["geometry"], "expected key.path=value"),
    ]:
        result = runner.invoke(app, ["replay", str(session), "-q", *[a for s in sets for a in ("--set", s)]])
        assert result.exit_code == 2, (sets, result.output)
        assert isinstance(result.exception, SystemExit), (sets, result.exception)
        assert fragment in " ".join(result.output.split()), (sets, result.output)
    result = runner.invoke(app, ["replay", str(session), "-q", "--set", "robots.1.formation.0.d=0.3"])
    assert result.exit_code == 0, result.output


HOSTILE_NAMES = ["../../escaped", "../sibling", "/tmp/labctl-hardening-abs", "..", "a/../../b", "sub/dir", "x\x00y", "~root"]


def _tree(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def test_sim_never_writes_outside_out_for_hostile_names(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    out = work / "out"
    before = _tree(tmp_path)
    runner = CliRunner()
    for i, name in enumerate(HOSTILE_NAMES):
        path = _write(work, _with(name=name), f"hostile{i}.yaml")
        before.add(path)
        result = runner.invoke(app, ["sim", str(path), "--out", str(out), "--duration", "0.05", "-q"])
        assert result.exit_code == 2, (name, result.output)
        assert "safe file name" in " ".join(result.output.split()) or "U+0000" in result.output, (name, result.output)
    # and once as a real child process, from another working directory
    proc = subprocess.run([sys.executable, "-m", "labctl", "sim", str(work / "hostile0.yaml"), "--out", "out",
                           "--duration", "0.05", "-q"], cwd=work, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert _tree(tmp_path) - before <= {out}
    assert not out.exists() or not any(out.iterdir())
    assert not Path("/tmp/labctl-hardening-abs").exists()


def test_valid_profiles_at_the_bounds_load_and_simulate(tmp_path):
    """The limits themselves are usable: a 500-robot profile, extreme gains, the shortest and longest tick."""
    from labctl.sim.experiment import simulate

    edge = {
        "leader_gains": {"zeta": [100.0, 1e-3], "omega": [1e4, 1e-3], "wbar": [100.0, 1e-3], "extended_states": 4},
        "follower_gains": {"zeta": [100.0, 100.0], "omega": [1e4, 1e4], "wbar": [100.0, 100.0], "extended_states": 4},
        "seed": 2**32 - 1,
    }
    for tick in (1e-4, 0.1):
        data = yaml.safe_load(_with(**edge, tick_s=tick, duration_s=20 * tick))
        data["safety"] = {"stale_pose_s": 0.2, "geofence": None}
        profile = parse_profile(data, f"edge tick {tick}")
        log = simulate(profile)
        assert log.t.size == 20
    big = load_profile(_write(tmp_path, _chain(500)))
    assert len(big.robots) == 500 and big.graph().order[-1] == "N499"
    result = CliRunner().invoke(app, ["check", str(tmp_path / "hostile.yaml")])
    assert result.exit_code == 0, result.output
    log = simulate(big.model_copy(update={"duration_s": 4 * big.tick_s}))
    assert log.t.size == 4


def test_what_if_name_stays_a_safe_name_of_at_most_64_characters():
    from labctl.cli.common import apply_sets as _apply_sets

    profile = parse_profile({**profile_dict("paper-exp1-adrc"), "name": "n" * 64})
    other = _apply_sets(profile, ["robots.1.formation.0.d=0.3", "name=../../x"], "pi")
    assert other.name == "n" * 56 + "-what-if" and other.controller == "pi"
    assert other.robot("R2").formation[0].d == 0.3


def test_yaml_merge_and_small_anchors_stay_allowed():
    data = load_yaml_text("base: &g {zeta: [4.0, 4.0], omega: [30.0, 30.0]}\nleader: {<<: *g, zeta: [7.0, 7.0]}\n")
    assert data["leader"] == {"zeta": [7.0, 7.0], "omega": [30.0, 30.0]}


# ---- hypothesis: mutations of the shipped profiles -------------------------------------------

SHIPPED = sorted(p.stem for p in PROFILES.glob("*.yaml"))
HOSTILE_VALUES = st.one_of(
    st.sampled_from([
        0, -1, 1, 2**32, 2**70, -(2**70), 10**50, 1e308, -1e308, 1e-9, 1e-300, 1e9, math.nan, math.inf, -math.inf,
        "", "\x00", "a\x00b", "../../x", "/etc/passwd", "..", ".", "a/b", "a\\b", "[/]", "x" * 5000, "R1", "R9",
        True, False, None, [], {}, [[[[[[[[]]]]]]]], {"driver": "sim"}, "tcp/127.0.0.1:7447", "bogus",
    ]),
    st.integers(), st.floats(), st.text(max_size=20),
    st.recursive(st.none() | st.integers(-5, 5) | st.text(max_size=3), lambda c: st.lists(c, max_size=3), max_leaves=6),
)


def _paths(node, prefix=(), seen=None) -> list[tuple]:
    """Every key path of a profile tree, each shared container once (a bomb is walked, not expanded)."""
    seen = set() if seen is None else seen
    if id(node) in seen:
        return []
    seen.add(id(node))
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else []
    for key, value in items:
        out.append(prefix + (key,))
        out.extend(_paths(value, prefix + (key,), seen))
    return out


def _deep(depth: int) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


def _bomb(levels: int) -> list:
    value: list = ["lol"] * 9
    for _ in range(levels):
        value = [value] * 9  # one object repeated: yaml.safe_dump writes anchors and aliases
    return value


@st.composite
def mutated_profiles(draw) -> bytes:
    data = copy.deepcopy(profile_dict(draw(st.sampled_from(SHIPPED))))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        old = parent[path[-1]]
        kind = draw(st.sampled_from(["delete", "hostile", "swap", "deep", "bomb", "share", "nudge", "nudge"]))
        if kind == "delete":
            del parent[path[-1]]
            continue
        new = {
            "hostile": lambda: draw(HOSTILE_VALUES),
            "swap": lambda: draw(st.sampled_from(
                [[old], {"x": old}] + ([] if isinstance(old, (list, dict)) else [str(old), repr(old)]))),
            "deep": lambda: _deep(draw(st.integers(20, 60))),
            "bomb": lambda: _bomb(draw(st.integers(1, 6))),
            "share": lambda: copy.deepcopy(data.get("robots", old)),
            "nudge": lambda: old * draw(st.sampled_from([0.5, 0.99, 1.01, 2.0])) if type(old) is float else old,
        }[kind]()
        parent[path[-1]] = new
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=False).encode()
    tail = draw(st.sampled_from(["", "", "", "dup", "byte"]))
    if tail == "dup" and data:
        text += f"\n{draw(st.sampled_from(sorted(data)))}: 1\n".encode()
    elif tail == "byte":
        at = draw(st.integers(0, len(text)))
        text = text[:at] + bytes([draw(st.sampled_from([0x00, 0x80, 0xFF, 0x1B, 0x0A, 0x7B, 0x26, 0x2A]))]) + text[at:]
    return text


def _field_names() -> set[str]:
    names: set[str] = set()

    def walk(schema: dict) -> None:
        for key, value in schema.items():
            if key == "properties":
                names.update(value)
            if isinstance(value, dict):
                walk(value)
            elif isinstance(value, list):
                for v in value:
                    if isinstance(v, dict):
                        walk(v)

    walk(Profile.model_json_schema())
    return names


FIELDS = _field_names()
COUNTS = {"valid": 0, "refused": 0}


@settings(max_examples=200, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example])
@given(mutated_profiles())
def test_mutated_profiles_are_valid_or_refused_naming_the_field(content):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(Path(folder), content)
        t0 = time.perf_counter()
        try:
            profile = load_profile(path)
            check_drivers(profile)
        except ProfileError as exc:
            message = str(exc)
            COUNTS["refused"] += 1
            assert message.startswith(str(path)) or "drivers" in message, message
            assert "Traceback" not in message and len(message) < 20_000
            named = any(f in message for f in FIELDS) or "line " in message or "top level" in message
            assert named, f"no field named in {message!r}"
        else:
            COUNTS["valid"] += 1
            profile.graph()
            profile.initial_poses()
            profile.schedules()
            assert 0 < profile.n_ticks() <= MAX_ROBOT_TICKS
            profile.model_dump_json()
        assert time.perf_counter() - t0 < 5.0, "one profile took over 5 s to load"
        result = CliRunner().invoke(app, ["check", str(path)])
        assert result.exit_code in (0, 2), result.output
        assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
        assert os.listdir(folder) == ["hostile.yaml"]


def test_zz_hypothesis_counts_reported(capsys):
    """Prints how many mutated profiles were valid and how many were refused (for the closing note)."""
    if sum(COUNTS.values()):
        with capsys.disabled():
            print(f"\nprofile hardening: {len(CLASSES)} classes; mutated profiles: {COUNTS['valid']} valid, "
                  f"{COUNTS['refused']} refused (exit 2)")


def test_more_robots_than_the_limit_are_refused_naming_it():
    """A YAML file reaches the node limit first (3000-robot chain above); a profile built in Python
    reaches MAX_ROBOTS."""
    import yaml

    from labctl.profile import parse_profile
    from labctl.profile_types import MAX_ROBOTS

    data = yaml.safe_load(_chain(MAX_ROBOTS + 1))
    with pytest.raises(ProfileError) as info:
        parse_profile(data)
    assert "robots" in str(info.value) and f"at most {MAX_ROBOTS} items" in str(info.value)

"""Platform × Python wheel table for labctl's dependencies, from pip's own resolver.

For each CPython (3.11–3.13) × platform (Linux x86_64/aarch64, macOS arm64/x86_64) this asks
``pip install --dry-run --only-binary=:all: --platform … --python-version …`` to resolve the
hard dependencies of ``pyproject.toml`` (markers evaluated for that platform, transitive
dependencies included), then each extra on its own. A cell is the wheel version pip picked, or
``NO WHEEL``. Needs the package index (network); takes ~1–2 min.

    python benchmarks/wheel_table.py [--extras mocap] [--macos 12_0] [--markdown]

Exit 0 when every hard dependency has a wheel on every combination, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
PYTHONS = ("3.11", "3.12", "3.13")
MANYLINUX = [f"manylinux_2_{minor}" for minor in range(35, 16, -1)] + ["manylinux2014"]
PLATFORMS = {
    # name: (pip --platform tags, sys_platform, platform_machine); Linux: glibc ≤ 2.35
    # (Raspberry Pi OS 12, Jetson/Ubuntu 22.04); macOS: --macos (12_0, Monterey; pip adds older tags).
    "linux x86_64": ([f"{m}_x86_64" for m in MANYLINUX], "linux", "x86_64"),
    "linux aarch64": ([f"{m}_aarch64" for m in MANYLINUX], "linux", "aarch64"),
    "macos arm64": (["macosx_{macos}_arm64"], "darwin", "arm64"),
    "macos x86_64": (["macosx_{macos}_x86_64"], "darwin", "x86_64"),
}
NO_WHEEL = "NO WHEEL"


def project_requirements() -> tuple[list[Requirement], dict[str, list[Requirement]]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = {k: [Requirement(r) for r in v] for k, v in project.get("optional-dependencies", {}).items()}
    return [Requirement(r) for r in project["dependencies"]], extras


def applicable(reqs: list[Requirement], python: str, sys_platform: str, machine: str) -> list[Requirement]:
    """The requirements whose markers hold on that platform (pip does not re-evaluate them)."""
    env = {
        **default_environment(),
        "python_version": python,
        "python_full_version": f"{python}.0",
        "sys_platform": sys_platform,
        "platform_system": {"linux": "Linux", "darwin": "Darwin"}[sys_platform],
        "platform_machine": machine,
        "os_name": "posix",
        "implementation_name": "cpython",
        "platform_python_implementation": "CPython",
        "extra": "",
    }
    return [r for r in reqs if r.marker is None or r.marker.evaluate(env)]


def _pip_resolve(specs: list[str], tags: list[str], python: str) -> tuple[dict[str, str], str | None]:
    """(name → version pip picked, the first unsatisfiable requirement or None)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--quiet", "--ignore-installed",
               "--only-binary=:all:", "--python-version", python, "--target", str(Path(tmp) / "t"),
               "--report", str(report), "--disable-pip-version-check"]
        for tag in tags:
            cmd += ["--platform", tag]
        proc = subprocess.run(cmd + specs, capture_output=True, text=True, timeout=600)
        if proc.returncode == 0:
            picked = json.loads(report.read_text())["install"]
            return {canonicalize_name(i["metadata"]["name"]): i["metadata"]["version"] for i in picked}, None
        missing = re.search(r"No matching distribution found for (\S+)", proc.stderr)
        if missing is None:
            raise RuntimeError(f"pip failed for {specs} on {tags[0]} py{python}:\n{proc.stderr[-2000:]}")
        return {}, missing.group(1)


def resolve(reqs: list[Requirement], tags: list[str], python: str) -> dict[str, str]:
    """Each requirement → its wheel version; those without a wheel (or whose dependency has
    none: ``NO WHEEL (via dep)``) are dropped one by one and the rest resolved again."""
    left = {canonicalize_name(r.name): r for r in reqs}
    cells: dict[str, str] = {}
    while left:
        picked, missing = _pip_resolve([str(r).split(";")[0] for r in left.values()], tags, python)
        if missing is None:
            cells.update({name: picked.get(name, "?") for name in left})
            break
        name = canonicalize_name(Requirement(missing).name)
        if name in left:
            cells[name] = NO_WHEEL
            del left[name]
            continue
        for culprit in list(left):  # a transitive dependency: find which direct one pulls it in
            if _pip_resolve([str(left[culprit]).split(";")[0]], tags, python)[1] is not None:
                cells[culprit] = f"{NO_WHEEL} (via {name})"
                del left[culprit]
                break
        else:
            raise RuntimeError(f"{missing} has no wheel but no single requirement pulls it in")
    return cells


def table(extras: list[str], macos: str = "12_0") -> tuple[list[str], list[list[str]], int]:
    hard, optional = project_requirements()
    columns = [canonicalize_name(r.name) for r in hard]
    for extra in extras:
        columns += [f"[{extra}] {canonicalize_name(r.name)}" for r in optional[extra]]
    rows, gaps = [], 0
    for platform, (tag_patterns, sys_platform, machine) in PLATFORMS.items():
        tags = [t.format(macos=macos) for t in tag_patterns]
        for python in PYTHONS:
            wanted = applicable(hard, python, sys_platform, machine)
            cells = resolve(wanted, tags, python)
            row = [cells.get(c, "not required") for c in columns[: len(hard)]]
            gaps += any(v.startswith(NO_WHEEL) for v in row)
            for extra in extras:
                extra_cells = resolve(applicable(optional[extra], python, sys_platform, machine), tags, python)
                row += [extra_cells.get(canonicalize_name(r.name), "not required") for r in optional[extra]]
            rows.append([platform, f"cp{python.replace('.', '')}", *row])
            print(f"  {platform} py{python}: done", file=sys.stderr, flush=True)
    return ["platform", "python", *columns], rows, gaps


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--extras", nargs="*", default=["mocap"], help="extras to add as columns")
    parser.add_argument("--macos", default="12_0", help="oldest macOS to support, as in wheel tags (14_0: Sonoma)")
    parser.add_argument("--markdown", action="store_true", help="a Markdown table (default: aligned text)")
    args = parser.parse_args()
    header, rows, gaps = table(args.extras, args.macos)
    if args.markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for row in rows:
            print("| " + " | ".join(row) + " |")
    else:
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        for row in [header, *rows]:
            print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())
    print(f"\n{len(rows) - gaps} of {len(rows)} platform × Python combinations install every hard dependency from wheels")
    return 0 if gaps == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

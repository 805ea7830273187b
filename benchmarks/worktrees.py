"""Source trees for benchmarks that compare this checkout with a baseline commit.

    from worktrees import ROOT, compared_trees, tree_env, worktree

    with worktree("ff6baac") as base:                       # a git worktree under /tmp, removed afterwards
        subprocess.run([sys.executable, "-m", "labctl", ...], cwd=base, env=tree_env(base))

    with compared_trees(baseline="ff6baac", after=None) as trees:   # {"before ff6baac": …, "working tree": ROOT}
        for label, tree in trees.items(): ...

A tree runs with this venv: ``tree_env(tree)`` puts the tree first on ``PYTHONPATH``, so
``import labctl`` finds the tree's package before the venv's editable install. That install
maps ``labctl.drivers`` and ``labctl.profiles`` to this checkout's ``drivers/`` and
``profiles/``; a worktree gets ``labctl/drivers`` and ``labctl/profiles`` links to its own, so the
old tree runs its own code throughout (checked by importing both from the tree once).

A worktree is made in a fresh directory under /tmp (``tempfile.mkdtemp``: a unique name, so
parallel benchmarks do not collide) and removed on every way out of the ``with``: normal end,
exception, Ctrl-C, and SIGTERM (turned into ``SystemExit`` while the ``with`` runs). Ctrl-C and
SIGTERM are ignored while the removal itself runs. A SIGKILL leaves the directory behind:
``git worktree prune`` (run before each new worktree) drops its record once the directory is gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
"""This checkout (the working tree)."""

MAPPED = {"drivers": "drivers", "profiles": "profiles"}
"""``labctl/<name>`` → the top-level folder the editable install maps the subpackage to."""

CHECK = "import importlib, sys\nfor name in sys.argv[1:]:\n    print(importlib.import_module(name).__file__)"
"""Prints the file each module named on the command line imports from."""


class WorktreeError(RuntimeError):
    """A baseline tree could not be made or does not import its own code."""


def tree_env(tree: Path, env: dict[str, str] | None = None, **extra: str) -> dict[str, str]:
    """The environment a process of ``tree`` runs with: ``tree`` first on ``PYTHONPATH`` (this
    checkout: unchanged), no ``PYTHONSTARTUP``; ``extra`` variables added."""
    out = dict(os.environ if env is None else env)
    out.pop("PYTHONSTARTUP", None)
    if Path(tree).resolve() != ROOT:
        rest = out.get("PYTHONPATH")
        out["PYTHONPATH"] = str(tree) + (os.pathsep + rest if rest else "")
    out.update(extra)
    return out


def link_mapped(tree: Path) -> None:
    """Link ``tree/labctl/drivers`` → ``../drivers`` (and profiles) where the tree keeps them at the top."""
    for name, folder in MAPPED.items():
        link = tree / "labctl" / name
        if (tree / folder).is_dir() and not link.exists():
            link.symlink_to(Path("..") / folder)


def check_imports(tree: Path) -> None:
    """Raise WorktreeError unless ``labctl`` and the mapped subpackages the tree has import from ``tree``."""
    names = ["labctl"] + [f"labctl.{name}" for name in MAPPED if (tree / "labctl" / name / "__init__.py").exists()]
    done = subprocess.run([sys.executable, "-c", CHECK, *names], cwd=tree, env=tree_env(tree), capture_output=True,
                          text=True, timeout=120, check=False)
    if done.returncode != 0:
        raise WorktreeError(f"{tree}: importing labctl failed: {done.stderr.strip()[-500:]}")
    root = Path(tree).resolve()
    for path in done.stdout.split():
        if root not in Path(path).resolve().parents:
            raise WorktreeError(f"{tree}: imports {path}, outside the tree")


@contextlib.contextmanager
def _sigterm_exits() -> Iterator[None]:
    """While inside: SIGTERM raises SystemExit (so ``finally`` blocks run), where it would kill."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return

    def _exit(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def _shielded() -> Iterator[None]:
    """Ctrl-C and SIGTERM ignored while inside (the clean-up itself), where this thread may set them."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=300, check=False)


def remove_worktree(path: Path) -> None:
    """Remove the worktree at ``path``: git's record and the directory (whatever git left)."""
    with _shielded():
        _git("worktree", "remove", "--force", "--force", str(path))
        shutil.rmtree(path, ignore_errors=True)
        _git("worktree", "prune")


@contextlib.contextmanager
def worktree(rev: str, label: str = "base") -> Iterator[Path]:
    """A detached git worktree of ``rev`` in a new directory ``/tmp/labctl-<label>-XXXX``, ready to
    run with ``tree_env``; removed when the ``with`` ends, however it ends."""
    safe = "".join(c if c.isalnum() or c in "-_." else "-" for c in f"{label}-{rev}")
    with _sigterm_exits():
        path = Path(tempfile.mkdtemp(prefix=f"labctl-{safe}-", dir="/tmp"))
        try:
            _git("worktree", "prune")
            done = _git("worktree", "add", "--detach", str(path), rev)
            if done.returncode != 0:
                raise WorktreeError(f"git worktree add {rev}: {done.stderr.strip()}")
            link_mapped(path)
            check_imports(path)
            yield path
        finally:
            remove_worktree(path)


@contextlib.contextmanager
def code_tree(spec: str | os.PathLike | None, label: str = "base") -> Iterator[Path]:
    """The tree ``spec`` names: None → this checkout; an existing directory → that directory, used
    as is (kept; its ``labctl/drivers``/``profiles`` links added if missing); else a git revision →
    a temporary ``worktree``."""
    if spec is None:
        yield ROOT
        return
    given = Path(spec)
    if given.is_dir():
        given = given.resolve()
        link_mapped(given)
        check_imports(given)
        yield given
        return
    with worktree(str(spec), label) as path:
        yield path


@contextlib.contextmanager
def compared_trees(baseline: str | os.PathLike | None, after: str | os.PathLike | None = None,
                   names: tuple[str, str, str] = ("before {}", "after {}", "working tree")) -> Iterator[dict[str, Path]]:
    """Label → tree, in measuring order: ``baseline`` (if given), then ``after`` (if given, else this
    checkout). Labels from ``names``: before (formatted with the baseline), after (with ``after``),
    this checkout. Worktrees made here are removed when the ``with`` ends."""
    with contextlib.ExitStack() as stack:
        trees: dict[str, Path] = {}
        if baseline:
            trees[names[0].format(baseline)] = stack.enter_context(code_tree(baseline, "before"))
        if after:
            trees[names[1].format(after)] = stack.enter_context(code_tree(after, "after"))
        else:
            trees[names[2]] = ROOT
        yield trees

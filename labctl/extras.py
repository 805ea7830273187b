"""Packages a lean install may lack, and the one-line error that says how to add them.

``pip install labctl`` works wherever its hard dependencies have wheels; what does not is an
extra (``labctl[mocap]``: libmotioncapture) or left out by a platform marker (rerun-sdk on
macOS x86_64, which it has no wheel for). Code that needs one calls :func:`require` first, so
the user gets ``MissingDependencyError`` (a ProfileError: the CLI exits 2, one line) naming the
``pip install`` line, not a ModuleNotFoundError traceback. Finding is not importing: this
module and :func:`require` import nothing heavy.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from labctl.errors import ProfileError


class MissingDependencyError(ProfileError):
    """Something the run asks for needs a package this install lacks; the message says how to add it."""


@dataclass(frozen=True)
class Requirement:
    """A module imported on use, and the pip requirement that provides it: ``labctl[<extra>]``
    for an extra, else ``install`` (left out on this platform, or a dependency gone missing)."""

    module: str
    extra: str | None = None
    install: str | None = None
    note: str = ""

    def pip_line(self) -> str:
        if self.extra is not None:
            return f"pip install 'labctl[{self.extra}]'"
        return f"pip install '{self.install or self.module}'"

    def present(self) -> bool:
        """Whether the module can be found (not imported); a finder that refuses it counts as absent."""
        try:
            return importlib.util.find_spec(self.module) is not None
        except (ImportError, ValueError):
            return False


RERUN = Requirement(
    "rerun", install="rerun-sdk>=0.41,<0.42",
    note="rerun-sdk 0.41 has no wheel for macOS x86_64, where labctl installs without it",
)


def require(what: str, *requirements: Requirement) -> None:
    """MissingDependencyError naming the pip line(s) when ``what`` needs an absent module."""
    missing = [r for r in requirements if not r.present()]
    if not missing:
        return
    needs = ", ".join(r.module for r in missing)
    fixes = " and ".join(dict.fromkeys(r.pip_line() for r in missing))
    notes = "".join(f" ({r.note})" for r in missing if r.note)
    raise MissingDependencyError(f"{what} needs {needs}, which this install lacks{notes}: {fixes}")

"""Command-line interface: ``labctl sim``, ``run``, ``agent``, ``replay``, ``report``, ``sessions``,
``check``, ``drivers``, ``profile``, ``version``. One module per group of commands; importing the
package registers them all on :data:`app`.

Exit codes: 0 success; 1 the run failed its own checks (diverged, or a replay did not
reproduce); 2 bad input (profile, path, option) — reported as one message, no traceback;
3 pre-flight failed; 4 a fault during the run; 130 SIGINT; 143 SIGTERM.
"""

from __future__ import annotations

import sys

from labctl.cli import simulate, run, sessions, info  # noqa: F401, I001 - registers the commands, in help order
from labctl.cli import certs  # noqa: F401 - registers labctl certs
from labctl.cli.common import EXIT_BAD_INPUT, app, err_console, resolve_profile
from labctl.errors import LabctlError

__all__ = ["app", "main", "resolve_profile"]


def main() -> None:
    """Entry point: run the CLI; user errors exit 2 without a traceback."""
    try:
        app()
    except LabctlError as exc:
        err_console.print(f"error: {exc}", highlight=False, markup=False)
        sys.exit(EXIT_BAD_INPUT)

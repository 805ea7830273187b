"""Command-line interface: ``labctl sim``, ``run``, ``agent``, ``replay``, ``report``, ``sessions``,
``check``, ``drivers``, ``profile``, ``version``. One module per group of commands; importing the
package registers them all on :data:`app`.

Exit codes: 0 success; 1 the run failed its own checks (diverged, or a replay did not
reproduce); 2 bad input (profile, path, option) — reported as one message, no traceback;
3 pre-flight failed; 4 a fault during the run; 130 SIGINT; 143 SIGTERM.
"""

from __future__ import annotations

import copy
import sys

import typer
from typer._click.exceptions import ClickException

from labctl.cli import simulate, run, sessions, info  # noqa: F401, I001 - registers the commands, in help order
from labctl.cli import certs  # noqa: F401 - registers labctl certs
from labctl.cli import identify  # noqa: F401 - registers labctl identify
from labctl.cli import tune  # noqa: F401 - registers labctl tune
from labctl.cli import profile_generate  # noqa: F401 - registers labctl profile generate
from labctl.cli import merge  # noqa: F401 - registers labctl merge
from labctl.cli.common import EXIT_BAD_INPUT, app, err_console, known_profiles, resolve_profile
from labctl.errors import LabctlError

__all__ = ["app", "app_for", "main", "resolve_profile"]

PROFILE_ARGUMENTS = ("profile", "profiles")


def usage_error_line(exc: typer.BadParameter | Exception) -> str:
    """A command-line usage error as one line: the problem, the shipped profiles when one is
    missing, and where the help is."""
    ctx = getattr(exc, "ctx", None)
    message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
    param = getattr(exc, "param", None)
    if type(exc).__name__ == "MissingParameter" and getattr(param, "name", None) in PROFILE_ARGUMENTS:
        message = f"{message.rstrip('.')}: a profile file or one of {', '.join(sorted(known_profiles()))}."
    where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
    return " ".join(message.split()) + where


def app_for(argv: list[str]) -> typer.Typer:
    """The app with only the command ``argv`` starts with (typer builds the parameters of every
    registered command at each start: ~15 ms of ``labctl sim``'s); the whole app when ``argv``
    starts with anything else (an option, a group such as ``profile``, help, a typo to suggest for)."""
    from typer.main import get_command_name

    name = argv[0] if argv else ""
    chosen = [c for c in app.registered_commands if (c.name or get_command_name(c.callback.__name__)) == name]
    if len(chosen) != 1:
        return app
    one = copy.copy(app)  # the same callback (labctl's own options), help and settings
    one.registered_commands = chosen
    one.registered_groups = []
    return one


def main() -> None:
    """Entry point: run the CLI; user errors exit 2 (usage errors too), one line, no traceback."""
    try:
        code = app_for(sys.argv[1:])(prog_name="labctl", standalone_mode=False)
    except LabctlError as exc:
        err_console.print(f"error: {exc}", highlight=False, markup=False)
        sys.exit(EXIT_BAD_INPUT)
    except ClickException as exc:
        if type(exc).__name__ != "NoArgsIsHelpError":  # the help was printed already
            err_console.print(f"error: {usage_error_line(exc)}", highlight=False, markup=False)
        sys.exit(exc.exit_code)
    except typer.Abort:
        err_console.print("aborted", highlight=False, markup=False)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)

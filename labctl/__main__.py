"""``python -m labctl`` and the ``labctl`` command: the CLI, with SIGINT/SIGTERM turned into a
clean exit (130/143, one line, no traceback) from the very first import on."""

from __future__ import annotations

import sys


def main() -> None:
    """Entry point (``labctl``): heavy imports and the command run under signal handling."""
    from labctl.runtime.signals import Interrupted, signals_raise

    try:
        with signals_raise():
            from labctl.cli import main as cli_main

            cli_main()
    except Interrupted as exc:
        sys.stderr.write(f"labctl: interrupted ({exc}); exit {exc.exit_code}\n")
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()

"""SIGINT/SIGTERM outside the daemon's event loop: while a command sets up and while it
finalises its session.

Inside :meth:`labctl.runtime.daemon.Daemon.run` the loop's own handlers turn a signal into a
stop request (robots stopped, exit 130/143). Before that — loading a profile, opening a
session, starting helpers — :func:`signals_raise` makes either signal raise
:class:`Interrupted` at once (no traceback: the CLI maps it to its exit code). Afterwards —
writing ``session.json`` and the summary — :func:`signals_deferred` notes a signal instead of
dying halfway through a file; the command exits with the signal's code when it is done.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable, Iterator

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived outside the tick loop; ``exit_code`` is 130 or 143.

    A BaseException, neither a :class:`labctl.errors.LabctlError` (a signal is not an error)
    nor a KeyboardInterrupt (click would turn that into exit 130 whatever the signal): it
    passes through ``except Exception`` to ``labctl.__main__``, which exits with its code."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.exit_code = EXIT_CODES.get(signum, 130)
        super().__init__(f"{signal.Signals(signum).name} received")


def _raise(signum: int, frame: object) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def signals_raise() -> Iterator[None]:
    """SIGINT/SIGTERM raise :class:`Interrupted` in the main thread while inside."""
    previous = {sig: signal.signal(sig, _raise) for sig in EXIT_CODES}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class DeferredSignals:
    """What :func:`signals_deferred` saw: the first signal's exit code and number, or None;
    ``on_repeat``, if set, is called (in the handler: it must only set a flag) at every later one."""

    def __init__(self) -> None:
        self.exit_code: int | None = None
        self.signum: int | None = None
        self.on_repeat: Callable[[], None] | None = None

    def noted(self) -> bool:
        """True once a signal came (cheap enough to ask after every simulated tick)."""
        return self.exit_code is not None

    def note(self, signum: int, frame: object) -> None:
        if self.exit_code is None:
            self.exit_code = EXIT_CODES.get(signum, 130)
            self.signum = signum
        elif self.on_repeat is not None:
            self.on_repeat()


@contextlib.contextmanager
def signals_deferred() -> Iterator[DeferredSignals]:
    """SIGINT/SIGTERM are noted, not acted upon, while inside (finalising files)."""
    seen = DeferredSignals()
    previous = {sig: signal.signal(sig, seen.note) for sig in EXIT_CODES}
    try:
        yield seen
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

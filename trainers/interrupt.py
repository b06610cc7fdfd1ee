"""Stopping a long run on Ctrl-C (SIGINT) or SIGTERM: at once, and never half-way through a
checkpoint.

:func:`handling` installs a handler that raises :class:`Interrupted` (a ``KeyboardInterrupt``)
at once, as Python's own does, except inside :func:`deferred` sections (the writing of a
mission's checkpoint and metric files), where it is raised when the section ends.  The signal
also stays *pending* until :func:`clear`: :func:`check`, called after every MPC solve, raises it
again, so an interrupt that some code swallowed still stops the run at the next solve.
Measured: CasADi's IPOPT interface (the MPC's fallback NLP solver) catches the
``KeyboardInterrupt`` of a Ctrl-C during a solve and returns a failed solve
(``NonIpopt_Exception_Thrown``); a ``KeyboardInterrupt`` raised inside a destructor is only
printed as "Exception ignored".  (PIQP and Clarabel install no signal handling: a Ctrl-C
during their solve is raised when it returns.)

The handler is installed also where SIGINT was inherited as *ignored*: a shell without job
control (a script, ``cmd &``) starts background commands that way, and ``kill -INT PID`` on
such a run then did nothing at all, which looks like a swallowed interrupt.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

__all__ = ["Interrupted", "RunInterrupted", "handling", "deferred", "check", "clear", "pending"]

#: the signals a run stops on
SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)

_pending: int | None = None
_deferring = 0


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (``signum``: SIGINT for Ctrl-C, SIGTERM)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by a signal: 128 + its number."""
        return 128 + self.signum


class RunInterrupted(Interrupted):
    """A run stopped by Ctrl-C or SIGTERM; ``what`` says what was interrupted, ``folder`` where
    the run is (``torchship-train --resume FOLDER`` continues it from its last checkpoint)."""

    def __init__(self, signum: int, folder: Path, what: str, done: int, total: int, hint: str | None = None) -> None:
        super().__init__(signum)
        self.folder, self.what, self.done, self.total = Path(folder), what, done, total
        self.hint = hint or (f"{self.folder} holds {done} of {total} training missions. "
                             f"Continue with: torchship-train --resume {self.folder}")

    def __str__(self) -> str:
        return f"interrupted ({signal_name(self.signum)}) during {self.what}; {self.hint}"


def signal_name(signum: int) -> str:
    return "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name


def _handler(signum: int, frame: FrameType | None) -> None:
    global _pending
    _pending = signum
    if not _deferring:
        raise Interrupted(signum)


def pending() -> int | None:
    """The signal received and not yet cleared, or None."""
    return _pending


def check() -> None:
    """Raise :class:`Interrupted` if a signal is pending (outside a deferred section)."""
    if _pending is not None and not _deferring:
        raise Interrupted(_pending)


def behind(err: BaseException) -> Interrupted | None:
    """The interruption behind ``err``: the handler's :class:`Interrupted` in its chain of
    causes, or -- when a compiled extension swallowed it (numba's dispatcher, interrupted
    while it compiles a kernel, raises ``SystemError: ... returned a result with an exception
    set``) -- the pending signal.  None for an error of its own."""
    seen: set[int] = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        if isinstance(e, Interrupted):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    if isinstance(err, SystemError) and _pending is not None:
        return Interrupted(_pending)
    return None


def clear() -> None:
    """Forget a pending signal (after the interruption has been handled)."""
    global _pending
    _pending = None


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def handling(signals: Sequence[int] = SIGNALS) -> Iterator[None]:
    """Within: ``signals`` raise :class:`Interrupted` (see the module docstring); the previous
    handlers are restored on exit.  Outside the main thread (where Python cannot install
    signal handlers) it does nothing."""
    if not _main_thread():
        yield
        return
    previous = {s: signal.signal(s, _handler) for s in signals}
    clear()
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        clear()


@contextmanager
def deferred() -> Iterator[None]:
    """Within: a signal is only recorded; it is raised when the section ends.  For writes that
    must complete together (a checkpoint and the files made from it).  Without
    :func:`handling`, SIGINT is deferred too (Python's default handler is swapped for ours
    for the section)."""
    global _deferring
    own = _main_thread() and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    previous = signal.signal(signal.SIGINT, _handler) if own else None
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
        if own:
            signal.signal(signal.SIGINT, previous)
    if own and _pending is not None:  # Python's own handler would have raised a KeyboardInterrupt
        clear()
        raise KeyboardInterrupt
    check()

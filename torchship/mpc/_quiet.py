"""Solver chatter kept off the console.

PIQP prints data warnings (``h_l[i] and h_u[i] are both close to -/+ infinity ...``) from C++
straight to the process's stderr whatever its ``verbose`` setting, and CasADi writes its
evaluation warnings (``NaN detected for output ...``, ``Failed to calculate multipliers``)
through Python's ``sys.stderr``.  At a state the model cannot handle (50 m/s, say) a single
solve prints dozens of such lines, while the :class:`~torchship.mpc.Solution`'s status already
says what happened.  :func:`captured` runs a call with both routes redirected and hands what
was written to the ``torchship.mpc.solver`` logger at DEBUG level (``logging.basicConfig(
level=logging.DEBUG)`` shows it again).
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import logging
import os
import tempfile
from collections.abc import Iterator

__all__ = ["captured"]

LOG = logging.getLogger("torchship.mpc.solver")

_FDS = (1, 2)
_sink: tuple[int, int] | None = None  # (pid, fd of this process's scratch file)


def _c_library() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None)
    except (OSError, TypeError):  # no C library to ask (Windows)
        return None


_LIBC = _c_library()


def _libc_fflush() -> None:
    """Flush C's stdio buffers: text a solver printed must land in the scratch file, not
    reach the console after the file descriptors are restored."""
    if _LIBC is not None:
        _LIBC.fflush(None)


def _scratch() -> int:
    """This process's scratch file (a forked worker gets its own: a shared offset would mix them)."""
    global _sink
    if _sink is None or _sink[0] != os.getpid():
        f = tempfile.TemporaryFile(prefix="torchship-solver-")
        _sink = (os.getpid(), os.dup(f.fileno()))
        f.close()
    return _sink[1]


@contextlib.contextmanager
def captured(what: str) -> Iterator[None]:
    """Run the body with the stdout/stderr file descriptors and ``sys.stdout``/``sys.stderr``
    redirected; what was written goes to :data:`LOG` (DEBUG) under ``what``."""
    sink = _scratch()
    saved: list[int] = []
    text = io.StringIO()
    try:
        for fd in _FDS:
            saved.append(os.dup(fd))
            os.dup2(sink, fd)
    except OSError:  # no such descriptor (a daemon without a console): leave them be
        for fd, old in zip(_FDS, saved):
            os.dup2(old, fd)
            os.close(old)
        saved = []
    try:
        with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
            yield
    finally:
        if saved:
            _libc_fflush()
            for fd, old in zip(_FDS, saved):
                os.dup2(old, fd)
                os.close(old)
        _forward(what, sink, text.getvalue())


def _forward(what: str, sink: int, python_text: str) -> None:
    size = os.lseek(sink, 0, os.SEEK_END)
    c_text = ""
    if size:
        os.lseek(sink, 0, os.SEEK_SET)
        c_text = os.read(sink, size).decode(errors="replace")
        os.ftruncate(sink, 0)
        os.lseek(sink, 0, os.SEEK_SET)
    chatter = (c_text + python_text).strip()
    if chatter:
        LOG.debug("%s: %s", what, chatter)


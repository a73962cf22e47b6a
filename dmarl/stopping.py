"""How a run is stopped from outside: Ctrl-C (SIGINT) and SIGTERM.

- ``Terminated`` is what SIGTERM raises while ``sigterm_raises()`` is active: a subclass of
  ``KeyboardInterrupt``, so every path that lands the drones and closes the recording on
  Ctrl-C does the same on SIGTERM (``kill PID``, a service manager, a container stop).
- ``signals_held()`` holds both signals during a critical section (writing a mission step to
  the recording, closing it) and delivers a held one when the section ends, so a stop never
  leaves part of a step in the file.

Signal handlers only exist in the main thread: elsewhere both are no-ops. A signal whose
handler the process has set to "ignore" stays ignored.

Exit codes of a stopped command: 130 after Ctrl-C, 143 after SIGTERM (128 + the signal).
Imports: the standard library.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (raised like Ctrl-C's KeyboardInterrupt)."""


def stop_reason(exc: BaseException) -> str:
    """'terminated' for SIGTERM, 'interrupted' for Ctrl-C."""
    return "terminated" if isinstance(exc, Terminated) else "interrupted"


def as_stop(exc: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM behind ``exc``, or None for anything else: ``exc`` itself, or a
    KeyboardInterrupt that an import wrapped, as the direct cause of a RuntimeError or an
    ImportError, once or more:

    - Python 3.11 wraps an exception raised inside a class body's ``__set_name__`` in a
      RuntimeError ("Error calling __set_name__ on ..."), and a class body is where an import
      that runs then often is (a lazily imported module in the middle of a flight:
      skimage.io's tifffile, found by a SIGTERM test);
    - pybind11 turns an exception in a module's initialisation into an ImportError, and
      packages wrap that again (pycolmap: a RuntimeError, "Cannot import the C++ backend").
    """
    for _ in range(8):
        if isinstance(exc, KeyboardInterrupt):
            return exc
        if not isinstance(exc, RuntimeError | ImportError) or exc.__cause__ is None:
            return None
        exc = exc.__cause__
    return None


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    raise Terminated()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """While active, SIGTERM raises ``Terminated`` (when its handler is the default one)."""
    if not _main_thread() or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then deliver the first one that came."""
    if not _main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        pending.append(int(signum))

    previous: dict[int, Any] = {}
    for sig in _SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:
            previous[int(sig)] = signal.signal(sig, hold)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        if pending:
            signal.raise_signal(pending[0])


__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_TERMINATED",
    "Terminated",
    "signals_held",
    "sigterm_raises",
    "stop_reason",
]


@contextmanager
def handlers_kept() -> Iterator[None]:
    """Put back the Python handlers of Ctrl-C and SIGTERM after the block: importing pycolmap
    installs glog's failure handler over SIGTERM at the C level, so a ``kill`` of a rebuild
    printed a native stack trace and died, instead of running the command's cleanup and
    saying "terminated" (exit 143)."""
    if not _main_thread():
        yield
        return
    saved = {s: signal.getsignal(s) for s in _SIGNALS}
    try:
        yield
    finally:
        for s, handler in saved.items():
            if handler is not None:  # None: not set from Python, nothing to put back
                signal.signal(s, handler)

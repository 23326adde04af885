"""Ctrl-C in the ``calidea`` command line, from the process's first instant: one line, exit 130.

Importing calidea_mi (Mitsuba, Dr.Jit, SciPy, ...) takes seconds, and a ``KeyboardInterrupt``
raised inside those imports either prints a long traceback, is swallowed by a library's broad
``except`` (the run then goes on as if Ctrl-C had never been pressed), or leaves a half-imported
module that fails later with a confusing ``NameError``. So a process started as the CLI
(``calidea ...`` or ``python -m calidea_mi.cli ...``) installs :func:`exit_now` as its SIGINT
handler before those imports (``calidea_mi/__init__.py`` calls :func:`install_if_cli` first
thing): nothing has been written yet, so it prints ``calidea: interrupted`` and exits. When
:func:`calidea_mi.cli.main` starts the command's work it switches to :func:`raise_interrupt`:
a ``KeyboardInterrupt`` unwinds the work (locks and temporary files are cleaned up) and the CLI
prints ``calidea COMMAND: interrupted``; :func:`was_interrupted` tells it that an error which
follows a Ctrl-C (a library that turned the interrupt into another exception) is the interrupt.
A library user (``import calidea_mi`` in Python or Jupyter) keeps Python's own handler.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys

#: the exit status of a process stopped by Ctrl-C (128 + SIGINT), as a shell reports it
EXIT_INTERRUPTED = 130

_interrupted = False


def started_as_cli() -> bool:
    """Whether this process runs the ``calidea`` command line (the console script, or
    ``python -m calidea_mi.cli``)."""
    argv = list(getattr(sys, "orig_argv", []))
    if "-m" in argv[:-1] and argv[argv.index("-m") + 1] == "calidea_mi.cli":
        return True
    script = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return script in ("calidea", "calidea.exe", "calidea-script.py")


def exit_now(signum=None, frame=None) -> None:
    """SIGINT handler while nothing is written: one line on stderr, exit 130 at once."""
    try:
        os.write(2, b"calidea: interrupted\n")
    finally:
        os._exit(EXIT_INTERRUPTED)


def raise_interrupt(signum=None, frame=None) -> None:
    """SIGINT handler while a command works: remember it and raise ``KeyboardInterrupt``."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def was_interrupted() -> bool:
    """Whether Ctrl-C was pressed while the command worked (see :func:`raise_interrupt`)."""
    return _interrupted


def install(handler) -> None:
    """Make ``handler`` the SIGINT handler (only the main thread may; elsewhere nothing)."""
    try:
        signal.signal(signal.SIGINT, handler)
    except (ValueError, OSError):  # not the main thread, or no signals here
        pass


@contextlib.contextmanager
def while_working():
    """:func:`raise_interrupt` as the SIGINT handler while the block runs (the previous one
    restored after it); :func:`was_interrupted` answers for this block."""
    global _interrupted
    _interrupted = False
    previous = signal.getsignal(signal.SIGINT)
    install(raise_interrupt)
    try:
        yield
    finally:
        if previous is not None:
            install(previous)


def install_if_cli() -> None:
    """:func:`exit_now` as the SIGINT handler, if this process is the CLI (see module doc)."""
    if started_as_cli() and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        install(exit_now)

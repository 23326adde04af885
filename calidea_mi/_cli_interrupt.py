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
prints ``calidea COMMAND: interrupted`` (SIGTERM, from ``kill`` or ``timeout``, likewise:
``terminated``, exit status 143); :func:`was_interrupted` tells it that an error which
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

#: the signal that stopped the command's work (0: none)
_interrupted = 0
#: how many :func:`while_working` blocks are open (:func:`raise_if_interrupted` raises only in one)
_working = 0


def started_as_cli() -> bool:
    """Whether this process runs the ``calidea`` command line (the console script, or
    ``python -m calidea_mi.cli``); not a worker it spawned (``--workers``, Dask), which gets the
    command's ``sys.argv`` too: there Ctrl-C is the pool's (a worker printed its own
    ``calidea: interrupted`` beside the command's when Ctrl-C came while it started)."""
    argv = list(getattr(sys, "orig_argv", []))
    if "--multiprocessing-fork" in argv:
        return False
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
    """SIGINT (or SIGTERM) handler while a command works: remember the signal and raise
    ``KeyboardInterrupt``, so the work unwinds and its temporary files and locks go."""
    global _interrupted
    _interrupted = signum or signal.SIGINT
    raise KeyboardInterrupt


def raise_if_interrupted() -> None:
    """``KeyboardInterrupt`` again if Ctrl-C (or SIGTERM) came while the command worked: a library
    can swallow the first one (raised inside a Python callback that Dr.Jit or Mitsuba called),
    and the work then went on (a CI run: a 1e9-ray spectrum still tracing 30 s after Ctrl-C).
    The engines' loops call it per step; outside a :func:`while_working` block (a library call,
    also after an interrupted ``main()`` in the same process) it never raises."""
    if _interrupted and _working:
        raise KeyboardInterrupt


def was_interrupted() -> bool:
    """Whether Ctrl-C (or SIGTERM) came while the command worked (see :func:`raise_interrupt`)."""
    return bool(_interrupted)


def exit_status() -> int:
    """130 after Ctrl-C, 143 after SIGTERM (128 + the signal, as a shell reports it)."""
    return 128 + int(_interrupted) if _interrupted else EXIT_INTERRUPTED


def what() -> str:
    """"terminated" after SIGTERM, else "interrupted"."""
    return "terminated" if _interrupted == signal.SIGTERM else "interrupted"


def install(handler, signum=signal.SIGINT) -> None:
    """Make ``handler`` the handler of ``signum`` (only the main thread may; elsewhere nothing)."""
    try:
        signal.signal(signum, handler)
    except (ValueError, OSError):  # not the main thread, or no signals here
        pass


@contextlib.contextmanager
def while_working():
    """:func:`raise_interrupt` as the SIGINT and SIGTERM handler while the block runs (the
    previous ones restored after it); :func:`was_interrupted` answers for this block. A signal
    the process was started ignoring stays ignored (POSIX: a shell's background job ignores
    SIGINT; the CLI had ignored it while importing, then caught it: a suite launched so saw a
    Ctrl-C during the imports lost, and its test hang)."""
    global _interrupted, _working
    _interrupted = 0
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, handler in previous.items():
        if handler is not signal.SIG_IGN:    # (a process started with it ignored, a shell's `cmd &`, keeps it so)
            install(raise_interrupt, sig)
    _working += 1
    try:
        yield
    finally:
        _working -= 1
        for sig, handler in previous.items():
            if handler is not None:
                install(handler, sig)


def install_if_cli() -> None:
    """:func:`exit_now` as the SIGINT handler, if this process is the CLI (see module doc)."""
    if started_as_cli() and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        install(exit_now)

"""The ``calidea`` command line: ``calidea <command> [options]``; ``calidea <command> -h``.

Each command lives in its own module under :mod:`calidea_mi.commands`, exposing ``HELP`` (one
line), ``add_arguments(parser)`` and ``run(args) -> int``; what commands share is in
:mod:`calidea_mi.commands._common`. Every error reaches the user as one line
``calidea COMMAND: error: ...`` (exit status 2); ``calidea --debug COMMAND ...`` shows the
traceback instead. Ctrl-C is one line ``... interrupted`` (exit status 130) from the process's
first instant (:mod:`calidea_mi._cli_interrupt`).
"""
from __future__ import annotations

import argparse
import importlib
import contextlib
import os
import re
import sys
import warnings

from . import _cli_interrupt

#: command name -> module under calidea_mi.commands
COMMANDS = {
    "demo": "demo",
    "stack": "stack",
    "spectrum": "spectrum",
    "iridescence": "iridescence",
    "mesh": "mesh",
    "info": "info",
    "render": "render",
    "sweep": "sweep",
    "plot": "plot",
    "fit": "fit",
    "brdf": "brdf",
}

#: errors a user can cause (bad values, files, Mitsuba/Dr.Jit refusing a scene): one line, exit 2
EXPECTED = (ValueError, TypeError, OSError, RuntimeError, MemoryError)


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (and name the ``-h`` that shows the usage)."""

    def error(self, message):
        message = message.replace("' -", "'-")          # (a value as typed: _as_value's space taken back)
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``calidea`` argument parser: one sub-command per module of :data:`COMMANDS`."""
    parser = _Parser(prog="calidea", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error instead of one line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    #: command name -> its parser (:func:`parse`: it reports the command's unknown options)
    parser.commands = {}
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"calidea_mi.commands.{module_name}")
        p = parser.commands[name] = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the full traceback of an error instead of one line")
        p.set_defaults(_run=module.run)
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``argv`` parsed by :func:`build_parser`'s ``parser``; arguments no parser knows are
    refused by the command's own parser (``calidea spectrum: error: unrecognized arguments:
    --bogus 1``, exit status 2), not by the top level's (which named no command), unless they
    come before the command."""
    argv = sys.argv[1:] if argv is None else list(argv)
    ends = argv.index("--") if "--" in argv else len(argv)          # (after "--" every token is a value)
    args, unknown = parser.parse_known_args([_as_value(a) for a in argv[:ends]] + argv[ends:])
    _strip_values(args)
    unknown = [u.lstrip(" ") if isinstance(u, str) else u for u in unknown]
    if unknown:
        before = argv[:argv.index(args.command)] if args.command in argv else []
        owner = parser if any(u in before for u in unknown) else parser.commands[args.command]
        owner.error(f"unrecognized arguments: {' '.join(unknown)}")
    return args


#: what argparse reads as a negative number (a value): "-5", "-.5"
_ARGPARSE_NEGATIVE = re.compile(r"^-\d+$|^-\d*\.\d+$")
#: numbers argparse would take for a flag: "-1,20", "-1e3", "-0.5,3" (not a name like "-1.nc")
_NEGATIVE_LIKE = re.compile(r"^-\.?\d[\d.eE+\-,\s]*$")


def _as_value(token: str) -> str:
    """``token``, or with a space before it where it starts like a negative number that argparse
    would take for a flag (``--incidence -1,20`` said "expected one argument"): no flag of
    calidea starts with a digit, and a leading space keeps it a value, which the command then
    checks and names (numbers are read with their spaces stripped)."""
    if isinstance(token, str) and _NEGATIVE_LIKE.match(token) and not _ARGPARSE_NEGATIVE.match(token):
        return " " + token
    return token


def _strip_values(args: argparse.Namespace) -> None:
    """Take back the space :func:`_as_value` put before a value (a name such as ``--store
    -1e3`` is that folder, an error shows what was typed)."""
    for name, value in vars(args).items():
        if isinstance(value, str) and value.startswith(" -"):
            setattr(args, name, value[1:])
        elif isinstance(value, list):
            setattr(args, name, [v[1:] if isinstance(v, str) and v.startswith(" -") else v for v in value])


def one_line(error: BaseException) -> str:
    """An exception's message on one line; for a Dr.Jit error that says "see above", the
    message of the error that caused it."""
    while error.__cause__ is not None and "see above" in str(error):
        error = error.__cause__
    parts = [line.strip() for line in str(error).splitlines() if line.strip()]
    text = "; ".join(parts) or type(error).__name__
    if isinstance(error, MemoryError):
        text = "out of memory" + (f" ({text})" if parts else "") + "; ask for less"
    return text


def _quiet_broken_pipe() -> int:
    """The reader of stdout went away (``calidea info x.exr | head``): stop quietly."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
    except (OSError, ValueError, AttributeError):
        pass
    return 141  # 128 + SIGPIPE, as a shell tool that stops on a closed pipe


@contextlib.contextmanager
def one_line_warnings(name: str):
    """While the block runs, each warning is one line ``calidea COMMAND: warning: ...`` on
    stderr (Python's own format adds the file, line number and source line of the call)."""
    def show(message, category, filename, lineno, file=None, line=None):
        text = one_line(message) if isinstance(message, BaseException) else " ".join(str(message).split())
        print(f"{name}: warning: {text}", file=sys.stderr if file is None else file)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def _interrupted(name: str) -> int:
    print(f"{name}: {_cli_interrupt.what()}", file=sys.stderr)
    return _cli_interrupt.exit_status()


def main(argv: list[str] | None = None) -> int:
    """Run ``calidea`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parse(parser, argv)
    except SystemExit as e:  # -h, or a usage error already printed on one line
        return int(e.code or 0)
    name = f"calidea {args.command}"
    quiet_warnings = contextlib.nullcontext() if getattr(args, "debug", False) else one_line_warnings(name)
    try:
        with _cli_interrupt.while_working(), quiet_warnings:
            return int(args._run(args) or 0)
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except KeyboardInterrupt:
        return _interrupted(name)
    except EXPECTED as e:
        if _cli_interrupt.was_interrupted():  # a library turned Ctrl-C into another error
            return _interrupted(name)
        if getattr(args, "debug", False):
            raise
        print(f"{name}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug: still one line, with the way to see more
        if _cli_interrupt.was_interrupted():
            return _interrupted(name)
        if getattr(args, "debug", False):
            raise
        print(f"{name}: internal error: {type(e).__name__}: {one_line(e)} (rerun with "
              f"--debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

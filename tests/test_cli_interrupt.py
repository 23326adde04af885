"""Ctrl-C in the ``calidea`` CLI is one line and exit status 130, also while Mitsuba and Dr.Jit
are still being imported (the first seconds of every run)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from calidea_mi import _cli_interrupt
from calidea_mi.cli import main

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def sigint_as_from_a_terminal():
    """Python's own SIGINT handler for each test, whatever this suite inherited: run as a shell's
    background job (``make test &``) the process ignores SIGINT, and so, rightly, would the CLI."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _wait_for_library(pid: int, name: str, timeout_s: float = 60.0) -> bool:
    """Poll /proc/PID/maps until the shared library ``name`` is mapped (the imports are under
    way); False if the process ended or the time ran out first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if name in Path(f"/proc/{pid}/maps").read_text():
                return True
        except OSError:
            return False
        time.sleep(0.002)
    return False


def _signal_state(pid: int) -> str:
    """The process's state and signal masks from /proc (SigCgt bit 1: SIGINT caught)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError as e:
        return f"no /proc status: {e}"
    keep = ("State", "Threads", "SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt")
    return ", ".join(line.replace("\t", " ") for line in lines if line.split(":")[0] in keep)


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc")
def test_ctrl_c_while_importing_is_one_line(tmp_path):
    out = tmp_path / "s.csv"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONFAULTHANDLER="1")   # (SIGABRT: stacks)
    # (as from a terminal: SIGINT at its default, whatever this suite inherited; a suite run as a
    # shell's background job ignores SIGINT, and so did the CLI it started: this test then hung)
    proc = subprocess.Popen([sys.executable, "-m", "calidea_mi.cli", "spectrum", "--rays", "1e9",
                             "--quiet", "--out", str(out)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        # Dr.Jit's core library is mapped while `import calidea_mi` runs, seconds before the
        # command starts: before the fix, SIGINT here printed an import traceback, or was
        # swallowed by a library (the 1e9-ray run went on), or broke SciPy's import
        assert _wait_for_library(proc.pid, "libdrjit-core"), "Dr.Jit never loaded"
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            # a fresh-clone CI run once timed out here (never reproduced): say where it was
            state = _signal_state(proc.pid)
            proc.send_signal(signal.SIGABRT)              # faulthandler prints every thread's stack
            _, err = proc.communicate(timeout=30)
            pytest.fail(f"SIGINT did not stop the CLI in 30 s ({state}); its stderr:\n{err.decode()[-4000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err.decode()
    assert err.decode() == "calidea: interrupted\n"
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_turned_into_another_error_is_still_an_interrupt(monkeypatch, capsys):
    """A library whose import catches the KeyboardInterrupt and fails later (SciPy: "NameError:
    name '_ndimage_api' is not defined") is reported as the interrupt, not as a bug."""
    from calidea_mi.commands import stack

    def interrupted_import(*args, **kwargs):
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass
        raise NameError("name '_ndimage_api' is not defined")

    monkeypatch.setattr(stack, "print_table", interrupted_import)
    before = signal.getsignal(signal.SIGINT)
    assert main(["stack"]) == 130
    assert capsys.readouterr().err == "calidea stack: interrupted\n"
    assert signal.getsignal(signal.SIGINT) is before  # main() leaves the caller's handler
    monkeypatch.setattr(stack, "print_table", lambda *a, **k: (_ for _ in ()).throw(NameError("a bug")))
    assert main(["stack"]) == 1  # without Ctrl-C the same error is a bug, with the --debug hint
    assert "internal error: NameError: a bug" in capsys.readouterr().err


@pytest.mark.parametrize("orig_argv, argv0, cli", [
    (["python", "-m", "calidea_mi.cli", "stack"], "/x/calidea_mi/cli.py", True),
    (["/venv/bin/python", "/venv/bin/calidea", "stack"], "/venv/bin/calidea", True),
    (["python", "-m", "pytest", "tests"], "/venv/bin/pytest", False),
    (["python", "-c", "import calidea_mi"], "-c", False),
    (["python", "-m"], "-m", False),
    (["/venv/bin/python", "-c", "from multiprocessing.spawn import spawn_main; spawn_main(tracker_fd=5, "
      "pipe_handle=7)", "--multiprocessing-fork"], "/venv/bin/calidea", False),   # a --workers child
])
def test_only_the_cli_replaces_pythons_sigint_handler(monkeypatch, orig_argv, argv0, cli):
    monkeypatch.setattr(sys, "orig_argv", orig_argv, raising=False)
    monkeypatch.setattr(sys, "argv", [argv0])
    assert _cli_interrupt.started_as_cli() is cli


def test_sigterm_while_working_cleans_up_and_says_terminated(monkeypatch, capsys, tmp_path):
    """``kill`` or ``timeout`` (SIGTERM) during the work unwinds it like Ctrl-C: the CSV being
    written is not left half-made, no temporary or lock file stays, exit status 143 (before,
    SIGTERM killed the process where it stood, leaving its lock and temporary files)."""
    from calidea_mi import files
    from calidea_mi.commands import stack

    def killed_while_writing(path, *args, **kwargs):
        with files.atomic_path(path, "--csv") as tmp:
            Path(tmp).write_text("wavelength_nm,R_15")
            signal.raise_signal(signal.SIGTERM)
            time.sleep(5)  # not reached: the handler raises

    def not_main(signum, frame):  # without main's handler, this (not SIGTERM) ends the test
        raise AssertionError("SIGTERM reached the caller's handler")

    monkeypatch.setattr(stack, "write_csv", killed_while_writing)
    before = signal.signal(signal.SIGTERM, not_main)
    try:
        assert main(["stack", "--csv", str(tmp_path / "R.csv")]) == 143
        assert signal.getsignal(signal.SIGTERM) is not_main  # main() leaves the caller's handler
    finally:
        signal.signal(signal.SIGTERM, before)
    assert capsys.readouterr().err.splitlines()[-1] == "calidea stack: terminated"
    assert list(tmp_path.iterdir()) == []


def test_sigterm_during_a_sweep_says_terminated_and_where_its_points_are(monkeypatch, capsys, tmp_path):
    """A tester's find: ``timeout`` (SIGTERM) on ``calidea sweep`` said "interrupted" and exited
    130, as after Ctrl-C; now "terminated", 143, and still how many points are in the store."""
    import calidea_mi.studies

    def killed(*args, **kwargs):
        signal.raise_signal(signal.SIGTERM)
        time.sleep(5)  # not reached: the handler raises

    monkeypatch.setattr(calidea_mi.studies, "sweep", killed)      # (the command imports it when it runs)
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        assert main(["sweep", "--incidence", "0", "10", "--rays", "64", "--batches", "2", "--preset", "paper",
                     "--out", str(tmp_path / "s.zarr"), "--quiet"]) == 143
    finally:
        signal.signal(signal.SIGTERM, before)
    err = capsys.readouterr().err
    assert "calidea sweep: terminated: 0 of 2 points are in" in err, err


def test_a_swallowed_interrupt_still_stops_the_work():
    """A CI run's Ctrl-C did not stop a 1e9-ray spectrum (still tracing 30 s later): the
    KeyboardInterrupt can be swallowed where a library called back into Python. The engine's
    trace loop raises it again at its next event; without an interrupt it runs as before."""
    import calidea_mi as cm
    with _cli_interrupt.while_working():
        try:
            _cli_interrupt.raise_interrupt(signal.SIGINT)
        except KeyboardInterrupt:
            pass                                   # (what a library's broad except did)
        with pytest.raises(KeyboardInterrupt):
            cm.measure(15.0, rays=256, batches=2, preset="paper", bin_width_nm=50.0)
    # after the block (a later library call in the same process, e.g. after main() in Jupyter)
    # the interrupt is the CLI's to report, not the library's to raise; a fresh block is clean
    assert _cli_interrupt.was_interrupted()
    r = cm.measure(15.0, rays=256, batches=2, preset="paper", bin_width_nm=50.0)
    with _cli_interrupt.while_working():
        r = cm.measure(15.0, rays=256, batches=2, preset="paper", bin_width_nm=50.0)
    assert r.values.min() > 0


def test_a_signal_the_process_ignores_stays_ignored_while_working():
    """A process started with SIGINT ignored (a shell's ``calidea ... &``) keeps ignoring it: the
    CLI had caught it once its work began, though it ignored it during the imports."""
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with _cli_interrupt.while_working():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is _cli_interrupt.raise_interrupt
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
    with _cli_interrupt.while_working():
        assert signal.getsignal(signal.SIGINT) is _cli_interrupt.raise_interrupt

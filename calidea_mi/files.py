"""Writing files, one owner: atomic writes, output-path checks, locks, and the one CSV table format.

Every output of calidea_mi (CSV, EXR, PNG, JSON, PLY/OBJ) goes through :func:`atomic_write`
or :func:`atomic_path`, and a new folder of files (a Zarr store's skeleton) through
:func:`atomic_folder`: the data goes to a temporary file (or folder) in the destination's folder,
which is renamed over (or to) the destination only once it is complete, so a failure midway (a full disk,
``ulimit -f``, Ctrl-C) leaves an existing file as it was. :func:`check_outputs` refuses, before
any work is done, outputs that would overwrite each other or cannot be written, naming the
flag or parameter; :func:`output_lock` refuses a second writer of the same output.

The CSV format (:func:`write_table_csv`): one header row of column names (letters, digits and
``_``), then ``# key=value`` comment lines (the settings, ``rows=<n>`` last), then ``n`` rows of
numbers (``%.9g``; an empty field is missing, NaN). The header comes first because
``numpy.genfromtxt(names=True)`` takes its names from the first line; both
``pandas.read_csv(path, comment="#")`` and ``numpy.genfromtxt(path, delimiter=",", names=True,
comments="#")`` load it. :func:`read_table_csv` refuses a file whose row count differs from
``rows=`` or whose last line is cut off (a truncated file).
"""
from __future__ import annotations

import contextlib
import csv
import errno
import io as _io
import math
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

__all__ = ["atomic_write", "atomic_path", "atomic_folder", "check_outputs", "check_output_folder", "output_folder", "output_lock", "csv_lines", "write_table_csv",
           "read_table_csv", "same_file", "OutputError"]


class OutputError(ValueError):
    """An output that cannot or must not be written (the message names the flag and the path)."""


def _destination(path: Any, name: str) -> Path:
    if isinstance(path, bytes):
        path = path.decode()
    if not isinstance(path, (str, os.PathLike)) or str(path).strip() == "":
        raise OutputError(f"{name} must be a file path, got {path!r}")
    text = os.fspath(path)
    if isinstance(text, str) and (text.endswith(os.sep) or text.endswith("/")):
        raise OutputError(f"{name} {text!r} names a folder; give a file name")
    try:
        str(text).encode("utf-8")
    except UnicodeEncodeError:          # (bytes no codec gave a name: the writers fail after the work)
        raise OutputError(f"{name} {text!r} is not a valid UTF-8 file name; choose another") from None
    return Path(path)


def check_outputs(outputs: Mapping[str, Any], inputs: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Check output paths before any work: ``{flag or parameter name: path or None}``.

    Refuses an empty path, a directory, a parent that is a file or cannot be created or
    written, two names that point at the same file, and an output that is one of the
    ``inputs`` (``{flag: path, a list of paths, or None}``: the files the command reads).
    Returns ``{name: Path}`` for the given (non-None) paths. Parent folders are created.
    """
    seen: dict[Path, str] = {}
    out = {}
    for name, path in outputs.items():
        if path is None:
            continue
        p = _destination(path, name)
        if p.is_dir():
            raise OutputError(f"{name} {str(p)!r} is a directory; give a file name")
        parent = p.parent if str(p.parent) else Path(".")
        up = first_existing(parent)
        if not up.is_dir():
            raise OutputError(f"{name} {str(p)!r}: {str(up)!r} is a file, not a folder")
        _writable_folder(name, p, parent, parent, "its folder")
        if p.exists() and not os.access(p, os.W_OK):
            raise OutputError(f"{name} {str(p)!r} exists and is not writable")
        key = p.resolve()
        if key in seen:
            raise OutputError(f"{name} and {seen[key]} are the same file {str(p)!r}; outputs must not "
                              f"overwrite each other")
        seen[key] = name
        out[name] = p
    _not_an_input(out, inputs or {})
    return out


def _not_an_input(outputs: Mapping[str, Path], inputs: Mapping[str, Any]) -> None:
    """Refuse an output that is one of ``inputs`` (the same path, or the same file through a
    link): it would be replaced by what was computed from it."""
    for in_name, paths in inputs.items():
        for given in paths if isinstance(paths, (list, tuple)) else [paths]:
            if given is None or str(given).strip() == "":
                continue
            for name, p in outputs.items():
                if same_file(p, Path(given)):
                    raise OutputError(f"{name} {str(p)!r} is the input {in_name} {str(given)!r}; an output "
                                      f"never replaces an input: choose another name")
                if Path(given).is_dir() and Path(given).resolve() in p.resolve().parents:
                    raise OutputError(f"{name} {str(p)!r} is inside the input {in_name} {str(given)!r} (a folder the "
                                      f"command reads, e.g. a store): put it elsewhere")


def same_file(a: Any, b: Any) -> bool:
    """Whether two paths name one file: the same file (:func:`os.path.samefile`) if both
    exist, else the same resolved path."""
    a, b = Path(a), Path(b)
    with contextlib.suppress(OSError):
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def check_output_folder(path: Any, name: str = "path") -> Path:
    """Check a folder output before any work (a new folder, or one written into such as a sweep
    store being resumed): refuses an empty path, a file, a path under a file, a parent that
    cannot be created, and a folder (for a new one: its parent) that is not writable, naming
    ``name``. Parent folders are created; the folder itself is not."""
    if path is None or str(path).strip() == "":
        raise OutputError(f"{name} must be a folder path, got {path!r}")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{name} {str(p)!r} is a file; give a folder")
    up = first_existing(p.parent)
    if not up.is_dir():
        raise OutputError(f"{name} {str(p)!r} is under the file {str(up)!r}; give a folder")
    _writable_folder(name, p, p.parent, p if p.exists() else p.parent, "the folder")
    return p


def _writable_folder(name: str, p: Path, parent: Path, where: Path, what: str) -> None:
    """Create ``parent`` (refusing in one line naming ``name`` if it cannot be) and check that a
    file can be written in ``where`` by writing one: the real test (root passes os.access on
    read-only file systems such as /proc)."""
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{name} {str(p)!r}: cannot create its folder ({e.strerror})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".probe", dir=where)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{name} {str(p)!r}: {what} {str(where)!r} is not writable ({e.strerror})") from None


def first_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (where a new folder would hang)."""
    for up in [path, *path.parents]:
        if up.exists():
            return up
    return Path(".")  # pragma: no cover - the root always exists


def output_folder(path: Any, name: str = "path") -> Path:
    """A folder for outputs, created: refused (naming ``name``) if it is a file, lies under a
    file, or cannot be created."""
    if path is None or str(path).strip() == "":
        raise OutputError(f"{name} must be a folder, got {path!r}")
    p = Path(path)
    up = first_existing(p)
    if not up.is_dir():
        what = "is a file" if up == p else f"is under the file {str(up)!r}"
        raise OutputError(f"{name} {str(p)!r} {what}; give a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{name} {str(p)!r}: cannot create the folder ({e.strerror})") from None
    return p


@contextlib.contextmanager
def atomic_path(path: Any, name: str = "path") -> Iterator[Path]:
    """A temporary path beside ``path`` for a library that writes by file name; renamed over
    ``path`` when the block ends without error, removed otherwise.

    The temporary file ``.<name>.<random>.tmp<suffix>`` keeps the destination's suffix (some
    writers choose the format by it). Before the rename its data are flushed to disk; the new
    file gets the old file's permissions, or the umask's for a new file.
    """
    dest = _destination(path, name)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp" + dest.suffix, dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(f"nothing was written to {dest}")
        _fsync(tmp)
        os.chmod(tmp, _new_mode(dest))
        os.replace(tmp, dest)
        _fsync(dest.parent)
    except OSError as e:
        if e.errno in _NO_ROOM:          # the OS's words alone did not say which output
            raise OutputError(f"{name} {str(dest)!r} could not be written: {e.strerror}") from None
        raise
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


#: write errors that mean no room for an output (a full disk, a quota, ``ulimit -f``)
_NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


@contextlib.contextmanager
def atomic_folder(path: Any, name: str = "path", replace: bool = False) -> Iterator[Path]:
    """A temporary folder beside ``path`` for a writer of a folder of files (a Zarr store);
    renamed to ``path`` when the block ends without error, removed with its content otherwise
    (an error, Ctrl-C), so ``path`` appears complete or not at all.

    An existing ``path`` is refused (naming ``name``), unless ``replace``: then the old folder
    is moved aside, the new one renamed into place and the old one deleted (put back if the
    rename fails), so ``path`` is never a mix of the two. Before the rename every file and
    folder in it is flushed to disk; the folder gets the umask's permissions (not
    ``mkdtemp``'s private 0o700).
    """
    if path is None or str(path).strip() == "":
        raise OutputError(f"{name} must be a folder path, got {path!r}")
    dest = Path(path)
    if dest.exists() and not (replace and dest.is_dir()):
        what = "a new folder never replaces it" if dest.is_dir() else "it is not a folder"
        raise OutputError(f"{name} {str(dest)!r} exists; {what}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    try:
        yield tmp
        for folder, _, names in os.walk(tmp):
            for n in names:
                _fsync(Path(folder) / n)
            _fsync(Path(folder))
        os.chmod(tmp, 0o777 & ~_umask())
        _move_into_place(tmp, dest, name, replace)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _move_into_place(tmp: Path, dest: Path, name: str, replace: bool) -> None:
    """Rename the folder ``tmp`` to ``dest``; with ``replace`` an existing ``dest`` is moved
    aside first and deleted after (put back if the rename fails)."""
    old = None
    if replace and dest.is_dir():
        old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".old", dir=dest.parent))
        os.rename(dest, old / dest.name)
    try:
        os.rename(tmp, dest)     # refused (ENOTEMPTY) if another writer's folder appeared
    except OSError as e:
        if old is not None:
            os.rename(old / dest.name, dest)
        raise OutputError(f"{name} {str(dest)!r}: cannot move the new folder into place "
                          f"({e.strerror})") from None
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    _fsync(dest.parent)


@contextlib.contextmanager
def atomic_write(path: Any, mode: str = "w", name: str = "path", **open_kwargs):
    """``open(path, mode)`` whose content lands whole or not at all (see the module doc)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path, name) as tmp:
        with open(tmp, mode, **open_kwargs) as fh:
            yield fh


def _fsync(path: Path) -> None:
    """Flush a file's (or a folder's) data to disk; folders that cannot be opened are skipped."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):  # e.g. EINVAL on file systems without fsync
            os.fsync(fd)
    finally:
        os.close(fd)


def _new_mode(dest: Path) -> int:
    """Permissions for the file replacing ``dest``: its own if it exists, else 0o666 less the
    umask (read from /proc where possible: os.umask is process-wide and not thread safe)."""
    with contextlib.suppress(OSError):
        return dest.stat().st_mode & 0o7777
    return 0o666 & ~_umask()


def _umask() -> int:
    """The process's umask, read from /proc where possible (os.umask is process-wide and not
    thread safe)."""
    try:
        with open("/proc/self/status") as fh:
            mask = next(int(line.split()[1], 8) for line in fh if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0)
        os.umask(mask)
    return mask


@contextlib.contextmanager
def output_lock(path: Any, name: str = "path") -> Iterator[None]:
    """Refuse a second writer of ``path`` while this block runs (a ``path.lock`` file made with
    O_EXCL; a lock left by a dead process is taken over)."""
    dest = _destination(path, name)
    lock = dest.with_name(dest.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            if _lock_owner_alive(lock):
                raise OutputError(f"{name} {str(dest)!r} is being written by another run "
                                  f"(lock {str(lock)!r}); wait for it or choose another file") from None
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
    else:  # pragma: no cover - lost the race twice
        raise OutputError(f"{name} {str(dest)!r}: could not take the lock {str(lock)!r}")
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


#: An empty lock file older than this [s] was left by a process that died before writing its pid.
_EMPTY_LOCK_S = 10.0


def _lock_owner_alive(lock: Path) -> bool:
    try:
        text = lock.read_text().strip()
        age_s = time.time() - lock.stat().st_mtime
    except FileNotFoundError:
        return False
    except OSError:
        return True  # unreadable: assume alive
    if not text:
        return age_s < _EMPTY_LOCK_S  # being written right now, or left by a dead process
    try:
        pid = int(text)
    except ValueError:
        return True
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _format(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "" if math.isnan(value) else f"{value:.9g}"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return str(value)


def _meta_line(key: str, value) -> str:
    text = str(value).replace("\n", " ")
    if "=" in key or "\n" in key:
        raise ValueError(f"meta key {key!r} must not contain '=' or a newline")
    return f"# {key}={text}\n"


#: Column names numpy.genfromtxt(names=True) keeps as they are (it drops or replaces other
#: characters, and appends "_" to these three).
_COLUMN_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_GENFROMTXT_EXCLUDED = ("return", "file", "print")


def _check_column_name(key: Any) -> str:
    if not isinstance(key, str) or not _COLUMN_RE.match(key) or key in _GENFROMTXT_EXCLUDED:
        raise ValueError(f"column name {key!r} must be letters, digits and '_' (not starting with "
                         f"a digit, not {'/'.join(_GENFROMTXT_EXCLUDED)}), so that pandas and "
                         f"numpy.genfromtxt read it unchanged")
    return key


def write_table_csv(path: Any, columns: Mapping[str, Any], meta: Mapping[str, Any] | None = None,
                    name: str = "path") -> Path:
    """Write equally long 1-D ``columns`` as CSV, atomically (the format: see the module doc).

    Parameters
    ----------
    path : str or os.PathLike
        Destination (its folder is created).
    columns : mapping str -> array_like (n,)
        Column name (letters, digits, ``_``) -> values; NaN or None is written as an empty field.
    meta : mapping str -> value, optional
        Settings written as ``# key=value`` lines below the header (newlines become spaces);
        ``rows=<n>`` is appended, which :func:`read_table_csv` checks.
    name : str
        The flag or parameter named in errors.

    Returns
    -------
    pathlib.Path
    """
    if not columns:
        raise ValueError("write_table_csv needs at least one column")
    arrays = {_check_column_name(key): np.asarray(values, dtype=object).ravel()
              for key, values in columns.items()}
    lengths = {len(a) for a in arrays.values()}
    if len(lengths) != 1:
        raise ValueError(f"columns must have one length, got "
                         f"{ {k: len(a) for k, a in arrays.items()} }")
    buf = _io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(arrays))
    meta = {**(meta or {}), "rows": lengths.pop()}
    for key, value in meta.items():
        buf.write(_meta_line(str(key), value))
    for row in zip(*arrays.values()):
        writer.writerow([_format(v) for v in row])
    with atomic_write(path, "w", name=name, newline="") as fh:
        fh.write(buf.getvalue())
    return Path(path)


def csv_lines(path: Any, complete: bool = True) -> tuple[list[tuple[int, str]], dict[str, str]]:
    """(table lines with their line numbers, meta) of a CSV text file: ``# key=value`` lines
    are the meta, blank lines are skipped. Refuses a missing or binary file, and with
    ``complete`` (a calidea_mi file always ends in a newline) one whose last line is cut off;
    a CSV from elsewhere (a measurement) may lack the final newline."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no such file") from None
    except (UnicodeDecodeError, IsADirectoryError) as e:
        raise ValueError(f"{p}: not a CSV text file ({type(e).__name__})") from None
    if complete and text and not text.endswith("\n"):
        raise ValueError(f"{p}: the last line is cut off (truncated file)")
    meta: dict[str, str] = {}
    lines = []
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("#"):
            key, _, value = line[1:].partition("=")
            meta[key.strip()] = value.strip()
        elif line.strip():
            lines.append((number, line))
    return lines, meta


def _parse_rows(p: Path, header: list[str], rows: list[list[str]]) -> np.ndarray:
    data = np.full((len(rows), len(header)), np.nan)
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise ValueError(f"{p}: table row {i + 1} has {len(row)} fields, the header "
                             f"{len(header)} (truncated or edited file?)")
        for j, field in enumerate(row):
            if field.strip():
                try:
                    data[i, j] = float(field)
                except ValueError:
                    raise ValueError(f"{p}: table row {i + 1}, column {header[j]!r}: {field!r} "
                                     f"is not a number") from None
    return data


def read_table_csv(path: Any, required: tuple = ()) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a file written by :func:`write_table_csv`: ``(columns, meta)``.

    Columns are float64 arrays (empty fields NaN), meta values strings. Refuses, with one line
    naming the file, a file with no header, duplicate or missing ``required`` columns, rows of
    the wrong length, a non-number, a cut-off last line, or a row count that differs from the
    ``rows=`` line (or no such line: a file truncated in its settings, or not written by
    :func:`write_table_csv`).
    """
    p = Path(path)
    numbered, meta = csv_lines(p)
    lines = [line for _, line in numbered]
    if not lines:
        raise ValueError(f"{p}: no header row (empty, or not a calidea_mi CSV)")
    rows = list(csv.reader(lines))
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        raise ValueError(f"{p}: duplicate column names in the header {header}")
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(f"{p}: missing column(s) {', '.join(missing)} (has {', '.join(header)})")
    data = _parse_rows(p, header, rows[1:])
    count = meta.get("rows")
    if count is None or not count.isdigit():
        raise ValueError(f"{p}: no 'rows=' line (truncated before the table, or not written by "
                         f"calidea_mi)")
    if int(count) != len(data):
        raise ValueError(f"{p}: {len(data)} table rows, the file says rows={count} (truncated file?)")
    return {h: data[:, j] for j, h in enumerate(header)}, meta

"""calidea_mi.files: atomic writes, output checks, locks, the CSV table format."""
import os
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from calidea_mi import files
from calidea_mi.files import (OutputError, atomic_folder, atomic_path, atomic_write, check_output_folder, check_outputs, output_lock,
                              read_table_csv, write_table_csv)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name or p.name.endswith(".lock"))


# --------------------------------------------------------------------------------------------
# atomic writes
# --------------------------------------------------------------------------------------------

def test_writer_failing_midway_leaves_the_old_file_and_no_temp(tmp_path):
    out = tmp_path / "table.csv"
    out.write_text("old content\n")
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_write(out) as fh:
            fh.write("new content, half of it")
            raise RuntimeError("disk on fire")
    assert out.read_text() == "old content\n"
    assert _leftovers(tmp_path) == []
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "image.npy") as tmp:
            np.save(tmp, np.zeros(10))
            raise RuntimeError("interrupted")
    assert not (tmp_path / "image.npy").exists() and _leftovers(tmp_path) == []


def test_atomic_folder_appears_whole_or_not_at_all(tmp_path):
    out = tmp_path / "deep" / "store.zarr"
    for stop in (RuntimeError("disk on fire"), KeyboardInterrupt()):
        with pytest.raises(type(stop)):
            with atomic_folder(out, "--out") as tmp:
                (tmp / "a").mkdir()
                (tmp / "a" / "chunk").write_bytes(b"12")
                assert not out.exists()          # nothing at the destination while writing
                raise stop
        assert not out.exists() and _leftovers(out.parent) == []
    old_umask = os.umask(0o027)
    try:
        with atomic_folder(out, "--out") as tmp:
            (tmp / "a").mkdir()
            (tmp / "a" / "chunk").write_bytes(b"12")
    finally:
        os.umask(old_umask)
    assert (out / "a" / "chunk").read_bytes() == b"12" and _leftovers(out.parent) == []
    assert stat.S_IMODE(out.stat().st_mode) == 0o750         # the umask's, not mkdtemp's 0o700
    with pytest.raises(OutputError, match=r"^--out '.*store.zarr' exists; a new folder never replaces it$"):
        with atomic_folder(out, "--out") as tmp:
            (tmp / "other").write_text("x")
    assert sorted(p.name for p in out.iterdir()) == ["a"] and _leftovers(out.parent) == []


def test_check_output_folder_accepts_new_and_existing_folders_only(tmp_path):
    new = tmp_path / "a" / "b" / "store.zarr"
    assert check_output_folder(new, "--out") == new
    assert new.parent.is_dir() and not new.exists()          # parents made, the folder itself not
    new.mkdir()
    assert check_output_folder(new, "--out") == new          # an existing folder (resumed)
    (tmp_path / "f").write_text("x")
    for path, match in ((tmp_path / "f", "is a file; give a folder"), (tmp_path / "f" / "s.zarr", "is under the file"),
                        ("", "must be a folder path"), ("/proc/s.zarr", "is not writable")):
        with pytest.raises(OutputError, match=match):
            check_output_folder(path, "--out")


def test_atomic_folder_replaces_whole_only_when_asked(tmp_path):
    out = tmp_path / "table.zarr"
    out.mkdir()
    (out / "old_chunk").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_folder(out, "--out", replace=True) as tmp:
            (tmp / "new_chunk").write_text("half")
            raise RuntimeError("interrupted")
    assert [p.name for p in out.iterdir()] == ["old_chunk"] and _leftovers(tmp_path) == []
    with atomic_folder(out, "--out", replace=True) as tmp:
        (tmp / "new_chunk").write_text("new")
        assert (out / "old_chunk").exists()          # the old folder stays until the new one is whole
    assert [p.name for p in out.iterdir()] == ["new_chunk"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.zarr"]     # no temp, no .old left
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(OutputError, match="exists; it is not a folder"):
        with atomic_folder(tmp_path / "a_file", "--out", replace=True):
            pass


def test_atomic_folder_never_merges_into_a_folder_made_meanwhile(tmp_path):
    out = tmp_path / "store.zarr"
    with pytest.raises(OutputError, match="cannot move the new folder into place"):
        with atomic_folder(out, "store") as tmp:
            (tmp / "mine").write_text("x")
            out.mkdir()
            (out / "theirs").write_text("y")         # another writer got there first
    assert [p.name for p in out.iterdir()] == ["theirs"] and _leftovers(tmp_path) == []


def test_file_size_limit_midway_leaves_the_old_file_and_no_temp(tmp_path):
    """``ulimit -f`` in a child: the write fails with EFBIG after 64 KiB (Python ignores
    SIGXFSZ), the old file is intact and the temporary file is removed; the error names the
    output (the OS's words alone, "File too large", did not say which)."""
    out = tmp_path / "spectrum.csv"
    write_table_csv(out, {"wavelength_nm": [500.0], "reflectance": [0.25]}, {"run": "old"})
    before = out.read_bytes()
    script = textwrap.dedent(f"""
        import resource, sys, numpy as np
        sys.path.insert(0, {ROOT!r})
        from calidea_mi.files import write_table_csv
        resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))
        n = 100000
        try:
            write_table_csv({str(out)!r}, {{"wavelength_nm": np.linspace(380, 780, n),
                                             "reflectance": np.random.rand(n)}}, {{"run": "new"}}, name="--out")
        except ValueError as e:
            print("refused", e)
            sys.exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert f"refused --out {str(out)!r} could not be written: File too large" in proc.stdout, proc.stdout  # EFBIG
    assert out.read_bytes() == before
    assert read_table_csv(out)[1]["run"] == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_path_replaces_whole_and_keeps_permissions(tmp_path):
    out = tmp_path / "mesh.ply"
    out.write_bytes(b"old")
    os.chmod(out, 0o640)
    with atomic_path(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".tmp.ply") and tmp != out
        assert out.read_bytes() == b"old"  # nothing replaced until the block ends
        tmp.write_bytes(b"new mesh")
    assert out.read_bytes() == b"new mesh"
    assert stat.S_IMODE(out.stat().st_mode) == 0o640
    fresh = tmp_path / "sub" / "new.json"
    with atomic_write(fresh) as fh:
        fh.write("{}")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o666 & ~mask
    assert _leftovers(tmp_path) == [] and _leftovers(tmp_path / "sub") == []


def test_concurrent_writers_land_whole(tmp_path):
    """Two processes writing the same file at once: the result is one of them, never a mix."""
    out = tmp_path / "shared.csv"
    script = textwrap.dedent(f"""
        import sys, numpy as np
        sys.path.insert(0, {ROOT!r})
        from calidea_mi.files import write_table_csv
        v = float(sys.argv[1])
        for _ in range(20):
            write_table_csv({str(out)!r}, {{"x": np.full(20000, v)}})
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script, str(v)]) for v in (1.0, 2.0)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    cols, _ = read_table_csv(out)
    assert len(cols["x"]) == 20000 and len(set(cols["x"].tolist())) == 1
    assert _leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------
# output checks
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make,match", [
    (lambda d: {"--out": d}, "is a directory"),
    (lambda d: {"--out": d / "a_file" / "x.csv"}, "is a file, not a folder"),
    (lambda d: {"--out": d / "a_file" / "deeper" / "x.csv"}, "is a file, not a folder"),
    (lambda d: {"--out": "/proc/x.exr"}, "is not writable"),
    (lambda d: {"--out": ""}, "must be a file path"),
    (lambda d: {"--out": "   "}, "must be a file path"),
    (lambda d: {"--out": f"{d}/newdir/"}, "names a folder"),
    (lambda d: {"--out": 3}, "must be a file path"),
    (lambda d: {"--out": d / "s.csv", "--png": d / "s.csv"}, "--png and --out are the same file"),
    (lambda d: {"--out": d / "s.csv", "--png": d / "sub" / ".." / "s.csv"}, "same file"),
])
def test_check_outputs_refuses(tmp_path, make, match):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(OutputError, match=match) as err:
        check_outputs(make(tmp_path))
    assert "\n" not in str(err.value) and "--" in str(err.value)


def test_check_outputs_accepts_and_creates_folders(tmp_path):
    got = check_outputs({"--out": tmp_path / "new" / "s.csv", "--png": None,
                         "--exr": str(tmp_path / "s.exr")})
    assert set(got) == {"--out", "--exr"} and (tmp_path / "new").is_dir()
    assert list((tmp_path / "new").iterdir()) == []  # the probe file is gone


def test_check_outputs_refuses_an_input(tmp_path):
    """An output that is one of the command's inputs (the same path, another spelling of it, or
    a link to it) is refused naming both flags; the input is left as it was."""
    (tmp_path / "in.json").write_text("{}")
    (tmp_path / "link.json").symlink_to(tmp_path / "in.json")
    for given in (tmp_path / "in.json", str(tmp_path / "sub" / ".." / "in.json"), tmp_path / "link.json"):
        with pytest.raises(OutputError, match=r"^--out '.*in.json' is the input --stack '.*json'; an output "
                                              r"never replaces an input"):
            check_outputs({"--out": tmp_path / "in.json"}, inputs={"--stack": given, "--other": None})
    with pytest.raises(OutputError, match="--out .* is the input FILE.csv .*b.csv"):
        check_outputs({"--out": tmp_path / "b.csv"}, inputs={"FILE.csv": [tmp_path / "a.csv", tmp_path / "b.csv"]})
    assert check_outputs({"--out": tmp_path / "out.json"}, inputs={"--stack": tmp_path / "in.json"})
    assert (tmp_path / "in.json").read_text() == "{}"


# --------------------------------------------------------------------------------------------
# locks
# --------------------------------------------------------------------------------------------

def test_lock_refused_while_held_and_released_after(tmp_path):
    out = tmp_path / "run.csv"
    with output_lock(out, "--out"):
        assert (tmp_path / "run.csv.lock").read_text() == str(os.getpid())
        with pytest.raises(OutputError, match="--out .* is being written by another run"):
            with output_lock(out, "--out"):
                pass
        script = (f"import sys; sys.path.insert(0, {ROOT!r})\n"
                  f"from calidea_mi.files import output_lock, OutputError\n"
                  f"try:\n    output_lock({str(out)!r}).__enter__()\n"
                  f"except OutputError:\n    sys.exit(5)\n")
        assert subprocess.run([sys.executable, "-c", script], timeout=60).returncode == 5
    assert not (tmp_path / "run.csv.lock").exists()
    with output_lock(out):  # free again
        pass


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "run.csv"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "run.csv.lock").write_text(str(dead.pid))
    with output_lock(out):
        assert (tmp_path / "run.csv.lock").read_text() == str(os.getpid())
    # an empty lock: fresh = a writer between creating it and writing its pid; old = dead
    lock = tmp_path / "run.csv.lock"
    lock.write_text("")
    with pytest.raises(OutputError):
        with output_lock(out):
            pass
    old = time.time() - 2 * files._EMPTY_LOCK_S
    os.utime(lock, (old, old))
    with output_lock(out):
        pass
    assert not lock.exists()


# --------------------------------------------------------------------------------------------
# CSV table format
# --------------------------------------------------------------------------------------------

def _table(tmp_path):
    wl = np.arange(400.0, 420.0, 2.5)
    cols = {"wavelength_nm": wl, "reflectance": np.sin(wl / 50.0) ** 2,
            "flat": [np.nan] * len(wl)}
    path = write_table_csv(tmp_path / "t.csv", cols, {"seed": 7, "note": "two\nlines"})
    return path, cols


def test_table_round_trip_and_layout(tmp_path):
    path, cols = _table(tmp_path)
    lines = path.read_text().splitlines()
    assert lines[0] == "wavelength_nm,reflectance,flat"
    assert lines[1:4] == ["# seed=7", "# note=two lines", "# rows=8"]
    assert lines[4].startswith("400,") and lines[4].endswith(",")  # NaN -> empty field
    back, meta = read_table_csv(path, required=("wavelength_nm",))
    np.testing.assert_allclose(back["reflectance"], cols["reflectance"], rtol=1e-8)
    assert np.isnan(back["flat"]).all() and meta == {"seed": "7", "note": "two lines", "rows": "8"}


def test_pandas_and_genfromtxt_read_the_table(tmp_path):
    pd = pytest.importorskip("pandas")
    path, cols = _table(tmp_path)
    df = pd.read_csv(path, comment="#")
    assert list(df.columns) == list(cols) and len(df) == 8
    np.testing.assert_allclose(df["reflectance"], cols["reflectance"], rtol=1e-8)
    arr = np.genfromtxt(path, delimiter=",", names=True, comments="#")
    assert arr.dtype.names == tuple(cols) and arr.shape == (8,)
    np.testing.assert_allclose(arr["wavelength_nm"], cols["wavelength_nm"])


def test_every_truncation_is_refused(tmp_path):
    path, _ = _table(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.csv"
    for n in range(len(data)):
        cut.write_bytes(data[:n])
        with pytest.raises(ValueError, match="cut.csv"):
            read_table_csv(cut)


@pytest.mark.parametrize("text,match", [
    ("a,b\n# rows=1\n1,2,3\n", "row 1 has 3 fields, the header 2"),
    ("a,b\n# rows=1\n1,x\n", "'x' is not a number"),
    ("a,a\n# rows=0\n", "duplicate column"),
    ("a,b\n1,2\n", "no 'rows=' line"),
    ("a,b\n# rows=2\n1,2\n", "1 table rows, the file says rows=2"),
])
def test_inconsistent_tables_are_refused(tmp_path, text, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(ValueError, match=match):
        read_table_csv(tmp_path / "bad.csv")


def test_table_writer_refuses_bad_columns(tmp_path):
    for bad in ("R(15deg)", "a b", "1st", "", "print"):
        with pytest.raises(ValueError, match="column name"):
            write_table_csv(tmp_path / "x.csv", {bad: [1.0]})
    with pytest.raises(ValueError, match="one length"):
        write_table_csv(tmp_path / "x.csv", {"a": [1.0], "b": [1.0, 2.0]})
    assert not (tmp_path / "x.csv").exists()

"""Writes that cannot destroy (ksbcore.outputs): single files and result sets,
including real SIGKILL / SIGTERM of a ``ksbcore run`` subprocess while it writes."""

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import cli
from ksbcore.errors import OutputError
from ksbcore.outputs import RESULT_MANIFEST, ResultSet, check_output_path, write_table, write_text

REPO = Path(__file__).resolve().parents[1]
RUN_FILES = {"galaxies.fits", "stars.fits", "psf_model.ecsv", "stats.ecsv", "shear.ecsv"}


def _table():
    return Table({"x": [1.0, 2.0], "y": [3.0, 4.0]})


# --- single files -----------------------------------------------------------------

def test_new_file_is_written_and_no_temporary_is_left(tmp_path):
    path = write_table(_table(), tmp_path / "sub" / "t.fits")
    assert Table.read(path)["x"].tolist() == [1.0, 2.0]
    assert sorted(p.name for p in path.parent.iterdir()) == ["t.fits"]


def test_existing_file_needs_overwrite(tmp_path):
    path = tmp_path / "t.ecsv"
    path.write_text("precious")
    with pytest.raises(OutputError, match="exists .*overwrite"):
        write_table(_table(), path)
    assert path.read_text() == "precious"
    write_table(_table(), path, overwrite=True)
    assert len(Table.read(path)) == 2


def test_output_equal_to_an_input_is_refused_even_with_overwrite(tmp_path):
    source = tmp_path / "image.fits"
    source.write_bytes(b"input")
    link = tmp_path / "alias.fits"
    link.symlink_to(source)
    hard = tmp_path / "hard.fits"
    os.link(source, hard)
    for path in (source, link, hard, tmp_path / "." / "image.fits"):
        with pytest.raises(OutputError, match="input"):
            write_table(_table(), path, inputs=[source], overwrite=True)
    assert source.read_bytes() == b"input"


@pytest.mark.parametrize("kind", ["directory", "fifo", "device"])
def test_non_regular_files_are_never_replaced(tmp_path, kind):
    if kind == "directory":
        path = tmp_path / "d.fits"
        path.mkdir()
    elif kind == "fifo":
        path = tmp_path / "f.fits"
        os.mkfifo(path)
    else:
        path = Path("/dev/null")
    with pytest.raises(OutputError, match="not a regular file"):
        write_table(_table(), path, overwrite=True)
    assert path.exists() and not path.is_file()


def test_read_only_file_is_not_replaced(tmp_path):
    path = tmp_path / "ro.fits"
    path.write_bytes(b"keep")
    path.chmod(0o444)
    if os.access(path, os.W_OK):  # running as root: permissions do not bind
        pytest.skip("root ignores file permissions")
    with pytest.raises(OutputError, match="read-only"):
        write_table(_table(), path, overwrite=True)
    assert path.read_bytes() == b"keep"


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "t.ecsv"
    path.write_text("old")
    bad = Table({"x": [object()]})  # astropy cannot write an object column
    with pytest.raises(Exception):
        write_table(bad, path, overwrite=True)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["t.ecsv"]


def test_check_refuses_a_file_as_parent(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a directory"):
        check_output_path(tmp_path / "file" / "out.ecsv")


# --- the CLI's measure -------------------------------------------------------------

def _exposure(tmp_path):
    from ksbcore.io import write_chip_images

    yy, xx = np.mgrid[:64, :64]
    image = 100 * np.exp(-((xx - 30.0) ** 2 + (yy - 31.0) ** 2) / 8.0)
    write_chip_images(tmp_path / "exp.fits", {3: image})
    write_table(Table({"x": [30.0], "y": [31.0], "chip": [3]}), tmp_path / "cat.ecsv")
    return tmp_path / "exp.fits", tmp_path / "cat.ecsv"


def test_measure_never_writes_over_its_input(tmp_path, capsys):
    image, catalogue = _exposure(tmp_path)
    before = image.read_bytes(), catalogue.read_bytes()
    for out in (image, catalogue):
        assert cli.main(["measure", str(image), str(catalogue), "-o", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert "input" in err and err.count("\n") == 1, err
    assert (image.read_bytes(), catalogue.read_bytes()) == before
    out = tmp_path / "m.ecsv"
    assert cli.main(["measure", str(image), str(catalogue), "-o", str(out)]) == 0
    assert cli.main(["measure", str(image), str(catalogue), "-o", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(["measure", str(image), str(catalogue), "-o", str(out), "--overwrite"]) == 0
    assert cli.main(["measure", str(image), str(catalogue), "-o", "/dev/null", "--overwrite"]) == 2
    assert Path("/dev/null").is_char_device()


# --- result sets --------------------------------------------------------------------

def test_result_set_is_written_as_a_unit(tmp_path):
    out = tmp_path / "res"
    with ResultSet(out, kind="test") as rs:
        rs.write_table(_table(), "a.ecsv")
        rs.write_text("hello", "sub/b.txt")
        assert not out.exists()  # nothing at DIR until the set is complete
    manifest = json.loads((out / RESULT_MANIFEST).read_text())
    assert manifest["files"] == ["a.ecsv", "sub/b.txt"] and manifest["kind"] == "test"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".res.partial")] == []


def test_result_set_exception_leaves_the_previous_set(tmp_path):
    out = tmp_path / "res"
    with ResultSet(out, kind="test") as rs:
        rs.write_text("one", "a.txt")
    with pytest.raises(OutputError, match="overwrite"):
        ResultSet(out, kind="test").__enter__()
    with pytest.raises(RuntimeError):
        with ResultSet(out, kind="test", overwrite=True) as rs:
            rs.write_text("two", "a.txt")
            raise RuntimeError("killed")
    assert (out / "a.txt").read_text() == "one"
    with ResultSet(out, kind="test", overwrite=True) as rs:
        rs.write_text("three", "c.txt")
    assert sorted(p.name for p in out.iterdir()) == sorted([RESULT_MANIFEST, "c.txt"])  # no stale a.txt


def test_a_set_left_aside_by_a_run_killed_between_two_renames_is_put_back(tmp_path):
    out = tmp_path / "res"
    aside = tmp_path / ".res.partial-old-abc" / "set"
    aside.mkdir(parents=True)
    (aside / "a.txt").write_text("old")
    (aside / RESULT_MANIFEST).write_text(json.dumps({"kind": "test", "files": ["a.txt"]}))
    with pytest.raises(OutputError, match="previous test result"):
        with ResultSet(out, kind="test"):
            pass
    assert (out / "a.txt").read_text() == "old"
    assert not list(tmp_path.glob(".res.partial-*"))


def test_result_set_never_replaces_other_files(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputError, match="not a test result"):
        ResultSet(out, kind="test", overwrite=True).__enter__()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a directory"):
        ResultSet(tmp_path / "file", kind="test", overwrite=True).__enter__()
    with pytest.raises(OutputError, match="input"):
        ResultSet(tmp_path, kind="test", overwrite=True, inputs=[out]).__enter__()
    assert (out / "thesis.tex").read_text() == "years of work"


def test_run_refuses_an_existing_result_without_overwrite(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["run", "--data", str(tiny_dataset), "--out", str(out), "--quiet", "--fit-order", "3"]
    assert cli.main(args) == 0
    assert RUN_FILES <= set(json.loads((out / RESULT_MANIFEST).read_text())["files"])
    capsys.readouterr()
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1
    assert cli.main(args + ["--overwrite"]) == 0
    assert cli.main(["run", "--data", str(tiny_dataset), "--out", str(tiny_dataset), "--quiet"]) == 2
    assert "input" in capsys.readouterr().err


# --- real signals to a real ksbcore run -----------------------------------------------

def _start_run(data, out, *extra):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "ksbcore.cli", "run", "--data", str(data), "--out", str(out),
                             "--fit-order", "3", "--quiet", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(condition, proc, timeout=120.0):
    """Poll ``condition()`` until true; fail if the process ends first or on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.001)
    raise AssertionError("condition not reached")


def _writing(out):
    """True once the run has started writing files into its temporary directory."""
    return lambda: any(any(p.iterdir()) for p in out.parent.glob(f".{out.name}.partial-*") if p.is_dir())


def _assert_complete_or_absent(out):
    if not out.exists():
        return "absent"
    manifest = json.loads((out / RESULT_MANIFEST).read_text())
    for name in manifest["files"]:
        Table.read(out / name)  # every listed file is whole
    assert RUN_FILES <= set(manifest["files"])
    return "complete"


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_killed_while_writing_leaves_no_torn_set(tiny_dataset, tmp_path, signum):
    out = tmp_path / "out"
    proc = _start_run(tiny_dataset, out)
    reached = _wait_for(_writing(out), proc)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    if reached and proc.returncode != 0:  # the signal arrived while writing
        assert proc.returncode == (-signal.SIGKILL if signum == signal.SIGKILL else 128 + signal.SIGTERM), err
        assert not out.exists()
        if signum == signal.SIGTERM:
            assert "interrupted (SIGTERM)" in err and err.count("\n") == 1, err
            assert not list(tmp_path.glob(".out.partial-*"))  # cleaned up on SIGTERM
    assert _assert_complete_or_absent(out) in ("absent", "complete")
    # the next run is not blocked by the dead one and removes its leftovers
    assert cli.main(["run", "--data", str(tiny_dataset), "--out", str(out), "--quiet", "--fit-order", "3",
                     "--overwrite"]) == 0
    assert _assert_complete_or_absent(out) == "complete"
    assert not list(tmp_path.glob(".out.partial-*"))


def test_killed_overwrite_keeps_the_old_set_and_readers_never_see_a_torn_one(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    assert cli.main(["run", "--data", str(tiny_dataset), "--out", str(out), "--quiet", "--fit-order", "3"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = _start_run(tiny_dataset, out, "--overwrite")
    seen = set()
    reached = _wait_for(_writing(out), proc)
    while proc.poll() is None and len(seen) < 50:  # a reader polling while the set is written
        seen.add(_assert_complete_or_absent(out))
    proc.kill()
    proc.communicate(timeout=60)
    # the old set is swapped for the new in one atomic exchange: DIR is never absent
    assert _assert_complete_or_absent(out) == "complete"
    assert seen <= {"complete"}, seen
    if reached and proc.returncode == -signal.SIGKILL:
        after = {p.name: p.read_bytes() for p in out.iterdir()}
        if after[RESULT_MANIFEST] == before[RESULT_MANIFEST]:  # killed before the swap: the old set, intact
            assert after == before


def test_two_runs_into_one_directory(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    proc = _start_run(tiny_dataset, out)
    lock = tmp_path / ".out.lock"

    def held():
        if not lock.exists():
            return False
        with open(lock) as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(handle, fcntl.LOCK_UN)
            return False
    try:
        if _wait_for(held, proc):
            status = cli.main(["run", "--data", str(tiny_dataset), "--out", str(out), "--quiet"])
            err = capsys.readouterr().err
            assert status == 2 and "another process is writing there" in err and err.count("\n") == 1, err
    finally:
        proc.kill()
        proc.communicate(timeout=60)


# --- ksbcore simulate ------------------------------------------------------------------

def test_simulate_never_replaces_the_shipped_data_by_default(capsys):
    from ksbcore.simulate.dataset import default_output_dir

    shipped = default_output_dir() / "dataset.toml"
    before = shipped.read_bytes()
    start = time.monotonic()
    assert cli.main(["simulate", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1, err
    assert time.monotonic() - start < 10, "refused only after simulating"
    assert shipped.read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["--pointings", "0"], "pointings"), (["--pointings", "-3"], "pointings"),
    (["--pointings", "100000"], "pointings"), (["--seed", "-1"], "seed"),
])
def test_simulate_validates_before_any_work(tmp_path, capsys, args, message):
    assert cli.main(["simulate", "--quiet", "--out", str(tmp_path / "new"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "new").exists()


def test_simulate_refuses_a_directory_of_other_files(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("keep")
    assert cli.main(["simulate", "--quiet", "--out", str(tmp_path), "--overwrite"]) == 2
    assert "refusing to replace" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "keep"

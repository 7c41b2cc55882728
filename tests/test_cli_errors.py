"""The CLI's errors (issue 9's list), called in-process, and the error table of docs/errors.md row
by row through real commands in children (issue 29): each asserts the exit code, the one line on
stderr naming the option, field or file as written, and what is (or is not) on disk."""
from __future__ import annotations

import argparse
import errno
import fcntl
import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.cli.main import main as cli
from orchestrator.scenarios.outputs import OutputDir

FAST = ["--inprocess", "--set", "run.stop_time=2.0", "run.snapshots=[0.0]"]


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def _files(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


@pytest.mark.parametrize("args, line", [
    (["run", "single_cell", "--seed", "-1"],
     "morphsurf run: error: argument --seed: '-1' is not an integer >= 0"),
    (["build", "--cols", "3", "--rows", "1", "--objects", "1", "--ref", "a,b"],
     "morphsurf build: error: argument --ref: 'a,b' is not I,J (two integers, e.g. 3,1)"),
    (["build", "--cols", "3", "--rows", "1", "--objects", "1", "--ref", "2"],
     "morphsurf build: error: argument --ref: '2' is not I,J"),
    (["build", "--cols", "0", "--rows", "2", "--objects", "1"],
     "morphsurf build: error: argument --cols: '0' is not an integer >= 1"),
    (["build", "--cols", "2", "--rows", "-3", "--objects", "1"],
     "morphsurf build: error: argument --rows: '-3' is not an integer >= 1"),
    (["compare", "paper_grid", "--seeds", "0"],
     "morphsurf compare: error: argument --seeds: '0' is not an integer >= 1"),
    (["sweep", "paper_grid", "--taus", "0,x"],
     "morphsurf sweep: error: argument --taus: 'x' in '0,x' is not a number"),
    (["sweep", "paper_grid", "--taus", "0,-1"],
     "morphsurf sweep: error: argument --taus: '-1' in '0,-1' must be >= 0"),
    (["compare", "paper_grid", "--workers", "0"],
     "morphsurf compare: error: argument --workers: '0' is not an integer >= 1"),
])
def test_bad_option_is_one_line_and_writes_nothing(tmp_path, capsys, args, line):
    out = tmp_path / "out"
    assert cli(args + ["--out", str(out)]) == 2
    got = _err(capsys)
    assert got.startswith(line), got
    assert not out.exists()


def test_objects_margin_is_named(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli(["run", "paper_grid_si", *FAST, "objects.margin=0.7", "--out", str(out)]) == 2
    assert "objects.margin = 0.7 must be in [0, 0.5)" in _err(capsys)
    assert not out.exists()


def test_set_takes_several_assignments(tmp_path, capsys):
    """`--set a=1 b=2` (one --set, two fields) applies both."""
    out = tmp_path / "o"
    assert cli(["run", "single_cell", "--inprocess", "--set", "run.stop_time=3.0",
                "controller.Dx=0.25", "--set", "run.snapshots=[0.0]", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"]["run"]["stop_time"] == pytest.approx(3.0, abs=1e-12)
    assert s["scenario"]["controller"]["Dx"] == 0.25


# --- mask files -------------------------------------------------------------------------------
def _build_mask(tmp_path, content, cols=3, rows=2):
    m = tmp_path / "m.mask"
    if isinstance(content, bytes):
        m.write_bytes(content)
    elif content is not None:
        m.write_text(content)
    out = tmp_path / "fmus"
    return cli(["build", "--cols", str(cols), "--rows", str(rows), "--objects", "1", "--mask", str(m),
                "--out", str(out)]), m, out


@pytest.mark.parametrize("content, fragment", [
    (None, "no such file"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00", "not a text file"),
    ("111\n01\n", "rows have different lengths [2, 3]"),
    ("1#1\n010\n", "line 1: mixes 1/0 with #/."),
    ("111\n.#.\n", "line 2: mixes 1/0 with #/."),
    ("11x\n010\n", "line 1: unexpected characters 'x'"),
    ("# only a comment\n", "no mask rows"),
    ("1111\n0100\n", "has 2 rows of 4 cells; --cols 3 --rows 2 need 2 rows of 3"),
])
def test_bad_mask_file(tmp_path, capsys, content, fragment):
    rc, m, out = _build_mask(tmp_path, content)
    assert rc == 2
    line = _err(capsys)
    assert line.startswith(f"morphsurf: error: --mask {m}") and fragment in line, line
    assert not out.exists()


def test_mask_notations_and_comments(tmp_path, capsys):
    """'#'/'.' rows are cells, not comments; a line of words after '#' is a comment."""
    rc, _, out = _build_mask(tmp_path, "# the T\n###\n.#.\n")
    assert rc == 0, capsys.readouterr().err
    from fmpy import read_model_description
    md = read_model_description(str(out / "MorphsurfActuators.fmu"))
    nodes = [v.name for v in md.modelVariables if v.causality == "output" and v.name.startswith("z[")]
    assert len(nodes) == 10     # the T: 4 cells on 10 actuators


# --- output folders ---------------------------------------------------------------------------
def test_out_naming_an_existing_file(tmp_path, capsys):
    f = tmp_path / "f.txt"
    f.write_text("keep me")
    assert cli(["run", "single_cell", *FAST, "--out", str(f)]) == 2
    assert _err(capsys) == (f"morphsurf: error: --out {f}: exists and is not a folder; give a "
                            "folder for the results")
    assert f.read_text() == "keep me"


def test_ssp_out_naming_a_folder(tmp_path, capsys):
    assert cli(["ssp", "paper_grid_si", "--out", str(tmp_path)]) == 2
    assert _err(capsys) == (f"morphsurf: error: --out {tmp_path} is a folder; give the .ssp file "
                            f"to write (e.g. {tmp_path / 'system.ssp'})")
    assert _files(tmp_path) == []


def test_second_command_into_a_locked_folder_fails(tmp_path, capsys):
    out = tmp_path / "o"
    with OutputDir(out):     # as a first command would hold it
        assert cli(["run", "single_cell", *FAST, "--out", str(out)]) == 2
    assert _err(capsys) == (f"morphsurf: error: --out {out}: another morphsurf command (pid "
                            f"{os.getpid()}) is writing there; wait for it or choose another folder")
    assert not (out / "results.csv").exists()


def test_a_rerun_replaces_the_old_runs_files(tmp_path, capsys):
    """The second run into a folder removes the first one's files before it writes, so a
    stopped rerun never leaves an old summary or plot beside its new CSV; other files stay."""
    out = tmp_path / "o"
    assert cli(["run", "single_cell", "--inprocess", "--set", "run.stop_time=2.0",
                "--out", str(out)]) == 0
    assert {"summary.json", "positions.png", "surface.png"} <= set(_files(out))
    (out / "notes.txt").write_text("mine")
    with OutputDir(out) as od:   # a new command takes the folder over
        assert sorted(od.replaced) == ["positions.png", "results.csv", "summary.json",
                                       "surface.png", "velocities.png"]
    assert _files(out) == [".morphsurf-files.json", ".morphsurf.lock", "notes.txt"]


def _under(path, root: Path) -> bool:
    try:
        return Path(os.fsdecode(path)).resolve().is_relative_to(root)
    except (TypeError, ValueError):  # a file descriptor, or a path that cannot be one
        return False


@pytest.fixture
def read_only_folder(tmp_path, monkeypatch):
    """A folder on which every creation fails as on a read-only mount (or one without write
    permission), whoever runs the test: os.mkdir and os.open with a write or create flag raise
    OSError(errno) for paths inside it. Root ignores permission bits and needs a bind mount
    for a real read-only folder, so the system calls the program makes are failed instead."""
    ro = tmp_path / "ro"
    ro.mkdir()
    root = ro.resolve()
    state = {"errno": errno.EROFS}
    real_mkdir, real_open = os.mkdir, os.open
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND

    def fail(path):
        n = state["errno"]
        raise OSError(n, os.strerror(n), os.fsdecode(path))

    def mkdir(path, *a, **k):
        if _under(path, root):
            fail(path)
        return real_mkdir(path, *a, **k)

    def open_(path, flags, *a, **k):
        if flags & writing and _under(path, root):
            fail(path)
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(os, "open", open_)
    return ro, state


@pytest.mark.parametrize("code, what", [(errno.EROFS, "read-only file system"),
                                        (errno.EACCES, "permission denied")])
def test_read_only_out(read_only_folder, capsys, code, what):
    ro, state = read_only_folder
    state["errno"] = code
    rc = cli(["run", "single_cell", *FAST, "--out", str(ro / "o")])
    want = f"morphsurf: error: --out {ro / 'o'}: {what}"
    assert rc == 2
    assert _err(capsys) == want
    assert not (ro / "o").exists()


@pytest.fixture
def small_tmpfs(tmp_path, monkeypatch):
    """A folder that fills up like a 96 kB file system, whoever runs the test (a real small
    tmpfs needs root and mount(8)). The program's data reaches its files through os.write and
    os.pwrite (outputs.atomic_write, the CSV recorder, the lock file): for a descriptor of a
    file inside the folder these write what still fits (a short write, as the kernel does)
    and then raise OSError(ENOSPC); the space used is the size of the files in the folder,
    so removing or truncating a file frees it."""
    d = tmp_path / "disk"
    d.mkdir()
    root = d.resolve()
    size = 96 * 1024
    real_write, real_pwrite = os.write, os.pwrite

    def cut(fd, data, end: int):
        """``data``, or the part of it that still fits when it ends at offset ``end``."""
        try:
            ours = _under(os.readlink(f"/proc/self/fd/{fd}").removesuffix(" (deleted)"), root)
        except OSError:
            ours = False
        if not ours:
            return data
        if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_APPEND:
            end = os.fstat(fd).st_size + len(data)
        grow = end - os.fstat(fd).st_size
        free = size - sum(p.lstat().st_size for p in root.rglob("*") if p.is_file() and not p.is_symlink())
        if grow <= free:
            return data
        keep = len(data) - (grow - max(free, 0))
        if keep <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return memoryview(data)[:keep]

    def write(fd, data):
        return real_write(fd, cut(fd, data, os.lseek(fd, 0, os.SEEK_CUR) + len(data)))

    def pwrite(fd, data, offset):
        return real_pwrite(fd, cut(fd, data, offset + len(data)), offset)

    monkeypatch.setattr(os, "write", write)
    monkeypatch.setattr(os, "pwrite", pwrite)
    return d


def test_full_disk_leaves_whole_rows_and_no_broken_files(small_tmpfs, capsys):
    """single_cell for 120 s writes ~170 kB of CSV: the 96 kB file system fills mid-run. The
    CSV must end on a whole row, summary.json and the plots must be absent or whole (never
    truncated), and no temporary file may be left."""
    out = small_tmpfs / "o"
    rc = cli(["run", "single_cell", "--inprocess", "--set", "run.stop_time=120.0", "--out", str(out)])
    assert rc == 2
    line = _err(capsys)
    assert line == (f"morphsurf: error: --out {out}: no space left on device (writing "
                    "results.csv; files already written are whole)")
    raw = (out / "results.csv").read_bytes()
    assert raw.endswith(b"\n")
    rows = raw.decode().splitlines()
    width = len(rows[0].split(","))
    assert len(rows) > 10 and all(len(r.split(",")) == width for r in rows)
    [float(v) for r in rows[1:] for v in r.split(",")]   # every value parses
    if (out / "summary.json").exists():
        json.loads((out / "summary.json").read_text())
    for png in out.glob("*.png"):
        assert png.read_bytes()[-8:] == b"IEND\xaeB`\x82"     # a whole PNG ends with IEND
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]


def test_full_disk_for_the_out_folder_itself(small_tmpfs, capsys):
    """When not even the folder's lock file fits, the error names --out and nothing is left."""
    (small_tmpfs / "filler").write_bytes(b"\0" * 96 * 1024)  # fill it up
    out = small_tmpfs / "o"
    rc = cli(["run", "single_cell", *FAST, "--out", str(out)])
    assert rc == 2
    line = _err(capsys)
    assert line.startswith(f"morphsurf: error: --out {out}: no space left on device"), line


# --- the error table (docs/errors.md; orchestrator/cli/support.py ERRORS), row by row ------------
def _child(args, cwd, preexec=None, code=None, env=None):
    """``morphsurf ARGS`` in a child process (or ``python -c CODE ARGS``); rc and its stderr line."""
    cmd = [sys.executable, "-c", code] if code else [sys.executable, "-m", "orchestrator.cli.main"]
    r = subprocess.run(cmd + args, cwd=cwd, capture_output=True, text=True, timeout=300,
                       preexec_fn=preexec, stdin=subprocess.DEVNULL, env=env)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return r.returncode, lines[0]


def _file_size_limit(limit: int):
    """A child whose files cannot grow past ``limit`` bytes (RLIMIT_FSIZE): its writes beyond
    fail with EFBIG, as on a file system with a file size limit (SIGXFSZ ignored)."""
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


#: a command with a bug put in (the build command divides by zero): the last row's case
_BUG = ("import sys\nfrom orchestrator.cli import main as m\n"
        "def cmd_build(a):\n    return 1 // 0\n"
        "m.cmd_build = cmd_build\nsys.exit(m.main(sys.argv[1:]))\n")


@pytest.mark.parametrize("row", ["MorphsurfError: mask file", "MorphsurfError: hardware's VisionError",
                                 "OSError", "Exception"])
def test_each_row_of_the_error_table_through_a_real_command(tmp_path, row):
    """Reference: the rc and the line written by hand from docs/errors.md's table for each row
    (exact match; the internal error's traceback path is the one file the line names). A bad mask
    file is a MaskError naming the file and the line (no longer an FMU BuildError); calibrate's
    VisionError is mapped by the table (it used to print its own line, and as a RuntimeError it
    would have been an internal error)."""
    if row == "MorphsurfError: mask file":
        m = tmp_path / "m.mask"
        m.write_text("11x\n010\n")
        rc, line = _child(["build", "--cols", "3", "--rows", "2", "--objects", "1", "--mask", str(m),
                           "--out", "fmus"], tmp_path)
        assert (rc, line) == (2, f"morphsurf: error: --mask {m} line 1: unexpected characters 'x' "
                                 "(cells are 1/0 or #/.)")
        assert not (tmp_path / "fmus").exists()
    elif row == "MorphsurfError: hardware's VisionError":
        rc, line = _child(["calibrate", "--images", "no-such-folder", "--out", "c.json"], tmp_path)
        assert (rc, line) == (2, "morphsurf: error: --images no-such-folder: not a folder")
        assert not (tmp_path / "c.json").exists()
    elif row == "OSError":   # single_cell for 60 s writes ~85 kB of CSV; 64 kB may be written
        rc, line = _child(["run", "single_cell", "--inprocess", "--set", "run.stop_time=60.0", "--out", "o"],
                          tmp_path, _file_size_limit(64 * 1024))
        assert (rc, line) == (2, "morphsurf: error: --out o: file too large (writing results.csv; files "
                                 "already written are whole)")
        rows = (tmp_path / "o" / "results.csv").read_text().splitlines()
        assert len(rows) > 10 and len({len(r.split(",")) for r in rows}) == 1   # whole rows only
    else:   # the bug comes before --out is made: the traceback goes to the temporary folder
        tmp = tmp_path / "tmp"
        tmp.mkdir()
        rc, line = _child(["build", "--cols", "1", "--rows", "1", "--objects", "1", "--out", "o"], tmp_path,
                          code=_BUG, env={**os.environ, "TMPDIR": str(tmp)})
        [tb] = tmp.iterdir()
        assert (rc, line) == (70, "morphsurf: internal error: ZeroDivisionError: integer division or modulo by "
                                  f"zero; the traceback is in {tb}, please report it")
        assert tb.name.startswith("morphsurf-traceback-") and "in cmd_build\nZeroDivisionError" in tb.read_text()


def test_a_missing_serial_port_is_the_links_row(tmp_path, capsys):
    """A LinkError (an OSError too) from a real open of a port that does not exist takes the
    link's row, not the file system's: reference, the line written by hand from docs/errors.md
    (exact); rc 2."""
    from hardware.link import SerialLink
    from orchestrator.cli.support import run_command

    port = str(tmp_path / "ttyNOPE0")
    rc = run_command(lambda a: SerialLink(port, open_timeout=0.0).open(), argparse.Namespace())
    assert rc == 2
    assert _err(capsys) == f"morphsurf: error: board link: cannot open {port}: no such file or directory"


def test_a_missing_serial_port_through_hil(tmp_path):
    """``morphsurf hil --port`` naming no device, in a child, with a camera (a video file) and
    a calibration that are fine: rc 2 and the link's line naming the port (reference: the line
    written by hand, exact); no result written. About 17 s: the tracker waits 10 s for markers
    on the black video, then the link retries the port for its 5 s open timeout."""
    import cv2
    import numpy as np

    video = cv2.VideoWriter(str(tmp_path / "cam.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 7, (64, 48))
    for _ in range(5):
        video.write(np.zeros((48, 64, 3), np.uint8))
    video.release()
    (tmp_path / "cal.json").write_text(json.dumps({
        "camera_matrix": [[50, 0, 32], [0, 50, 24], [0, 0, 1]], "dist_coeffs": [0, 0, 0, 0, 0],
        "image_width": 64, "image_height": 48}))
    port = str(tmp_path / "ttyNOPE0")
    rc, line = _child(["hil", "prototype_t", "--port", port, "--camera", "cam.avi", "--calibration", "cal.json",
                       "--inprocess", "--no-video", "--out", "o"], tmp_path)
    assert (rc, line) == (2, f"morphsurf: error: board link: cannot open {port}: no such file or directory")
    assert _files(tmp_path / "o") == [".morphsurf-files.json", ".morphsurf.lock"]

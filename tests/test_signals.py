"""SIGINT and SIGTERM end a command cleanly (subprocesses, kept few and short): rc 130 / 143,
one line "interrupted: partial results in ...", the partial CSV whole, a summary marked
interrupted, and no extracted FMU folder left in the temporary directory."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_cli_guards import _session  # processes of a session still alive

from orchestrator.sweeps.store import Store
from tests.support.waiting import poll_until

ROOT = Path(__file__).resolve().parent.parent


def _start(args, tmp_path, session=False):
    tmpdir = tmp_path / "tmp"      # the child's TMPDIR: its extracted FMUs go there
    tmpdir.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", *args], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                         start_new_session=session)
    return p, tmpdir


def _wait_rows(csv_path: Path, rows: int, p, polls=4800):
    if poll_until(lambda: csv_path.exists() and csv_path.read_bytes().count(b"\n") > rows, proc=p, polls=polls):
        return
    if p.poll() is not None:
        pytest.fail(f"finished before the signal: {p.communicate()}")
    p.kill()
    pytest.fail("no rows appeared")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_fmu_run_stops_cleanly(tmp_path, sig, code):
    """FMU mode, where the signal used to land in the FMU's Python code ('component plant
    failed to step ... KeyboardInterrupt', rc 2): now the master stops between ticks."""
    out = tmp_path / "out"
    # a run that cannot settle and outlasts the signal: since issue 21 the 160 s of
    # paper_grid_si take about 0.5 s and the wave settled before the signal on a busy machine
    # (lagged actuators, 3000 s: the wave does not settle under lag in SI, docs/findings.md)
    p, tmpdir = _start(["run", "paper_grid_si", "--set", "actuators.tau=0.3", "--set", "run.stop_time=3000.0",
                        "--out", str(out)], tmp_path)
    _wait_rows(out / "results.csv", 50, p)
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == code, stderr.decode()
    lines = stderr.decode().strip().splitlines()
    assert lines[-1] == f"interrupted: partial results in {out}", stderr.decode()
    assert "Traceback" not in stderr.decode()
    rows = list(csv.reader(open(out / "results.csv")))
    assert len(rows) > 51 and len({len(r) for r in rows}) == 1      # whole rows only
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["converged"] is False
    assert 0 < s["simulated_time_s"] < 3000.0
    assert sorted(os.listdir(tmpdir)) == []      # every extracted FMU folder removed


def test_pool_experiment_stops_cleanly_on_sigterm(tmp_path):
    """compare on the process pool, SIGTERM to the parent only: the command ends with 143 and
    the one line; runs finished before the signal stay in the store, no table is written and
    no worker is left behind.

    The signal lands while the command is at work by construction, not by the poll's timing
    (which raced a loaded machine): once a run is stored, the whole command (parent and pool)
    is stopped (SIGSTOP to its session), the runs stored counted, SIGTERM queued for the parent
    and the session continued; the parent takes the signal as it resumes, with 17 runs left."""
    out = tmp_path / "out"
    p, tmpdir = _start(["compare", "paper_grid_si", "--mode", "inprocess", "--seeds", "6",
                        "--workers", "2", "--out", str(out)], tmp_path, session=True)
    runs = out / "store" / "runs"
    # the pool is at work: its processes started, a run finished and was stored (a Parquet
    # file appears whole, renamed from a temporary name), and the other 17 are still to come
    stored_one = poll_until(lambda: runs.is_dir() and any(runs.glob("*.parquet")), proc=p)
    assert stored_one and p.poll() is None, p.communicate()
    os.killpg(p.pid, signal.SIGSTOP)
    try:
        stored = len(Store(out / "store", create=False).keys())
        p.send_signal(signal.SIGTERM)
    finally:
        os.killpg(p.pid, signal.SIGCONT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 143, stderr.decode()
    err = stderr.decode().strip().splitlines()
    assert err[-1].startswith(f"interrupted: partial results in {out}"), stderr.decode()
    assert "Traceback" not in stderr.decode()
    assert not (out / "compare.csv").exists()
    assert 1 <= stored <= len(Store(out / "store", create=False).keys()) < 18   # the runs stored stay
    assert sorted(os.listdir(tmpdir)) == []
    r = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True)
    assert r.stdout == b""


def _caught(pid: int) -> int:
    """The mask of signals process ``pid`` has handlers for (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return int(line.split()[1], 16)
    except OSError:
        pass
    return 0


@pytest.mark.parametrize("group", [False, True], ids=["parent-only", "ctrl-c"])
def test_stability_map_stops_cleanly_on_sigint(tmp_path, group):
    """`morphsurf stability` simulating on its process pool (72 runs): SIGINT to the parent
    alone, or to its whole process group as Ctrl-C sends it, once both pool processes are ready
    (their SIGTERM handler is installed, seen in /proc): rc 130, the one line last (after the
    map's progress lines), no traceback, and no process of the command left. (Its pool used to be a bare ProcessPoolExecutor: the parent waited for
    every queued run, and Ctrl-C failed the workers' runs inside their code.)"""
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", "stability", "single_cell",
                          "--seeds", "2", "--workers", "2", "--out", str(out)], cwd=ROOT,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        term = 1 << (signal.SIGTERM - 1)

        def ready():
            kids = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
            return len([k for k in kids if _caught(int(k)) & term]) == 2

        ok = poll_until(ready, proc=p, polls=4800)
        assert p.poll() is None, p.communicate()
        assert ok, "the pool's processes never became ready"
        (os.killpg if group else os.kill)(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    except BaseException:  # a failed wait or a hung command: the whole session goes
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise
    assert p.returncode == 130, err
    lines = err.strip().splitlines()               # the map's progress lines, then the one line
    assert lines[-1] == f"interrupted: nothing written to {out}", err
    assert all(ln.startswith("stability map: ") for ln in lines[:-1]) and "Traceback" not in err, err
    assert _session(p.pid) == []


def test_a_workers_interrupt_reaches_the_parent_whole():
    """A pool worker whose run a signal stopped returns signals.Interrupted to the parent
    through pickle (concurrent.futures): it comes back with its signal, as raised (reference:
    the exception before the round trip). It used to fail to unpickle ('interrupted by SIGTERM'
    is not a signal), which broke the pool."""
    import pickle

    from orchestrator.cosim.signals import Interrupted
    for sig in (signal.SIGINT, signal.SIGTERM):
        e = pickle.loads(pickle.dumps(Interrupted(sig)))
        assert type(e) is Interrupted and e.signum == sig and str(e) == str(Interrupted(sig))


def test_sigterm_while_plotting_many_objects_ends_the_command(tmp_path):
    """20 000 objects on one cell for 1 s (issue 28: the plots ran past 45 s and SIGTERM took
    9.3 s to end the command): SIGTERM once summary.json is written, as the plots start, ends
    it with 143 and the one line; the plots written whole or not at all. (How fast: within 2 s,
    benchmarks/sigkill_cleanup.py.)"""
    out = tmp_path / "out"
    p, tmpdir = _start(["run", "single_cell", "--inprocess", "--set", "objects.count=20000",
                        "objects.layout='random'", "run.stop_time=1.0", "--out", str(out)], tmp_path)
    written = poll_until((out / "summary.json").exists, proc=p, every=0.02, polls=15000)
    assert written and p.poll() is None, p.communicate()
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 143, stderr.decode()
    assert stderr.decode().strip().splitlines()[-1] == f"interrupted: partial results in {out}"
    assert not (out / "surface.png").exists()    # the last plot: the signal ended the plotting
    assert not [f for f in os.listdir(out) if ".tmp" in f]         # no half-written plot
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert sorted(os.listdir(tmpdir)) == []

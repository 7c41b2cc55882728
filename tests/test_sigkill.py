"""SIGKILL of a command (issue 28): nothing it started stays alive, no lock stays held, and the
same command run again completes. Each case starts the command with a TMPDIR of its own, waits
until it is at work (its pool workers, Dask cluster, FMUs or simulated board running), kills the
command's own process with SIGKILL (as the kernel's out-of-memory killer would), then waits
(a generous timeout, not a bound) until no process carries that TMPDIR, and reruns it.

Before issue 28 the sweep's two pool workers stayed for good as orphans blocked on a pipe read,
holding OUT/.morphsurf.lock and the store's lock, and the rerun was refused ("another morphsurf
command (pid N) is writing there") for a dead pid. How fast they go is measured by
benchmarks/sigkill_cleanup.py (within 2 s)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.waiting import poll_until

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "orchestrator.cli.main"]


def _carrying(tag: str) -> list[int]:
    """Live processes whose environment holds ``tag`` (the test's TMPDIR: every process the
    command started inherits it, also the Dask processes in sessions of their own)."""
    out = []
    needle = tag.encode()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            stat = (d / "stat").read_text()
            if stat[stat.rindex(")") + 2] in "ZX":
                continue
            if needle in (d / "environ").read_bytes():
                out.append(int(d.name))
        except (OSError, ValueError):
            continue
    return out


def _env(tmpdir: Path) -> dict:
    return dict(os.environ, TMPDIR=str(tmpdir), PYTHONUNBUFFERED="1")


def _kill_when(args, tmp_path, ready, polls=4800):
    """Start ``morphsurf ARGS``, SIGKILL its process once ``ready(p)`` holds; return the
    TMPDIR. Whatever is left when the test fails is killed."""
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir(exist_ok=True)
    p = subprocess.Popen(CLI + args, cwd=tmp_path, env=_env(tmpdir), start_new_session=True,
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if not poll_until(lambda: ready(p), proc=p, polls=polls):
            assert p.poll() is None, f"ended before the kill: {p.communicate()[1].decode()[-2000:]}"
            raise AssertionError("never got to work")
        p.kill()
        p.wait()
        p.stderr.close()
        poll_until(lambda: not _carrying(str(tmpdir)), polls=1200)   # the parent-death signals land
        left = _carrying(str(tmpdir))
        assert left == [], [Path(f"/proc/{q}/cmdline").read_bytes()[:200] for q in left]
    finally:
        for q in _carrying(str(tmpdir)):
            try:
                os.kill(q, signal.SIGKILL)
            except ProcessLookupError:
                pass
    return tmpdir


def _children(pid: int) -> list[int]:
    r = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(x) for x in r.stdout.split()]


def _parts(store: Path) -> int:
    return len(list((store / "runs").glob("*.parquet"))) if (store / "runs").is_dir() else 0


def _rerun(args, tmp_path, tmpdir):
    r = subprocess.run(CLI + args, cwd=tmp_path, env=_env(tmpdir), stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_sigkilled_sweep_on_the_pool_leaves_no_worker_and_its_rerun_completes(tmp_path):
    """The issue's case, smaller: a sweep through the FMUs on 2 pool workers, killed once both
    workers are at work and a run is stored; the rerun finishes the other runs (exactly the
    missing ones: 8 in all) and leaves no extracted FMU folder."""
    out = tmp_path / "D"
    args = ["sweep", "paper_grid_si", "--taus", "0,0.3", "--seeds", "2", "--laws", "wave,funnel",
            "--workers", "2", "--out", str(out)]
    tmpdir = _kill_when(args, tmp_path, lambda p: len(_children(p.pid)) >= 2 and _parts(out / "store") >= 1)
    r = _rerun(args, tmp_path, tmpdir)
    assert "already in" in r.stderr and "8 runs" in r.stderr, r.stderr
    assert (out / "lag_sweep.csv").read_text().count("\n") == 1 + 4  # header + law x tau rows
    assert "took over" not in r.stderr        # the workers died with it: the locks were free
    assert sorted(os.listdir(tmpdir)) == []   # the killed runs' FMU folders removed by the rerun


def test_sigkilled_compare_on_the_pool_resumes(tmp_path):
    out = tmp_path / "C"
    args = ["compare", "paper_grid_si", "--mode", "inprocess", "--seeds", "4", "--laws", "wave,funnel",
            "--workers", "2", "--out", str(out)]
    tmpdir = _kill_when(args, tmp_path, lambda p: len(_children(p.pid)) >= 2 and _parts(out / "store") >= 1)
    _rerun(args, tmp_path, tmpdir)
    assert (out / "compare.csv").read_text().count("\n") == 1 + 2
    assert sorted(os.listdir(tmpdir)) == []


def test_sigkilled_sweep_on_a_local_dask_cluster_leaves_no_cluster(tmp_path):
    """--cluster local: the scheduler and workers run in sessions of their own; they die with
    the sweep (parent-death signal), their run processes follow (orphan watch), and the rerun
    removes the dead cluster's folder."""
    pytest.importorskip("distributed")
    out = tmp_path / "K"
    args = ["sweep", "paper_grid_si", "--mode", "inprocess", "--taus", "0,0.3", "--seeds", "2",
            "--laws", "wave,funnel", "--cluster", "local", "--workers", "2", "--out", str(out)]
    tmpdir = _kill_when(args, tmp_path, lambda p: _parts(out / "store") >= 1)
    _rerun(args, tmp_path, tmpdir)
    assert (out / "lag_sweep.csv").read_text().count("\n") == 1 + 4
    assert sorted(os.listdir(tmpdir)) == []


def test_sigkilled_fmu_run_leaves_nothing_and_the_folder_is_free(tmp_path):
    out = tmp_path / "R"
    csv = out / "results.csv"
    tmpdir = _kill_when(["run", "paper_grid_si", "--set", "actuators.tau=0.3", "--set", "run.stop_time=3000.0",
                         "--out", str(out)], tmp_path,
                        lambda p: csv.exists() and csv.read_bytes().count(b"\n") > 50)
    assert len(os.listdir(tmpdir)) == 3       # the three FMUs' extracted folders, left by the kill
    _rerun(["run", "paper_grid_si", "--set", "run.stop_time=2.0", "--out", str(out)], tmp_path, tmpdir)
    assert sorted(os.listdir(tmpdir)) == []   # removed by the rerun (their owner is gone)


def test_sigkilled_simulated_hil_leaves_no_board(tmp_path):
    """`hil prototype_t --simulated`: the board's simavr harness dies with the command."""
    out = tmp_path / "H"
    csv = out / "results.csv"
    args = ["hil", "prototype_t", "--simulated", "--inprocess", "--no-video", "--full-time"]
    tmpdir = _kill_when(args + ["--set", "run.stop_time=600.0", "--out", str(out)], tmp_path,
                        lambda p: csv.exists() and csv.read_bytes().count(b"\n") > 20)
    _rerun(args + ["--set", "run.stop_time=2.0", "--out", str(out)], tmp_path, tmpdir)
    assert sorted(os.listdir(tmpdir)) == []


# -- locks that name their holder (fmus/common/procs.py) ------------------------------------------
HOLD = ("import fcntl, os, sys, time\n"
        "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "print('held', flush=True)\n"
        "time.sleep(120)\n")


@pytest.fixture
def orphan_holder(tmp_path):
    """A process holding the flock of a lock file (as an orphaned worker held a killed sweep's),
    and the function that writes the file's holder record."""
    procs = []

    def hold(lock: Path, record: str):
        lock.parent.mkdir(parents=True, exist_ok=True)
        lock.write_text(record)
        p = subprocess.Popen([sys.executable, "-c", HOLD, str(lock)], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline() == "held\n"
        procs.append(p)
        return p
    yield hold
    for p in procs:
        p.kill()
        p.wait()


#: a pid above Linux's largest pid_max (2^22): no process has it
GONE = 999_999_999


def _start_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])


def test_a_lock_whose_holder_is_gone_is_taken_over_with_one_line(tmp_path, orphan_holder):
    out = tmp_path / "o"
    orphan_holder(out / ".morphsurf.lock", f"{GONE} 12345\n")
    r = subprocess.run(CLI + ["run", "single_cell", "--inprocess", "--set", "run.stop_time=1.0",
                              "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines()[0] == (f"morphsurf: note: --out {out}: took over the lock of pid {GONE}, "
                                        "which is gone (a killed command); its files are replaced")
    assert (out / "summary.json").is_file()
    assert (out / ".morphsurf.lock").read_text().split()[0] != str(GONE)  # now names the taker


def test_a_reused_pid_is_not_taken_for_the_holder_but_a_live_holder_is(tmp_path, orphan_holder):
    """The record is ``pid start``: the pid of a live process with another start time (the pid
    reused after the holder died) is taken over; the live holder itself is refused, named."""
    from orchestrator.scenarios.outputs import OutputDir, OutputError
    from orchestrator.sweeps.store import Store, StoreError

    live = orphan_holder(tmp_path / "a" / ".morphsurf.lock", "")
    (tmp_path / "a" / ".morphsurf.lock").write_text(f"{live.pid} {_start_of(live.pid)}\n")
    with pytest.raises(OutputError, match=rf"another morphsurf command \(pid {live.pid}\) is writing there"):
        OutputDir(tmp_path / "a").open()
    other = orphan_holder(tmp_path / "b" / ".morphsurf.lock", f"{live.pid} {_start_of(live.pid) + 1}\n")
    with OutputDir(tmp_path / "b") as od:
        assert od._lock.took_over == live.pid
    assert other.poll() is None                 # the orphan is left alone, only its lock file replaced
    orphan_holder(tmp_path / "s" / ".lock", f"pid {GONE}")   # the store's lock, as it was written before
    with Store(tmp_path / "s") as st:
        assert st._lock.took_over == GONE
        with pytest.raises(StoreError, match=rf"in use by pid {os.getpid()} "):
            Store(tmp_path / "s").lock()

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
import time
from pathlib import Path

import pytest

from orchestrator.sweeps.store import Store

ROOT = Path(__file__).resolve().parent.parent


def _start(args, tmp_path):
    tmpdir = tmp_path / "tmp"      # the child's TMPDIR: its extracted FMUs go there
    tmpdir.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", *args], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    return p, tmpdir


def _wait_rows(csv_path: Path, rows: int, p, timeout=240.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if p.poll() is not None:
            pytest.fail(f"finished before the signal: {p.communicate()}")
        if csv_path.exists() and csv_path.read_bytes().count(b"\n") > rows:
            return
        time.sleep(0.05)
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
    no worker is left behind."""
    out = tmp_path / "out"
    p, tmpdir = _start(["compare", "paper_grid_si", "--mode", "inprocess", "--seeds", "6",
                        "--workers", "2", "--out", str(out)], tmp_path)
    runs = out / "store" / "runs"
    t0 = time.monotonic()
    # the pool is at work: its processes started, a run finished and was stored (a Parquet
    # file appears whole, renamed from a temporary name), and the other 17 are still to come
    while not (runs.is_dir() and any(runs.glob("*.parquet"))):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 300
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 143, stderr.decode()
    err = stderr.decode().strip().splitlines()
    assert err[-1].startswith(f"interrupted: partial results in {out}"), stderr.decode()
    assert "Traceback" not in stderr.decode()
    assert not (out / "compare.csv").exists()
    assert 1 <= len(Store(out / "store", create=False).keys()) < 18   # the runs stored stay
    assert sorted(os.listdir(tmpdir)) == []
    r = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True)
    assert r.stdout == b""

"""How fast a killed or signalled command is gone (issue 28): prints, per case, the seconds from
the signal to the last process of the command gone, the rerun's exit code, and the load.

    .venv/bin/python benchmarks/bench_kill_cleanup.py [--case NAME ...]

Cases (the issue's, as stated):

- ``sweep-pool``: ``sweep paper_grid_si --taus 0,0.3 --seeds 4 --workers 2`` through the FMUs,
  SIGKILL of its process after 8 s (and once its two pool workers run); then the same command
  again.
- ``sweep-dask``: the same with ``--cluster local --mode inprocess``, SIGKILL once a run is stored.
- ``hil``: ``hil prototype_t --simulated --inprocess --no-video --full-time`` (600 s), SIGKILL
  once rows are written; then a 2 s run into the same folder.
- ``plots-sigterm``: ``run single_cell`` with 20 000 objects for 1 s in-process, SIGTERM
  ``--delay`` s (default 1) after summary.json is written (the plots start then): seconds to
  the command's end, its exit code (0 if it finished first).

Each command gets a TMPDIR of its own; "gone" means no live process carries that TMPDIR in its
environment (the Dask processes run in sessions of their own). The tests that hold the same
behaviour without timing it are tests/test_sigkill.py and tests/test_signals.py.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "orchestrator.cli.main"]


def _carrying(tag: bytes) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            st = (d / "stat").read_text()
            if st[st.rindex(")") + 2] not in "ZX" and tag in (d / "environ").read_bytes():
                out.append(int(d.name))
        except (OSError, ValueError):
            continue
    return out


def _children(pid: int) -> list[str]:
    return subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()


def _load() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0]


def _parts(store: Path) -> int:
    return len(list((store / "runs").glob("*.parquet"))) if (store / "runs").is_dir() else 0


def _case(work: Path, args, ready, sig, rerun=None, timeout=300.0):
    tmp = work / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONUNBUFFERED="1")
    p = subprocess.Popen(CLI + args, cwd=work, env=env, start_new_session=True, stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not ready(p, time.monotonic() - t0):
        if p.poll() is not None or time.monotonic() - t0 > timeout:
            raise SystemExit(f"{args[0]}: ended or hung before the signal: {p.communicate()[1][-500:]!r}")
        time.sleep(0.01)
    load0 = _load()
    ts = time.monotonic()
    os.kill(p.pid, sig)
    tag = str(tmp).encode()
    while (p.poll() is None or _carrying(tag)) and time.monotonic() - ts < 120:
        time.sleep(0.01)
    gone = time.monotonic() - ts
    left = _carrying(tag)
    for q in left:
        os.kill(q, signal.SIGKILL)
    p.communicate()
    rc = None
    if rerun is not None:
        rc = subprocess.run(CLI + rerun, cwd=work, env=env, stdin=subprocess.DEVNULL,
                            capture_output=True).returncode
    return {"seconds": gone, "left": len(left), "rc": p.returncode, "rerun_rc": rc, "load": f"{load0}-{_load()}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", action="append", choices=["sweep-pool", "sweep-dask", "hil", "plots-sigterm"])
    ap.add_argument("--delay", type=float, default=1.0,
                    help="plots-sigterm: seconds after summary.json appears (into the plots) to send SIGTERM")
    a = ap.parse_args(argv)
    cases = a.case or ["sweep-pool", "sweep-dask", "hil", "plots-sigterm"]
    base = Path(tempfile.mkdtemp(prefix="bench-kill-"))
    try:
        for name in cases:
            work = base / name
            work.mkdir()
            if name == "sweep-pool":
                args = ["sweep", "paper_grid_si", "--taus", "0,0.3", "--seeds", "4", "--workers", "2", "--out", "D"]
                r = _case(work, args, lambda p, t: t >= 8.0 and len(_children(p.pid)) >= 2, signal.SIGKILL,
                          rerun=args)
            elif name == "sweep-dask":
                args = ["sweep", "paper_grid_si", "--taus", "0,0.3", "--seeds", "4", "--workers", "2",
                        "--mode", "inprocess", "--cluster", "local", "--out", "D"]
                r = _case(work, args, lambda p, t: _parts(work / "D" / "store") >= 1, signal.SIGKILL, rerun=args)
            elif name == "hil":
                args = ["hil", "prototype_t", "--simulated", "--inprocess", "--no-video", "--full-time"]
                csv = work / "H" / "results.csv"
                r = _case(work, args + ["--set", "run.stop_time=600.0", "--out", "H"],
                          lambda p, t: csv.exists() and csv.read_bytes().count(b"\n") > 20, signal.SIGKILL,
                          rerun=args + ["--set", "run.stop_time=2.0", "--out", "H"])
            else:
                args = ["run", "single_cell", "--inprocess", "--set", "objects.count=20000",
                        "objects.layout='random'", "run.stop_time=1.0", "--out", "P"]
                seen = []

                def plotting(p, t):
                    if not seen and (work / "P" / "summary.json").exists():
                        seen.append(t)
                    return bool(seen) and t >= seen[0] + a.delay
                r = _case(work, args, plotting, signal.SIGTERM)
            print(f"{name:14s} {r['seconds']:.2f} s from the signal to no process left ({r['left']} killed "
                  f"by the benchmark after 120 s), command rc {r['rc']}, rerun rc {r['rerun_rc']}, "
                  f"load {r['load']}", flush=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

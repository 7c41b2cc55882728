"""Stress the three FMUs across processes (run by hand; tests/test_fmi_conformance.py runs a
few): N consecutive processes, each loading the plant, actuator and controller FMUs of
scenario A, making one failing call of every kind in the conformance table on each, running
the closed loop for 20 s with those same instances, freeing them and exiting.

    .venv/bin/python scripts/stress_fmus.py [--host fmpy|ecospy|libcosimpy] [--count 1000] [--jobs 2] [--stop 20]

A process counts as a crash when it exits with a signal or a non-zero code; as a mismatch
when a refused call got another status or message, or when its final plant outputs differ
from those of a process that made no failing call (refused calls must leave no trace).
Hosts are functions in HOSTS (name -> child body); add one to stress another importer.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def child_fmpy(fmu_dir: Path, stop: float, misuse: bool) -> int:
    from tests.support.conformance import Fmu, misuse_all, run_chain

    paths = {k: fmu_dir / f"{m}.fmu" for k, m in
             (("plant", "MorphsurfPlant"), ("actuators", "MorphsurfActuators"),
              ("controller", "MorphsurfController"))}
    fmus = {k: Fmu(p) for k, p in paths.items()}
    bad, inst = [], None
    if misuse:
        inst = {}
        for k, f in fmus.items():
            inst[k], b = misuse_all(f, k)
            bad += [f"{k}.{x}" for x in b]
    out = run_chain(fmus, stop=stop, inst=inst, free=False)
    if inst is not None:
        for k, i in inst.items():
            i.terminate()
            mark = i.mark()
            if i.step(stop, 0.1) != 3 or "not allowed in terminated" not in i.since(mark):
                bad.append(f"{k}.step_after_terminate")
            i.free()
    for f in fmus.values():
        f.close()
    print("DIGEST", hashlib.sha1(out.tobytes()).hexdigest())
    for b in bad:
        print("MISMATCH", b)
    return 3 if bad else 0


def _child_engine(engine: str):
    """A child for another importer: the failing calls of the table go to raw instances of the
    three FMUs (fmpy's loader, in this process), then the engine loads the same FMUs from the
    SSP archive itself and runs the closed loop for the whole stop time, frees them and exits."""

    def child(fmu_dir: Path, stop: float, misuse: bool) -> int:
        import numpy as np

        from orchestrator.ssp.hosts import record
        from tests.support.conformance import Fmu, misuse_all

        bad = []
        if misuse:
            for k, m in (("plant", "MorphsurfPlant"), ("actuators", "MorphsurfActuators"),
                         ("controller", "MorphsurfController")):
                f = Fmu(fmu_dir / f"{m}.fmu")
                inst, b = misuse_all(f, k)
                bad += [f"{k}.{x}" for x in b]
                inst.terminate()
                inst.free()
                f.close()
        names = [f"plant.obj[{k}].{c}" for c in "xy" for k in range(1, 21)]
        values, _, _ = record(engine, fmu_dir / "system.ssp", names)
        if not np.isfinite(values[-1]).all():
            bad.append("non-finite final outputs")
        print("DIGEST", hashlib.sha1(np.ascontiguousarray(values[-1]).tobytes()).hexdigest())
        for b in bad:
            print("MISMATCH", b)
        return 3 if bad else 0

    return child


HOSTS = {"fmpy": child_fmpy, "ecospy": _child_engine("ecospy"), "libcosimpy": _child_engine("libcosimpy")}


def build(out: Path, stop: float = 20.0) -> Path:
    """Scenario A's three FMUs, and an SSP archive of them for the engines (stop time ``stop``)."""
    from orchestrator.scenarios.schema import load
    from orchestrator.scenarios.system import build_fmus
    from orchestrator.ssp.export import export_ssp

    sc = load("paper_grid_si")
    build_fmus(sc, out)
    export_ssp(sc.with_overrides([f"run.stop_time={stop}", "run.method='jacobi'"]), out / "system.ssp")
    return out


def run_one(fmu_dir: Path, host: str, stop: float, misuse: bool, timeout: float = 300.0):
    cmd = [sys.executable, __file__, "--child", str(fmu_dir), "--host", host, "--stop", str(stop)]
    if not misuse:
        cmd.append("--clean")
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return "timeout", None, ""
    digest = next((ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("DIGEST")), None)
    return r.returncode, digest, r.stdout[-2000:] + r.stderr[-2000:]


def stress(fmu_dir: Path, host: str, count: int, jobs: int = 1, stop: float = 20.0,
           progress: bool = False) -> dict:
    """Run ``count`` child processes; returns counts of crashes, mismatches and the
    reference digest (from a clean process)."""
    rc, ref, text = run_one(fmu_dir, host, stop, misuse=False)
    if rc != 0 or ref is None:
        raise RuntimeError(f"the clean reference run failed (rc {rc}):\n{text}")
    res = {"count": count, "crashes": 0, "mismatches": 0, "codes": {}, "examples": [], "reference": ref}
    t0 = time.time()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_one, fmu_dir, host, stop, True) for _ in range(count)]
        for n, f in enumerate(futures, 1):
            rc, digest, text = f.result()
            if rc not in (0, 3):
                res["crashes"] += 1
                res["codes"][str(rc)] = res["codes"].get(str(rc), 0) + 1
                if len(res["examples"]) < 3:
                    res["examples"].append(text)
            elif rc == 3 or digest != ref:
                res["mismatches"] += 1
                if len(res["examples"]) < 3:
                    res["examples"].append(text)
            if progress and n % 50 == 0:
                print(f"  {n}/{count} processes, {res['crashes']} crashes, {res['mismatches']} mismatches, "
                      f"{time.time() - t0:.0f} s", flush=True)
    res["wall_s"] = time.time() - t0
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="fmpy", choices=sorted(HOSTS))
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    ap.add_argument("--stop", type=float, default=20.0)
    ap.add_argument("--fmus", type=Path, help="directory with the three FMUs (default: build scenario A's)")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--clean", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        sys.exit(HOSTS[a.host](a.child, a.stop, not a.clean))
    fmu_dir = a.fmus or build(Path(tempfile.mkdtemp(prefix="msurf_stress_")), a.stop)
    print(f"{a.count} processes on {a.host}, {a.jobs} at a time, FMUs in {fmu_dir}")
    r = stress(fmu_dir, a.host, a.count, a.jobs, a.stop, progress=True)
    print(f"host {a.host}: {r['count']} processes, {r['crashes']} crashes {r['codes'] or ''}, "
          f"{r['mismatches']} mismatches, {r['wall_s']:.0f} s")
    for e in r["examples"]:
        print("---\n" + e)
    sys.exit(1 if r["crashes"] or r["mismatches"] else 0)


if __name__ == "__main__":
    main()

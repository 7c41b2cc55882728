"""Benchmark (run by hand, not a test): co-simulation through the FMUs' own FMI binary vs
the same blocks in-process, at S(5,6)/20, S(20,20)/200 and S(100,100)/1000 objects.

    .venv/bin/python benchmarks/bench_fmi_layer.py [--repeat 3]

Same master, schedule and step sizes in both modes (funnel law, ideal actuators, plant at the
11 Hz control rate); stepping only (instantiation and initialisation timed apart, the final
terminate/free/clean-up left out), wall and CPU time of this process, best of --repeat. Everything runs in one invocation so the ratios
are comparable on a shared machine. Targets: ratio <= 1.2 at S(5,6), 1.3 at S(20,20),
1.5 at S(100,100).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.cosim.master import CosimConfig, Cosimulation  # noqa: E402
from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import initial_positions, timing, validate  # noqa: E402

SIZES = ((5, 6, 20, 60.0, 1.2), (20, 20, 200, 20.0, 1.3), (100, 100, 1000, 4.0, 1.5))


def scenario(n, m, K, T):
    return validate({"name": f"S{n}x{m}", "surface": {"cols": n, "rows": m, "W": 2.0, "L": 2.0, "stroke": 1.0},
                     "objects": {"count": K, "layout": "random"},
                     "controller": {"reference": [max(1, n // 2), 1], "law": "funnel"},
                     "actuators": {"tau": 0.0}, "run": {"stop_time": T, "hold_time": min(1.0, T / 2)}})


def stepping(sc, mode, paths):
    """(wall s, CPU s, steps, setup wall s) of one run's stepping."""
    x0, y0 = initial_positions(sc, 0)
    tm = timing(sc)
    comps, conns, order = system.assemble(sc, mode, paths)
    for name, p in system.parameters_of(sc, x0, y0).items():
        comps[name].set_parameters(p)
    dec = {"controller": tm.dec_controller, "actuators": tm.dec_plant, "plant": tm.dec_plant}
    cfg = CosimConfig(base_step=tm.base_step, stop_time=tm.stop_time, decimation=dec, order=order,
                      method=sc["run.method"])
    cosim = Cosimulation(list(comps.values()), conns, cfg, [])
    t0 = time.perf_counter()
    cosim.setup()
    t1, c1 = time.perf_counter(), time.process_time()
    cosim.step_ticks(cosim.stop_tick - cosim.tick)  # the stepping alone: close() frees and
    t2, c2 = time.perf_counter(), time.process_time()  # deletes the extracted FMUs
    cosim.close("completed")
    return t2 - t1, c2 - c1, int(round(tm.stop_time / tm.base_step)), t1 - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="msurf_bench_fmi_"))
    print(f"{'structure':<18}{'steps':>6}{'inproc ms/step':>15}{'cosim ms/step':>14}{'wall ratio':>11}"
          f"{'CPU ratio':>10}{'target':>8}{'FMU setup s':>12}")
    for n, m, K, T, target in SIZES:
        sc = scenario(n, m, K, T)
        t = time.perf_counter()
        paths = system.build_fmus(sc, tmp / f"S{n}x{m}")
        build_s = time.perf_counter() - t
        best = {}
        for mode in ("inprocess", "fmu") * a.repeat:
            w, c, steps, setup = stepping(sc, mode, paths if mode == "fmu" else None)
            b = best.get(mode)
            best[mode] = (min(w, b[0]), min(c, b[1]), steps, setup) if b else (w, c, steps, setup)
        (wi, ci, steps, _), (wf, cf, _, sf) = best["inprocess"], best["fmu"]
        print(f"S({n},{m})/{K:<10}{steps:>6}{1e3 * wi / steps:>15.3f}{1e3 * wf / steps:>14.3f}"
              f"{wf / wi:>11.2f}{cf / ci:>10.2f}{target:>8.1f}{sf:>12.2f}   (build {build_s:.0f} s)")


if __name__ == "__main__":
    main()

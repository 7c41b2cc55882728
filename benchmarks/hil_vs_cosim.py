"""prototype_t through the simulated rig (stepped) beside the pure co-simulation (FMUs), the
latter with each actuator model (the scenario's own, the firmware's motion law, then the other):
when the object enters each cell of its U-turn, when it is delivered, and how far the cells warp,
in each run.

    .venv/bin/python benchmarks/hil_vs_cosim.py [--stop 6]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from orchestrator.hil.system import HilOptions, run_hil
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load


def cells(t, x, y, W, L):
    out, last = [], None
    for ti, xi, yi in zip(t, x, y):
        c = (int(np.floor(xi / W)) + 1, int(np.floor(yi / L)) + 1)
        if c != last:
            out.append((c, ti))
            last = c
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stop", type=float, default=6.0)
    a = ap.parse_args()
    sc = load("prototype_t").with_overrides({"run.stop_time": a.stop})
    W, L = sc["surface.W"], sc["surface.L"]
    models = [sc["actuators.model"]] + [m for m in ("firmware", "lag") if m != sc["actuators.model"]]
    described = {"firmware": "the firmware's coordinated straight-line law, "
                             f"{sc['actuators.slew']:g} mm/s, {1e3 * sc['actuators.update_period']:g} ms ticks",
                 "lag": f"{sc['actuators.tau']:g} s lag, {sc['actuators.v_max']:g} mm/s per node"}
    with tempfile.TemporaryDirectory() as d:
        paths = system.build_fmus(sc, Path(d) / "fmus")
        co, wall = {}, {}
        for m in models:                 # the model is an FMI parameter: the same FMUs for both
            w0 = time.perf_counter()
            co[m] = system.run(sc.with_overrides({"actuators.model": m}), mode="fmu", fmu_paths=paths)
            wall[m] = time.perf_counter() - w0
        w1 = time.perf_counter()
        hil = run_hil(sc, HilOptions(controller="fmu", fmu_paths=paths), out_dir=Path(d) / "hil")
        w2 = time.perf_counter()
        import csv
        with open(Path(d) / "hil" / "results.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    col = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    on = col["rig.obj[1].delivered"] < 0.5
    t_rig_del = col["time"][np.argmax(~on)] if (~on).any() else None
    t_vis_del = col["time"][np.argmax(col["vision.obj[1].delivered"] > 0.5)]
    print(f"prototype_t, law {sc['controller.law']}, {a.stop:g} s; co-simulation wall "
          + ", ".join(f"{wall[m]:.1f} s ({m})" for m in models)
          + f"; simulated rig (stepped) wall {w2 - w1:.1f} s")
    for m in models:
        r = co[m]
        r_on = ~r.delivered[:, 0]
        default = " (the scenario's)" if m == sc["actuators.model"] else ""
        print(f"co-simulation, actuators.model = {m!r}{default} (plant FMU, actuator FMU: "
              f"{described[m]}; camera model at 7 Hz):")
        for c, t in cells(r.time[r_on], r.x[r_on, 0], r.y[r_on, 0], W, L):
            print(f"  enters C{c} at {t:6.3f} s")
        print(f"  delivered at {r.time[np.argmax(r.delivered[:, 0])]:.3f} s; arrival (metric) "
              f"{r.metrics.arrival_times_s[0]:.3f} s; largest cell non-planarity "
              f"{r.metrics.max_nonplanarity:.2f} mm")
    print("simulated rig (firmware in simavr, L12-I model on the pulses, plant core; rendered camera, tracker):")
    for c, t in cells(col["time"][on], col["rig.obj[1].x"][on], col["rig.obj[1].y"][on], W, L):
        print(f"  enters C{c} at {t:6.3f} s (plant truth)")
    print(f"  delivered at {t_rig_del:.3f} s (plant), {t_vis_del:.3f} s (tracker); arrival (metric, "
          f"tracker) {hil.metrics.arrival_times_s[0]:.3f} s; largest cell non-planarity "
          f"{hil.metrics.max_nonplanarity:.2f} mm (reported)")

if __name__ == "__main__":
    main()

"""Cross-validation (run by hand): the point-mass plant against the MuJoCo plant.

    .venv/bin/python benchmarks/crossval_plants.py [--no-t]

Prints, for every scene of tests/support/crossval.py, the largest distance between the two
trajectories over 5 s, the distance travelled, their ratio and, where the models differ,
why; then the prototype T (closed loop, U-turn to the exit) with each plant, under each actuator
model (the scenario's first).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import load  # noqa: E402
from tests.support import crossval as cv  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-t", action="store_true", help="skip the prototype T runs")
    a = ap.parse_args()
    print(f"{'scene':<52}{'max dev':>9}{'travelled':>10}{'ratio':>9}  same  why")
    for sc in cv.SCENES:
        r = cv.compare(sc)
        print(f"{r['scene']:<52}{r['max_dev']:>9.4f}{r['travelled']:>10.3f}{100 * r['ratio']:>8.2f}%"
              f"  {'yes ' if r['same'] else 'no  '}  {r['why']}", flush=True)
    if a.no_t:
        return
    print("\nprototype T (60 s, U-turn to the exit of C(2,1)), in-process, with the scenario's "
          f"actuators ({load('prototype_t')['actuators.model']}) and then the other model:")
    print(f"{'actuators':<11}{'plant':<12}{'delivered':>10}{'arrival s':>11}{'wall s':>9}")
    own = load("prototype_t")["actuators.model"]
    for act in [own] + [m for m in ("firmware", "lag") if m != own]:
        for model in ("paper", "physical", "mujoco"):
            over = {"plant.model": model, "actuators.model": act}
            if model == "paper":
                over["objects.radius"] = 0.0
            sc = load("prototype_t").with_overrides(over)
            t0 = time.perf_counter()
            r = system.run(sc, mode="inprocess", record_z=False)
            arr = r.summary().get("arrival_times_s") or [None]
            print(f"{act:<11}{model:<12}{r.metrics.delivered:>10}"
                  f"{arr[0] if arr[0] is not None else float('nan'):>11.3f}"
                  f"{time.perf_counter() - t0:>9.2f}", flush=True)


if __name__ == "__main__":
    main()

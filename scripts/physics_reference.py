"""The paper model's reference results of scenario A, as digests (issue 21: "the same physics").

    .venv/bin/python scripts/physics_reference.py [--tree DIR] [--out FILE] [--workers N]

Runs scenario A in both unit systems (paper_grid, paper_grid_si) for the main job's four laws
(wave, distributed, funnel, track) over layouts 0-19, in-process, stopping at the main job's
table stop times (330 s in the paper's units, 160 s in SI), and prints (or writes to FILE) a
JSON record of

- ``csv``: the sha256 of ``results.csv`` (as ``morphsurf run`` writes it) of layouts 0-2;
- ``layouts``: per run the verdict, convergence, rest and entry times, and the sha256 of the
  trajectory the metrics are computed from (x, y, vx, vy, delivered at every control instant);
- ``outputs``: for the scenes of :data:`SCENES` (the 3-D plant held and moving, disks,
  Coulomb friction, the prototype T, lag, single cell and track), the sha256 of every output
  of the plant, actuators and controller at every tick, and the plant's event counters.

``--tree DIR`` runs the code of another source tree, e.g. an export of the commit the record
was made at (``git archive 5e2f983 | tar -x -C DIR``): the record in
tests/reference/physics_5e2f983*.json are this script's output there, and
tests/test_physics_reference.py holds the current code to it.

Bit-level digests depend on the machine's floating-point kernels as well as on the code:
5e2f983's own code gives other trajectory bits (not other verdicts or times) on a machine
whose CPU takes other SIMD paths in numpy and OpenBLAS. Each record therefore carries
``numerics``, a digest of a fixed set of such kernels (:func:`numerics`) on the machine that
made it, and the test compares with the record of the machine it runs on.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

UNITS = ("paper_grid", "paper_grid_si")
LAWS = ("wave", "distributed", "funnel", "track")
#: the main job's table stop times (orchestrator/cli/mainjob.py TABLE_STOP at 5e2f983), s
STOP = {"paper_grid": 330.0, "paper_grid_si": 160.0}
SEEDS = 20
CSV_SEEDS = 3
#: scenes whose every output is recorded: name -> (scenario, overrides); layout seed 1
SCENES = {
    "si_funnel_tau": ("paper_grid_si", {"controller.law": "funnel", "actuators.tau": 0.1,
                                        "run.plant_substeps": 5, "run.stop_time": 60.0}),
    "si_phys_held": ("paper_grid_si", {"controller.law": "wave", "plant.model": "physical",
                                       "plant.surface": "held", "run.stop_time": 60.0}),
    "si_phys_moving": ("paper_grid_si", {"controller.law": "wave", "plant.model": "physical",
                                         "plant.surface": "moving", "run.stop_time": 40.0}),
    "si_disks": ("paper_grid_si", {"controller.law": "funnel", "plant.model": "physical",
                                   "plant.surface": "held", "objects.radius": 0.1, "run.stop_time": 30.0}),
    "si_coulomb": ("paper_grid_si", {"controller.law": "funnel", "objects.mu_s": 0.05,
                                     "objects.mu_k": 0.04, "run.stop_time": 40.0}),
    "si_coulomb_phys": ("paper_grid_si", {"controller.law": "funnel", "plant.model": "physical",
                                          "plant.surface": "held", "objects.mu_s": 0.05,
                                          "objects.mu_k": 0.04, "run.stop_time": 20.0}),
    "prototype_t": ("prototype_t", {}),
    "prototype_t_lag": ("prototype_t", {"actuators.model": "lag"}),
    "single_cell": ("single_cell", {}),
    "single_track_si": ("single_track_si", {"run.stop_time": 60.0}),
}


def _sha(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(a.tobytes())
    return h.hexdigest()


def numerics() -> str:
    """A digest of the floating-point kernels this machine runs: numpy's element-wise
    transcendental functions (dispatched by CPU feature), reductions and OpenBLAS's dot and
    matrix products (their kernels are chosen by CPU type) on fixed inputs. Two machines with
    the same digest give the same bits to the plant's and the controller's arithmetic."""
    import numpy as np

    x = np.linspace(-40.0, 40.0, 4099)
    y = np.linspace(0.001, 7.0, 4099)
    a = np.sin(np.arange(64 * 64, dtype=float)).reshape(64, 64)
    parts = [np.exp(x / 8), np.sin(x), np.cos(x), np.tan(x / 30), np.log(y), np.log1p(y),
             np.expm1(x / 10), np.arctan2(x, y), np.hypot(x, y), np.sqrt(y), np.power(y, 1.7),
             np.tanh(x / 9), np.arcsin(x / 41), np.cbrt(x),
             np.array([x.sum(), (x * y).sum(), np.dot(x, y), np.linalg.norm(x)]),
             a @ a, a @ x[:64], np.linalg.solve(a + 64 * np.eye(64), x[:64])]
    return _sha(*(np.ascontiguousarray(p) for p in parts))[:16]


def _modules():
    """The run API of the tree being recorded (MORPHSURF_TREE, set by :func:`record`), by its layout."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import trees
    return trees.modules(os.environ.get("MORPHSURF_TREE") or None)


def one(task):
    """One run: (key, record) with the CSV digest for the first CSV_SEEDS layouts."""
    import numpy as np

    m = _modules()
    system, load = m.system, m.schema.load

    name, law, seed = task
    sc = load(name).with_overrides({"controller.law": law, "run.stop_time": STOP[name]})
    with tempfile.TemporaryDirectory(prefix="msurf_ref_") as d:
        out = Path(d) if seed < CSV_SEEDS else None
        r = system.run(sc, seed=seed, mode="inprocess", out_dir=out, record_z=False)
        csv = hashlib.sha256((out / "results.csv").read_bytes()).hexdigest() if out else None
    m = r.metrics
    rec = {"verdict": m.verdict, "convergence_time_s": m.convergence_time_s,
           "rest_time_s": m.rest_time_s, "entry_time_s": m.entry_time_s,
           "trajectory_sha256": _sha(np.ascontiguousarray(r.time), *(np.ascontiguousarray(a) for a in
                                     (r.x, r.y, r.vx, r.vy, r.delivered.astype(np.uint8))))}
    return f"{name}/{law}/{seed}", rec, csv


def scene(name):
    """(name, record) of one scene of :data:`SCENES`: every output at every tick."""
    import numpy as np

    m = _modules()
    CosimConfig, Cosimulation = m.master.CosimConfig, m.master.Cosimulation
    MemoryRecorder, system = m.observers.MemoryRecorder, m.system
    initial_positions, load = m.schema.initial_positions, m.schema.load

    scn, over = SCENES[name]
    sc = load(scn).with_overrides(over) if over else load(scn)
    x0, y0 = initial_positions(sc, 1)
    tm = m.schema.timing(sc)
    comps, conns, order = system.assemble(sc, "inprocess")
    for n, p in system.parameters_of(sc, x0, y0).items():
        comps[n].set_parameters(p)
    dec = {"controller": tm.dec_controller, "actuators": tm.dec_plant, "plant": tm.dec_plant}
    if "camera" in comps:
        dec["camera"] = tm.dec_camera
    names = [f"{c}.{v}" for c in ("controller", "actuators", "plant") for v in comps[c].output_names()]
    rec = MemoryRecorder(names, every=1)
    cfg = CosimConfig(base_step=tm.base_step, stop_time=tm.stop_time, decimation=dec, order=order,
                      method=sc["run.method"])
    Cosimulation(list(comps.values()), conns, cfg, [rec]).run()
    s = comps["plant"].block.state
    return name, {"ticks": int(rec.values.shape[0]), "variables": len(names),
                  "sha256": _sha(np.ascontiguousarray(rec.time), np.ascontiguousarray(rec.values)),
                  "events": [s.events, s.impacts, s.flights, s.collisions]}


def _any(task):
    return scene(task[1]) if task[0] == "scene" else one(task)


def record(tree: Path | None, workers: int, seeds: int = SEEDS) -> dict:
    """The record of the code in ``tree`` (default: the tree this script is in)."""
    tasks = [(n, law, s) for n in UNITS for law in LAWS for s in range(seeds)]
    if tree is not None:
        # the other tree's packages are imported in the workers (a fresh interpreter each)
        os.environ["PYTHONPATH"] = str(tree)
        os.environ["MORPHSURF_TREE"] = str(tree)
        sys.path.insert(0, str(tree))
    with ProcessPoolExecutor(workers) as pool:
        # the long scenes first, so that the pool's two ends finish together
        res = list(pool.map(_any, [("scene", n) for n in SCENES] + tasks))
    scenes, runs = res[:len(SCENES)], res[len(SCENES):]
    return {"numerics": numerics(),
            "units": list(UNITS), "laws": list(LAWS), "stop_time_s": STOP, "seeds": seeds,
            "csv_seeds": CSV_SEEDS,
            "csv": {k: c for k, _, c in runs if c is not None},
            "layouts": {k: r for k, r, _ in runs},
            "scenes": {n: {"scenario": SCENES[n][0], "overrides": SCENES[n][1]} for n in SCENES},
            "outputs": dict(scenes)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, help="source tree to run (default: this one)")
    ap.add_argument("--out", type=Path, help="write the JSON record here (default: print it)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seeds", type=int, default=SEEDS, help=f"layouts per law (default {SEEDS})")
    a = ap.parse_args(argv)
    if a.tree is None:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    rec = record(a.tree.resolve() if a.tree else None, a.workers, a.seeds)
    text = json.dumps(rec, indent=1, sort_keys=True) + "\n"
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

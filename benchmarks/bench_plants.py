"""Benchmark (run by hand, not a test): cost per simulated second of each plant.

    .venv/bin/python benchmarks/bench_plants.py [--seconds 30] [--repeat 5] [--base-commit 12b04fd]

Records the node heights a closed-loop in-process run feeds its plant at every step (S(5,6)
with 20 objects in SI with ideal actuators and with a 0.1 s lag at 5 plant substeps, and the
prototype T), then replays them through: the plant core as it was at ``--base-commit``
(today's, loaded from git), the current core with the paper's model, the 3-D model with held
and with moving heights, and the MuJoCo plant block. All in one run, so the ratios compare; the point-mass cores are
replayed ``--repeat`` times, interleaved, and the fastest replay of each counts (the others
measure the other processes on the machine, not the code).
"""
from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fmus.surface_plant import core as P  # noqa: E402
from fmus.surface_plant.block import PlantBlock  # noqa: E402
from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import initial_positions, load  # noqa: E402


def old_core(commit: str):
    """The plant core (and the geometry it imports) at ``commit``, as a module."""
    tmp = Path(tempfile.mkdtemp(prefix="msurf_oldcore_"))
    pkg = tmp / "msurf_old"
    (pkg / "common").mkdir(parents=True)
    (pkg / "surface_plant").mkdir()
    for d in (pkg, pkg / "common", pkg / "surface_plant"):
        (d / "__init__.py").write_text("")
    for src, dst in (("fmus/common/geometry.py", "common/geometry.py"),
                     ("fmus/surface_plant/core.py", "surface_plant/core.py")):
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{src}"], check=True,
                              capture_output=True, text=True).stdout
        (pkg / dst).write_text(text)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("msurf_old.surface_plant.core")


def record(sc, seed=0):
    """Heights (start of run + after every plant step) and step sizes of one closed-loop run."""
    Zs, hs = [], []
    orig = PlantBlock.step

    def rec(self, buf, t, h):
        Zs.append(buf[self._zs].copy())
        hs.append(h)
        return orig(self, buf, t, h)

    PlantBlock.step = rec
    try:
        system.run(sc, seed=seed, mode="inprocess", record_z=False)
    finally:
        PlantBlock.step = orig
    return np.array(Zs), np.array(hs)


def replay_core(mod, sc, Zs, hs, params, moving=False):
    g = sc.grid()
    model = mod.PlantModel(g, params, tuple(mod.Exit(int(e["I"]), int(e["J"]), e["side"],
                                                     float(e.get("lo", 0.0)), float(e.get("hi", 1.0)))
                                            for e in sc["surface.exits"]))
    x0, y0 = initial_positions(sc, 0)
    s = mod.initial_state(model, x0, y0)
    ia, ja = g.node_index
    Z = np.zeros((g.n + 1, g.m + 1))
    Zp = Z.copy()
    Zp[ia, ja] = Zs[0]
    t = 0.0
    t0 = time.perf_counter()
    for k in range(len(hs)):
        Z = np.zeros_like(Zp)
        Z[ia, ja] = Zs[k]
        if moving:
            mod.step(model, s, Z, t, hs[k], Zp)
        else:
            mod.step(model, s, Z, t, hs[k])
        Zp = Z
        t += hs[k]
    return time.perf_counter() - t0


def replay_block(block, sc, Zs, hs):
    params = system.parameters_of(sc, *initial_positions(sc, 0))["plant"]
    buf = block.start_values()
    for k, v in params.items():
        try:
            buf[block.index(k)] = v
        except KeyError:
            pass
    buf[block.group("z")] = Zs[0]
    block.initialize(buf, 0.0)
    t = 0.0
    t0 = time.perf_counter()
    for k in range(len(hs)):
        buf[block.group("z")] = Zs[k]
        block.step(buf, t, hs[k])
        t += hs[k]
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per case")
    ap.add_argument("--base-commit", default="12b04fd", help="commit of today's plant core")
    ap.add_argument("--repeat", type=int, default=5, help="replays of each point-mass core (fastest counts)")
    a = ap.parse_args()
    old = old_core(a.base_commit)
    cases = [
        ("S(5,6)/20 SI ideal", load("paper_grid_si").with_overrides(
            {"run.stop_time": a.seconds, "controller.law": "wave"})),
        ("S(5,6)/20 SI tau=0.1 x5", load("paper_grid_si").with_overrides(
            {"run.stop_time": a.seconds, "controller.law": "wave", "actuators.tau": 0.1,
             "run.plant_substeps": 5})),
        # pinned to the lagging actuators that docs/physics.md's figures were taken with (the
        # scenario's default is now the firmware's law, whose cells stay planar)
        ("prototype T, lag", load("prototype_t").with_overrides({"run.stop_time": a.seconds,
                                                                 "actuators.model": "lag"})),
    ]
    print(f"cost per simulated second [ms/s], {a.seconds:g} s replayed per case; old = plant core at "
          f"{a.base_commit}")
    cols = ("old core", "paper", "3-D held", "3-D moving", "MuJoCo", "paper/old", "held/old",
            "3-D mov/old")
    print(f"{'case':<26}" + "".join(f"{c:>12}" for c in cols))
    for label, sc in cases:
        Zs, hs = record(sc)
        o = sc.data["objects"]
        base = dict(g=o["g"], b=o["b"], mass=o["mass"], mu_s=o["mu_s"], mu_k=o["mu_k"], h_max=o["h_max"])
        T = float(np.sum(hs))
        r = o["radius"]
        runs = {"old": lambda: replay_core(old, sc, Zs, hs, old.PlantParams(**base)),
                "paper": lambda: replay_core(P, sc, Zs, hs, P.PlantParams(**base, model="paper")),
                "held": lambda: replay_core(P, sc, Zs, hs, P.PlantParams(**base, radius=r,
                                                                          moving_surface=False)),
                "moving": lambda: replay_core(P, sc, Zs, hs, P.PlantParams(**base, radius=r),
                                              moving=True)}
        best = {k: float("inf") for k in runs}
        for _ in range(a.repeat):
            for k, f in runs.items():
                try:
                    best[k] = min(best[k], f())
                except P.SimulationError:  # the moving surface on S(5,6): not simulable
                    best[k] = float("nan")
        t_old, t_pap, t_held, t_mov = best["old"], best["paper"], best["held"], best["moving"]
        mj_sc = sc.with_overrides({"plant.model": "mujoco"})
        from fmus.surface_plant.mujoco_block import MujocoPlantBlock
        t_mj = replay_block(MujocoPlantBlock(system.structure_of(mj_sc)), mj_sc, Zs, hs)
        row = [t_old, t_pap, t_held, t_mov, t_mj]
        print(f"{label:<26}" + "".join(f"{1e3 * v / T:>12.1f}" for v in row)
              + f"{t_pap / t_old:>12.2f}{t_held / t_old:>12.2f}{t_mov / t_old:>12.2f}", flush=True)


if __name__ == "__main__":
    main()

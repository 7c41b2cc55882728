"""Stability maps of the state-feedback laws: predicted by the sampled, lagged axis model
(closed-loop spectral radius) and checked by in-process simulation (does the run settle, or
does it end in a limit cycle?), over gain scale x tau and control rate x tau.

``morphsurf stability`` writes the table (CSV) and the plot; see docs/control.md.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchestrator.design import control_design as cd
from orchestrator.scenarios.schema import Scenario
from orchestrator.sweeps.backends import run_in_order
from orchestrator.sweeps.specs import make_specs

__all__ = ["MapPoint", "nominal_gains", "predict_point", "simulate_point", "stability_map",
           "write_map", "plot_map"]


@dataclass
class MapPoint:
    """One point of a map: predicted spectral radius (both axes' worst) and the simulation."""

    scale: float
    tau: float
    rate_hz: float
    rho: float
    predicted_stable: bool
    settled: int | None = None
    runs: int = 0
    mean_time_s: float | None = None

    def row(self) -> dict:
        return {"gain_scale": self.scale, "tau_s": self.tau, "rate_hz": self.rate_hz,
                "spectral_radius": self.rho, "predicted_stable": int(self.predicted_stable),
                "simulated_settled": self.settled, "simulated_runs": self.runs,
                "simulated_mean_s": self.mean_time_s,
                "agree": None if self.settled is None else
                int(self.predicted_stable == (self.settled == self.runs))}


def nominal_gains(sc: Scenario) -> dict:
    """The law's designed gains at the scenario's own tau and rate (``controller.design`` as
    'lqr'): the centre of a map, held fixed while tau and the rate vary."""
    return cd.designed_gains(sc.with_overrides({"controller.design": "lqr"}))


def _axis_gains(g: dict, axis: str, scale: float) -> cd.Gains:
    return cd.Gains(g[f"K{axis}"], g[f"D{axis}"], g[f"F{axis}"]).scaled(scale)


def predict_point(sc: Scenario, gains: dict, scale: float, tau: float, rate_hz: float) -> MapPoint:
    """Spectral radius of the linear sampled loop (worst of x and y) with the gains times scale."""
    rho = max(cd.spectral_radius(cd.model_of(sc, ax, tau, rate_hz), _axis_gains(gains, ax, scale))
              for ax in ("x", "y"))
    return MapPoint(scale, tau, rate_hz, rho, rho < 1.0)


def scenario_at(sc: Scenario, gains: dict, scale: float, tau: float, rate_hz: float) -> Scenario:
    """The scenario run at one map point: fixed (not redesigned) gains times scale."""
    # the plant holds the actuator heights over each base step: keep that step <= 1/22 s and
    # <= tau/5, or the simulated lag is coarser than the one the model (and the map) has
    h = 1.0 / 22.0 if tau == 0 else min(1.0 / 22.0, tau / 5.0)
    subs = max(sc["run.plant_substeps"], math.ceil(1.0 / (rate_hz * h) - 1e-9))
    over = {"controller.design": "none", "actuators.tau": float(tau), "controller.rate_hz": float(rate_hz),
            "run.plant_substeps": subs}
    for ax in ("x", "y"):
        over[f"controller.K{ax}"] = gains[f"K{ax}"] * scale
        over[f"controller.D{ax}"] = gains[f"D{ax}"] * scale
        over[f"controller.F{ax}"] = gains[f"F{ax}"] * scale
        over[f"controller.M{ax}"] = gains[f"M{ax}"] / scale  # K·M (the position term's cap) kept
    if "band" in gains:
        over["controller.band"] = gains["band"]
    return sc.with_overrides(over)


def _tasks(sc: Scenario, gains: dict, point: MapPoint, seeds) -> list:
    s2 = scenario_at(sc, gains, point.scale, point.tau, point.rate_hz)
    return [(s2, s, "inprocess", None) for s in seeds]


def _fill(point: MapPoint, times: list) -> MapPoint:
    ok = [t for t in times if t is not None]
    point.settled, point.runs = len(ok), len(times)
    point.mean_time_s = float(np.mean(ok)) if ok else None
    return point


def simulate_point(sc: Scenario, gains: dict, point: MapPoint, seeds, workers: int | None = None) -> MapPoint:
    """Run the point's scenario over ``seeds`` (in-process, on the pool backend); fills
    settled/runs/mean_time_s."""
    tasks = _tasks(sc, gains, point, seeds)
    jobs = [(spec, None) for spec in make_specs(tasks)]
    return _fill(point, [r["convergence_time_s"] for r in run_in_order(jobs, workers, "stability map", None)])


def stability_map(sc: Scenario, scales, taus, rates, seeds=(), workers: int | None = None):
    """Two maps around the nominal design: gain scale x tau (at the scenario's rate) and rate x
    tau (gains at scale 1). Returns (gains, [MapPoint], [MapPoint]); simulated where ``seeds``,
    every point's runs together on the pool backend (``workers`` processes, default 2 or the
    cores if fewer)."""
    gains = nominal_gains(sc)
    rate0 = sc["controller.rate_hz"]
    gmap = [predict_point(sc, gains, s, t, rate0) for s in scales for t in taus]
    rmap = [predict_point(sc, gains, 1.0, t, r) for r in rates for t in taus]
    seeds = list(seeds)
    if seeds:
        points = gmap + rmap
        tasks = [t for p in points for t in _tasks(sc, gains, p, seeds)]
        # a Ctrl-C stops the pool's runs (sweeps/pool.py)
        res = run_in_order([(spec, None) for spec in make_specs(tasks)],
                           workers or min(2, os.cpu_count() or 1), "stability map")
        n = len(seeds)
        for k, p in enumerate(points):
            _fill(p, [r["convergence_time_s"] for r in res[k * n:(k + 1) * n]])
    return gains, gmap, rmap


def write_map(points, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(points[0].row()))
        w.writeheader()
        w.writerows(p.row() for p in points)


def plot_map(gmap, rmap, path: Path, title: str) -> Path:
    """Predicted spectral radius as a shaded field with its boundary (rho = 1), simulated
    outcomes on top (o: every run settled, x: a run did not settle)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, pts, key, lab in ((axes[0], gmap, "scale", "gain scale (x designed)"),
                              (axes[1], rmap, "rate_hz", "control rate [Hz]")):
        ys = sorted({getattr(p, key) for p in pts})
        xs = sorted({p.tau for p in pts})
        R = np.array([[next(p.rho for p in pts if getattr(p, key) == y and p.tau == x) for x in xs] for y in ys])
        xi = np.arange(len(xs))
        yi = np.arange(len(ys))
        im = ax.pcolormesh(xi, yi, np.minimum(R, 1.5), shading="nearest", cmap="RdYlGn_r", vmin=0.5, vmax=1.5)
        if len(xs) > 1 and len(ys) > 1:
            ax.contour(xi, yi, R, levels=[1.0], colors="k", linewidths=1.5)
        for p in pts:
            if p.settled is None:
                continue
            ok = p.settled == p.runs
            ax.plot(xs.index(p.tau), ys.index(getattr(p, key)), "o" if ok else "x", color="k",
                    mfc="none" if ok else None, ms=8)
        ax.set_xticks(xi, [f"{x:g}" for x in xs])
        ax.set_yticks(yi, [f"{y:g}" for y in ys])
        ax.set_xlabel("actuator tau [s]")
        ax.set_ylabel(lab)
        fig.colorbar(im, ax=ax, label="predicted spectral radius")
    fig.suptitle(title + "\nline: predicted boundary (rho = 1); o settled, x limit cycle / not settled (simulated)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)

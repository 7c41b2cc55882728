"""Stability maps of the state-feedback laws: predicted by the sampled, lagged axis model
(closed-loop spectral radius) and checked by in-process simulation (does the run settle, or
does it end in a limit cycle?), over gain scale x tau and control rate x tau.

``morphsurf stability`` writes the table (CSV) and the plot; see docs/control.md.
"""
from __future__ import annotations

import csv
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import control_design as cd
from . import system
from .component import ConfigError
from .scenario import Scenario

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


def _run(args):
    sc, seed = args
    r = system.run(sc, seed=seed, mode="inprocess", record_z=False)
    return r.metrics.convergence_time_s


def simulate_point(sc: Scenario, gains: dict, point: MapPoint, seeds, pool=None) -> MapPoint:
    """Run the point's scenario over ``seeds``; fills settled/runs/mean_time_s."""
    s2 = scenario_at(sc, gains, point.scale, point.tau, point.rate_hz)
    tasks = [(s2, s) for s in seeds]
    res = list(pool.map(_run, tasks)) if pool is not None else [_run(t) for t in tasks]
    ok = [t for t in res if t is not None]
    point.settled, point.runs = len(ok), len(res)
    point.mean_time_s = float(np.mean(ok)) if ok else None
    return point


def stability_map(sc: Scenario, scales, taus, rates, seeds=(), workers: int | None = None):
    """Two maps around the nominal design: gain scale x tau (at the scenario's rate) and rate x
    tau (gains at scale 1). Returns (gains, [MapPoint], [MapPoint]); simulated where ``seeds``."""
    gains = nominal_gains(sc)
    rate0 = sc["controller.rate_hz"]
    gmap = [predict_point(sc, gains, s, t, rate0) for s in scales for t in taus]
    rmap = [predict_point(sc, gains, 1.0, t, r) for r in rates for t in taus]
    if seeds:
        workers = workers or min(2, os.cpu_count() or 1)
        with ProcessPoolExecutor(workers) as pool:
            for p in gmap + rmap:
                simulate_point(sc, gains, p, seeds, pool)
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


def add_parser(sub) -> None:
    """Register ``morphsurf stability`` (called from the CLI)."""
    from .cli_support import OUT_HELP, SET_HELP, float_list, int_at_least

    s = sub.add_parser("stability", help="stability map of the single_cell/track law: model vs simulation",
                       description="Predict from the sampled, lagged model where the designed law "
                                   "(track, or single_cell) is stable over gain scale x actuator lag "
                                   "and control rate x lag (spectral radius < 1), and check the "
                                   "prediction with --seeds simulated layouts per point; writes "
                                   "gain_tau.csv, rate_tau.csv and stability.png (docs/control.md).")
    s.add_argument("scenario", metavar="SCENARIO", help="a scenario name or a .toml file")
    s.add_argument("--controller", choices=["track", "single_cell"],
                   help="the law mapped (default: the scenario's)")
    s.add_argument("--scales", type=float_list(0.0), default=[0.5, 1, 2, 4, 8],
                   help="gain scales, comma-separated (default 0.5,1,2,4,8)")
    s.add_argument("--taus", type=float_list(0.0), default=[0, 0.1, 0.3, 1],
                   help="actuator time constants [s], comma-separated (default 0,0.1,0.3,1)")
    s.add_argument("--rates", type=float_list(0.0), default=[2, 4, 11, 22],
                   help="control rates [Hz], comma-separated (default 2,4,11,22)")
    s.add_argument("--seeds", type=int_at_least(0, 1000), default=2,
                   help="layouts simulated per point (default 2; 0: prediction only)")
    s.add_argument("--workers", type=int_at_least(1, 4096), help="worker processes (default 2)")
    s.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE", help=SET_HELP)
    s.add_argument("--out", required=True, help=OUT_HELP)
    s.set_defaults(func=cmd_stability)


def cmd_stability(a) -> int:
    from .scenario import load

    from .cli_support import flat_sets
    from .outputs import OutputDir

    sc = load(a.scenario)
    over = flat_sets(a.set)
    if a.controller:
        over.append(f"controller.law='{a.controller}'")
    sc = sc.with_overrides(over) if over else sc
    if any(r <= 0 for r in a.rates):
        raise ConfigError(f"--rates {','.join(f'{r:g}' for r in a.rates)}: every rate must be > 0 Hz")
    with OutputDir(a.out) as od:
        out = od.path
        for f in ("gain_tau.csv", "rate_tau.csv", "stability.png"):
            od.file(f)
        gains, gmap, rmap = stability_map(sc, a.scales, a.taus, a.rates, list(range(a.seeds)), a.workers)
        write_map(gmap, out / "gain_tau.csv")
        write_map(rmap, out / "rate_tau.csv")
        png = plot_map(gmap, rmap, out / "stability.png",
                       f"{sc.name} [{sc['units']}], law {sc['controller.law']}, gains designed at "
                       f"tau = {sc['actuators.tau']:g} s, {sc['controller.rate_hz']:g} Hz")
    print(f"{sc.name} [{sc['units']} units] law {sc['controller.law']}: designed gains "
          + ", ".join(f"{k} {v:.3g}" for k, v in gains.items()))
    for name, pts in (("gain scale x tau", gmap), ("rate x tau", rmap)):
        print(f"\n{name}: {'scale':>6}{'rate':>6}{'tau':>6}{'rho':>8}{'pred':>6}{'settled':>9}{'agree':>7}")
        for p in pts:
            r = p.row()
            sim = "-" if p.settled is None else f"{p.settled}/{p.runs}"
            print(f"{'':>{len(name) + 1}} {p.scale:>6g}{p.rate_hz:>6g}{p.tau:>6g}{p.rho:>8.3f}"
                  f"{'yes' if p.predicted_stable else 'no':>6}{sim:>9}{'' if r['agree'] is None else r['agree']:>7}")
    sim = [p for p in gmap + rmap if p.settled is not None]
    if sim:
        agree = sum(p.row()["agree"] for p in sim)
        print(f"\nmodel and simulation agree at {agree} of {len(sim)} points")
    print(f"wrote {out / 'gain_tau.csv'}, {out / 'rate_tau.csv'}, {png}")
    return 0

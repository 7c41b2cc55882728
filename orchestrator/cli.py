"""``morphsurf`` command line: build FMUs, run a scenario, compare controllers, sweep lag, and
the main job (scenario A co-simulated for the three controllers, with tables and plots)."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from fmus.build import BuildError, build_all
from fmus.common.geometry import GeometryError
from fmus.controller.core import LAWS
from hardware.vision import cli as vision_cli

from .component import MorphsurfError
from . import experiments as ex
from .scenario import initial_positions, load
from . import system

__all__ = ["main"]


def _read_mask(path: str):
    """Mask file: one line per row from north to south, '1'/'#' present, '0'/'.' absent."""
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.split("#")[0].strip() if not set(line.strip()) <= {"#", ".", " "} else line.strip()
        if not line:
            continue
        cells = line.replace(" ", "").replace(",", "")
        bad = set(cells) - set("10#.")
        if bad:
            raise BuildError(f"--mask {path}: unexpected characters {''.join(sorted(bad))!r}")
        rows.append([c in "1#" for c in cells])
    if not rows or len({len(r) for r in rows}) != 1:
        raise BuildError(f"--mask {path}: rows must be non-empty and of equal length")
    return np.array(rows[::-1], dtype=bool).T  # [I-1, J-1]


def cmd_build(a) -> int:
    if a.scenario:
        sc = load(a.scenario).with_overrides(a.set or [])
        st = system.structure_of(sc)
        params = {}
        for p in system.parameters_of(sc, *initial_positions(sc, a.seed)).values():
            params.update(p)
        st["params"] = {k: v for k, v in params.items() if not k.startswith("obj[")}
    else:
        if a.cols is None or a.rows is None or a.objects is None:
            raise BuildError("give a SCENARIO or all of --cols, --rows and --objects")
        st = {"n": a.cols, "m": a.rows, "objects": a.objects, "params": {}}
        if a.mask:
            st["mask"] = _read_mask(a.mask).tolist()
        if a.ref:
            I, J = (int(v) for v in a.ref.split(","))
            st["params"].update(Ir=I, Jr=J)
        for k in ("stroke", "tau", "W", "L"):
            if getattr(a, k) is not None:
                st["params"][k] = getattr(a, k)
    paths = build_all(st, a.out)
    for kind, p in paths.items():
        print(f"{kind:<11} {p}")
    return 0


def _scenario(a):
    sc = load(a.scenario)
    over = list(a.set or [])
    if getattr(a, "controller", None):
        over.append(f"controller.law='{a.controller}'")
    return sc.with_overrides(over) if over else sc


def cmd_run(a) -> int:
    from .plots import plot_run

    from .ssp_run import scenario_of

    ssp = _ssp_argument(a)  # an SSP archive runs as its SSD says (docs/hosts.md)
    sc = scenario_of(ssp) if ssp else _scenario(a)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = None
    if not a.inprocess and ssp is None:
        paths = system.build_fmus(sc, out / "fmus")
    seed = sc["run.seed"] if a.seed is None else a.seed
    try:
        r = system.run(sc, seed=seed, mode="inprocess" if a.inprocess else "fmu", fmu_paths=paths,
                       out_dir=out, progress=True, ssp=ssp)
    except KeyboardInterrupt:
        print(f"interrupted: partial results in {out / 'results.csv'}", file=sys.stderr)
        return 130
    finally:
        if ssp is not None:
            ssp.close()
    summary = r.summary()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    figs = plot_run(r, sc.grid(), sc["controller.reference"], out, sc["run.snapshots"], sc["length_unit"])
    print(f"{sc.name} [{sc['units']} units] law={sc['controller.law']} seed={seed} mode={r.mode}: "
          + _verdict(r)
          + f"; {r.metrics.delivered} delivered; wall {r.wall_time:.2f} s "
          f"({summary['real_time_factor']:.0f}x real time)")
    print(f"wrote {out / 'results.csv'}, {out / 'summary.json'}, " + ", ".join(str(f) for f in figs))
    return 0


def _verdict(r) -> str:
    """One phrase: converged at which time, or why not (docs/metrics.md)."""
    m = r.metrics
    if m.converged:
        return f"converged in {m.convergence_time_s:.2f} s (at rest from {m.rest_time_s:.2f} s)"
    return (f"not converged within {r.time[-1]:g} s: {m.verdict} (fastest object "
            f"{m.final_max_speed:.3g} {r.scenario['length_unit']}/s, bound {m.speed_bound:.3g})")


def _ssp_argument(a):
    """The opened archive when SCENARIO names a .ssp file, else None."""
    if not str(a.scenario).endswith(".ssp"):
        return None
    from .ssp_run import open_ssp

    for opt, val in (("--set", a.set), ("--controller", a.controller), ("--seed", a.seed),
                     ("--inprocess", a.inprocess)):
        if val:
            raise MorphsurfError(f"{opt} does not apply to an SSP archive ({a.scenario}): its "
                                 "FMUs carry their parameters; export another with 'morphsurf ssp'")
    return open_ssp(a.scenario)


def _table(sc, stats, title):
    wave = next((s.mean() for s in stats if s.law == "wave"), None)
    rows = [s.row(wave) for s in stats]
    return rows, ex.format_table(rows, title)


def cmd_compare(a) -> int:
    from .plots import plot_distributions

    sc = _scenario(a)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = system.build_fmus(sc, out / "fmus") if a.mode == "fmu" else None
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    stats = ex.compare(sc, seeds, a.mode, paths, workers=a.workers, runner=_runner(a, out, "compare"),
                       laws=tuple(a.laws.split(",")))
    rows, text = _table(sc, stats, f"{sc.name} [{sc['units']} units], {len(seeds)} layouts, mode {a.mode}")
    print(text)
    ex.write_table(rows, out / "compare.csv")
    (out / "compare.json").write_text(json.dumps({"scenario": sc.data, "seeds": seeds, "rows": rows,
                                                   "times": {s.law: s.times for s in stats}}, indent=2))
    plot_distributions({f"{sc.name} ({sc['units']})": stats}, out / "compare.png", "convergence time")
    print(f"wrote {out / 'compare.csv'}, {out / 'compare.json'}, {out / 'compare.png'}")
    return 0


def cmd_sweep(a) -> int:
    from .plots import plot_lag_sweep
    from .report import format_sweep, sweep_rows

    sc = _scenario(a)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    taus = [float(t) for t in a.taus.split(",")]
    seeds = list(range(a.seeds))
    paths = system.build_fmus(sc, out / "fmus") if a.mode == "fmu" else None
    sweep = ex.lag_sweep(sc, taus, seeds, a.slew, a.mode, paths, workers=a.workers,
                         laws=tuple(a.laws.split(",")), runner=_runner(a, out, "lag_sweep"))
    slew = a.slew if a.slew is not None else sc["actuators.v_max"]
    rows = sweep_rows(sweep, slew)
    ex.write_table(rows, out / "lag_sweep.csv")
    print(format_sweep(rows, f"{sc.name} [{sc['units']} units], {len(seeds)} layouts, "
                             f"slew {slew if slew else 'none'}"))
    plot_lag_sweep(sweep, taus, out / "lag_sweep.png",
                   f"{sc.name} ({sc['units']}): convergence against actuator lag")
    print(f"wrote {out / 'lag_sweep.csv'}, {out / 'lag_sweep.png'}")
    return 0


def _runner(a, out: Path, experiment: str):
    """The store runner of compare/sweep: --store (default OUT/store), --cluster, --retries."""
    from .distributed import Runner

    return Runner(a.store or out / "store", cluster=a.cluster, workers=a.workers, retries=a.retries,
                  experiment=experiment)


def cmd_report(a) -> int:
    from .report import report

    report(a.store, a.out)
    return 0


def _sweep_args(q) -> None:
    """Options of the stored, resumable experiments (compare, sweep)."""
    q.add_argument("--cluster", nargs="?", const="local", metavar="local|tcp://HOST:PORT",
                   help="run on Dask: 'local' (the default of a bare --cluster) starts a LocalCluster "
                        "over this machine's cores, tcp://HOST:PORT uses an existing scheduler; "
                        "without it a process pool")
    q.add_argument("--store", help="results store directory (default OUT/store); runs already "
                                   "in it are not run again")
    q.add_argument("--retries", type=int, help="times a run whose worker process dies is tried "
                                               "again (default 2; on an existing scheduler, its own)")


def cmd_ssp(a) -> int:
    from .ssp import export_ssp

    sc = _scenario(a)
    seed = sc["run.seed"] if a.seed is None else a.seed
    path = export_ssp(sc, a.out, seed)
    print(f"wrote {path}: {sc.name} [{sc['units']} units], layout seed {seed}, law {sc['controller.law']}")
    return 0


def cmd_main(a) -> int:
    """Scenario A co-simulated (FMUs) for the three controllers, plots; then the table over
    many layouts in the paper's units and in SI."""
    from .plots import plot_distributions, plot_run

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tables = {}
    report = {}
    for name in ("paper_grid", "paper_grid_si"):
        sc = load(name)
        paths = system.build_fmus(sc, out / name / "fmus")
        for law in ex.LAW_ORDER:
            s2 = sc.with_overrides({"controller.law": law})
            d = out / name / law
            r = system.run(s2, seed=0, mode="fmu", fmu_paths=paths, out_dir=d, progress=True)
            (d / "summary.json").write_text(json.dumps(r.summary(), indent=2))
            plot_run(r, s2.grid(), s2["controller.reference"], d, s2["run.snapshots"], s2["length_unit"])
            print(f"{name} [{sc['units']}] {law:<12} layout 0: " + _verdict(r)
                  + f" (co-simulation wall {r.wall_time:.1f} s, {r.summary()['real_time_factor']:.0f}x real time)")
        seeds = list(range(a.seeds))
        stats = ex.compare(sc, seeds, "fmu", paths, workers=a.workers)
        rows, text = _table(sc, stats, f"\n{name} [{sc['units']} units]: {len(seeds)} random layouts, FMU co-simulation")
        print(text)
        ex.write_table(rows, out / f"{name}_table.csv")
        tables[f"{name} ({sc['units']})"] = stats
        report[name] = rows
    plot_distributions(tables, out / "convergence.png", "Scenario A: convergence time over random layouts")
    paper = {r["law"]: r["mean_settled_s"] for r in report["paper_grid"]}
    target = {"wave": 70.0, "distributed": 130.0, "funnel": 200.0}
    print("\npaper units vs the paper's table: " + ", ".join(
        f"{k} {paper[k]:.0f} s (paper {v:.0f} s, {100 * (paper[k] / v - 1):+.0f} %)" for k, v in target.items()))
    si = {r["law"]: r["mean_settled_s"] for r in report["paper_grid_si"]}
    order_si = " < ".join(sorted(si, key=si.get))
    print(f"SI units: fastest to slowest {order_si}. In SI, gravity is 100x stronger relative to the\n"
          "cell size than in the paper's run (lengths in cm with g = 9.81 in that unit), so objects\n"
          "move ~10x faster and the friction b = 0.1 1/s damps them relatively less. A likely reading\n"
          "(not separately verified): the steep dynamic slopes of wave/distributed throw objects across\n"
          "the level reference cell and they come back, while the funnel's gentle fixed slopes do not\n"
          "(DESIGN.md §7 reports the same reversal).")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out}/ (per-run results.csv, summary.json, plots; tables; convergence.png)")
    return 0


def _scenario_parser(sub, name: str, help: str):
    """A sub-command on one scenario run: SCENARIO, --controller, --seed, --set."""
    q = sub.add_parser(name, help=help)
    q.add_argument("scenario")
    q.add_argument("--controller", choices=sorted(LAWS))
    q.add_argument("--seed", type=int)
    q.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario field")
    return q


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="morphsurf", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build the plant, actuator and controller FMUs")
    b.add_argument("scenario", nargs="?")
    b.add_argument("--cols", type=int)
    b.add_argument("--rows", type=int)
    b.add_argument("--objects", type=int)
    b.add_argument("--mask", help="mask file: rows north to south, 1/# present, 0/. absent")
    b.add_argument("--ref", help="reference cell I,J (default start value)")
    b.add_argument("--stroke", type=float)
    b.add_argument("--tau", type=float)
    b.add_argument("--W", type=float)
    b.add_argument("--L", type=float)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--set", action="append", metavar="KEY=VALUE")
    b.add_argument("--out", required=True)
    r = _scenario_parser(sub, "run", "run one scenario, or an SSP archive (.ssp) as its SSD says")
    r.add_argument("--inprocess", action="store_true", help="run the cores without FMUs")
    r.add_argument("--out", required=True)
    c = sub.add_parser("compare", help="compare the controllers over random layouts")
    c.add_argument("scenario")
    c.add_argument("--seeds", type=int, default=20)
    c.add_argument("--first-seed", type=int, default=0)
    c.add_argument("--mode", choices=["fmu", "inprocess"], default="fmu")
    c.add_argument("--workers", type=int)
    c.add_argument("--laws", default="wave,distributed,funnel",
                   help="comma-separated laws (all: wave,distributed,funnel,blend,track)")
    c.add_argument("--set", action="append", metavar="KEY=VALUE")
    c.add_argument("--out", required=True)
    _sweep_args(c)
    s = sub.add_parser("sweep", help="convergence against actuator lag for each controller")
    s.add_argument("scenario")
    s.add_argument("--taus", default="0,0.1,0.3,1,3")
    s.add_argument("--laws", default="wave,distributed,funnel,blend,track")
    s.add_argument("--seeds", type=int, default=10)
    s.add_argument("--slew", type=float)
    s.add_argument("--workers", type=int)
    s.add_argument("--mode", choices=["fmu", "inprocess"], default="fmu")
    s.add_argument("--set", action="append", metavar="KEY=VALUE")
    s.add_argument("--out", required=True)
    _sweep_args(s)
    rp = sub.add_parser("report", help="print the compare/sweep tables and draw their plots from a results store")
    rp.add_argument("store")
    rp.add_argument("--out", help="directory for the plots and CSV tables (default STORE/report)")
    x = _scenario_parser(sub, "ssp", "export a scenario as an SSP 1.0 archive for other engines")
    x.add_argument("--out", required=True, help="the .ssp file to write")
    m = sub.add_parser("main", help="the main job: scenario A, three controllers, tables and plots")
    m.add_argument("--seeds", type=int, default=20)
    m.add_argument("--workers", type=int)
    m.add_argument("--out", default="results/main")
    vision_cli.add_calibrate_parser(sub)
    from .stability_map import add_parser as add_stability
    add_stability(sub)
    from . import cli_hil
    cli_hil.add_parser(sub)
    a = p.parse_args(argv)
    try:
        if hasattr(a, "func"):
            return a.func(a)
        return {"build": cmd_build, "run": cmd_run, "compare": cmd_compare, "sweep": cmd_sweep,
                "ssp": cmd_ssp, "main": cmd_main, "calibrate": vision_cli.cmd_calibrate,
                "report": cmd_report, "hil": cli_hil.cmd_hil}[a.cmd](a)
    except (MorphsurfError, BuildError, GeometryError) as e:
        print(f"morphsurf: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

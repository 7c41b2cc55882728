"""The main job (``morphsurf main``, ``scripts/main.sh``): scenario A co-simulated through the
FMUs for the paper's three laws and the designed law 'track' (one showcase layout, paper units
and SI, with plots), then the table over many random layouts run in-process, and a reading
computed from what was measured.
"""
from __future__ import annotations

import io
import time

from orchestrator.cli.support import fmus_summary
from orchestrator.scenarios.outputs import OutputDir

__all__ = ["add_parser", "cmd_main", "TABLE_STOP", "PAPER", "SLOWEST_S", "MEASURED_S", "measured"]

#: stop times of the table runs, s: a layout that needs longer shows up as "not settled" in the
#: table, never as a shorter time (docs/metrics.md); the job prints how long before them its
#: slowest settled layout settled
TABLE_STOP = {"paper_grid": 330.0, "paper_grid_si": 160.0}
#: the slowest settled layout of the tables as measured (20 layouts, issue 18's run at commit
#: 56b624b, the same at 19838c2 on 25 Dec): paper units funnel 214.5 s, SI wave 121.5 s
#: (README quotes them and the margins slowest_line prints from them)
SLOWEST_S = {"paper_grid": 214.5, "paper_grid_si": 121.5}


def slowest_line(name: str, time_s: float, law: str) -> str:
    """The job's line on its slowest settled layout: the time to 0.1 s and the margin to the
    table's stop time computed from that printed time (so the two figures add up)."""
    shown = round(time_s, 1)
    return (f"slowest settled layout: {law} at {shown:.1f} s, "
            f"{TABLE_STOP[name] - shown:.1f} s before the stop time")
#: the main job's wall time as measured, s, set-up done, 2 cores (./scripts/main.sh, 25 Dec,
#: after issue 27's planning law: 94 at load 1.7-1.8, the law's co-simulated runs in the paper's
#: units take 4.5 s of it); it was 38-69 s at commit b9fb985 (21 Dec) and 179-266 s before
#: issue 21 (commit 56b624b); --help and README quote it
MEASURED_S = (94, 94)


def measured() -> str:
    """The main job's measured time as help and README state it."""
    lo, hi = MEASURED_S
    return f"{lo} s on 2 cores (measured)" if lo == hi else f"{lo}-{hi} s on 2 cores (measured)"
#: the paper's convergence times of scenario A, s
PAPER = {"wave": 70.0, "distributed": 130.0, "funnel": 200.0}


def _laws() -> tuple:
    """The laws the main job runs: the paper's three, then the designed law (docs/control.md)."""
    from orchestrator.sweeps.experiments import LAW_ORDER

    return LAW_ORDER + ("track",)


def __getattr__(name: str):
    """``LAWS`` (:func:`_laws`), read on first use: the sweeps import numpy, the parser must not."""
    if name == "LAWS":
        return _laws()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def add_parser(sub, workers) -> None:
    m = sub.add_parser(
        "main", help="the main job: scenario A, the paper's three controllers and track, tables and "
                     f"plots ({measured()})",
        description="Scenario A (5 x 6 cells, 20 objects, reference C(3,1)) in the paper's units "
                    "and in SI: layout 0 co-simulated through the three FMUs for the wave, "
                    "distributed and funnel laws and the designed law track (results.csv, "
                    "summary.json, plots each), then "
                    "--seeds layouts per law run in-process (the same models bit for bit) for the "
                    f"tables; every run stops at {TABLE_STOP['paper_grid']:g} s (paper units) or "
                    f"{TABLE_STOP['paper_grid_si']:g} s (SI). Prints both tables, the deviation from "
                    "the paper's 70 / 130 / 200 s, a reading of the difference, and track against the "
                    f"fastest of the paper's laws. Takes {measured()}; it prints its expected duration "
                    "from probe runs when it starts.")
    m.add_argument("--seeds", type=_int1, default=20, help="layouts per law for the tables (default 20)")
    workers(m)
    m.add_argument("--out", default="results/main", help="output folder (default results/main)")


def _int1(text):
    from orchestrator.cli.support import int_at_least
    return int_at_least(1)(text)


def _reentries(r, ref) -> int:
    """How often an object left the reference cell again after being in it (all objects)."""
    import numpy as np

    from fmus.common.geometry import Grid
    from orchestrator.scenarios.metrics import inside_cell

    g = r.scenario["surface"]
    grid = Grid(g["cols"], g["rows"], g["W"], g["L"])
    inside = inside_cell(grid, r.x, r.y, ref) | r.delivered
    return int(np.sum(inside[:-1] & ~inside[1:]))


def _peak_speed_cells(r) -> float:
    """Highest object speed over the run, in cell widths per second."""
    import numpy as np

    v = np.hypot(r.vx, r.vy)
    return float(v.max()) / r.scenario["surface"]["W"]


def cmd_main(a) -> int:
    from orchestrator.scenarios import system
    from orchestrator.scenarios.metrics import verdict_of
    from orchestrator.scenarios.plots import plot_distributions, plot_run
    from orchestrator.scenarios.schema import load
    from orchestrator.sweeps import experiments as ex

    LAWS = _laws()
    t0 = time.perf_counter()
    seeds = list(range(a.seeds))
    print(f"main job: scenario A, layout 0 co-simulated through the FMUs for {', '.join(LAWS)} "
          f"in the paper's units and in SI; then {len(seeds)} layouts per law in-process for the "
          f"tables; runs stop at {TABLE_STOP['paper_grid']:g} s (paper units) and "
          f"{TABLE_STOP['paper_grid_si']:g} s (SI)")
    tables, report, show = {}, {}, {}
    with OutputDir(a.out) as od:
        out = od.path
        built = {}
        for name in ("paper_grid", "paper_grid_si"):
            for law in LAWS:  # each showcase run's own FMUs: its law, layout 0 and stop time as start values
                od.file(f"{name}/{law}/fmus")
                built[name, law] = system.build_fmus(
                    _showcase(load(name), law), out / name / law / "fmus", 0,
                    command=f"morphsurf run {name} --controller {law} --seed 0 --set run.stop_time={TABLE_STOP[name]!r}",
                    runs="Built by `morphsurf main` for its layout-0 run of this law: the results.csv and "
                         "summary.json in the folder above are that run (the same as the command above).")
        _expect({name: built[name, LAWS[0]] for name in ("paper_grid", "paper_grid_si")}, len(seeds), a.workers)
        for name in ("paper_grid", "paper_grid_si"):
            sc = load(name)
            show[name] = {}
            for law in LAWS:
                s2 = _showcase(sc, law)
                paths = built[name, law]
                d = f"{name}/{law}"
                for f in ("results.csv", "summary.json", "positions.png", "velocities.png", "surface.png"):
                    od.file(f"{d}/{f}")
                r = system.run(s2, seed=0, mode="fmu", fmu_paths=paths, out_dir=out / d)
                od.write_json(f"{d}/summary.json", {**r.summary(), "fmus": fmus_summary(s2, 0)})
                plot_run(r, s2.grid(), s2["controller.reference"], out / d, s2["run.snapshots"],
                         s2["length_unit"])
                show[name][law] = r
                print(f"{name} [{sc['units']}] {law:<12} layout 0 (FMUs): " + verdict_of(r)
                      + f"; {r.simulated_time:g} s simulated in {r.wall_time + r.extra['setup_time_s']:.1f} s")
            st = sc.with_overrides({"run.stop_time": TABLE_STOP[name]})
            stats = ex.compare(st, seeds, "inprocess", laws=LAWS, workers=a.workers)
            rows, text = ex.compare_table(stats, f"\n{name} [{sc['units']} units]: {len(seeds)} random layouts, "
                                           f"in-process, stop time {TABLE_STOP[name]:g} s")
            print(text)
            slow = max(((t, s.law) for s in stats for t in s.converged), default=None)
            if slow is not None:
                print(slowest_line(name, *slow))
            ex.write_table(rows, od.file(f"{name}_table.csv"))
            tables[f"{name} ({sc['units']})"] = stats
            report[name] = rows
        plot_distributions(tables, od.file("convergence.png"),
                           "Scenario A: convergence time over random layouts (settled runs)")
        lines = _reading(report, show)
        print("\n" + "\n".join(lines))
        od.write_json("report.json", {"tables": report, "reading": lines,
                                      "table_stop_time_s": TABLE_STOP, "seeds": seeds})
    print(f"wrote {out}/ (per-run results.csv, summary.json, plots; tables; convergence.png; "
          f"report.json) in {time.perf_counter() - t0:.0f} s")
    return 0


def _showcase(sc, law: str):
    """The scenario of the main job's layout-0 run of ``law`` (through the FMUs)."""
    return sc.with_overrides({"controller.law": law, "run.stop_time": TABLE_STOP[sc.name]})


def _expect(built: dict, seeds: int, workers) -> None:
    """Print the job's expected duration from probes timed here now (the model:
    :class:`orchestrator.sweeps.experiments.Probe`): per scenario, a whole in-process run of
    each law to the table's stop time, and a short run through the FMUs, whose extra cost per
    simulated second over the in-process short run is what the FMUs add; the showcase runs
    (FMUs, one after the other) and the tables (in-process, on the pool) from them. The plots
    and the FMU builds come on top."""
    from orchestrator.scenarios.schema import load
    from orchestrator.sweeps import experiments as ex

    LAWS = _laws()
    parts, total = [], 0.0
    n = ex.cap_workers(workers, len(LAWS) * seeds, io.StringIO())  # the pool says it again
    for name, paths in built.items():
        stop = TABLE_STOP[name]
        sc = load(name).with_overrides({"run.stop_time": stop})
        fmu = ex.probe(sc.with_overrides({"controller.law": LAWS[0]}), "fmu", paths, seed=0, whole=False)
        laws = {law: ex.probe(sc.with_overrides({"controller.law": law}), "inprocess", seed=0) for law in LAWS}
        extra = max(0.0, fmu.per_sim_s - laws[LAWS[0]].per_sim_s) * stop + fmu.setup_s
        show = sum(p.run_s(stop) - p.setup_s + extra for p in laws.values())
        longest = max(laws.values(), key=lambda p: p.whole_s or 0.0)  # the longest share measured
        table = sum(p.run_s(stop) for p in laws.values()) * seeds / n * longest.contention(n)
        total += show + table
        parts.append(f"{name} {ex.duration(show)} + {ex.duration(table)}")
    print(f"expected about {ex.duration(total)} of runs ({'; '.join(parts)}: layout 0 through the "
          f"FMUs + the tables on {n} processes), from probes timed here at load "
          f"{fmu.load:.1f}; FMU builds and plots on top")


def _order(rows) -> list[str]:
    """The paper's laws, fastest first (the ones with a settled layout)."""
    m = {r["law"]: r["mean_settled_s"] for r in rows if r["settled"] and r["law"] in PAPER}
    return sorted(m, key=m.get)


def _reading(report, show) -> list[str]:
    """Sentences computed from the tables and the showcase runs (no fixed conclusion)."""
    from orchestrator.sweeps.experiments import LAW_ORDER

    out = []
    paper = {r["law"]: r for r in report["paper_grid"]}
    parts = []
    for law, ref in PAPER.items():
        r = paper[law]
        if r["settled"]:
            parts.append(f"{law} {r['mean_settled_s']:.0f} s (paper {ref:.0f} s, "
                         f"{100 * (r['mean_settled_s'] / ref - 1):+.0f} %, {r['settled']}/{r['runs']} settled)")
        else:
            parts.append(f"{law}: no layout settled (paper {ref:.0f} s)")
    out.append("paper units against the paper's table: " + ", ".join(parts))
    o_paper, o_si = _order(report["paper_grid"]), _order(report["paper_grid_si"])
    o_ref = sorted(PAPER, key=PAPER.get)
    out.append(f"fastest to slowest: paper units {' < '.join(o_paper)} (the paper: {' < '.join(o_ref)}); "
               f"SI {' < '.join(o_si)}")
    if o_si == o_paper:
        out.append("SI keeps the ordering of the paper's units.")
        return out + _track_line(report)
    rev = "reverses" if o_si == o_paper[::-1] else "changes"
    out.append(f"SI {rev} the ordering. Measured on layout 0 (FMU runs):")
    for law in LAW_ORDER:
        a_, b_ = show["paper_grid"][law], show["paper_grid_si"][law]
        ref = a_.scenario["controller"]["reference"]
        out.append(f"  {law:<12} peak speed {_peak_speed_cells(a_):.2f} cells/s (paper units) vs "
                   f"{_peak_speed_cells(b_):.2f} cells/s (SI); objects leaving the reference cell "
                   f"again {_reentries(a_, ref)} vs {_reentries(b_, ref)} times")
    slow_si = o_si[-1]
    fast_si = o_si[0]
    re_slow = _reentries(show["paper_grid_si"][slow_si], ref)
    re_fast = _reentries(show["paper_grid_si"][fast_si], ref)
    if re_slow > re_fast:
        out.append(f"In SI the slowest law ({slow_si}) throws objects back out of the reference cell "
                   f"more often than the fastest ({fast_si}): {re_slow} against {re_fast} on layout 0, "
                   "consistent with overshoot of the level reference cell costing the dynamic laws "
                   "their lead (one layout; docs/findings.md).")
    else:
        out.append(f"Re-exits from the reference cell do not explain it on layout 0 ({slow_si} "
                   f"{re_slow}, {fast_si} {re_fast}); the cause is not settled by these runs.")
    return out + _track_line(report)


def _track_line(report) -> list[str]:
    """Law track against the fastest of the paper's laws, in each unit system."""
    parts = []
    for name, units in (("paper_grid_si", "SI"), ("paper_grid", "paper units")):
        rows = {r["law"]: r for r in report[name]}
        t, order = rows.get("track"), _order(report[name])
        if t is None or not order:
            continue
        best = rows[order[0]]
        if not t["settled"]:
            parts.append(f"{units}: no layout settled (the fastest paper law, {order[0]}, "
                         f"{best['mean_settled_s']:.1f} s)")
            continue
        ratio = best["mean_settled_s"] / t["mean_settled_s"]
        than = (f"{ratio:.2f} times as fast as" if ratio >= 1 else f"{1 / ratio:.2f} times as long as")
        parts.append(f"{units} {t['mean_settled_s']:.1f} s, {t['settled']}/{t['runs']} settled "
                     f"({than} {order[0]}, {best['mean_settled_s']:.1f} s)")
    if not parts:
        return []
    return ["Beyond the paper, the designed law track (docs/control.md): " + "; ".join(parts) + "."]

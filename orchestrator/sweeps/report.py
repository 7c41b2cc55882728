"""``morphsurf report STORE``: the tables and plots of ``compare`` and ``sweep``, rebuilt from the
results store alone: one table per recorded experiment, from the stored runs it asked for.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from orchestrator.sweeps import experiments as ex
from orchestrator.sweeps.store import Store, StoreError

__all__ = ["sweep_rows", "format_sweep", "report"]

# what each experiment varies inside one table; every other scenario field defines the table
_VARIED = {"compare": ("controller.law",), "lag_sweep": ("controller.law", "actuators.tau")}


def sweep_rows(sweep: dict, slew: float) -> list[dict]:
    """Rows of the lag-sweep table from ``{(law, tau): Stats}``."""
    rows = []
    for (law, tau), st in sweep.items():
        n = len(st.times)
        rows.append({"law": law, "tau_s": tau, "slew": slew, "runs": n, "settled": st.settled,
                     "mean_settled_s": st.mean(), "share_not_settled": st.never / n if n else math.nan,
                     "max_nonplanarity": st.nonplanarity})
    return rows


def format_sweep(rows: list[dict], title: str, length_unit: str = "m") -> str:
    """The lag-sweep table as ``morphsurf sweep`` prints it; ``length_unit`` is the scenario's
    (the non-planarity is a length: a cell's |Z1 - Z2 + Z3 - Z4|, the twist a rigid panel would
    have to take, docs/model.md)."""
    head = f"max nonplanarity {length_unit}"
    lines = [title, "mean s: convergence time over the settled runs only (docs/metrics.md)"
             + ("; '-': none settled" if any(not r["settled"] for r in rows) else ""),
             f"{'law':<12}{'tau s':>7}{'runs':>6}{'settled':>8}{'mean s':>9}{head:>21}"]
    for r in rows:
        lines.append(f"{r['law']:<12}{r['tau_s']:>7g}{r['runs']:>6}{r['settled']:>8}"
                     f"{ex.num(r['mean_settled_s'], 9)}{ex.num(r['max_nonplanarity'], 21, '.3g')}")
    return "\n".join(lines)


def _stats(rows, law):
    ok = sorted((r for r in rows if r["controller.law"] == law and r["status"] == "ok"),
                key=lambda r: r["seed"])
    return ex.Stats(law, [r["convergence_time_s"] for r in ok],
                    max((r["max_nonplanarity"] for r in ok), default=math.nan),
                    [r["entry_time_s"] for r in ok])


def report(store, out=None, stream=None) -> list[Path]:
    """Print every compare and sweep table held by ``store`` and draw their plots into ``out``
    (default ``STORE/report``); returns the files written."""
    import sys

    from orchestrator.scenarios.plots import plot_distributions, plot_lag_sweep

    stream = stream or sys.stdout
    store = store if isinstance(store, Store) else Store(store, create=False)
    try:  # damaged parts are moved aside when no sweep holds the store, else only skipped
        store.lock()
    except StoreError:
        pass
    try:
        store.check()
    finally:
        store.unlock()
    skipped = store.quarantine_log() + [{"file": str(f.relative_to(store.path)), "reason": why}
                                        for f, why in store.unreadable.items()]
    runs = store.rows()
    exps = [e for e in store.experiments() if e["kind"] in _VARIED]
    if not runs or not exps:
        gone = f" ({len(skipped)} damaged part(s) skipped, e.g. {skipped[0]['file']}: {skipped[0]['reason']})" \
            if skipped else ""
        raise StoreError(f"store {store.path}: no compare or sweep runs stored{gone}")
    out = Path(out) if out is not None else store.path / "report"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for e in exps:
        grp = [runs[k] for k in dict.fromkeys(e["keys"]) if k in runs]
        if not grp:
            continue
        exp = e["kind"]
        missing = len(set(e["keys"])) - len(grp)
        first = grp[0]
        name, units, mode = first["name"], first["units"], first["mode"]
        seeds = sorted({r["seed"] for r in grp})
        stem = f"{exp}_{name}_{e['id']}" if len(exps) > 1 else exp
        # in the order the command ran them (the experiment keeps its runs' order)
        laws = list(dict.fromkeys(r["controller.law"] for r in grp))
        if exp == "compare":
            stats = [_stats(grp, law) for law in laws]
            table, text = ex.compare_table(stats, f"{name} [{units} units], {len(seeds)} layouts, mode {mode}")
            plot = plot_distributions({f"{name} ({units})": stats}, out / f"{stem}.png", "convergence time")
        else:
            taus = list(dict.fromkeys(r["actuators.tau"] for r in grp))
            sweep = {}
            for law in laws:
                for tau in taus:
                    st = _stats([r for r in grp if r["actuators.tau"] == tau], law)
                    sweep[(law, tau)] = st
            slew = first["actuators.v_max"]
            table = sweep_rows(sweep, slew)
            unit = json.loads(first["scenario_json"]).get("length_unit", "m")
            text = format_sweep(table, f"{name} [{units} units], {len(seeds)} layouts, slew "
                                       f"{slew if slew else 'none'}", unit)
            plot = plot_lag_sweep(sweep, taus, out / f"{stem}.png",
                                  f"{name} ({units}): convergence against actuator lag")
        ex.write_table(table, out / f"{stem}.csv")
        failed = [r for r in grp if r["status"] != "ok"]
        stream.write(text + "\n")
        stream.write(f"  {len(grp)} runs stored (code {first['code_version']}), {len(failed)} failed"
                     + (f", {missing} not run yet (interrupted?)" if missing else "") + "\n")
        for r in failed:
            stream.write(f"  failed: law {r['controller.law']} seed {r['seed']}: {r['error']}\n")
        written += [out / f"{stem}.csv", plot]
    for q in skipped:
        where = f"moved to {q['moved_to']}" if q.get("moved_to") else "left in place: the store is in use"
        stream.write(f"skipped {q['file']}: {q['reason']} ({where}; a compare or sweep into this "
                     f"store runs the runs it held again)\n")
    stream.write(f"wrote {', '.join(str(p) for p in written)}\n")
    return written

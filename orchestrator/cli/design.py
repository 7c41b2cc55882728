"""``morphsurf stability`` (the designed law's stability map, model against simulation) and
``morphsurf bound`` (the closed-form lower bound on the convergence time under the stroke
limit); docs/control.md."""
from __future__ import annotations

from orchestrator.cli.support import OUT_HELP, SET_HELP, flat_sets, float_list, int_at_least
from orchestrator.cosim.errors import ConfigError
from orchestrator.scenarios.outputs import OutputDir

__all__ = ["add_parsers"]


def add_parsers(sub) -> None:
    """Register ``morphsurf stability`` and ``morphsurf bound`` (called from the CLI)."""
    add_stability(sub)
    b = sub.add_parser("bound", help="closed-form lower bound on the convergence time (stroke limit)",
                       description="Per layout, the time-optimal bang-bang motion of the worst object "
                                   "at the largest slope the stroke allows each axis, with the laws' "
                                   "fixed stroke shares and with the whole stroke for either axis "
                                   "(a bound for every law); docs/control.md, 'A lower bound'.")
    b.add_argument("scenario", metavar="SCENARIO", help="a scenario name or a .toml file")
    b.add_argument("--seeds", type=int_at_least(1, 100_000), default=20,
                   help="layouts (seeds 0..N-1; default 20)")
    b.set_defaults(func=cmd_bound)


def cmd_bound(a) -> int:
    import numpy as np

    from orchestrator.design.control_design import stroke_bound
    from orchestrator.scenarios.schema import load

    sc = load(a.scenario)
    for how in ("fixed", "whole"):
        t = np.array(stroke_bound(sc, range(a.seeds), how))
        print(f"{sc.name} {how:>5} stroke share: lower bound per layout mean {t.mean():.1f} s, "
              f"min {t.min():.1f}, max {t.max():.1f} ({a.seeds} layouts)")
    return 0


def add_stability(sub) -> None:
    """Register ``morphsurf stability``."""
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
    from orchestrator.scenarios.schema import load
    from orchestrator.sweeps.stability_map import plot_map, stability_map, write_map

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

"""Plots in the paper's style: positions against time with the reference cell shaded,
velocities, surface snapshots, and convergence-time distributions (matplotlib, Agg)."""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_run", "plot_distributions", "plot_lag_sweep"]


def _save(fig, path: Path) -> Path:
    """Write the figure whole or not at all (a temporary file renamed; orchestrator/outputs.py)."""
    from .outputs import atomic_write

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write(Path(path), buf.getvalue())


def plot_run(result, grid, ref, out_dir: Path, snapshots=(), unit="m") -> list[Path]:
    """positions.png, velocities.png, surface.png for one run; returns the paths."""
    out_dir = Path(out_dir)
    paths = []
    t = result.time
    I, J = ref
    m = result.metrics
    head = f"{result.scenario['name']} — law {result.scenario['controller']['law']}"
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for a, data, lo, hi, lab in ((ax[0], result.x, (I - 1) * grid.W, I * grid.W, "x"),
                                 (ax[1], result.y, (J - 1) * grid.L, J * grid.L, "y")):
        a.axhspan(lo, hi, color="tab:green", alpha=0.15, label=f"reference cell C({I},{J})")
        lines = a.plot(t, data, lw=0.8)
        lines[0].set_label(f"objects ({data.shape[1]}, one line each)")
        if m.convergence_time_s is not None:
            a.axvline(m.convergence_time_s, color="k", ls="--", lw=0.8,
                      label=f"converged at {m.convergence_time_s:.1f} s")
        a.set_ylabel(f"{lab} [{unit}]")
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{head}: object positions, " + (
        f"converged at {m.convergence_time_s:.1f} s" if m.converged else f"not converged ({m.verdict})"),
        fontsize=10)
    ax[1].set_xlabel("time [s]")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "positions.png"))

    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, v, lab in ((ax[0], result.vx, "vx"), (ax[1], result.vy, "vy")):
        lines = a.plot(t, v, lw=0.7)
        lines[0].set_label(f"objects ({v.shape[1]}, one line each)")
        a.set_ylabel(f"{lab} [{unit}/s]")
        a.grid(alpha=0.3)
    ax[0].axhline(m.speed_bound, color="k", ls=":", lw=0.8,
                  label=f"at-rest bound ±{m.speed_bound:.3g} {unit}/s")
    ax[0].axhline(-m.speed_bound, color="k", ls=":", lw=0.8)
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{head}: object velocities", fontsize=10)
    ax[1].set_xlabel("time [s]")
    fig.tight_layout()
    paths.append(_save(fig, out_dir / "velocities.png"))

    snaps = [s for s in snapshots if s <= t[-1]] if len(t) else []
    skipped = [s for s in snapshots if s not in snaps]
    if len(result.z_time) and snaps:
        stroke = result.scenario["surface"]["stroke"]
        fig, axs = plt.subplots(1, len(snaps), figsize=(3.6 * len(snaps) + 1.0, 3.6), squeeze=False)
        ia, ja = grid.node_index
        xs = np.arange(grid.n + 1) * grid.W
        ys = np.arange(grid.m + 1) * grid.L
        for a, s in zip(axs[0], snaps):
            k = int(np.searchsorted(result.z_time, s, side="right")) - 1
            Z = np.full((grid.n + 1, grid.m + 1), np.nan)
            Z[ia, ja] = result.z[max(k, 0)]
            # one colour scale, the actuators' whole stroke: a flat surface shows as one colour
            im = a.pcolormesh(xs, ys, Z.T, shading="gouraud", cmap="viridis", vmin=0.0, vmax=stroke)
            kk = int(np.searchsorted(t, s, side="right")) - 1
            on = ~result.delivered[kk]
            a.plot(result.x[kk, on], result.y[kk, on], "o", color="tab:red", ms=4, label="objects")
            a.add_patch(plt.Rectangle(((I - 1) * grid.W, (J - 1) * grid.L), grid.W, grid.L,
                                      fill=False, ec="w", lw=1.5, label="reference cell"))
            a.set_aspect("equal")
            a.set_title(f"t = {s:g} s", fontsize=10)
            a.set_xlabel(f"x [{unit}]")
        axs[0][0].set_ylabel(f"y [{unit}]")
        axs[0][0].legend(loc="lower left", fontsize=7, facecolor="0.85")
        fig.colorbar(im, ax=list(axs[0]), shrink=0.85, label=f"actuator extension z [{unit}]")
        note = f" (snapshots after the stop time not drawn: {', '.join(f'{s:g}' for s in skipped)} s)" \
            if skipped else ""
        fig.suptitle(f"{head}: surface heights{note}", fontsize=10)
        paths.append(_save(fig, out_dir / "surface.png"))
    return paths


def plot_distributions(tables: dict[str, list], path: Path, title: str) -> Path:
    """Box plots of convergence times per law, one panel per unit system / scenario."""
    fig, axs = plt.subplots(1, len(tables), figsize=(5 * len(tables), 4), squeeze=False)
    for a, (name, stats) in zip(axs[0], tables.items()):
        data = [s.converged or [np.nan] for s in stats]
        a.boxplot(data, tick_labels=[f"{s.law}\n({s.settled}/{len(s.times)} settled)" for s in stats])
        for i, d in enumerate(data):
            a.plot(np.full(len(d), i + 1) + np.random.default_rng(0).uniform(-0.08, 0.08, len(d)), d,
                   ".", alpha=0.5)
        a.set_title(name)
        a.set_ylabel("convergence time of the settled runs [s]")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_lag_sweep(sweep: dict, taus, path: Path, title: str) -> Path:
    """Mean convergence time of settled layouts and share of unsettled ones against actuator tau."""
    order = ("wave", "distributed", "funnel", "blend")
    laws = sorted({k[0] for k in sweep}, key=lambda s: order.index(s) if s in order else 9)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(taus))
    for law in laws:
        st = [sweep[(law, t)] for t in taus]
        ax[0].plot(x, [s.mean() for s in st], "o-", label=law)
        ax[1].plot(x, [s.never / max(1, len(s.times)) for s in st], "o-", label=law)
    for a in ax:
        a.set_xticks(x, [f"{t:g}" for t in taus])
        a.set_xlabel("actuator time constant tau [s]")
        a.grid(alpha=0.3)
        a.legend()
    ax[0].set_ylabel("mean convergence time of settled layouts [s]")
    ax[1].set_ylabel("share of layouts not settled (docs/metrics.md)")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)

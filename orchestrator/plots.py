"""Plots in the paper's style: positions against time with the reference cell shaded,
velocities, surface snapshots, and convergence-time distributions (matplotlib, Agg)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_run", "plot_distributions", "plot_lag_sweep"]


def plot_run(result, grid, ref, out_dir: Path, snapshots=(), unit="m") -> list[Path]:
    """positions.png, velocities.png, surface.png for one run; returns the paths."""
    out_dir = Path(out_dir)
    paths = []
    t = result.time
    I, J = ref
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for a, data, lo, hi, lab in ((ax[0], result.x, (I - 1) * grid.W, I * grid.W, "x"),
                                 (ax[1], result.y, (J - 1) * grid.L, J * grid.L, "y")):
        a.axhspan(lo, hi, color="tab:green", alpha=0.15, label="reference cell")
        a.plot(t, data, lw=0.8)
        a.set_ylabel(f"{lab} [{unit}]")
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right")
    ct = result.metrics.convergence_time_s
    title = f"{result.scenario['name']} — {result.scenario['controller']['law']}, " + \
            (f"converged at {ct:.1f} s" if ct is not None else "did not converge")
    ax[0].set_title(title)
    if ct is not None:
        for a in ax:
            a.axvline(ct, color="k", ls="--", lw=0.8)
    ax[1].set_xlabel("time [s]")
    fig.tight_layout()
    paths.append(out_dir / "positions.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    ax[0].plot(t, result.vx, lw=0.7)
    ax[1].plot(t, result.vy, lw=0.7)
    ax[0].set_ylabel(f"vx [{unit}/s]")
    ax[1].set_ylabel(f"vy [{unit}/s]")
    ax[1].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out_dir / "velocities.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if len(result.z_time) and snapshots:
        snaps = [s for s in snapshots if s <= t[-1]]
        fig, axs = plt.subplots(1, len(snaps), figsize=(3.6 * len(snaps), 3.4), squeeze=False)
        ia, ja = grid.node_index
        for a, s in zip(axs[0], snaps):
            k = int(np.searchsorted(result.z_time, s, side="right")) - 1
            Z = np.full((grid.n + 1, grid.m + 1), np.nan)
            Z[ia, ja] = result.z[max(k, 0)]
            xs = np.arange(grid.n + 1) * grid.W
            ys = np.arange(grid.m + 1) * grid.L
            im = a.pcolormesh(xs, ys, Z.T, shading="gouraud", cmap="viridis")
            kk = int(np.searchsorted(t, s, side="right")) - 1
            on = ~result.delivered[kk]
            a.plot(result.x[kk, on], result.y[kk, on], "o", color="tab:red", ms=4)
            a.add_patch(plt.Rectangle(((I - 1) * grid.W, (J - 1) * grid.L), grid.W, grid.L,
                                      fill=False, ec="w", lw=1.5))
            a.set_aspect("equal")
            a.set_title(f"t = {s:g} s")
            fig.colorbar(im, ax=a, shrink=0.8, label=f"z [{unit}]")
        fig.tight_layout()
        paths.append(out_dir / "surface.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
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
        a.set_ylabel("convergence time [s]")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_lag_sweep(sweep: dict, taus, path: Path, title: str) -> Path:
    """Mean convergence time of settled layouts and share of unsettled ones against actuator tau."""
    order = ("wave", "distributed", "funnel", "blend")
    laws = sorted({k[0] for k in sweep}, key=lambda s: order.index(s) if s in order else 9)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(taus))
    for law in laws:
        st = [sweep[(law, t)] for t in taus]
        ax[0].plot(x, [s.mean() for s in st], "o-", label=law)
        ax[1].plot(x, [s.never / len(s.times) for s in st], "o-", label=law)
    for a in ax:
        a.set_xticks(x, [f"{t:g}" for t in taus])
        a.set_xlabel("actuator time constant tau [s]")
        a.grid(alpha=0.3)
        a.legend()
    ax[0].set_ylabel("mean convergence time of settled layouts [s]")
    ax[1].set_ylabel("share of layouts not settled (docs/metrics.md)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)

"""The figures, rendered and measured (issue 18): no two tick labels of a figure overlap, every
legend lies outside every panel (so it covers no data), surface panels fill the figure and their
colour scale shows the tilts drawn, and a delivered object's line ends at its delivery with a mark.

The references are geometric facts read back from matplotlib's renderer (window extents in
pixels), not the plotting code's own numbers."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from orchestrator.scenarios import plots, system
from orchestrator.scenarios.schema import load
from orchestrator.sweeps.experiments import Stats


@pytest.fixture
def figures(monkeypatch):
    """Every figure the plot functions save: name -> Figure (drawn, not closed)."""
    got = {}
    save = plots._save

    def keep(fig, path):
        fig.canvas.draw()
        got[path.name] = fig
        import io
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        path.write_bytes(buf.getvalue())
        return path
    monkeypatch.setattr(plots, "_save", keep)
    yield got
    import matplotlib.pyplot as plt
    for f in got.values():
        plt.close(f)
    assert save is not None


def _overlap(a, b, pad: float = 0.5) -> bool:
    return (a.x0 < b.x1 - pad and b.x0 < a.x1 - pad and a.y0 < b.y1 - pad and b.y0 < a.y1 - pad)


def tick_label_overlaps(fig) -> list[tuple[str, str]]:
    """Pairs of visible, non-empty tick labels of the whole figure whose boxes overlap (px)."""
    r = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            tol = 1e-9 * max(1.0, abs(hi - lo))
            for tick in axis.get_major_ticks():  # the ones drawn: inside the view, label on
                for lab in (tick.label1, tick.label2):
                    if (lab.get_visible() and lab.get_text().strip()
                            and lo - tol <= tick.get_loc() <= hi + tol):
                        boxes.append((lab.get_text(), lab.get_window_extent(r)))
    return [(a[0], b[0]) for a, b in itertools.combinations(boxes, 2) if _overlap(a[1], b[1])]


def legends_over_panels(fig) -> list[str]:
    """Legends (of the axes and of the figure) whose box overlaps a panel (colour bars excluded)."""
    r = fig.canvas.get_renderer()
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    out = []
    for lg in legends:
        lb = lg.get_window_extent(r)
        for ax in panels:
            if _overlap(lb, ax.get_window_extent(r)):
                out.append(f"legend {[t.get_text() for t in lg.get_texts()]} over a panel")
    return out


def _check_layout(fig, name):
    assert tick_label_overlaps(fig) == [], name
    assert legends_over_panels(fig) == [], name


@pytest.fixture(scope="module")
def runs():
    """Two short in-process runs: scenario A in SI with law track (small tilts), and the
    prototype T whose object leaves through the exit."""
    a = load("paper_grid_si").with_overrides({"controller.law": "track", "run.stop_time": 40.0,
                                              "run.snapshots": [0.0, 10.0, 30.0]})
    t = load("prototype_t").with_overrides({"run.stop_time": 8.0})
    return {"A": (a, system.run(a, seed=0, mode="inprocess")),
            "T": (t, system.run(t, seed=0, mode="inprocess"))}


@pytest.mark.parametrize("which", ["A", "T"])
def test_run_figures_have_separate_tick_labels_legends_off_the_data_and_full_surface_panels(
        tmp_path, figures, runs, which):
    sc, r = runs[which]
    plots.plot_run(r, sc.grid(), sc["controller.reference"], tmp_path, sc["run.snapshots"], sc["length_unit"])
    assert set(figures) == {"positions.png", "velocities.png", "surface.png"}
    for name, fig in figures.items():
        _check_layout(fig, name)
    fig = figures["surface.png"]
    rend = fig.canvas.get_renderer()
    W, H = fig.bbox.width, fig.bbox.height
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    # the panels (as drawn, after their equal aspect) fill at least 70 % of the width and
    # 55 % of the height of the figure: no third of it left empty
    xs = [ax.get_window_extent(rend) for ax in panels]
    assert sum(b.width for b in xs) >= 0.70 * W - 0.2 * W * (len(panels) == 1), [b.width / W for b in xs]
    assert min(b.height for b in xs) >= 0.55 * H, [b.height / H for b in xs]
    # the colour scale shows the tilts: the panel with the widest spread of heights uses at
    # least 90 % of the colour bar's range (reference: the heights recorded in the result)
    spans = []
    for ax in panels:
        mesh = ax.collections[0]
        z = np.ma.masked_invalid(mesh.get_array())
        spans.append((float(z.max() - z.min()), mesh.norm.vmax - mesh.norm.vmin))
    widest = max(spans)
    assert widest[0] >= 0.9 * widest[1], spans
    snaps = [s for s in sc["run.snapshots"] if s <= r.time[-1]]
    k = [int(np.searchsorted(r.z_time, s, side="right")) - 1 for s in snaps]
    recorded = max(np.ptp(r.z[i]) for i in k)
    assert widest[0] == pytest.approx(recorded, rel=0.02)


def test_a_delivered_object_line_ends_at_its_delivery_with_a_mark(tmp_path, figures, runs):
    sc, r = runs["T"]
    assert r.delivered[-1].all(), "the prototype's object should leave through the exit by 8 s"
    plots.plot_run(r, sc.grid(), sc["controller.reference"], tmp_path, sc["run.snapshots"], sc["length_unit"])
    ax = figures["positions.png"].axes[0]
    k = int(np.argmax(r.delivered[:, 0]))                    # first sample counted delivered
    obj = next(ln for ln in ax.lines if ln.get_label().startswith("objects"))
    x = np.asarray(obj.get_ydata(), float)
    assert np.isfinite(x[:k + 1]).all() and not np.isfinite(x[k + 1:]).any()   # ends there
    mark = next(ln for ln in ax.lines if ln.get_label().startswith("delivered"))
    assert mark.get_xdata()[0] == pytest.approx(r.time[k], abs=1e-12)
    assert mark.get_ydata()[0] == pytest.approx(r.x[k, 0], abs=1e-12)


@pytest.mark.parametrize("which", ["A", "T"])
def test_positions_and_velocities_mark_when_the_run_converged_and_came_to_rest(tmp_path, figures, runs, which):
    """Issue 30: a positions plot marked "converged at" while objects still moved. Both plots
    now draw the run's convergence time and its rest time as vertical lines at the metrics'
    values (reference: summary's convergence_time_s and rest_time_s, exact), labelled so; a run
    that did not converge (A stopped at 40 s, still moving) has neither mark."""
    sc, r = runs[which]
    m = r.metrics
    assert m.converged == (which == "T"), (which, m.verdict)
    want = {f"converged at {m.convergence_time_s:.1f} s": m.convergence_time_s,
            f"at rest from {m.rest_time_s:.1f} s": m.rest_time_s} if m.converged else {}
    plots.plot_run(r, sc.grid(), sc["controller.reference"], tmp_path, sc["run.snapshots"], sc["length_unit"])
    for name in ("positions.png", "velocities.png"):
        for ax in figures[name].axes[:2]:
            marks = {ln.get_label(): ln.get_xdata()[0] for ln in ax.lines
                     if ln.get_label().startswith(("converged at", "at rest from"))}
            assert marks == want, (name, marks)


def _stats(law, mu, n, miss, rng):
    return Stats(law, list(rng.normal(mu, 0.15 * mu, n - miss)) + [None] * miss)


def test_distribution_and_lag_sweep_figures(tmp_path, figures):
    rng = np.random.default_rng(3)
    laws = ("wave", "distributed", "funnel", "track")
    tables = {f"paper_grid ({u})": [_stats(law, 80 + 30 * i, 20, i, rng) for i, law in enumerate(laws)]
              for u in ("paper", "SI")}
    plots.plot_distributions(tables, tmp_path / "convergence.png", "Scenario A: convergence time")
    taus = [0.0, 0.1, 0.3, 1.0, 3.0]
    sweep = {(law, tau): _stats(law, 60 + 10 * i, 10, 2 * j if law != "funnel" else 0, rng)
             for i, law in enumerate(laws + ("blend",)) for j, tau in enumerate(taus)}
    plots.plot_lag_sweep(sweep, taus, tmp_path / "lag_sweep.png", "lag sweep")
    for name, fig in figures.items():
        _check_layout(fig, name)
    # every law's tick says how many of its layouts settled
    ticks = [t.get_text() for t in figures["convergence.png"].axes[0].get_xticklabels()]
    assert ticks == [f"{law}\n{20 - i}/20" for i, law in enumerate(laws)]


def test_the_lag_sweep_shows_every_law_when_their_values_are_equal(tmp_path, figures):
    """Five laws with the same means and none unsettled (issue 30: lag_sweep.png hid laws behind
    each other): in the left panel every law's points sit at their own place (reference: five
    distinct positions at each tau, all within half a tick of it), with its own marker; in the
    right panel each law's count is written, "0/8" included."""
    taus = [0.0, 0.3, 3.0]
    laws = ("wave", "distributed", "funnel", "blend", "track")
    sweep = {(law, t): Stats(law, [30.0 + j] * 8) for law in laws for j, t in enumerate(taus)}
    plots.plot_lag_sweep(sweep, taus, tmp_path / "lag_sweep.png", "lag sweep")
    left, right = figures["lag_sweep.png"].axes[:2]
    lines = [ln for ln in left.lines if ln.get_label() in laws]
    assert [ln.get_label() for ln in lines] == list(laws)
    for j in range(len(taus)):
        xs = [float(ln.get_xdata()[j]) for ln in lines]
        assert len(set(xs)) == 5 and all(abs(x - j) < 0.5 for x in xs), xs
    assert len({ln.get_marker() for ln in lines}) == 5
    labels = [t.get_text() for t in right.texts]
    assert labels.count("0/8") == len(laws) * len(taus), labels


def test_the_layout_checks_can_fail(figures, tmp_path):
    """The measures above see what they claim to: a legend on the data and crowded tick labels
    of an old-style figure are both reported."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot(range(100), range(100), label="data")
    ax.legend(loc="center")
    ax.set_xticks(range(0, 100, 5), [f"{v:.4f}" for v in range(0, 100, 5)])
    fig.canvas.draw()
    assert tick_label_overlaps(fig) and legends_over_panels(fig)
    plt.close(fig)

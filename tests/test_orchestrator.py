"""Orchestrator on the real blocks: scenarios, co-simulation against the in-process run,
metrics, the paper's table (paper units and SI), scenarios B-D, lag, CLI behaviour."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from orchestrator.cli.main import main as cli
from orchestrator.scenarios import system
from orchestrator.scenarios.metrics import settle_time
from orchestrator.scenarios.schema import ScenarioError, initial_positions, load, timing
from orchestrator.sweeps import experiments as ex


# --- scenarios --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper_grid", "paper_grid_si", "single_track", "single_track_si",
                                  "single_cell", "prototype_t"])
def test_scenarios_load(name):
    sc = load(name)
    assert sc.name == name
    assert sc["units"] in ("SI", "paper")


def test_paper_grid_units_and_layout_cover_every_row_and_column():
    paper, si = load("paper_grid"), load("paper_grid_si")
    assert (paper["surface.W"], paper["surface.stroke"], paper["length_unit"]) == (200.0, 100.0, "cm")
    assert (si["surface.W"], si["surface.stroke"], si["length_unit"]) == (2.0, 1.0, "m")
    g = paper.grid()
    for seed in range(30):
        x, y = initial_positions(paper, seed)
        ci, cj = g.locate(x, y)
        assert set(ci) == set(range(5)) and set(cj) == set(range(6)) and len(x) == 20


def test_prototype_t_structure():
    sc = load("prototype_t")
    g = sc.grid()
    assert len(g.nodes) == 10 and sorted(g.cells) == [(1, 2), (2, 1), (2, 2), (3, 2)]
    tm = timing(sc)
    # 11 Hz control and 7 Hz vision on one base step of 1/77 s
    assert tm.base_step == pytest.approx(1 / 77, rel=1e-12)
    assert (tm.dec_controller, tm.dec_camera) == (7, 11)


@pytest.mark.parametrize("override, fragment", [
    ({"controller.reference": [9, 1]}, "outside the grid"),
    ({"surface.cols": 0}, "surface.cols = 0"),
    ({"surface.stroke": -1.0}, "surface.stroke = -1.0"),
    ({"actuators.tau": -0.1}, "actuators.tau = -0.1"),
    ({"controller.law": "zigzag"}, "controller.law = 'zigzag'"),
    ({"objects.count": 0}, "objects.count = 0"),
])
def test_bad_scenario_fields_are_named(override, fragment):
    with pytest.raises(ScenarioError, match=fragment.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("]", r"\]")):
        load("paper_grid_si").with_overrides(override)


def test_unknown_field_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="surface.colz: unknown field"):
        load("paper_grid_si").with_overrides(["surface.colz=3"])
    p = tmp_path / "bad.toml"
    p.write_text("name = 'x'\n[surface\ncols = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(p)


# --- metrics ----------------------------------------------------------------------------------
def test_settle_time_exact():
    t = np.arange(6.0)
    assert settle_time(t, [0, 1, 0, 1, 1, 1]) == 3.0
    assert settle_time(t, [1, 1, 1, 1, 1, 1]) == 0.0
    assert settle_time(t, [1, 1, 1, 1, 1, 0]) is None


# --- co-simulation against the in-process reference -------------------------------------------
@pytest.fixture(scope="module")
def fmus_si(tmp_path_factory):
    sc = load("paper_grid_si")
    return system.build_fmus(sc, tmp_path_factory.mktemp("fmu_si"))


@pytest.mark.parametrize("law, tau", [("wave", 0.0), ("distributed", 0.3), ("funnel", 0.1)])
def test_cosim_matches_inprocess(fmus_si, law, tau):
    """Same blocks, same steps: FMU co-simulation and in-process run agree to 1e-9 (in fact
    bit for bit) in every recorded position."""
    sc = load("paper_grid_si").with_overrides({"controller.law": law, "actuators.tau": tau,
                                               "run.stop_time": 40.0, "run.plant_substeps": 2})
    a = system.run(sc, seed=3, mode="fmu", fmu_paths=fmus_si)
    b = system.run(sc, seed=3, mode="inprocess")
    assert a.status == b.status == "completed"
    assert np.max(np.abs(a.x - b.x)) <= 1e-9 and np.max(np.abs(a.y - b.y)) <= 1e-9
    assert np.max(np.abs(a.z - b.z)) <= 1e-9
    assert a.metrics.convergence_time_s == b.metrics.convergence_time_s


def test_assembly_goes_through_the_component_registry(monkeypatch):
    """system.assemble makes every component with its kind's factory (cosim.registry): a
    factory put in the registry for a kind is what the assembled system holds, in both modes
    (reference: the very objects the replacement factories returned)."""
    from orchestrator.cosim import registry
    assert {"controller_fmu", "actuators_fmu", "plant_fmu", "controller_inprocess",
            "actuators_inprocess", "plant_inprocess", "camera"} <= set(registry.kinds())
    sc = load("prototype_t")                       # measured by a camera: four components
    made = {}
    for kind in ("controller_fmu", "actuators_fmu", "plant_fmu", "controller_inprocess",
                 "actuators_inprocess", "plant_inprocess", "camera"):
        monkeypatch.setitem(registry._FACTORIES, kind, lambda ctx, kind=kind: made.setdefault(kind, object()))
    for mode, paths in (("inprocess", None), ("fmu", {})):
        comps, _, order = system.assemble(sc, mode, paths)
        assert order == ["camera", "controller", "actuators", "plant"]
        assert comps == {n: made[n if n == "camera" else f"{n}_{mode}"]
                         for n in order}


def test_run_writes_csv_and_summary(tmp_path):
    rc = cli(["run", "single_cell", "--inprocess", "--set", "run.stop_time=5.0", "--out", str(tmp_path)])
    assert rc == 0
    rows = list(csv.reader(open(tmp_path / "results.csv")))
    assert rows[0][0] == "time" and "plant.obj[1].x" in rows[0]
    # 11 Hz base step, 5 s: 56 samples including t = 0
    assert len(rows) - 1 == 56
    assert float(rows[-1][0]) == pytest.approx(5.0, abs=1e-12)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["scenario"]["controller"]["law"] == "single_cell"
    assert s["initial_positions"] == {"x": [0.3], "y": [1.6]}
    assert "convergence_time_s" in s
    for f in ("positions.png", "velocities.png", "surface.png"):
        assert (tmp_path / f).stat().st_size > 10000


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert cli(["run", "paper_grid_si", "--set", "controller.reference=[0,1]", "--out", str(tmp_path)]) == 2
    assert "controller.reference" in capsys.readouterr().err
    assert cli(["build", "--cols", "0", "--rows", "2", "--objects", "1", "--out", str(tmp_path)]) == 2
    assert "argument --cols: '0' is not an integer >= 1" in capsys.readouterr().err


# --- the paper's experiments ------------------------------------------------------------------
SEEDS = list(range(20))


# Stop times cut to what convergence needs (the slowest of these layouts settles by ~220 s in
# paper units and ~100 s in SI) to keep the suite short; the main job runs the full length.
@pytest.fixture(scope="module")
def table_paper():
    sc = load("paper_grid").with_overrides({"run.stop_time": 330.0})
    return {s.law: s for s in ex.compare(sc, SEEDS, "inprocess")}


@pytest.fixture(scope="module")
def table_si():
    sc = load("paper_grid_si").with_overrides({"run.stop_time": 160.0})
    return {s.law: s for s in ex.compare(sc, SEEDS, "inprocess")}


def test_paper_table_reproduced_in_paper_units(table_paper):
    """20 random layouts, ideal actuators, paper units: wave < distributed < funnel, each mean
    within 15 % of the paper's 70 / 130 / 200 s."""
    for law, ref in (("wave", 70.0), ("distributed", 130.0), ("funnel", 200.0)):
        assert table_paper[law].never == 0
        assert table_paper[law].mean() == pytest.approx(ref, rel=0.15), law
    assert table_paper["wave"].mean() < table_paper["distributed"].mean() < table_paper["funnel"].mean()


def test_si_units_reverse_the_ordering(table_si):
    """In consistent SI units (gravity 100x stronger) the funnel is fastest and the wave
    slowest. References: an independent fixed-step Euler implementation gave about 68 / 86 / 89 s
    (funnel / distributed / wave); this model gives 60.4 / 80.3 / 87.5 s (docs/findings.md)."""
    m = {k: v.mean() for k, v in table_si.items()}
    assert all(v.never == 0 for v in table_si.values())
    assert m["funnel"] < m["distributed"] < m["wave"]
    assert m["funnel"] == pytest.approx(68.0, rel=0.15)
    assert m["wave"] == pytest.approx(89.0, rel=0.15)


@pytest.mark.parametrize("name", ["single_track", "single_track_si"])
def test_single_track_all_laws_converge_funnel_slowest_in_paper_units(name):
    sc = load(name).with_overrides({"run.stop_time": 400.0 if name == "single_track" else 150.0})
    res = {law: system.run(sc.with_overrides({"controller.law": law}), mode="inprocess", record_z=False)
           for law in ex.LAW_ORDER}
    t = {k: r.metrics.convergence_time_s for k, r in res.items()}
    assert all(v is not None for v in t.values()), t
    if name == "single_track":
        # paper Figs. 16-17: the static funnel is the slowest
        assert t["funnel"] > t["wave"] and t["funnel"] > t["distributed"]


def _single_cell(D):
    sc = load("single_cell").with_overrides({"controller.Dx": D, "controller.Dy": D, "run.stop_time": 120.0})
    r = system.run(sc, mode="inprocess", record_z=False)
    late = r.time > 90.0
    err = np.hypot(r.x[late, 0] - 1.0, r.y[late, 0] - 1.0)
    return r, err.max()


def test_single_cell_velocity_feedback_settles_where_plain_law_cycles():
    """Plain saturated law at 11 Hz, b = 0.1: a limit cycle (late error stays > 0.1 m);
    with velocity feedback D = 0.3 s the object settles within 1 cm of the reference."""
    plain, e_plain = _single_cell(0.0)
    damped, e_damped = _single_cell(0.3)
    assert e_plain > 0.1
    assert e_damped < 0.01
    assert plain.metrics.convergence_time_s is None     # never stays within 2 cm
    assert 0.0 < damped.metrics.convergence_time_s < 60.0


def test_prototype_u_turn_delivers_through_the_exit():
    sc = load("prototype_t")
    r = system.run(sc, mode="inprocess", record_z=False)
    assert r.metrics.delivered == 1
    # the object visited the bar's east part before the stem (the U-turn), and left west
    k_del = int(np.argmax(r.delivered[:, 0]))
    # a disk of radius r leaves when its edge reaches the west border of C(2,1) (x = 250 mm)
    assert r.x[k_del, 0] == pytest.approx(250.0 + sc["objects.radius"], abs=1e-9)
    assert r.y[k_del, 0] < 250.0
    assert r.x[:k_del, 0].max() > 300.0                            # went east past the stem's west edge


def test_lag_breaks_the_wave_but_not_the_funnel():
    """docs/findings.md: with tau = 0.5 s at 11 Hz the wave does not settle in SI layouts, the
    static funnel is immune (3 layouts each, 150 s: the funnel settles in all, the wave in at most one)."""
    sc = load("paper_grid_si").with_overrides({"actuators.tau": 0.5, "run.plant_substeps": 2,
                                               "run.stop_time": 150.0})
    st = {s.law: s for s in ex.compare(sc, [0, 1, 2], "inprocess", laws=("wave", "funnel"))}
    assert st["funnel"].never == 0
    assert st["wave"].never >= 2   # at least 2 of the 3 layouts never settle within 150 s


def test_build_from_a_mask_file_gives_the_t(tmp_path, capsys):
    """`morphsurf build --mask FILE`: rows north to south; the T has 4 cells on 10 nodes."""
    mask = tmp_path / "t.mask"
    mask.write_text("# the prototype T\n111\n010\n")
    assert cli(["build", "--cols", "3", "--rows", "2", "--objects", "1", "--mask", str(mask),
                "--ref", "2,1", "--out", str(tmp_path / "fmus")]) == 0
    from fmpy import read_model_description
    md = read_model_description(str(tmp_path / "fmus" / "MorphsurfActuators.fmu"))
    nodes = sorted(v.name for v in md.modelVariables if v.causality == "output" and v.name.startswith("z["))
    assert nodes == sorted(f"z[{i},{j}]" for i, j in [(2, 1), (3, 1), (1, 2), (2, 2), (3, 2), (4, 2),
                                                       (1, 3), (2, 3), (3, 3), (4, 3)])
    bad = tmp_path / "bad.mask"
    bad.write_text("11x\n")
    assert cli(["build", "--cols", "3", "--rows", "1", "--objects", "1", "--mask", str(bad),
                "--out", str(tmp_path / "f2")]) == 2
    assert "unexpected characters 'x'" in capsys.readouterr().err


def test_compare_writes_table_and_plot(tmp_path, capsys):
    rc = cli(["compare", "paper_grid_si", "--seeds", "2", "--mode", "inprocess",
              "--set", "run.stop_time=120.0", "--out", str(tmp_path)])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "compare.csv")))
    assert [r["law"] for r in rows] == ["wave", "distributed", "funnel"]
    assert all(int(r["runs"]) == 2 for r in rows)
    assert float(rows[0]["ratio_to_wave"]) == pytest.approx(1.0, abs=1e-12)
    data = json.loads((tmp_path / "compare.json").read_text())
    assert data["seeds"] == [0, 1] and len(data["times"]["funnel"]) == 2
    assert (tmp_path / "compare.png").stat().st_size > 10000
    assert "paper_grid_si [SI units], 2 layouts" in capsys.readouterr().out


def test_ssp_export_runs_in_fmpys_ssp_runner_like_our_jacobi_master(tmp_path):
    """Cross-engine check: the exported SSP validates against the SSP 1.0 schema and FMPy's
    own SSP runner (single rate, Jacobi coupling, connectors starting at 0) gives the same
    object trajectories as our master in Jacobi mode, bit for bit. The funnel law is used
    because it does not read the positions, which FMPy's runner feeds as 0 in its first step."""
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import read_ssd

    over = ["controller.law='funnel'", "run.stop_time=8.0", "run.method='jacobi'"]
    assert cli(["ssp", "paper_grid_si", "--seed", "2", "--set", *over[:1], "--set", over[1],
                "--set", over[2], "--out", str(tmp_path / "a.ssp")]) == 0
    ssd = read_ssd(str(tmp_path / "a.ssp"))  # schema-validated
    assert sorted(c.name for c in ssd.system.elements) == ["actuators", "controller", "plant"]
    res = simulate_ssp(str(tmp_path / "a.ssp"), stop_time=8.0, step_size=1 / 11)
    sc = load("paper_grid_si").with_overrides(over)
    r = system.run(sc, seed=2, mode="inprocess")
    # FMPy accumulates `time += step_size` and runs while time < stop: 89 steps for 88 ticks
    assert len(res) == 89
    n = 88
    for f, arr in (("x", r.x), ("y", r.y)):
        theirs = np.array([res[f"plant.obj[{k}].{f}"] for k in range(1, 21)]).T[:n]
        # FMPy's row k holds the values after its step k (time column = step start)
        assert np.max(np.abs(theirs - arr[1:n + 1])) <= 1e-12


def test_ssp_export_refuses_a_camera_scenario(tmp_path, capsys):
    assert cli(["ssp", "prototype_t", "--out", str(tmp_path / "t.ssp")]) == 2
    assert "measurement.rate_hz = 0" in capsys.readouterr().err


def test_look_ahead_makes_the_wave_settle_under_lag():
    """Beyond the paper: with tau = 0.5 s the plain wave fails in most layouts (test above);
    looking ahead by predict = 0.5 s it settles in all 3, within 100 s."""
    sc = load("paper_grid_si").with_overrides({"actuators.tau": 0.5, "run.plant_substeps": 2,
                                               "run.stop_time": 150.0, "controller.predict": 0.5})
    st = ex.compare(sc, [0, 1, 2], "inprocess", laws=("wave",))[0]
    assert st.never == 0
    assert max(st.times) < 100.0


def test_look_ahead_distributed_beats_the_static_funnel_under_lag():
    """SI, tau = 0.3 s, 8 layouts: distributed allocation with a 0.5 s look-ahead settles in
    every layout and faster on average than the lag-immune static funnel (20 layouts gave
    53.2 ± 4.9 s against 61.6 ± 5.9 s; the margin here is 5 %)."""
    sc = load("paper_grid_si").with_overrides({"actuators.tau": 0.3, "run.plant_substeps": 2,
                                               "run.stop_time": 120.0, "controller.predict": 0.5})
    st = {s.law: s for s in ex.compare(sc, list(range(8)), "inprocess", laws=("distributed", "funnel"))}
    assert st["distributed"].never == 0 and st["funnel"].never == 0
    assert st["distributed"].mean() < 0.95 * st["funnel"].mean()

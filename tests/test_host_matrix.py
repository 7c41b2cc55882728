"""The host matrix on cases the other host tests do not use, each exported with the defaults
(`morphsurf ssp`, no engine option): a masked L-shaped grid, a multi-rate 7x3 grid with actuator
lag (the plant at twice the control rate), and prototype_t (the firmware's motion law, exits,
mm units). FMPy's SSP runner, ecospy, libcosimpy, the Ecos CLI (through scripts/ecos) and our
master reading the SSD must all agree to 1e-6 m.

References are the other engines. The funnel law is used because FMPy feeds 0 into every input
in its first step (it reads outputs only after a step): a law that reads the positions would
see every object at the origin once; the funnel law does not read them. The Ecos CLI writes 6
decimals (in the scenario's length unit), libcosim counts integer nanoseconds.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from orchestrator.cli.main import main as cli
from orchestrator.ssp.hosts import run_host

HOSTS = ("morphsurf", "fmpy", "ecospy", "libcosimpy", "ecos")
L_MASK = "[[1,1,1,0,0],[1,1,1,0,0],[1,1,1,0,0],[1,1,1,1,1],[1,1,1,1,1],[1,1,1,1,1]]"
CASES = {
    # name: scenario, --set overrides, objects, metres per length unit
    "masked_L": ("paper_grid_si", [f"surface.mask={L_MASK}", "objects.count=12"], 12, 1.0),
    "multirate_7x3_lag": ("paper_grid_si", ["surface.cols=7", "surface.rows=3", "controller.reference=[4,1]",
                                            "objects.count=10", "run.plant_substeps=2", "actuators.tau=0.1"],
                          10, 1.0),
    "prototype_t": ("prototype_t", ["measurement.rate_hz=0"], 1, 1e-3),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request, tmp_path_factory):
    name = request.param
    scenario, over, K, metres = CASES[name]
    path = tmp_path_factory.mktemp(name) / f"{name}.ssp"
    over = over + ["controller.law='funnel'", "run.stop_time=8.0"]
    assert cli(["ssp", scenario, "--seed", "2", *sum((["--set", o] for o in over), []),
                "--out", str(path)]) == 0
    names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, K + 1)]
    runs = {h: run_host(h, path, names) for h in HOSTS}
    return name, path, scenario, over, runs, metres


def test_every_host_runs_the_default_export_as_the_same_experiment(case):
    name, _, _, _, runs, metres = case
    for a, b in itertools.combinations(HOSTS, 2):
        d = np.abs(runs[a].values - runs[b].values) * metres
        # FMPy and libcosim expose no values before their first step: at most the first row
        assert np.isnan(d[1:]).sum() == 0, (a, b)
        assert float(np.nanmax(d)) <= 1e-6, (name, a, b, float(np.nanmax(d)))
    # the objects did move (a matrix of objects at rest would agree trivially)
    moved = np.nanmax(np.abs(runs["morphsurf"].values[-1] - runs["morphsurf"].values[0])) * metres
    assert moved > 0.01, (name, moved)


def test_morphsurf_run_of_the_archive_equals_the_scenario_run_with_jacobi(case, tmp_path):
    """The default export steps every FMU at the base step (the controller samples at its own
    period inside): `morphsurf run x.ssp` writes the results.csv, byte for byte, of `morphsurf
    run SCENARIO` with Jacobi coupling, multi-rate included (the controller decimated there)."""
    name, path, scenario, over, _, _ = case
    assert cli(["run", str(path), "--out", str(tmp_path / "a")]) == 0
    assert cli(["run", scenario, "--seed", "2", *sum((["--set", o] for o in over), []),
                "--set", "run.method='jacobi'", "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()


def _rewrite_ssd(src, dst, edit):
    """Copy archive ``src`` to ``dst`` with its SystemStructure.ssd passed through ``edit``."""
    import zipfile

    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "SystemStructure.ssd":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


def test_the_archive_declares_its_experiment_and_morphsurf_run_follows_the_ssd(tmp_path):
    """The SSD of a default export declares Jacobi coupling; every FMU's DefaultExperiment has
    the base step and the stop time; Integer parameters are ssv:Integer. `morphsurf run` of
    the archive follows the SSD: with its stopTime edited to 4 s it stops at 4 s, and with
    its coupling edited to Gauss-Seidel it writes the scenario's Gauss-Seidel run, byte for byte."""
    import json
    import xml.etree.ElementTree as ET
    import zipfile

    from orchestrator.ssp.export import NS

    path = tmp_path / "a.ssp"
    over = ["controller.law='funnel'", "run.stop_time=8.0", "run.plant_substeps=2", "objects.count=6"]
    sets = sum((["--set", o] for o in over), [])
    assert cli(["ssp", "paper_grid_si", "--seed", "2", *sets, "--out", str(path)]) == 0
    base = 1 / 22
    with zipfile.ZipFile(path) as z:
        ssd = z.read("SystemStructure.ssd").decode()
        for name in ("MorphsurfPlant", "MorphsurfActuators", "MorphsurfController"):
            (tmp_path / "f.fmu").write_bytes(z.read(f"resources/{name}.fmu"))
            with zipfile.ZipFile(tmp_path / "f.fmu") as f:
                de = ET.fromstring(f.read("modelDescription.xml")).find("DefaultExperiment")
            assert float(de.get("stepSize")) == pytest.approx(base, rel=1e-15) and float(de.get("stopTime")) == 8.0
    root = ET.fromstring(ssd)
    cp = root.find(f".//{{{NS['morphsurf']}}}Coupling")
    assert (cp.get("method"), cp.get("transfer")) == ("jacobi", "every-tick")
    typed = {p.get("name"): p[0].tag.split("}")[1] for p in root.iter(f"{{{NS['ssv']}}}Parameter")}
    for name in ("model", "physics", "crease", "moving_surface", "law", "Ir", "Jr"):
        assert typed[name] == "Integer", name
    assert typed["tau"] == typed["W"] == "Real"

    short = _rewrite_ssd(path, tmp_path / "short.ssp", lambda t: t.replace('stopTime="8.0"', 'stopTime="4.0"'))
    assert cli(["run", str(short), "--out", str(tmp_path / "s")]) == 0
    rows = (tmp_path / "s" / "results.csv").read_text().strip().splitlines()
    assert float(rows[-1].split(",")[0]) == pytest.approx(4.0, abs=1e-9)
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["scenario"]["run"]["stop_time"] == \
        pytest.approx(4.0, abs=1e-9)

    gs = _rewrite_ssd(path, tmp_path / "gs.ssp", lambda t: t.replace('method="jacobi"', 'method="gauss-seidel"'))
    assert cli(["run", str(gs), "--out", str(tmp_path / "g")]) == 0
    assert cli(["run", "paper_grid_si", "--seed", "2", *sets, "--set", "run.method='gauss-seidel'",
                "--out", str(tmp_path / "h")]) == 0
    assert (tmp_path / "g" / "results.csv").read_bytes() == (tmp_path / "h" / "results.csv").read_bytes()

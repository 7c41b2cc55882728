"""The host matrix on cases the other host tests do not use, each exported with the defaults
(`morphsurf ssp`, no engine option): a masked L-shaped grid, a multi-rate 7x3 grid with actuator
lag (the plant at twice the control rate), prototype_t (the firmware's motion law, exits,
mm units) and a hidden-style masked S(6,4) in mm with 7 objects, actuator lag and the wave law.
FMPy's SSP runner, the FMPy master of docs/examples/fmpy_cosim.py, ecospy, libcosimpy, the Ecos
CLI (through scripts/ecos) and our master reading the SSD must all agree.

References are the other engines. Each pair agrees to 1e-9 m but for two causes the bound names:
the Ecos CLI writes 6 decimals in the scenario's length unit (std::to_string; its CSV writer
has no precision option), i.e. 5e-7 m in metres and 5e-10 m in millimetres; libcosim counts
integer nanoseconds, so on a step such as 1/11 s (90909090 ns) its objects move by about 2e-7 m
differently. The hidden-style case steps at 1/20 s (a whole number of ns) in millimetres: every
host within 1e-9 m there. The first three cases use the funnel law because FMPy's SSP runner
feeds 0 into every input in its first step (it reads outputs only after a step): a law that
reads the positions sees every object at the origin once; the funnel law does not read them.
The FMPy master of docs/ propagates the outputs after initialisation, so the hidden-style case
runs the wave law, scenario A's default, there FMPy's runner is shown to differ.
"""
from __future__ import annotations

import csv
import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli.main import main as cli
from orchestrator.ssp.hosts import run_host

ROOT = Path(__file__).resolve().parents[1]

HOSTS = ("morphsurf", "fmpy", "ecospy", "libcosimpy", "ecos")
EXAMPLE = ROOT / "docs" / "examples" / "fmpy_cosim.py"
L_MASK = "[[1,1,1,0,0],[1,1,1,0,0],[1,1,1,0,0],[1,1,1,1,1],[1,1,1,1,1],[1,1,1,1,1]]"
CASES = {
    # name: scenario, --set overrides, objects, metres per length unit
    "masked_L": ("paper_grid_si", [f"surface.mask={L_MASK}", "objects.count=12"], 12, 1.0),
    "multirate_7x3_lag": ("paper_grid_si", ["surface.cols=7", "surface.rows=3", "controller.reference=[4,1]",
                                            "objects.count=10", "run.plant_substeps=2", "actuators.tau=0.1"],
                          10, 1.0),
    "prototype_t": ("prototype_t", ["measurement.rate_hz=0"], 1, 1e-3),
}
#: a masked grid in millimetres with objects and lag that no other test uses (issue 25)
HIDDEN_MM = """\
name = "hidden_mm"
description = "Masked S(6,4) in mm, 7 random objects, actuator lag 0.08 s, 20 Hz control"
units = "SI"
length_unit = "mm"
[surface]
cols = 6
rows = 4
W = 300.0
L = 250.0
stroke = 120.0
mask = [[1,1,1,1,0,0],[1,1,1,1,1,1],[0,1,1,1,1,1],[1,1,1,1,1,0]]
[objects]
count = 7
layout = "random"
mass = 0.4
b = 0.3
g = 9810.0
[plant]
model = "paper"
[actuators]
tau = 0.08
v_max = 0.0
[controller]
law = "wave"
reference = [4, 2]
a = 0.5
rate_hz = 20.0
[run]
stop_time = 6.0
method = "jacobi"
"""


def run_example(ssp, names: list[str], out) -> np.ndarray:
    """docs/examples/fmpy_cosim.py on the archive (no parameter set): row k the outputs at tick k."""
    p = subprocess.run([sys.executable, str(EXAMPLE), str(ssp), "--out", str(out)], capture_output=True,
                       text=True, timeout=600, cwd=str(ROOT))
    assert p.returncode == 0, p.stderr
    rows = list(csv.reader(open(out)))
    return np.array([[float(v) for v in r] for r in rows[1:]])[:, [rows[0].index(n) for n in names]]


def bound(a: str, b: str, metres: float, base_step: float) -> float:
    """What two hosts may differ by, m: 1e-9, plus the Ecos CLI's CSV rounding (half its 6th
    decimal, in the length unit) and libcosim's nanosecond time on a step that is not a whole
    number of ns (measured at most 6.5e-7 m with the CSV rounding: docs/hosts.md)."""
    pair = {a, b}
    tol = 1e-9
    if "ecos" in pair:
        tol += 0.5e-6 * metres
    if "libcosimpy" in pair and abs(base_step * 1e9 - round(base_step * 1e9)) > 1e-6:
        tol += 1e-6
    return tol


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request, tmp_path_factory):
    name = request.param
    scenario, over, K, metres = CASES[name]
    d = tmp_path_factory.mktemp(name)
    path = d / f"{name}.ssp"
    over = over + ["controller.law='funnel'", "run.stop_time=8.0"]
    assert cli(["ssp", scenario, "--seed", "2", *sum((["--set", o] for o in over), []),
                "--out", str(path)]) == 0
    names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, K + 1)]
    runs = {h: run_host(h, path, names) for h in HOSTS}
    example = run_example(path, names, d / "example.csv")
    return name, path, scenario, over, runs, metres, example


def test_every_host_runs_the_default_export_as_the_same_experiment(case):
    name, _, _, _, runs, metres, example = case
    values = {h: r.values for h, r in runs.items()} | {"example": example}
    base = float(runs["morphsurf"].time[1])
    for a, b in itertools.combinations(values, 2):
        d = np.abs(values[a] - values[b]) * metres
        # FMPy and libcosim expose no values before their first step: at most the first row
        assert np.isnan(d[1:]).sum() == 0, (a, b)
        assert float(np.nanmax(d)) <= bound(a, b, metres, base), (name, a, b, float(np.nanmax(d)))
    # the objects did move (a matrix of objects at rest would agree trivially)
    moved = np.nanmax(np.abs(values["morphsurf"][-1] - values["morphsurf"][0])) * metres
    assert moved > 0.01, (name, moved)


@pytest.fixture(scope="module")
def hidden(tmp_path_factory):
    d = tmp_path_factory.mktemp("hidden_mm")
    (d / "hidden_mm.toml").write_text(HIDDEN_MM)
    path = d / "hidden_mm.ssp"
    assert cli(["ssp", str(d / "hidden_mm.toml"), "--seed", "31", "--out", str(path)]) == 0
    names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, 8)]
    runs = {h: run_host(h, path, names).values for h in HOSTS + ("ecospy-bare",)}
    runs["example"] = run_example(path, names, d / "example.csv")
    return d, path, runs


def test_every_host_but_fmpys_ssp_runner_agrees_to_1e_9_m_on_a_hidden_style_masked_mm_case(hidden):
    """FMPy (the docs' master), ecospy, libcosimpy, the Ecos CLI and `morphsurf run x.ssp`
    (our master on the SSD) within 1e-9 m at every tick, with the wave law (it reads the
    positions) and actuator lag; the Ecos CLI's CSV in mm resolves 1e-9 m."""
    _, _, runs = hidden
    # ecospy-bare: Ecos without the archive's parameter set, on the FMUs' start values alone
    hosts = ("morphsurf", "example", "ecospy", "ecospy-bare", "libcosimpy", "ecos")
    for a, b in itertools.combinations(hosts, 2):
        d = np.abs(runs[a] - runs[b]) * 1e-3
        assert np.isnan(d[1:]).sum() == 0, (a, b)
        assert float(np.nanmax(d)) <= 1e-9, (a, b, float(np.nanmax(d)))
    moved = np.max(np.abs(runs["morphsurf"][-1] - runs["morphsurf"][0])) * 1e-3
    assert moved > 0.1, moved
    # the command itself: `morphsurf run x.ssp`'s results.csv, row by row against ecospy
    d, path, _ = hidden
    assert cli(["run", str(path), "--out", str(d / "run")]) == 0
    rows = list(csv.reader(open(d / "run" / "results.csv")))
    table = np.array([[float(v) for v in r] for r in rows[1:]])
    names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, 8)]
    ticks = np.rint(table[:, 0] / 0.05).astype(int)
    ours = table[:, [rows[0].index(n) for n in names]]
    assert len(ticks) > 10 and ticks[-1] == 120
    assert float(np.max(np.abs(ours - runs["ecospy"][ticks]))) * 1e-3 <= 1e-9


def test_fmpys_ssp_runner_differs_with_a_law_that_reads_positions_and_morphsurf_ssp_says_so(hidden, capsys):
    """FMPy's simulate_ssp feeds 0.0 to every input in its first step: with the wave law the
    objects end centimetres from every other host (measured 4.7 cm here; docs/hosts.md), and
    `morphsurf ssp` says so in one line on stderr."""
    d, _, runs = hidden
    gap = np.abs(runs["fmpy"][1:] - runs["morphsurf"][1:]) * 1e-3
    assert float(gap[-1].max()) > 0.01, float(gap[-1].max())
    capsys.readouterr()
    assert cli(["ssp", str(d / "hidden_mm.toml"), "--seed", "31", "--out", str(d / "again.ssp")]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "simulate_ssp" in line]
    assert len(err) == 1 and "first step" in err[0] and "wave" in err[0], err


def test_fmpys_ssp_runner_agrees_when_the_law_does_not_read_positions_and_morphsurf_ssp_is_silent(tmp_path, capsys):
    """The funnel law reads no position: no note (the cases above: FMPy's runner agrees)."""
    assert cli(["ssp", "paper_grid_si", "--controller", "funnel", "--set", "run.method='jacobi'",
                "--out", str(tmp_path / "f.ssp")]) == 0
    assert "simulate_ssp" not in capsys.readouterr().err


def test_morphsurf_ssp_says_fmpys_runner_cannot_run_a_multirate_archive(tmp_path, capsys):
    """`--multirate`: FMPy's runner has one step size (orchestrator/ssp/hosts.py refuses it too)."""
    assert cli(["ssp", "paper_grid_si", "--controller", "funnel", "--set", "run.method='jacobi'",
                "--set", "run.plant_substeps=2", "--multirate", "--out", str(tmp_path / "m.ssp")]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "simulate_ssp" in line]
    assert len(err) == 1 and "cannot run this archive" in err[0], err


def test_morphsurf_run_of_the_archive_equals_the_scenario_run_with_jacobi(case, tmp_path):
    """The default export steps every FMU at the base step (the controller samples at its own
    period inside): `morphsurf run x.ssp` writes the results.csv, byte for byte, of `morphsurf
    run SCENARIO` with Jacobi coupling, multi-rate included (the controller decimated there)."""
    name, path, scenario, over, _, _, _ = case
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

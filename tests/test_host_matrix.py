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

from orchestrator.cli import main as cli
from orchestrator.hosts import run_host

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

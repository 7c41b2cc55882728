"""Scenario validation through the CLI (in-process): each bad field of issue 9 is refused before
anything runs, with exit code 2, one line naming the field as written, and nothing on disk."""
from __future__ import annotations

import pytest

from orchestrator.cli.main import main as cli
from orchestrator.scenarios.guards import estimate, min_cover
from orchestrator.scenarios.schema import load, timing


def _refused(tmp_path, capsys, sets, fragment, scenario="single_cell"):
    out = tmp_path / "out"
    args = ["run", scenario, "--inprocess", "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    rc = cli(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("morphsurf: error: ") and fragment in lines[0], lines[0]
    assert not out.exists()          # refused before the output folder was made
    return lines[0]


@pytest.mark.parametrize("sets, fragment", [
    # zero-step and rounded runs
    (["run.stop_time=0.01"], "run.stop_time = 0.01 s is shorter than one control period"),
    (["controller.rate_hz=0.001"], "run.stop_time = 60.0 s is shorter than one control period "
                                   "(1 / controller.rate_hz = 1000 s)"),
    (["run.stop_time=1.2345"], "run.stop_time = 1.2345 s is not a whole number of base steps "
                               "(0.0909091 s, from the rates and run.plant_substeps): use "
                               "1.181818182 or 1.272727273"),
    # cost and size guards: estimate and field named
    (["controller.rate_hz=1e6", "run.stop_time=2.0", "run.hold_time=1.0", "run.snapshots=[0.0]"],
     "is 2e+06 steps, over the limit of 1e+06: lower run.stop_time or the rates"),
    (["surface.cols=1e9"], "surface.cols × surface.rows = 1000000000 × 1"),
    # lists and masks typed strictly
    (["run.snapshots=[-5, 1e9]"], "run.snapshots = [-5, 1000000000.0]: -5 s is before the start"),
    (["run.snapshots=['a']"], "run.snapshots = ['a'] must be numbers (s)"),
    (["surface.mask=[['false']]"], "surface.mask row 1, column 1 = 'false': must be true/false (or 1/0)"),
    (["surface.mask=[[2]]"], "surface.mask row 1, column 1 = 2: must be true/false"),
    (["surface.mask=[[-1]]"], "surface.mask row 1, column 1 = -1"),
    (["surface.mask=[[0.5]]"], "surface.mask row 1, column 1 = 0.5"),
    (["surface.mask=[[true, true]]"], "surface.mask row 1 must list surface.cols = 1 cells, got 2"),
    (["surface.mask=[[false]]"], "surface.mask has no present cell"),
    # fields that used to give tracebacks or be ignored
    (["run.seed=-1"], "run.seed = -1 must be in [0, 9223372036854775807] (seeds are stored as signed 64-bit"),
    (["objects.margin=0.7"], "objects.margin = 0.7 must be in [0, 0.5)"),
    (["controller.xr=0.3"], "--set controller.xr: unknown field (the single-cell law's target is "
                            "controller.target_point = [x, y])"),
    (["controller.target_point=[1.0]"], "controller.target_point = [1.0] must be [x, y]"),
])
def test_bad_field_refused_in_one_line(tmp_path, capsys, sets, fragment):
    _refused(tmp_path, capsys, sets, fragment)


def test_memory_guard_names_the_estimate(tmp_path, capsys):
    """A 300 × 300 surface for 300 s: 3301 samples of 90601 actuator heights are 2.4 GB of
    recorder alone (3301 · 90601 · 8 bytes), over the 2 GiB limit: refused with the estimate."""
    line = _refused(tmp_path, capsys, ["surface.cols=300", "surface.rows=300",
                                       "objects.layout='random'"],
                    "the run needs about 3.", scenario="paper_grid_si")
    assert "90601 actuators from surface.cols × surface.rows = 300 × 300" in line
    assert "3.3e+03 samples from run.stop_time = 300.0 s" in line


def test_csv_guard_names_record_every(tmp_path, capsys):
    """Scenario A, 100 plant substeps for 500 s: 550001 rows of 104 values at ~20 bytes each
    = 1.14 GB, over the 1 GiB limit: refused, naming run.record_every."""
    _refused(tmp_path, capsys, ["run.plant_substeps=100", "run.stop_time=500.0"],
             "results.csv would be about 1.14 GB (5.5e+05 steps, run.record_every = 1), over the "
             "limit of 1.07 GB: raise run.record_every", scenario="paper_grid_si")


def test_ragged_mask_refused(tmp_path, capsys):
    row = "[true, true, true, true, true]"
    _refused(tmp_path, capsys, [f"surface.mask=[{row}, {row}, [true], {row}, {row}, {row}]"],
             "surface.mask row 3 must list surface.cols = 5 cells, got 1", scenario="paper_grid_si")


def test_random_cover_impossible_is_refused_at_once(tmp_path, capsys):
    """20 objects cannot cover 300 columns and 300 rows: refused from the count alone (the
    minimum edge cover of a full 300 × 300 grid is 300), not after 10000 random tries (that
    message would be 'random layouts missed a row or column')."""
    _refused(tmp_path, capsys, ["surface.cols=300", "surface.rows=300", "objects.count=20",
                                "objects.layout='random_cover'", "run.stop_time=2.0",
                                "run.snapshots=[0.0]"],
             "objects.count = 20 cannot put an object in every row and column of the present "
             "cells (needs at least 300)", scenario="paper_grid_si")


def test_unknown_top_level_key_refused(tmp_path, capsys):
    p = tmp_path / "x.toml"
    p.write_text(load("single_cell").path.read_text() .replace('units = "SI"', 'units = "SI"\nfoo = 1'))
    rc = cli(["run", str(p), "--inprocess", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "unknown top-level key 'foo'" in err and not (tmp_path / "o").exists()


def test_min_cover_against_hand_counts():
    """Fewest objects covering every row and column, counted by hand."""
    assert min_cover([[True] * 6] * 5) == 6                       # full 5 × 6: max(5, 6)
    # the prototype T (index [I-1][J-1]): columns 1..3, rows 1..2; C(2,1) and C(1,2), C(3,2)
    # are needed for column 1, 3 and row 1: three objects
    assert min_cover([[False, True], [True, True], [False, True]]) == 3
    # a diagonal 3 × 3 needs one object per cell
    assert min_cover([[i == j for j in range(3)] for i in range(3)]) == 3


def test_estimate_of_the_paper_grid_by_hand():
    """paper_grid_si: 300 s at 11 Hz = 3300 ticks and 3301 samples; 42 actuator nodes."""
    sc = load("paper_grid_si")
    tm = timing(sc)
    e = estimate(sc.data, tm.base_step, tm.dec_controller)
    assert (e["ticks"], e["samples"], e["nodes"], e["cells"]) == (3300, 3301, 42, 30)
    # recorders alone: 3301 samples × (5·20 + 3 + 42) values × 8 bytes
    assert e["memory_bytes"] >= 3301 * 145 * 8
    assert e["csv_bytes"] == 3301 * 104 * 20

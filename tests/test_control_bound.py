"""The lower bound on scenario A's convergence time under the stroke limit (docs/control.md):
time-optimal bang-bang with viscous friction against hand-derived cases."""
from __future__ import annotations

import math

import numpy as np
import pytest

from orchestrator.design.control_design import axis_accel, bang_bang_time, stroke_bound
from orchestrator.scenarios.schema import load


def test_bang_bang_time_matches_hand_derived_cases():
    # no friction: D = A·t1², T = 2·sqrt(D/A)
    assert bang_bang_time(4.0, 1.0, 0.0) == pytest.approx(4.0, rel=1e-12)
    # no friction, arriving at 1: accelerate 2 s to 2 (covering 2), brake 1 s to 1 (1.5)
    assert bang_bang_time(3.5, 1.0, 0.0, v_end=1.0) == pytest.approx(3.0, rel=1e-12)
    # friction b = ln 2, A = 1, switching at t1 = 1 (e^-b = 1/2): by hand, v1 = (1 - 1/2)/b,
    # braking lasts ln(2 - 1/2)/b, D = (A/b²)·(b·t1 - ln(3/2)) = ln(4/3)/(ln 2)²,
    # T = 1 + log2(3/2)
    b = math.log(2.0)
    D = math.log(4.0 / 3.0) / b ** 2
    assert bang_bang_time(D, 1.0, b) == pytest.approx(1.0 + math.log2(1.5), rel=1e-9)
    # tiny friction is continuous with none
    assert bang_bang_time(4.0, 1.0, 1e-4) == pytest.approx(4.0, rel=1e-3)
    # too short to need braking: accelerating from rest to D at below v_end
    assert bang_bang_time(0.5, 1.0, 0.0, v_end=10.0) == pytest.approx(1.0, rel=1e-9)
    # slower than the terminal speed A/b everywhere: T > D·b/A
    assert bang_bang_time(900.0, 2.0, 0.1) > 900.0 * 0.1 / 2.0


def test_paper_units_bound_for_one_object_in_the_far_row():
    # scenario A in the paper's units (cm, g = 9.81 cm/s², b = 0.1 /s), one object in row 6
    # above the reference cell C(3,1): it must come down 1100 - 200 = 900 cm and stop there
    sc = load("paper_grid").with_overrides({"objects.layout": "explicit", "objects.count": 1,
                                            "objects.x0": [500.0], "objects.y0": [1100.0]})
    # the y share b·l = 50 cm over L = 200 cm: slope 0.25, A = 9.81·0.25/1.0625 = 2.3082 cm/s²
    assert axis_accel(9.81, 0.25) == pytest.approx(2.30824, rel=1e-5)
    fixed = stroke_bound(sc, [0], "fixed")[0]
    whole = stroke_bound(sc, [0], "whole")[0]
    assert fixed == pytest.approx(bang_bang_time(900.0, 9.81 * 0.25 / 1.0625, 0.1, 2.0), rel=1e-12)
    # never faster than the terminal speed A/b (23.08 cm/s; 39.24 cm/s with the whole
    # stroke, slope 0.5 -> 3.924 cm/s²) over the whole way: 39.0 s and 22.9 s
    assert fixed > 900.0 / 23.0824 and whole > 900.0 / 39.24
    assert fixed > 36.0                     # the paper-units target, for this object alone
    assert whole < fixed


def test_scenario_a_bounds_in_both_unit_systems():
    # the mean over the 20 layouts of the sweeps; the figures of docs/control.md
    paper = load("paper_grid")
    si = load("paper_grid_si")
    seeds = range(20)
    assert np.mean(stroke_bound(paper, seeds, "fixed")) == pytest.approx(53.7, abs=0.05)
    assert np.mean(stroke_bound(paper, seeds, "whole")) == pytest.approx(36.8, abs=0.05)
    assert np.mean(stroke_bound(si, seeds, "fixed")) == pytest.approx(4.0, abs=0.05)
    with pytest.raises(ValueError, match="allocation"):
        stroke_bound(si, [0], "dynamic")


def test_bound_command_prints_the_tables_means_and_refuses_bad_input_in_one_line(capsys):
    from orchestrator.cli.main import main
    # the means of docs/control.md (hand-checked above through stroke_bound), to the 0.1 s printed
    assert main(["bound", "paper_grid", "--seeds", "20"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("paper_grid fixed stroke share: lower bound per layout mean 53.7 s")
    assert out[1].startswith("paper_grid whole stroke share: lower bound per layout mean 36.8 s")
    for argv, says in ((["bound", "paper_grid", "--seeds", "0"], "--seeds"),
                       (["bound", "paper_grid", "--seeds", "x"], "--seeds"),
                       (["bound", "no_such_scenario"], "no_such_scenario")):
        assert main(argv) == 2, argv
        err = capsys.readouterr()
        lines = err.err.strip().splitlines()
        assert len(lines) == 1 and says in lines[0] and "Traceback" not in err.err, (argv, err.err)
        assert err.out == ""

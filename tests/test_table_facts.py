"""The parameter table (fmus/common/params.py) held by facts stated by hand.

tests/test_parameters.py checks that every view of the table (FMUs, schema, SSP, CLI, docs)
agrees with it; it cannot see a table that is wrong in itself. Here every expected value is
written by hand, with its source in a comment: the paper (its sections and equations), the
prototype definition (hardware/prototype.toml, docs/hil.md), physics, or a documented decision
of the project (docs/..., named). No expected value is read from the table. The views checked
are the scenario schema (defaults, ``validate``), the FMUs' declared start values (the blocks)
and the table's own checks (``in_range``, ``check``), which every other check calls.

scripts/mutate_table.py changes each default and bound of the table in turn and counts the
mutants these tests kill (docs/testing.md, "Mutation score of the table").
"""
from __future__ import annotations

import math

import pytest

from fmus.common import params as table
from fmus.controller.block import ControllerBlock
from orchestrator.scenarios.schema import ScenarioError
from orchestrator.scenarios.schema import validate as validate_scenario

STRUCTURE = {"n": 2, "m": 1, "objects": 1}


def _minimal():
    return {"name": "m", "surface": {"cols": 1, "rows": 1, "W": 2.0, "L": 2.0, "stroke": 1.0},
            "objects": {"count": 1}, "controller": {"reference": [1, 1]}}


# --- defaults: (scenario key, expected, absolute tolerance, source) ------------------------
DEFAULTS = [
    # the paper, section 7 (simulation study): "objects had masses of m = 1 kg"
    ("objects.mass", 1.0, 0.0),
    # the paper, section 7: "coefficient of friction ... b_f = 0.1" (viscous, F = -b v, eq. 11)
    ("objects.b", 0.1, 0.0),
    # physics: standard gravity 9.81 m/s² (the default length unit is m, below)
    ("objects.g", 9.81, 0.0),
    # the paper, section 6: the Uno executes the control algorithm "at 11 Hz"
    ("controller.rate_hz", 11.0, 0.0),
    # the paper, section 2 after eq. 4: Z is assumed equal to Z_com, "the actuator dynamics can
    # be neglected": ideal actuators, no lag and no slew limit
    ("actuators.tau", 0.0, 0.0),
    ("actuators.v_max", 0.0, 0.0),
    # the paper, eq. 4: the actuators are a first-order lag (not the prototype's firmware law)
    ("actuators.model", "lag", None),
    # the paper, section 7: impacts with the barrier "modeled as elastic": restitution 1
    ("plant.restitution", 1.0, 0.0),
    # the paper, section 3.2: "the object is constrained to lie on the surface": an object that
    # lands keeps no normal speed (restitution 0 on landing)
    ("plant.landing_restitution", 0.0, 0.0),
    # the paper, section 3.2: "the objects are treated as point masses"; friction is viscous
    # only (eq. 11, no Coulomb term)
    ("objects.radius", 0.0, 0.0),
    ("objects.mu_s", 0.0, 0.0),
    ("objects.mu_k", 0.0, 0.0),
    # the paper, section 6: the object is "a polycarbonate hemisphere" (a sphere, not a box)
    ("objects.shape", "sphere", None),
    # the paper, section 7: "at least one object was placed initially in each row and column"
    ("objects.layout", "random_cover", None),
    # the paper, section 7: the wave law converges fastest (70 s, against 130 s and 200 s)
    ("controller.law", "wave", None),
    # the paper, section 5.2: a and b "positive percentiles satisfying a + b = 1"; x and y
    # alike: a = b = 1/2
    ("controller.a", 0.5, 0.0),
    # the paper, section 3.3: K_x <= l / 2W (and K_y <= l / 2L) keeps the tips in [0, l]; the
    # paper's cells (section 7: l = 100 cm, W = L = 200 cm) give the largest such gain 0.25
    ("controller.Kx", 100.0 / (2 * 200.0), 0.0),
    ("controller.Ky", 100.0 / (2 * 200.0), 0.0),
    # the paper, eq. 17: no velocity term (it "may be augmented"), no feedback of the actual dZ,
    # no target box, no exit tilt, no look-ahead (docs/controllers.md: 0 is the paper's laws)
    ("controller.Dx", 0.0, 0.0),
    ("controller.Dy", 0.0, 0.0),
    ("controller.Fx", 0.0, 0.0),
    ("controller.Fy", 0.0, 0.0),
    ("controller.band", 0.0, 0.0),
    ("controller.exit_tilt", 0.0, 0.0),
    ("controller.predict", 0.0, 0.0),
    ("controller.shape", 0, 0),
    # the paper's simulation reads the objects' states: no camera model, no noise
    ("measurement.rate_hz", 0.0, 0.0),
    ("measurement.noise", 0.0, 0.0),
    # the paper's ideal actuators again: the firmware model's slew and resolution off
    ("actuators.slew", 0.0, 0.0),
    ("actuators.resolution", 0.0, 0.0),
    # the prototype (hardware/prototype.toml): one RC pulse frame of frame_us = 20000 µs per tick
    ("actuators.update_period", 20000e-6, 1e-15),
    # physics: the default gravity 9.81 is in m/s², so the default length unit is the metre,
    # SI's (the paper's units are cm with the same 9.81, docs/scenarios.md)
    ("units", "SI", None),
    ("length_unit", "m", None),
    # the paper, section 7: "20 initial locations randomly positioned": anywhere on a cell,
    # no margin kept free
    ("objects.margin", 0.0, 0.0),
    # the paper, eq. 4: the actuators move continuously (a lag), so the heights move within a
    # step ('moving'), not held between steps
    ("plant.surface", "moving", None),
    # docs/metrics.md: the single-cell goal radius is a share of the cell unless given: the
    # field's 0 means "not given" (the share itself: test_the_derived_defaults_...)
    ("controller.target_tolerance", 0.0, 0.0),
]


@pytest.mark.parametrize("key, expected, tol", DEFAULTS, ids=[d[0] for d in DEFAULTS])
def test_scenario_defaults_are_the_stated_facts(key, expected, tol):
    """A scenario giving only the required fields gets the stated value (within ``tol``;
    names and integers exactly)."""
    got = validate_scenario(_minimal())[key]
    if tol is None or isinstance(expected, int):
        assert got == expected
    else:
        assert got == pytest.approx(expected, rel=0, abs=tol)


def test_the_default_run_outlasts_the_papers_slowest_law():
    """The paper, section 7: the funnel converges in about 200 s, the slowest of its three
    laws; a default run stops after it (a fact pins the stop time from below only)."""
    assert validate_scenario(_minimal())["run.stop_time"] >= 200.0


# --- the FMUs' start values of the parameters the scenario does not set directly ----------
#: (block, variable, expected start), the source in a comment
STARTS = [
    # the reference cell C(1, 1), the one cell every surface has; no exit (surface.exits
    # defaults to none)
    (ControllerBlock, "Ir", 1), (ControllerBlock, "Jr", 1), (ControllerBlock, "exit_side", 0),
    # the track law's designed extras (docs/control.md, "Far-field approach") off, the edge
    # gain neutral (a factor of 1): an FMU built without a design runs the plain law
    (ControllerBlock, "boost", 0.0), (ControllerBlock, "boost_rate", 0.0),
    (ControllerBlock, "boost_from", 0.0), (ControllerBlock, "edge_gain", 1.0),
    (ControllerBlock, "plan", 0.0),
    # the paper's 11 Hz (section 6) as the controller's period, the wave law's code (2)
    (ControllerBlock, "period", 1.0 / 11.0), (ControllerBlock, "law", 2),
]


@pytest.mark.parametrize("block, name, expected", STARTS, ids=[f"{b.__name__}.{n}" for b, n, _ in STARTS])
def test_fmu_start_values_are_the_stated_facts(block, name, expected):
    """The block's declared start value, exactly (the 17-digit XML writes it back exactly)."""
    starts = {v.name: v.start for v in block(STRUCTURE).vars}
    assert starts[name] == expected


# --- bounds: (scenario key or (component, FMI name), legal values, illegal values) ---------
SI_LENGTHS = ([2.0, 200.0, 0.25, 250.0, 1e-3], [0.0, -0.1, -2.0])
RANGES = [
    # the paper, section 7: surfaces S(5, 6) and S(1, 10); a surface has at least one cell
    ("surface.cols", [1, 5, 10], [0, -1]),
    ("surface.rows", [1, 6, 10], [0, -1]),
    # the paper, section 7: 20 objects (and the single track's one a cell); a run has at least one
    ("objects.count", [1, 10, 20], [0, -1]),
    # physics: a cell and a stroke have positive size (the paper's 200 cm, 100 cm; the
    # prototype's 250 mm cells and 100 mm stroke; in m, cm and mm)
    ("surface.W", *SI_LENGTHS), ("surface.L", *SI_LENGTHS), ("surface.stroke", [1.0, 100.0, 0.1], [0.0, -1.0]),
    (("plant", "W"), *SI_LENGTHS), (("actuators", "stroke"), [1.0, 100.0, 0.1], [0.0, -1.0]),
    # geometry: a margin of half a cell on each side leaves no room (docs/scenarios.md: < 0.5)
    ("objects.margin", [0.0, 0.25, 0.49], [-0.1, 0.5, 0.6]),
    # physics: a mass is positive (the paper's 1 kg; a 10 g hemisphere)
    ("objects.mass", [1.0, 0.01], [0.0, -1.0]),
    # physics: viscous friction dissipates: b >= 0 (0: none, the paper's 0.1)
    ("objects.b", [0.0, 0.1, 5.0], [-0.1, -1.0]),
    # physics: gravity points down and is positive: 9.81 m/s², 981 cm/s², 9810 mm/s²
    ("objects.g", [9.81, 981.0, 9810.0], [0.0, -9.81]),
    # physics: Coulomb coefficients are >= 0 (0.3 plastic, 1.5 rubber on rubber)
    ("objects.mu_s", [0.0, 0.3, 1.5], [-0.1, -1.0]),
    ("objects.mu_k", [0.0, 0.3, 1.5], [-0.1, -1.0]),
    # a step is positive (docs/physics.md runs h_max = 4 ms)
    ("objects.h_max", [1e-3, 4e-3], [0.0, -1e-3]),
    # physics: a radius is >= 0 (0: points, the paper's)
    ("objects.radius", [0.0, 0.02], [-0.01, -1.0]),
    # physics: restitution in [0, 1]: above 1 an impact creates energy, below 0 it passes through
    ("plant.restitution", [0.0, 0.5, 1.0], [-0.1, -1.0, 1.1, 1.5]),
    ("plant.landing_restitution", [0.0, 0.5, 1.0], [-0.1, -1.0, 1.1, 1.5]),
    (("plant", "restitution"), [0.0, 1.0], [-0.1, 1.1]),
    # the paper, eq. 4: tau is positive, or 0 for its ideal actuators (docs/control.md runs 0.3 s)
    ("actuators.tau", [0.0, 0.05, 0.3], [-0.1, -5.0]),
    (("actuators", "tau"), [0.0, 0.3], [-0.1, -5.0]),
    (("controller", "tau"), [0.0, 0.3], [-0.1, -5.0]),
    # a speed limit is positive, or 0 for none (the L12-I's 23 mm/s: 0.023 m/s, 23 mm/s)
    ("actuators.v_max", [0.0, 0.023, 23.0], [-0.023, -1.0]),
    ("actuators.slew", [0.0, 0.02, 20.0], [-20.0, -1.0]),
    # heights are in [0, stroke]: a start below the actuator's zero is impossible (the
    # prototype's safe height 50 mm = 0.05 m)
    ("actuators.z_start", [0.0, 0.05], [-0.01, -1.0]),
    # the prototype's tick (20 ms) and resolution (0.1 mm); a tick is positive, a resolution >= 0
    ("actuators.update_period", [0.02, 0.5], [0.0, -0.02]),
    ("actuators.resolution", [0.0, 0.1, 1e-4], [-0.1, -1.0]),
    # the exits of a cell: 0 none, 1 W, 2 E, 3 S, 4 N (docs/controllers.md)
    (("controller", "exit_side"), [0, 1, 2, 3, 4], [-1, 5]),
    # the paper, section 5.2: a, b >= 0 with a + b = 1 (section 7 sets them to 0 or 1)
    ("controller.a", [0.0, 0.5, 1.0], [-0.1, 1.1, 2.0]),
    # the paper, section 6: 11 Hz; a rate is positive (docs/hil.md's 7 Hz)
    ("controller.rate_hz", [11.0, 7.0, 1.0], [0.0, -11.0]),
    (("controller", "period"), [1.0 / 11.0, 1.0], [0.0, -0.1]),
    # the paper, eq. 17: K, M "positive constants" (0: the law off); the paper's K = 0.25
    ("controller.Kx", [0.0, 0.25, 2.0], [-0.25, -1.0]),
    ("controller.Ky", [0.0, 0.25, 2.0], [-0.25, -1.0]),
    ("controller.Mx", [0.0, 1.0, 200.0], [-1.0, -0.1]),
    ("controller.My", [0.0, 1.0, 200.0], [-1.0, -0.1]),
    # the paper, section 3.3: velocity feedback injects damping: D >= 0
    ("controller.Dx", [0.0, 0.5], [-0.5, -1.0]),
    ("controller.Dy", [0.0, 0.5], [-0.5, -1.0]),
    # fmus/controller/core.py: the laws get the share 1 - exit_tilt of the stroke; at 1 none
    ("controller.exit_tilt", [0.0, 0.5, 0.99], [-0.1, 1.0, 1.5]),
    # shares of the stroke (docs/controllers.md: beta = controller.blend)
    ("controller.blend", [0.0, 0.5, 1.0], [-0.1, 1.1, 2.0]),
    # a look-ahead looks ahead (docs/controllers.md, seconds)
    ("controller.predict", [0.0, 2.0], [-1.0, -0.1]),
    # a radius and a half-width are >= 0; the feedbacks F take either sign
    ("controller.target_tolerance", [0.0, 0.04], [-0.01, -1.0]),
    ("controller.band", [0.0, 0.1], [-0.1, -1.0]),
    ("controller.Fx", [-0.5, 0.0, 0.5], [math.inf, math.nan]),
    ("controller.Fy", [-0.5, 0.0, 0.5], [math.inf, math.nan]),
    # the track law's designed extras: speeds, rates, distances, gains are >= 0; plan is 0..1
    (("controller", "boost"), [0.0, 1.0], [-1.0, -0.1]),
    (("controller", "boost_rate"), [0.0, 1.0], [-1.0, -0.1]),
    (("controller", "boost_from"), [0.0, 1.0], [-1.0, -0.1]),
    (("controller", "edge_gain"), [0.0, 1.0, 3.0], [-1.0, -0.1]),
    (("controller", "plan"), [0.0, 1.0], [-0.5, 1.5, 2.0]),
    # a switch: 0 or 1 (docs/controllers.md)
    ("controller.shape", [0, 1], [-1, 2]),
    # a camera: off (0) or a positive rate (30 Hz); a noise's standard deviation >= 0
    ("measurement.rate_hz", [0.0, 30.0], [-30.0, -1.0]),
    ("measurement.noise", [0.0, 0.001], [-0.001, -1.0]),
    # a run lasts: stop time > 0 (the paper's 200 s), hold time >= 0
    ("run.stop_time", [300.0, 1.0, 200.0], [0.0, -1.0]),
    ("run.hold_time", [0.0, 5.0], [-1.0, -0.5]),
    # counts of steps: at least 1
    ("run.plant_substeps", [1, 10], [0, -1]),
    ("run.record_every", [1, 10], [0, -1]),
    # "at rest" below a positive speed (docs/metrics.md: 0.02 m/s for 2 m cells)
    ("run.speed_bound", [0.02, 2.0], [0.0, -0.02]),
    # a layout seed is stored as a signed 64-bit integer (docs/outputs.md): 0 .. 2**63 - 1
    ("run.seed", [0, 1, 2**63 - 1], [-1, 2**63]),
    # snapshot times are after the start (docs/outputs.md)
    ("run.snapshots", [0.0, 10.0, 1e6], [-1.0, -0.5]),
]


def _refused(entry, v) -> bool:
    """Whether the table's own check refuses ``v`` (a scenario field's, or an FMI variable's)."""
    if isinstance(entry, tuple):
        try:
            table.check(*entry, v)
        except table.ParamError:
            return True
        return False
    return not table.in_range(table.row(entry), v)


@pytest.mark.parametrize("entry, legal, illegal", RANGES, ids=[str(r[0]) for r in RANGES])
def test_bounds_take_the_legal_values_and_refuse_the_illegal(entry, legal, illegal):
    """Each stated legal value passes, each stated illegal one is refused; for a scenario field
    with an FMI variable, the FMU's check agrees (its value converted: a rate's period)."""
    for v in legal:
        assert not _refused(entry, v), (entry, v)
    for v in illegal:
        assert _refused(entry, v), (entry, v)
    if isinstance(entry, str) and table.row(entry).fmi and not table.row(entry).codes:
        p = table.row(entry)
        for v in legal + illegal:
            if isinstance(v, float) and not math.isfinite(v) or (p.reciprocal and v == 0):
                continue
            fv = 1.0 / v if p.reciprocal else v
            assert _refused((p.to[0], p.fmi), fv) == (v in illegal), (entry, v)


@pytest.mark.parametrize("key, value, words", [
    ("objects.margin", 0.5, "objects.margin = 0.5 must be"),
    ("run.seed", -1, "run.seed = -1 must be"),
    ("run.snapshots", [0.0, -1.0], "-1.0 s is before the start"),
    ("actuators.tau", -0.1, "actuators.tau = -0.1 must be"),
])
def test_the_scenario_refuses_the_stated_illegal_values_naming_the_field(key, value, words):
    data = _minimal()
    sec, k = key.split(".")
    data.setdefault(sec, {})[k] = value
    with pytest.raises(ScenarioError, match=words.replace(".", r"\.").replace("[", r"\[")):
        validate_scenario(data)


# --- the named choices, as the docs list them ---------------------------------------------
CHOICES = [
    ("units", {"SI", "paper"}),
    ("length_unit", {"m", "cm", "mm"}),
    ("objects.layout", {"random_cover", "random", "cell_centres", "explicit"}),
    ("objects.shape", {"sphere", "box"}),
    # the paper's laws (section 5: funnel, distributed, wave; section 3.3: single cell) and the
    # project's two (docs/controllers.md: blend, track)
    ("controller.law", {"funnel", "distributed", "wave", "single_cell", "blend", "track"}),
    ("controller.design", {"auto", "none", "lqr"}),
    ("plant.model", {"physical", "paper", "mujoco"}),
    ("plant.crease", {"smooth", "inelastic"}),
    ("plant.surface", {"moving", "held"}),
    ("actuators.model", {"lag", "firmware"}),
    ("run.method", {"gauss-seidel", "jacobi"}),
]


@pytest.mark.parametrize("key, names", CHOICES, ids=[c[0] for c in CHOICES])
def test_named_choices_are_the_documented_ones(key, names):
    for n in names:
        assert table.in_range(table.row(key), n), (key, n)
    assert not table.in_range(table.row(key), "no such")


# --- the derived defaults: shares of the cell ----------------------------------------------
def test_the_derived_defaults_are_shares_of_the_smaller_cell_side():
    """docs/metrics.md: the single-cell target radius defaults to 2 % of the smaller cell side,
    the "at rest" speed bound to 1 % of it per second (0.02 m/s for 2 m cells; 2 cm/s for the
    paper's 200 cm cells); exact to 1e-12 relative."""
    from orchestrator.scenarios.metrics import default_speed_bound, default_target_tolerance

    assert default_speed_bound(2.0, 3.0) == pytest.approx(0.02, rel=1e-12)
    assert default_speed_bound(200.0, 200.0) == pytest.approx(2.0, rel=1e-12)
    assert default_target_tolerance(2.0, 3.0) == pytest.approx(0.04, rel=1e-12)
    assert default_target_tolerance(250.0, 200.0) == pytest.approx(4.0, rel=1e-12)


# --- issue 28's finite ranges: a documented convention, stated by hand ---------------------
#: the project's decision (issue 28, the table's header): lengths, masses, speeds and gains in
#: [1e-6, 1e6] (gravity to 1e16), times of the run to 1e9 s, internal steps and look-aheads to
#: 1e3 s, Coulomb coefficients to 1e3, rates at least 1e-3 Hz; both ends finite so that what is
#: derived stays finite. Not physics: a value just past an end is refused by decision.
CONVENTION = [
    ("surface.W", 1e6, 1.5e6), ("surface.L", 1e6, 1.5e6), ("surface.stroke", 1e6, 1.5e6),
    ("objects.mass", 1e6, 1.5e6), ("objects.b", 1e6, 1.5e6), ("objects.g", 1e16, 1.5e16),
    ("objects.mu_s", 1e3, 1.5e3), ("objects.mu_k", 1e3, 1.5e3), ("objects.h_max", 1e3, 1.5e3),
    ("objects.radius", 1e6, 1.5e6), ("actuators.tau", 1e6, 1.5e6), ("actuators.v_max", 1e6, 1.5e6),
    ("actuators.z_start", 1e6, 1.5e6), ("actuators.slew", 1e6, 1.5e6),
    ("actuators.update_period", 1e3, 1.5e3), ("actuators.resolution", 1e6, 1.5e6),
    ("controller.rate_hz", 1e6, 1.5e6), ("controller.Kx", 1e6, 1.5e6), ("controller.Ky", 1e6, 1.5e6),
    ("controller.Mx", 1e6, 1.5e6), ("controller.My", 1e6, 1.5e6), ("controller.Dx", 1e6, 1.5e6),
    ("controller.Dy", 1e6, 1.5e6), ("controller.predict", 1e3, 1.5e3),
    ("controller.target_tolerance", 1e6, 1.5e6), ("controller.Fx", 1e6, 1.5e6),
    ("controller.Fy", 1e6, 1.5e6), ("controller.band", 1e6, 1.5e6),
    ("measurement.rate_hz", 1e6, 1.5e6), ("measurement.noise", 1e6, 1.5e6),
    ("run.stop_time", 1e9, 1.5e9), ("run.hold_time", 1e9, 1.5e9), ("run.speed_bound", 1e6, 1.5e6),
]
#: the low ends of the convention: (key, smallest legal, a value below it that is refused)
CONVENTION_LOW = [
    ("surface.W", 1e-6, 5e-7), ("objects.mass", 1e-6, 5e-7), ("objects.g", 1e-6, 5e-7),
    ("objects.h_max", 1e-6, 5e-7), ("actuators.tau", 1e-6, 5e-7), ("actuators.v_max", 1e-6, 5e-7),
    ("actuators.slew", 1e-6, 5e-7), ("actuators.update_period", 1e-6, 5e-7),
    ("actuators.resolution", 1e-6, 5e-7), ("controller.rate_hz", 1e-3, 5e-4),
    ("measurement.rate_hz", 1e-3, 5e-4), ("controller.Fx", -1e6, -1.5e6), ("controller.Fy", -1e6, -1.5e6),
]


@pytest.mark.parametrize("key, top, past", CONVENTION, ids=[c[0] for c in CONVENTION])
def test_convention_issue_28_upper_ends(key, top, past):
    assert table.in_range(table.row(key), top) and not table.in_range(table.row(key), past)
    assert not table.in_range(table.row(key), 1e300)


@pytest.mark.parametrize("key, low, below", CONVENTION_LOW, ids=[c[0] for c in CONVENTION_LOW])
def test_convention_issue_28_lower_ends(key, low, below):
    assert table.in_range(table.row(key), low) and not table.in_range(table.row(key), below)

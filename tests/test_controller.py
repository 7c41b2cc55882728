"""Tier 1, controller core (docs/controllers.md): hand-computed multicell laws, constraint compliance
over random layouts, the sign-corrected single-cell law, the sampler.

Tolerances: 1e-12 on node heights (sums of <= 6 terms of size <= l = 1); hand-computed
values that are exact binary fractions are also exact in the code but are compared at 1e-12.
"""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import Grid, non_planarity
from fmus.controller.core import ControlParams, Sampler, command, distributed, funnel, occupied, single_cell, wave
from fmus.surface_plant import core as plant
from tests.conftest import T_MASK

TOL = 1e-12

# --- the paper's Figs. 7-12 situation on S(5,4), reference C(3,1), W = L = 2, l = 1, a = 0.6 ---
# objects in C(1,2), C(2,4), C(5,4), C(3,1); a fifth one in C(4,3) is inactive (delivered) and
# must be ignored. Occupied columns {1, 2, 3, 5}: C_l = {1, 2}, C_r = {5}; occupied rows
# {1, 2, 4}: R_d = {} (Jr = 1), R_u = {2, 4}. a·l = 0.6, b·l = 0.4.
G54 = Grid(5, 4, 2.0, 2.0)
X = np.array([1.0, 3.0, 9.5, 5.0, 7.0])
Y = np.array([3.0, 7.0, 6.5, 1.0, 5.0])
ACTIVE = np.array([True, True, True, True, False])
P54 = dict(Ir=3, Jr=1, stroke=1.0, a=0.6)

# each expected array is written row by row over Ia = 1..6, columns Ja = 1..5
EXPECTED = {
    # dZ1 = a·l/|C_l| = 0.3 on columns 1, 2; -a·l/|C_r| = -0.6 on column 5.
    # dZ2 = -b·l/|R_u| = -0.2 on rows 2, 4.
    # zc = [0.6, 0.3, 0, 0, 0, 0.6]; zr = [0, 0, 0.2, 0.2, 0.4]
    "distributed": ([0.3, 0.3, 0.0, 0.0, -0.6], [0.0, -0.2, 0.0, -0.2],
                    [[0.6, 0.6, 0.8, 0.8, 1.0],
                     [0.3, 0.3, 0.5, 0.5, 0.7],
                     [0.0, 0.0, 0.2, 0.2, 0.4],
                     [0.0, 0.0, 0.2, 0.2, 0.4],
                     [0.0, 0.0, 0.2, 0.2, 0.4],
                     [0.6, 0.6, 0.8, 0.8, 1.0]]),
    # dZ1 = a·l at min(C_l) = 1, -a·l at max(C_r) = 5; dZ2 = -b·l at max(R_u) = 4.
    # zc = [0.6, 0, 0, 0, 0, 0.6]; zr = [0, 0, 0, 0, 0.4]
    "wave": ([0.6, 0.0, 0.0, 0.0, -0.6], [0.0, 0.0, 0.0, -0.4],
             [[0.6, 0.6, 0.6, 0.6, 1.0],
              [0.0, 0.0, 0.0, 0.0, 0.4],
              [0.0, 0.0, 0.0, 0.0, 0.4],
              [0.0, 0.0, 0.0, 0.0, 0.4],
              [0.0, 0.0, 0.0, 0.0, 0.4],
              [0.6, 0.6, 0.6, 0.6, 1.0]]),
    # static funnel (occupancy ignored): a·l/(Ir-1) = 0.3 left, -a·l/(n-Ir) = -0.3 right;
    # rows 2..4 get -b·l/(m-Jr) = -2/15. zc = [0.6, 0.3, 0, 0, 0.3, 0.6]; zr = [0, 0, 2/15, 4/15, 0.4]
    "funnel": ([0.3, 0.3, 0.0, -0.3, -0.3], [0.0, -2 / 15, -2 / 15, -2 / 15],
               [[0.6, 0.6, 11 / 15, 13 / 15, 1.0],
                [0.3, 0.3, 13 / 30, 17 / 30, 0.7],
                [0.0, 0.0, 2 / 15, 4 / 15, 0.4],
                [0.0, 0.0, 2 / 15, 4 / 15, 0.4],
                [0.3, 0.3, 13 / 30, 17 / 30, 0.7],
                [0.6, 0.6, 11 / 15, 13 / 15, 1.0]]),
}


def test_occupancy_of_the_s54_layout():
    cols, rows = occupied(G54, X, Y, ACTIVE)
    assert cols.tolist() == [True, True, True, False, True]
    assert rows.tolist() == [True, True, False, True]


@pytest.mark.parametrize("law", sorted(EXPECTED))
def test_multicell_laws_hand_computed_s54(law):
    dz1_ref, dz2_ref, Z_ref = EXPECTED[law]
    p = ControlParams(law=law, **P54)
    Z, dz1, dz2 = command(G54, p, X, Y, active=ACTIVE)
    np.testing.assert_allclose(dz1, dz1_ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(dz2, dz2_ref, rtol=0, atol=TOL)
    assert Z.shape == (6, 5)
    np.testing.assert_allclose(Z, np.array(Z_ref), rtol=0, atol=TOL)


def test_wave_uses_min_of_lower_rows_and_max_of_upper():
    # S(3,3), reference C(2,2): objects in C(1,1) and C(3,3) -> dz1 = [a l, 0, -a l],
    # dz2 = [b l, 0, -b l]; zc = [a l, 0, 0, a l], zr = [b l, 0, 0, b l]
    g = Grid(3, 3)
    p = ControlParams(law="wave", Ir=2, Jr=2, stroke=1.0, a=0.75)
    Z, dz1, dz2 = command(g, p, [0.5, 2.5], [0.5, 2.5])
    np.testing.assert_allclose(dz1, [0.75, 0.0, -0.75], rtol=0, atol=TOL)
    np.testing.assert_allclose(dz2, [0.25, 0.0, -0.25], rtol=0, atol=TOL)
    zc, zr = np.array([0.75, 0, 0, 0.75]), np.array([0.25, 0, 0, 0.25])
    np.testing.assert_allclose(Z, zc[:, None] + zr[None, :], rtol=0, atol=TOL)


def _random_layouts(count, seed=7):
    rng = np.random.default_rng(seed)
    for k in range(count):
        if k % 4 == 3:
            grid = Grid(3, 2, 0.25, 0.25, T_MASK)
        else:
            n, m = (int(v) for v in rng.integers(1, 9, size=2))
            mask = rng.random((n, m)) < 0.8
            if not mask.any():
                mask[rng.integers(n), rng.integers(m)] = True
            grid = Grid(n, m, float(rng.uniform(0.5, 3)), float(rng.uniform(0.5, 3)), mask)
        I, J = grid.cells[rng.integers(len(grid.cells))]
        K = int(rng.integers(1, 25))
        cells = [grid.cells[i] for i in rng.integers(len(grid.cells), size=K)]
        x = np.array([(c[0] - rng.random()) * grid.W for c in cells])
        y = np.array([(c[1] - rng.random()) * grid.L for c in cells])
        p = dict(Ir=I, Jr=J, stroke=float(rng.uniform(0.05, 2.0)), a=float(rng.random()))
        yield grid, p, x, y, rng.random(K) < 0.8


@pytest.mark.parametrize("law", ["funnel", "distributed", "wave", "blend"])
def test_multicell_surfaces_are_constraint_compliant(law):
    count = 0
    for grid, pd, x, y, active in _random_layouts(300):
        p = ControlParams(law=law, **pd)
        p.validate(grid)
        Z, dz1, dz2 = command(grid, p, x, y, active=active)
        # every cell flat (eq. 3), including absent ones: the surface is separable
        assert non_planarity(Z).max() <= TOL
        # reference cell level at 0: its 4 corners
        Ir, Jr = p.Ir, p.Jr
        corners = Z[Ir - 1:Ir + 1, Jr - 1:Jr + 1]
        assert np.abs(corners).max() <= TOL
        # every existing tip in [0, l]
        tips = Z[grid.node_mask]
        assert tips.min() >= -TOL and tips.max() <= p.stroke + TOL
        count += 1
    assert count == 300


def test_single_cell_sign_tips_and_saturation():
    p = ControlParams(law="single_cell", stroke=1.0, Kx=0.25, Ky=0.5, Mx=1.0, My=1.0,
                      xr=0.5, yr=0.5)
    # displaced +x by 0.2 and -y by 0.1: dZ1 = -Kx·0.2 = -0.05 < 0, dZ2 = +Ky·0.1 = 0.05
    Z = single_cell(p, [0.7], [0.4], [0.0], [0.0])
    d1, d2 = -0.05, 0.05
    ref = np.array([[0.5 + d1 / 2 + d2 / 2, 0.5 + d1 / 2 - d2 / 2],    # Z1 (1,1), Z4 (1,2)
                    [0.5 - d1 / 2 + d2 / 2, 0.5 - d1 / 2 - d2 / 2]])   # Z2 (2,1), Z3 (2,2)
    np.testing.assert_allclose(Z, ref, rtol=0, atol=1e-15)
    assert Z[0, 0] - Z[1, 0] == pytest.approx(d1, abs=1e-15)
    assert Z[0, 0] - Z[0, 1] == pytest.approx(d2, abs=1e-15)
    assert non_planarity(Z)[0, 0] <= 1e-15
    # the surface accelerates the object back towards the reference point: ax < 0, ay > 0
    model = plant.PlantModel(Grid(1, 1, 1.0, 1.0), plant.PlantParams(b=0.0))
    s = plant.initial_state(model, [0.7], [0.4])
    ax, ay = plant.accelerations(model, Z, s)
    assert ax[0] < 0 and ay[0] > 0
    # command() reports the same differences
    Zc, c1, c2 = command(Grid(1, 1), p, [0.7], [0.4])
    np.testing.assert_allclose([c1[0], c2[0]], [d1, d2], rtol=0, atol=1e-15)


@pytest.mark.parametrize("x, y", [(1.0, 1.0), (0.0, 0.0), (1.0, 0.0), (0.0, 1.0)])
def test_single_cell_bounded_by_half_stroke(x, y):
    # huge gains: |dZ| is clipped to l/2 = 0.4 exactly, so tips stay in [0, l]
    p = ControlParams(law="single_cell", stroke=0.8, Kx=100.0, Ky=100.0, Mx=10.0, My=10.0,
                      Dx=3.0, Dy=3.0, xr=0.5, yr=0.5)
    Z = single_cell(p, [x], [y], [5.0], [-5.0])
    d1, d2 = Z[0, 0] - Z[1, 0], Z[0, 0] - Z[0, 1]
    assert abs(d1) == pytest.approx(0.4, abs=1e-15) and abs(d2) == pytest.approx(0.4, abs=1e-15)
    assert Z.min() >= -1e-15 and Z.max() <= 0.8 + 1e-15


def test_single_cell_velocity_feedback_damps():
    # at the reference point moving +x at 0.5: dZ1 = -Dx·vx = -0.1 (tilts against the motion)
    p = ControlParams(law="single_cell", Dx=0.2, Dy=0.0)
    Z = single_cell(p, [0.5], [0.5], [0.5], [0.0])
    assert Z[0, 0] - Z[1, 0] == pytest.approx(-0.1, abs=1e-15)


def test_laws_with_no_active_object():
    g = Grid(5, 4)
    cols, rows = occupied(g, [0.5], [0.5], [False])
    assert not cols.any() and not rows.any()
    p = ControlParams(law="wave", Ir=3, Jr=1)
    for law in (wave, distributed):
        d1, d2 = law(g, p, cols, rows)
        assert np.all(d1 == 0) and np.all(d2 == 0)
    f1, f2 = funnel(g, p)
    np.testing.assert_allclose(f1, [0.25, 0.25, 0, -0.25, -0.25], rtol=0, atol=TOL)


def test_sampler_fires_once_per_period():
    s = Sampler(1.0 / 11.0)
    h = 0.01
    fired = [k for k in range(100) if s.due(k * h)]
    # sample j is due at j/11: first step starting at or after it (t = k·0.01)
    expected = [int(np.ceil(j / 11 / h - 1e-9)) for j in range(11)]
    assert fired == expected
    # a step longer than a period samples once
    s2 = Sampler(0.1)
    assert [s2.due(t) for t in (0.0, 0.35, 0.36, 0.4)] == [True, True, False, True]


@pytest.mark.parametrize("kw, word", [(dict(Ir=6), "reference cell"), (dict(Jr=0), "reference cell"),
                                      (dict(stroke=0.0), "stroke"), (dict(a=1.5), r"\ba\b"),
                                      (dict(law="spiral"), "law"), (dict(Kx=-1.0), "Kx")])
def test_bad_control_params_name_the_parameter(kw, word):
    p = ControlParams(**{**dict(law="wave", Ir=3, Jr=1), **kw})
    with pytest.raises(ValueError, match=word):
        p.validate(Grid(5, 4))


@pytest.mark.parametrize("side", [1, 2, 3, 4])
@pytest.mark.parametrize("law", ["funnel", "distributed", "wave"])
def test_exit_tilt_keeps_cells_flat_and_tips_in_stroke(law, side):
    # the reference cell tilts towards its exit by exit_tilt·l: W -> Z1 - Z2 = -t·l,
    # E -> +t·l, S -> Z1 - Z4 = -t·l, N -> +t·l; all tips in [0, l] and the lowest at 0
    for grid, pd, x, y, active in _random_layouts(60, seed=side):
        p = ControlParams(law=law, exit_side=side, exit_tilt=0.3, **pd)
        Z, dz1, dz2 = command(grid, p, x, y, active=active)
        tilt = 0.3 * p.stroke
        ref = {1: (dz1, -tilt), 2: (dz1, tilt), 3: (dz2, -tilt), 4: (dz2, tilt)}[side]
        arr, val = ref
        idx = (p.Ir if side <= 2 else p.Jr) - 1
        assert arr[idx] == pytest.approx(val, abs=TOL)
        assert non_planarity(Z).max() <= TOL
        tips = Z[grid.node_mask]
        assert abs(tips.min()) <= TOL and tips.max() <= p.stroke + TOL


def test_blend_is_the_convex_combination_of_funnel_and_wave():
    """S(5,4), reference C(3,1), objects in columns 1, 2, 4 and rows 2, 3: beta = 0.25 of
    each side's stroke as the funnel, 0.75 as the wave (a = 0.6, l = 1)."""
    g = Grid(5, 4)
    x = [0.5, 1.5, 3.5]
    y = [1.5, 2.5, 1.5]
    p = ControlParams(law="blend", Ir=3, Jr=1, a=0.6, blend=0.25)
    Z, d1, d2 = command(g, p, x, y)
    # funnel: dz1 = [0.3, 0.3, 0, -0.3, -0.3], dz2 = [0, -0.4/3]*3 ; wave: dz1 = [0.6, 0, 0, 0, -0.6]
    # (max(C_r) = 4: column 5 unoccupied), dz2 = [0, 0, -0.4, 0] (max(R_u) = row 3)
    np.testing.assert_allclose(d1, [0.25 * 0.3 + 0.75 * 0.6, 0.25 * 0.3, 0.0,
                                    -0.25 * 0.3 - 0.75 * 0.6, -0.25 * 0.3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d2, [0.0, -0.25 * 0.4 / 3, -0.25 * 0.4 / 3 - 0.75 * 0.4,
                                    -0.25 * 0.4 / 3], rtol=0, atol=1e-15)
    assert Z.min() >= -1e-15 and Z.max() <= 1.0 + 1e-15


def test_predicted_occupancy_looks_ahead_by_predict_times_velocity():
    """S(5,4), reference C(3,1), W = L = 1: an object at x = 0.9 moving +x at 1 m/s lies in
    column 1 now and in column 2 after 0.5 s; with predict = 0.5 s the wave inclines column 2."""
    g = Grid(5, 4)
    now = ControlParams(law="wave", Ir=3, Jr=1, a=0.5)
    ahead = ControlParams(law="wave", Ir=3, Jr=1, a=0.5, predict=0.5)
    _, d_now, _ = command(g, now, [0.9], [0.5], [1.0], [0.0])
    _, d_ahead, _ = command(g, ahead, [0.9], [0.5], [1.0], [0.0])
    np.testing.assert_allclose(d_now, [0.5, 0, 0, 0, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d_ahead, [0, 0.5, 0, 0, 0], rtol=0, atol=1e-15)
    # the look-ahead is clipped to the surface: a fast object near the edge stays on the grid
    _, d_edge, _ = command(g, ahead, [4.9], [0.5], [10.0], [0.0])
    np.testing.assert_allclose(d_edge, [0, 0, 0, 0, -0.5], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="predict"):
        ControlParams(law="wave", Ir=3, Jr=1, predict=-1.0).validate(g)

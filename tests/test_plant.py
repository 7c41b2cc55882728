"""Tier 1, plant core (eq. 14, docs/physics.md): rest on a level surface, eq. 14 on a tilted
cell, energy, step-size independence, independent Euler cross-checks (of the paper's
horizontal model and of the 3-D model on a warped cell), barriers that cannot be tunnelled,
exits, Coulomb stiction (3-D, and the paper's horizontal variant).

Tolerances are stated per test; "exact" means bit-for-bit. The closed-form checks of the 3-D
model (walls, creases, flight, moving surface, disks) are in test_physics.py.
"""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import GeometryError, Grid, separable_heights
from fmus.surface_plant import core as P
from tests.conftest import T_MASK


def _state_vector(s):
    return np.concatenate([s.x, s.y, s.vx, s.vy])


def test_level_surface_leaves_objects_at_rest_exactly():
    g = Grid(5, 6, 2.0, 2.0)
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 10, 20), rng.uniform(0, 12, 20)
    m = P.PlantModel(g, P.PlantParams(b=0.1))
    Z = np.full((6, 7), 0.37)
    s = P.initial_state(m, x, y)
    for k in range(10):
        P.step(m, s, Z, k * 0.5, 0.5)
    np.testing.assert_array_equal(s.x, x)
    np.testing.assert_array_equal(s.y, y)
    assert np.all(s.vx == 0) and np.all(s.vy == 0)
    # also with Coulomb friction and on the T outline
    mt = P.PlantModel(Grid(3, 2, 0.25, 0.25, T_MASK), P.PlantParams(mu_s=0.2, mu_k=0.1))
    st = P.initial_state(mt, [0.375, 0.1, 0.7], [0.1, 0.4, 0.3])
    P.step(mt, st, np.full((4, 3), 0.05), 0.0, 0.1)
    np.testing.assert_array_equal(st.x, [0.375, 0.1, 0.7])
    np.testing.assert_array_equal(st.vy, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("dz1, dz2", [(0.3, 0.2), (-0.5, 0.1), (0.05, -0.7), (-0.2, -0.2)])
def test_tilted_cell_acceleration_is_eq_14_and_downhill(dz1, dz2):
    W, L, gr = 2.0, 1.5, 9.81
    m = P.PlantModel(Grid(1, 1, W, L), P.PlantParams(g=gr, b=0.0))
    Z = separable_heights([dz1], [dz2], 1, 1) + 1.0
    s = P.initial_state(m, [0.7, 1.3], [0.4, 1.1])
    ax, ay = P.accelerations(m, Z, s)
    theta = np.arctan(dz1 / W)
    phi = np.arctan(-(dz2 / L) * np.cos(theta))
    ax_ref = gr * np.cos(theta) * np.cos(phi) ** 2 * np.sin(theta)
    ay_ref = -gr * np.cos(theta) * np.cos(phi) * np.sin(phi)
    np.testing.assert_allclose(ax, ax_ref, rtol=1e-13, atol=0)
    np.testing.assert_allclose(ay, ay_ref, rtol=1e-13, atol=0)
    # downhill: Z1 > Z2 -> +x, Z1 > Z4 -> +y
    assert np.all(np.sign(ax) == np.sign(dz1)) and np.all(np.sign(ay) == np.sign(dz2))
    # and the motion from rest over a short step (no wall reached) is x0 + a t²/2 (1e-12)
    t = 0.05
    P.step(m, s, Z, 0.0, t)
    np.testing.assert_allclose(s.x, [0.7, 1.3] + 0.5 * ax_ref * t * t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.vy, ay_ref * t, rtol=0, atol=1e-12)


def test_viscous_friction_closed_form():
    # level cell, b/m = 0.5: v = v0 e^{-ct}, x = x0 + v0 (1 - e^{-ct})/c (1e-12)
    m = P.PlantModel(Grid(1, 1, 100.0, 100.0), P.PlantParams(b=1.0, mass=2.0))
    s = P.initial_state(m, [10.0], [50.0], [3.0], [0.0])
    P.step(m, s, np.zeros((2, 2)), 0.0, 2.0)
    assert s.vx[0] == pytest.approx(3.0 * np.exp(-1.0), abs=1e-12)
    assert s.x[0] == pytest.approx(10.0 + 3.0 * (1 - np.exp(-1.0)) / 0.5, abs=1e-12)


@pytest.mark.parametrize("model, dz2", [("paper", 0.0), ("physical", 0.0), ("physical", 0.25)])
def test_frictionless_cell_with_barriers_conserves_energy(model, dz2):
    # tilt along x only: the paper's flip of vx or vy leaves ż = gx·vx unchanged in size; the
    # 3-D impact conserves energy on a two-axis tilt as well
    m = P.PlantModel(Grid(1, 1, 2.0, 1.5), P.PlantParams(b=0.0, model=model))
    Z = separable_heights([0.3], [dz2], 1, 1) + 0.5
    s = P.initial_state(m, [0.3, 1.0, 1.9], [0.2, 0.7, 1.4], [1.3, -0.4, 0.0], [0.9, 2.1, -3.0])
    E0 = P.energy(m, Z, s)
    worst = 0.0
    for k in range(300):
        P.step(m, s, Z, k * 0.1, 0.1)
        worst = max(worst, float(np.abs(P.energy(m, Z, s) - E0).max()))
    assert s.impacts > 50  # the run does exercise the barriers
    assert worst <= 1e-9  # E0 ~ 6 (per unit mass): relative 2e-10


# a surface with crossings and bounces: S(3,2), mixed tilts, b = 0.1, 4 moving objects
_G32 = Grid(3, 2, 2.0, 2.0)
_Z32 = separable_heights([0.3, 0.0, -0.2], [0.0, -0.4], 2, 1)
_Z32 = _Z32 - _Z32.min()
_X0 = ([0.5, 3.1, 5.5, 1.0], [0.5, 3.3, 1.2, 3.9], [1.0, -2.0, 0.3, 0.0], [0.2, 1.5, -1.0, -3.0])


def _run(h, T, model="physical"):
    m = P.PlantModel(_G32, P.PlantParams(b=0.1, model=model))
    s = P.initial_state(m, *_X0)
    for k in range(int(round(T / h))):
        P.step(m, s, _Z32, k * h, h)
    return s


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_event_driven_result_does_not_depend_on_the_step(model):
    # 30 s with ~100 cell crossings and ~16 impacts (and flights over the ridges in the 3-D
    # model); the closed form is exact between events, so the final state agrees across
    # h = 0.001 .. 30 to 1e-9 (observed ~5e-12)
    ref = _run(0.001, 30.0, model)
    assert ref.events > 50 and ref.impacts > 5
    for h in (0.01, 0.1, 1.0, 30.0):
        s = _run(h, 30.0, model)
        np.testing.assert_allclose(_state_vector(s), _state_vector(ref), rtol=0, atol=1e-9)


def test_paper_model_against_independent_semi_implicit_euler():
    # the paper's horizontal model (crossings keep the horizontal velocity, walls flip one
    # component): one object, 5 s, a crossing and an impact; first-order Euler with reflection
    # at walls. Error at 1e-5 s observed 4.8e-6: bound 2e-5, and it must shrink ~10x from 1e-4 s.
    x0, y0, vx0, vy0, T = 0.5, 3.3, 1.0, 1.5, 5.0
    m = P.PlantModel(_G32, P.PlantParams(b=0.1, model="paper"))
    s = P.initial_state(m, [x0], [y0], [vx0], [vy0])
    P.step(m, s, _Z32, 0.0, T)
    assert s.events >= 3 and s.impacts >= 1
    ref = _state_vector(s)
    Z = _Z32.tolist()

    def euler(dt):
        x, y, vx, vy = x0, y0, vx0, vy0
        for _ in range(int(round(T / dt))):
            i, j = min(max(int(x // 2.0), 0), 2), min(max(int(y // 2.0), 0), 1)
            sx, sy = (Z[i][j] - Z[i + 1][j]) / 2.0, (Z[i][j] - Z[i][j + 1]) / 2.0
            den = 1.0 + sx * sx + sy * sy
            vx += dt * (9.81 * sx / den - 0.1 * vx)
            vy += dt * (9.81 * sy / den - 0.1 * vy)
            x += dt * vx
            y += dt * vy
            if x < 0.0:
                x, vx = -x, -vx
            elif x > 6.0:
                x, vx = 12.0 - x, -vx
            if y < 0.0:
                y, vy = -y, -vy
            elif y > 4.0:
                y, vy = 8.0 - y, -vy
        return np.array([x, y, vx, vy])

    e4 = np.abs(euler(1e-4) - ref).max()
    e5 = np.abs(euler(1e-5) - ref).max()
    assert e5 <= 2e-5
    assert e5 <= e4 / 5


@pytest.mark.parametrize("mask", [None, T_MASK], ids=["S32", "T"])
def test_no_tunnelling_at_huge_steps(mask):
    g = Grid(3, 2, 0.25, 0.25, mask)
    m = P.PlantModel(g, P.PlantParams(b=0.1))
    rng = np.random.default_rng(11)
    cells = [g.cells[i] for i in rng.integers(len(g.cells), size=8)]
    x = np.array([(c[0] - rng.random()) * 0.25 for c in cells])
    y = np.array([(c[1] - rng.random()) * 0.25 for c in cells])
    # flat cells with slopes up to 8, then warped cells with slopes up to 12
    surfaces = [(separable_heights([1.0, -2.0, 1.5], [-1.2, 0.8], 2, 1), (0.5, 3.0)),
                (rng.uniform(0, 3, (4, 3)), (0.3, 1.0))]
    for Z, steps in surfaces:
        for h in steps:
            s = P.initial_state(m, x, y, rng.uniform(-5, 5, 8), rng.uniform(-5, 5, 8))
            for k in range(2):
                P.step(m, s, Z, k * h, h)
                assert g.inside(s.x, s.y).all(), (h, s.x, s.y)
                # the cell each object is attributed to is present and holds it
                assert g.mask[s.ci, s.cj].all()
                assert np.all((s.x >= s.ci * 0.25) & (s.x <= (s.ci + 1) * 0.25))
            assert s.impacts > 0


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_warped_cell_result_does_not_depend_on_the_step(model):
    # internal steps of h_max = 1e-3 on a non-flat cell: one call of 1 s equals 1000 calls
    # of 1 ms (to 1e-12; the same internal steps), i.e. no time is lost per call
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0), P.PlantParams(b=0.0, model=model))
    Zw = np.array([[0.0, 0.0], [0.0, 1.0]])
    a = P.initial_state(m, [5.0], [5.0], [1.0], [0.0])
    P.step(m, a, Zw, 0.0, 1.0)
    b = P.initial_state(m, [5.0], [5.0], [1.0], [0.0])
    for k in range(1000):
        P.step(m, b, Zw, k * 1e-3, 1e-3)
    np.testing.assert_allclose(_state_vector(a), _state_vector(b), rtol=0, atol=1e-12)
    assert abs(a.x[0] - 5.0) > 0.5  # it did move for the whole second


def _t_exit_model(lo, hi, b=0.0):
    g = Grid(3, 2, 0.25, 0.25, T_MASK)
    return P.PlantModel(g, P.PlantParams(b=b), (P.Exit(2, 1, "S", lo, hi),))


def test_exit_delivers_and_records_time():
    # C(2,1) tilted south (Z1 - Z4 = -0.02 over L = 0.25): ay = g·sy/(1 + sy²), sy = -0.08;
    # from rest at y0 = 0.125 the object reaches y = 0 at t = sqrt(2 y0/|ay|) (1e-9)
    m = _t_exit_model(0.25, 0.75)
    Z = np.zeros((4, 3))
    Z[:, 1:] = 0.02
    s = P.initial_state(m, [0.375], [0.125])
    sy = -0.02 / 0.25
    ay = 9.81 * sy / (1 + sy * sy)
    t_ref = np.sqrt(2 * 0.125 / abs(ay))
    for k in range(10):
        P.step(m, s, Z, k * 0.1, 0.1)
    assert not s.active[0]
    assert s.t_delivered[0] == pytest.approx(t_ref, abs=1e-9)
    assert s.y[0] == 0.0 and s.impacts == 0
    x_after = s.x.copy()
    P.step(m, s, Z, 1.0, 0.1)  # a delivered object no longer moves
    np.testing.assert_array_equal(s.x, x_after)


def test_closed_part_of_an_exit_side_is_a_barrier():
    # same tilt, the object at x fraction 0.2 of the side, the exit opens 0.25..0.75 only
    m = _t_exit_model(0.25, 0.75)
    Z = np.zeros((4, 3))
    Z[:, 1:] = 0.02
    s = P.initial_state(m, [0.25 + 0.05], [0.125])
    for k in range(10):
        P.step(m, s, Z, k * 0.1, 0.1)
    assert s.active[0] and np.isnan(s.t_delivered[0])
    assert s.impacts >= 1 and 0.0 <= s.y[0] <= 0.25


def test_exit_not_on_the_outline_is_refused():
    g = Grid(3, 2, 0.25, 0.25, T_MASK)
    with pytest.raises(GeometryError, match=r"exits\[0\]"):
        P.PlantModel(g, P.PlantParams(), (P.Exit(2, 1, "N"),))  # C(2,2) lies north


@pytest.mark.parametrize("model", ["physical", "paper"])
@pytest.mark.parametrize("slope, moves", [(0.29, False), (0.30, False), (0.31, True), (0.6, True)])
def test_coulomb_stiction(slope, moves, model):
    # mu_s = 0.3, mu_k = 0.2: at rest while |grad z| = tan(alpha) <= mu_s; above it slides
    # down the fall line with g(sin a - mu_k cos a) along the incline, i.e. horizontally
    # a = g (s - mu_k)/(1 + s²) (2.885 at s = 0.6); the paper model's mu_k·g·cos(a) along the
    # horizontal velocity gives g s/(1+s²) - mu_k g/sqrt(1+s²) (2.646). x - x0 = a t²/2 (1e-12)
    mu_s, mu_k, gr, t = 0.3, 0.2, 9.81, 0.5
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0),
                     P.PlantParams(g=gr, b=0.0, mu_s=mu_s, mu_k=mu_k, model=model))
    Z = separable_heights([slope * 10.0], [0.0], 1, 1) + 5.0
    s = P.initial_state(m, [1.0], [5.0])
    for k in range(5):
        P.step(m, s, Z, k * t / 5, t / 5)
    if not moves:
        assert s.x[0] == 1.0 and s.vx[0] == 0.0
    else:
        alpha = np.arctan(slope)
        a = gr * (np.sin(alpha) - mu_k * np.cos(alpha)) * np.cos(alpha)
        if model == "paper":
            a = gr * slope / (1 + slope ** 2) - mu_k * gr / np.sqrt(1 + slope ** 2)
        assert s.x[0] - 1.0 == pytest.approx(0.5 * a * t * t, abs=1e-12)
        assert s.vx[0] == pytest.approx(a * t, abs=1e-12)
    assert s.y[0] == 5.0


def test_coulomb_friction_stops_a_sliding_object_on_a_level_cell():
    # v0 = 1, deceleration mu_k g: stops after v0²/(2 mu_k g) and stays (1e-12; the 3-D model
    # ends its last internal step at the stop)
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0), P.PlantParams(b=0.0, mu_s=0.3, mu_k=0.2))
    s = P.initial_state(m, [1.0], [5.0], [1.0], [0.0])
    for k in range(20):
        P.step(m, s, np.zeros((2, 2)), k * 0.1, 0.1)
    assert s.vx[0] == 0.0
    assert s.x[0] - 1.0 == pytest.approx(1.0 / (2 * 0.2 * 9.81), abs=1e-12)


def test_bad_positions_and_params():
    m = P.PlantModel(Grid(3, 2, 1.0, 1.0, T_MASK))
    with pytest.raises(GeometryError, match=r"obj\[2\]"):
        P.initial_state(m, [1.5, 0.5], [0.5, 0.5])  # C(1,1) is absent
    with pytest.raises(ValueError, match=r"obj\[1\]\.x"):
        P.initial_state(m, [np.nan], [0.5])
    for kw, word in ((dict(g=0.0), "g"), (dict(b=-0.1), "b"), (dict(mass=0.0), "mass"),
                     (dict(mu_s=0.1, mu_k=0.2), "mu_k")):
        with pytest.raises(ValueError, match=word):
            P.PlantParams(**kw)


@pytest.mark.parametrize("model", ["physical", "paper"])
def test_warped_cell_against_independent_euler(model):
    # bilinear patch (non-planarity 0.7), b = 0.1, 1 s, no wall reached. Reference: a 1e-5 s
    # semi-implicit Euler of the hand-derived equation a = -(g + vᵀHv)·∇f/(1 + |∇f|²) - c·v,
    # vᵀHv = 2·f_xy·vx·vy (the paper model omits vᵀHv). The 3-D model integrates with RK4
    # (observed 5e-6, Euler's own error): bound 3e-5; the paper model freezes the gradient over
    # 1 ms (first order, observed 1.3e-4): bound 3e-4.
    W = L = 4.0
    Zw = np.array([[0.0, 0.3], [0.2, 1.2]])
    m = P.PlantModel(Grid(1, 1, W, L), P.PlantParams(b=0.1, h_max=1e-3, model=model))
    s = P.initial_state(m, [1.5], [2.0], [0.5], [0.0])
    P.step(m, s, Zw, 0.0, 1.0)
    z1, z2, z3, z4 = 0.0, 0.2, 1.2, 0.3
    fxy = (z1 - z2 + z3 - z4) / (W * L) if model == "physical" else 0.0
    x, y, vx, vy, dt = 1.5, 2.0, 0.5, 0.0, 1e-5
    for _ in range(100000):
        u, v = x / W, y / L
        gx = ((z2 - z1) * (1 - v) + (z3 - z4) * v) / W
        gy = ((z4 - z1) * (1 - u) + (z3 - z2) * u) / L
        den = 1.0 + gx * gx + gy * gy
        geff = 9.81 + 2 * fxy * vx * vy
        vx += dt * (-geff * gx / den - 0.1 * vx)
        vy += dt * (-geff * gy / den - 0.1 * vy)
        x += dt * vx
        y += dt * vy
    assert s.events == 0
    tol = 3e-5 if model == "physical" else 3e-4
    np.testing.assert_allclose(_state_vector(s), [x, y, vx, vy], rtol=0, atol=tol)

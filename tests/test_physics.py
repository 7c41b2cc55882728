"""Closed-form checks of the 3-D plant model (docs/physics.md), each reference derived by hand
with 3-D vectors (cross products, the incline's own axes), independent of the plant's
horizontal-coordinate formulas: Coulomb sliding, energy on a warped two-axis surface, wall
impacts, creases (smooth, inelastic, flight over a ridge), sliding along a crease, a moving
surface, colliding disks, exits that respect size, units, closed cell edges."""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import Grid, separable_heights
from fmus.controller.core import occupied
from fmus.surface_plant import core as P
from tests.conftest import T_MASK

G = 9.81


def _plane(W, L, gx, gy, n=1, m=1, base=5.0):
    """Node heights of one plane with floor gradient (gx, gy) over S(n, m)."""
    xs = np.arange(n + 1)[:, None] * W
    ys = np.arange(m + 1)[None, :] * L
    return base + gx * xs + gy * ys


def _normal(gx, gy):
    n = np.array([-gx, -gy, 1.0])
    return n / np.linalg.norm(n)


def _run(m, s, Z, T, h):
    for k in range(int(round(T / h))):
        P.step(m, s, Z, k * h, h)
    return s


# --- friction -----------------------------------------------------------------------------------
@pytest.mark.parametrize("v0", [0.0, 0.8])
def test_coulomb_sliding_on_a_two_axis_plane(v0):
    """From rest (or moving down the fall line) on a plane of slope tan(a) = |grad f|: along
    the incline s = v0_3D t + g (sin a - mu_k cos a) t²/2; the floor position moves by
    s cos(a) down the gradient. After 1 s within 1e-6 relative of the distance."""
    gx, gy, mu = -0.35, 0.25, 0.2
    m = P.PlantModel(Grid(1, 1, 20.0, 20.0), P.PlantParams(b=0.0, mu_s=0.3, mu_k=mu))
    Z = _plane(20.0, 20.0, gx, gy)
    alpha = np.arctan(np.hypot(gx, gy))
    down = -np.array([gx, gy]) / np.hypot(gx, gy)
    vh = v0 * np.cos(alpha) * down  # floor velocity of a 3-D speed v0 down the fall line
    s = P.initial_state(m, [5.0], [12.0], [vh[0]], [vh[1]])
    _run(m, s, Z, 1.0, 0.1)
    dist = v0 * 1.0 + 0.5 * G * (np.sin(alpha) - mu * np.cos(alpha)) * 1.0
    ref = np.array([5.0, 12.0]) + dist * np.cos(alpha) * down
    got = np.array([s.x[0], s.y[0]])
    assert np.linalg.norm(got - ref) <= 1e-6 * dist * np.cos(alpha)


# --- energy ---------------------------------------------------------------------------------------
def test_frictionless_energy_over_100_s_on_a_warped_two_axis_bowl():
    """Four warped cells around a low centre node (valley creases), walls at restitution 1:
    100 s of crossings and bounces; relative energy drift <= 1e-6 (observed ~1e-12)."""
    g = Grid(2, 2, 1.0, 1.0)
    Z = np.array([[0.30, 0.22, 0.35], [0.18, 0.0, 0.25], [0.40, 0.20, 0.33]])
    assert np.abs(Z[:-1, :-1] - Z[1:, :-1] + Z[1:, 1:] - Z[:-1, 1:]).min() > 0.01  # warped
    m = P.PlantModel(g, P.PlantParams(b=0.0, h_max=4e-3))
    s = P.initial_state(m, [0.3, 1.6], [0.4, 0.5], [0.4, -0.3], [0.1, 0.5])
    E0 = P.energy(m, Z, s)
    worst = 0.0
    for k in range(100):
        P.step(m, s, Z, float(k), 1.0)
        worst = max(worst, float(np.max(np.abs(P.energy(m, Z, s) - E0) / E0)))
    assert s.events >= 100 and s.impacts >= 5 and s.flights == 0
    assert worst <= 1e-6


def _wall_reference(gx, gy, v):
    """3-D reflection at a wall x = const: the wall's line in the plane is N x e_x; the in-plane
    normal to it, m = t x N, has its velocity component reversed."""
    N = _normal(gx, gy)
    t = np.cross(N, [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    mvec = np.cross(t, N)
    v3 = np.array([v[0], v[1], gx * v[0] + gy * v[1]])
    return v3, mvec


@pytest.mark.parametrize("e", [1.0, 0.5])
def test_wall_impact_on_a_two_axis_tilt(e):
    """Constant acceleration a = -g grad f/(1+|grad f|²) to the east wall, the in-plane normal
    component reversed and scaled by e (3-D), then constant acceleration again: the state at
    T against that closed form (1e-9), and the energy lost = (1-e²)/2 (v·m)²."""
    W, L, gx, gy = 2.0, 3.0, -0.3, 0.2
    m = P.PlantModel(Grid(1, 1, W, L), P.PlantParams(b=0.0, restitution=e))
    Z = _plane(W, L, gx, gy)
    x0, v0 = np.array([1.0, 1.5]), np.array([0.5, 0.3])
    a = -G * np.array([gx, gy]) / (1 + gx * gx + gy * gy)
    # x(t) = x0 + v0 t + a t²/2 = W
    ti = max(np.roots([0.5 * a[0], v0[0], x0[0] - W]).real)
    vi = v0 + a * ti
    pi = x0 + v0 * ti + 0.5 * a * ti * ti
    v3, mvec = _wall_reference(gx, gy, vi)
    v3r = v3 - (1 + e) * (v3 @ mvec) * mvec
    T = ti + 0.2
    s = P.initial_state(m, [x0[0]], [x0[1]], [v0[0]], [v0[1]])
    E0 = P.energy(m, Z, s)[0]
    P.step(m, s, Z, 0.0, T)
    dt = T - ti
    ref = pi + v3r[:2] * dt + 0.5 * a * dt * dt
    np.testing.assert_allclose([s.x[0], s.y[0]], ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose([s.vx[0], s.vy[0]], v3r[:2] + a * dt, rtol=0, atol=1e-9)
    assert P.energy(m, Z, s)[0] - E0 == pytest.approx(-(1 - e * e) / 2 * (v3 @ mvec) ** 2, abs=1e-9)
    assert s.impacts == 1
    # the paper's flip of vx does not conserve energy on a two-axis tilt
    mp = P.PlantModel(Grid(1, 1, W, L), P.PlantParams(b=0.0, model="paper"))
    sp = P.initial_state(mp, [x0[0]], [x0[1]], [v0[0]], [v0[1]])
    P.step(mp, sp, Z, 0.0, T)
    if e == 1.0:
        assert abs(P.energy(mp, Z, sp)[0] - E0) > 1e-3


# --- creases ------------------------------------------------------------------------------------
def _two_cells(gxA, gxB, gy, W=2.0, L=4.0):
    """S(2,1): cell A = C(1,1) with floor gradient (gxA, gy), B = C(2,1) with (gxB, gy),
    continuous along the line x = W."""
    Z = np.zeros((3, 2))
    for ja, y in enumerate((0.0, L)):
        Z[0, ja] = 5.0 + gy * y
        Z[1, ja] = Z[0, ja] + gxA * W
        Z[2, ja] = Z[1, ja] + gxB * W
    return Grid(2, 1, W, L), Z


def _to_line(x0, v0, gxA, gy, W):
    a = -G * np.array([gxA, gy]) / (1 + gxA ** 2 + gy ** 2)
    tc = max(np.roots([0.5 * a[0], v0[0], x0[0] - W]).real)
    return tc, x0 + v0 * tc + 0.5 * a * tc * tc, v0 + a * tc


@pytest.mark.parametrize("law", ["smooth", "inelastic"])
def test_concave_crease(law):
    """Valley crease: the 3-D velocity keeps its component along the line; 'smooth' turns the
    across component into plane B keeping its size (energy conserved), 'inelastic' removes the
    part normal to B (energy lost = (w·N_B)²/2). Then constant acceleration on B (1e-9)."""
    gxA, gxB, gy, W = -0.3, 0.25, 0.15, 2.0
    g, Z = _two_cells(gxA, gxB, gy, W)
    m = P.PlantModel(g, P.PlantParams(b=0.0, crease=law))
    x0, v0 = np.array([0.5, 1.0]), np.array([0.6, 0.4])
    tc, pc, vc = _to_line(x0, v0, gxA, gy, W)
    w = np.array([vc[0], vc[1], gxA * vc[0] + gy * vc[1]])
    NB = _normal(gxB, gy)
    el = np.array([0.0, 1.0, gy]) / np.hypot(1.0, gy)
    if law == "smooth":
        across = np.linalg.norm(w - (w @ el) * el)
        nB = np.cross(el, NB)  # in plane B, across the line, pointing +x
        nB *= np.sign(nB[0]) / np.linalg.norm(nB)
        w2 = (w @ el) * el + across * nB
        dE = 0.0
    else:
        w2 = w - (w @ NB) * NB
        dE = -0.5 * (w @ NB) ** 2
    assert abs(w2 @ NB) < 1e-12  # the reference lies in plane B
    aB = -G * np.array([gxB, gy]) / (1 + gxB ** 2 + gy ** 2)
    T = tc + 0.3
    s = P.initial_state(m, [x0[0]], [x0[1]], [v0[0]], [v0[1]])
    E0 = P.energy(m, Z, s)[0]
    P.step(m, s, Z, 0.0, T)
    dt = T - tc
    np.testing.assert_allclose([s.x[0], s.y[0]], pc + w2[:2] * dt + 0.5 * aB * dt * dt, atol=1e-9)
    np.testing.assert_allclose([s.vx[0], s.vy[0]], w2[:2] + aB * dt, atol=1e-9)
    assert P.energy(m, Z, s)[0] - E0 == pytest.approx(dE, abs=1e-9)
    assert s.ci[0] == 1 and s.flights == 0


def test_flight_over_a_ridge():
    """Ridge crease, object fast enough: it leaves A with its 3-D velocity, flies on a parabola
    (no friction in the air) and lands on B where z(t) meets plane B (a quadratic); landing at
    restitution 0 keeps the tangential part; then constant acceleration on B (1e-9)."""
    gxA, gxB, gy, W = 0.1, -0.4, 0.05, 2.0
    g, Z = _two_cells(gxA, gxB, gy, W, L=4.0)
    g = Grid(2, 1, W, 4.0)
    m = P.PlantModel(g, P.PlantParams(b=0.1))
    x0, v0 = np.array([0.5, 1.0]), np.array([3.0, 0.2])
    # in A with viscous friction: closed form per axis, p = p0 + (v0 + a/c)(1 - e^{-ct})/c - a t/c
    c = 0.1
    a = -G * np.array([gxA, gy]) / (1 + gxA ** 2 + gy ** 2)

    def pos(t):
        return x0 + (v0 - a / c) * (1 - np.exp(-c * t)) / c + a * t / c

    from scipy.optimize import brentq  # noqa: PLC0415 (scipy comes with python-control)
    tc = brentq(lambda t: pos(t)[0] - W, 0.0, 2.0, xtol=1e-15)
    pc = pos(tc)
    vc = (v0 - a / c) * np.exp(-c * tc) + a / c
    zc = 5.0 + gxA * W + gy * pc[1]
    vz = gxA * vc[0] + gy * vc[1]
    # land: zc + vz t - g t²/2 = zc + gxB vx t + gy vy t (plane B through the crossing point)
    tl = (vz - gxB * vc[0] - gy * vc[1]) / (0.5 * G)
    assert tl > 0.05  # a real flight
    pl = pc + vc * tl
    w = np.array([vc[0], vc[1], vz - G * tl])
    NB = _normal(gxB, gy)
    w2 = w - (w @ NB) * NB
    aB = -G * np.array([gxB, gy]) / (1 + gxB ** 2 + gy ** 2)
    T = tc + tl + 0.1
    s = P.initial_state(m, [x0[0]], [x0[1]], [v0[0]], [v0[1]])
    P.step(m, s, Z, 0.0, tc + 0.5 * tl)
    assert s.fly[0] and s.flights == 1
    assert s.z[0] == pytest.approx(zc + vz * 0.5 * tl - 0.5 * G * (0.5 * tl) ** 2, abs=1e-9)
    P.step(m, s, Z, tc + 0.5 * tl, T - tc - 0.5 * tl)
    assert not s.fly[0]
    dt = T - tc - tl
    vB = (w2[:2] - aB / c) * np.exp(-c * dt) + aB / c
    pB = pl + (w2[:2] - aB / c) * (1 - np.exp(-c * dt)) / c + aB * dt / c
    np.testing.assert_allclose([s.x[0], s.y[0]], pB, atol=1e-9)
    np.testing.assert_allclose([s.vx[0], s.vy[0]], vB, atol=1e-9)
    # the paper model keeps the horizontal velocity and never flies
    mp = P.PlantModel(g, P.PlantParams(b=0.1, model="paper"))
    sp = P.initial_state(mp, [x0[0]], [x0[1]], [v0[0]], [v0[1]])
    P.step(mp, sp, Z, 0.0, tc + 0.5 * tl)
    assert not sp.fly[0]


def test_resting_in_a_valley_crease_slides_with_the_line_slope():
    """An object at rest on a valley line x = W slides along it with g·s/(1+s²), s the line's
    slope (not the cell's g·gy/(1+gx²+gy²)): y(t) = y0 - a t²/2 over 1 s (1e-9)."""
    gxA, gxB, gy, W = -0.3, 0.3, 0.2, 2.0
    g, Z = _two_cells(gxA, gxB, gy, W, L=10.0)
    m = P.PlantModel(g, P.PlantParams(b=0.0))
    s = P.initial_state(m, [W], [8.0])
    _run(m, s, Z, 1.0, 0.1)
    a = G * gy / (1 + gy * gy)
    assert s.x[0] == W
    assert s.y[0] == pytest.approx(8.0 - 0.5 * a, abs=1e-9)


# --- a moving surface ---------------------------------------------------------------------------
def test_surface_accelerating_upwards_adds_to_gravity():
    """A plane of slope s rising with acceleration A (heights given at 1 ms steps): the normal
    force carries g + A, so from rest x moves by (g + A) s/(1+s²) t²/2 down the slope; 1 s,
    relative 2e-3 (the heights are linear within each step)."""
    gx, A, h = -0.25, 0.5 * G, 1e-3
    m = P.PlantModel(Grid(1, 1, 20.0, 20.0), P.PlantParams(b=0.0))
    base = _plane(20.0, 20.0, gx, 0.0)
    s = P.initial_state(m, [5.0], [10.0])
    Zp = base
    for k in range(1000):
        t1 = (k + 1) * h
        Zn = base + 0.5 * A * t1 * t1
        P.step(m, s, Zn, k * h, h, Z0=Zp)
        Zp = Zn
    ref = 0.5 * (G + A) * (-gx) / (1 + gx * gx)
    assert s.x[0] - 5.0 == pytest.approx(ref, rel=2e-3)
    assert not s.fly[0]


def test_surface_dropping_faster_than_gravity_leaves_the_object_in_free_fall():
    """The plane accelerates downwards at 3g: the object lifts off at once and falls freely,
    z = z0 - g t²/2 (1e-9 after 0.1 s), its horizontal velocity unchanged (zero)."""
    m = P.PlantModel(Grid(1, 1, 20.0, 20.0), P.PlantParams(b=0.0))
    base = _plane(20.0, 20.0, -0.2, 0.1)
    s = P.initial_state(m, [5.0], [10.0])
    z0 = P.surface_height(m, base, s.x, s.y, s.ci, s.cj)[0]
    Zp, h = base, 1e-3
    for k in range(100):
        t1 = (k + 1) * h
        Zn = base - 1.5 * G * t1 * t1
        P.step(m, s, Zn, k * h, h, Z0=Zp)
        Zp = Zn
    assert s.fly[0]
    assert s.z[0] == pytest.approx(z0 - 0.5 * G * 0.1 ** 2, abs=1e-9)
    assert s.x[0] == 5.0 and s.y[0] == 10.0


def _flying(m, x, y, vx, vy, z, vz):
    s = P.initial_state(m, [x], [y], [vx], [vy])
    s.fly[0], s.z[0], s.vz[0] = True, z, vz
    return s


@pytest.mark.parametrize("e", [0.5, 0.8])
def test_bouncing_to_rest_takes_the_zeno_time(e):
    """Dropped from H onto a level plane with landing restitution e: the fall takes v0/g
    (v0 = sqrt(2gH)), the n-th rebound 2·eⁿ·v0/g, so the bounces end at
    T = (v0/g)(1 + e)/(1 - e). The plant stops the sequence when a rebound would rise less
    than rest_length (ℓ = 1e-6·min(W, L)): it comes to rest no later than T and no earlier
    than the missing tail 2·sqrt(2gℓ)/(g(1 - e)) before it; meanwhile it drifts at its
    horizontal speed (frictionless, 1e-9)."""
    H, vx = 1.0, 0.3
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0), P.PlantParams(b=0.0, landing_restitution=e))
    v0 = np.sqrt(2 * G * H)
    T = v0 / G * (1 + e) / (1 - e)
    tail = 2 * np.sqrt(2 * G * 1e-6 * 10.0) / (G * (1 - e))
    Z = np.full((2, 2), 2.0)
    for t_end, flying in ((T - tail - 1e-6, True), (T + 1e-9, False)):
        s = _flying(m, 2.0, 5.0, vx, 0.0, 2.0 + H, 0.0)
        P.step(m, s, Z, 0.0, t_end)
        assert bool(s.fly[0]) is flying, t_end
        assert s.x[0] == pytest.approx(2.0 + vx * t_end, abs=1e-9)
    assert s.impacts < 40  # a finite sequence: log(2gH/(2gℓ))/log(1/e²) rebounds


@pytest.mark.parametrize("u, ux, uy", [(0.8, 0.0, 0.0), (0.5, 0.05, -0.08)])
def test_landing_on_a_rising_tilting_plane(u, ux, uy):
    """An object in free flight over a plane z_s = z0 + (sx + ux·t)·x + (sy + uy·t)·y + u·t
    whose heights move linearly within one step: the gap
    H + vz·t - g t²/2 - z_s(x0 + vx t, y0 + vy t, t) is a quadratic in t (hand expanded
    below); the plant has the object flying at 1 - 1e-7 of its positive root and landed
    (restitution 0) at 1 + 1e-7 of it."""
    sx, sy, z0 = 0.1, -0.05, 1.0
    x0, y0, vx, vy, H, vz = 3.0, 4.0, 0.7, -0.4, 2.0, 1.5
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0), P.PlantParams(b=0.0))
    zs0 = z0 + sx * x0 + sy * y0
    # gap(t) = c0 + c1 t + c2 t² with
    c0 = H - zs0
    c1 = vz - (sx * vx + sy * vy + ux * x0 + uy * y0 + u)
    c2 = -0.5 * G - (ux * vx + uy * vy)
    t_land = (-c1 - np.sqrt(c1 * c1 - 4 * c2 * c0)) / (2 * c2)
    for f, flying in ((1 - 1e-7, True), (1 + 1e-7, False)):
        h = f * t_land
        xs = np.array([[0.0], [10.0]]) * np.ones((1, 2))
        ys = np.ones((2, 1)) * np.array([[0.0, 10.0]])
        Z0 = z0 + sx * xs + sy * ys
        Z1 = z0 + (sx + ux * h) * xs + (sy + uy * h) * ys + u * h
        s = _flying(m, x0, y0, vx, vy, H, vz)
        P.step(m, s, Z1, 0.0, h, Z0=Z0)
        assert bool(s.fly[0]) is flying, f


# --- disks --------------------------------------------------------------------------------------
@pytest.mark.parametrize("e", [1.0, 0.5])
def test_two_disk_collision(e):
    """Level frictionless plane, equal disks of radius r: straight lines to the contact
    |d0 + v_rel t| = 2r, then the normal relative velocity reversed and scaled by e. Momentum
    conserved, energy conserved at e = 1; final state against the closed form (1e-9)."""
    r = 0.2
    m = P.PlantModel(Grid(1, 1, 10.0, 10.0), P.PlantParams(b=0.0, radius=r, restitution=e))
    pa, pb = np.array([2.0, 5.0]), np.array([4.0, 5.15])
    va, vb = np.array([1.0, 0.0]), np.array([-0.5, 0.1])
    d0, vr = pb - pa, vb - va
    tc = min(np.roots([vr @ vr, 2 * d0 @ vr, d0 @ d0 - 4 * r * r]).real)
    n = (d0 + vr * tc) / (2 * r)
    jn = (1 + e) / 2 * (vr @ n)
    va2, vb2 = va + jn * n, vb - jn * n
    T = 2.0
    ref = np.concatenate([pa + va * tc + va2 * (T - tc), pb + vb * tc + vb2 * (T - tc)])
    s = P.initial_state(m, [pa[0], pb[0]], [pa[1], pb[1]], [va[0], vb[0]], [va[1], vb[1]])
    _run(m, s, np.zeros((2, 2)), T, 0.1)
    assert s.collisions == 1
    np.testing.assert_allclose([s.x[0], s.y[0], s.x[1], s.y[1]], ref, atol=1e-9)
    p_after = np.array([s.vx.sum(), s.vy.sum()])
    np.testing.assert_allclose(p_after, va + vb, atol=1e-12)
    ke0 = 0.5 * (va @ va + vb @ vb)
    ke1 = 0.5 * np.sum(s.vx ** 2 + s.vy ** 2)
    assert ke1 - ke0 == pytest.approx(-(1 - e * e) / 4 * (vr @ n) ** 2, abs=1e-12)


@pytest.mark.parametrize("steps", [1, 3])
def test_disks_accelerating_into_each_other_within_one_long_step_collide(steps):
    """Two disks released at rest on both sides of a symmetric valley (slopes ±0.5) meet at
    x = 0.9 / 1.1 after t_c = sqrt(2·0.6/a), a = g·s/(1 + s²), rebound elastically and are
    back at rest at their starts at 2·t_c, here reached in one or three communication steps
    (the collision broad phase must allow for the acceleration, or they pass through each
    other). Collisions are resolved at the end of chunks of at most h_max/10: the velocity
    errs by at most 2·a·h_max/10, the position by that times t_c."""
    r, sl = 0.1, 0.5
    Z = np.array([[0.5, 0.5], [0.0, 0.0], [0.5, 0.5]])
    m = P.PlantModel(Grid(2, 1, 1.0, 1.0), P.PlantParams(b=0.0, radius=r, restitution=1.0))
    a = G * sl / (1 + sl * sl)
    tc = np.sqrt(2 * 0.6 / a)
    s = P.initial_state(m, [0.3, 1.7], [0.5, 0.5])
    h = 2 * tc / steps
    for k in range(steps):
        P.step(m, s, Z, k * h, h)
        assert s.x[1] - s.x[0] >= 2 * r * (1 - 1e-9)
    assert s.collisions == 1
    dv = 2 * a * m.params.h_max / 10
    np.testing.assert_allclose(s.vx, [0.0, 0.0], atol=1.01 * dv)
    np.testing.assert_allclose(s.x, [0.3, 1.7], atol=1.01 * dv * tc)
    assert s.x[0] + s.x[1] == pytest.approx(2.0, abs=1e-12)  # the valley's symmetry


@pytest.mark.parametrize("radius, delivered", [(0.05, True), (0.07, False)])
def test_exit_respects_size(radius, delivered):
    """T, exit on the south side of C(2,1) from 0.25 to 0.75 of its 0.25 m (0.125 m wide): a
    disk of radius 0.05 fits and leaves when its edge reaches the border, y = r, at
    t = sqrt(2 (y0 - r)/|a|) (1e-9); one of radius 0.07 (0.14 m) hits the frame and stays."""
    g = Grid(3, 2, 0.25, 0.25, T_MASK)
    m = P.PlantModel(g, P.PlantParams(b=0.0, radius=radius), (P.Exit(2, 1, "S", 0.25, 0.75),))
    Z = np.zeros((4, 3))
    Z[:, 1:] = 0.02
    s = P.initial_state(m, [0.375], [0.125])
    _run(m, s, Z, 1.0, 0.1)
    sy = -0.02 / 0.25
    ay = G * sy / (1 + sy * sy)
    assert (not s.active[0]) == delivered
    if delivered:
        assert s.t_delivered[0] == pytest.approx(np.sqrt(2 * (0.125 - radius) / abs(ay)), abs=1e-9)
    else:
        assert s.impacts >= 1 and s.y[0] >= radius - 1e-12


# --- units and edges ----------------------------------------------------------------------------
def test_the_same_scene_in_metres_and_millimetres():
    """Lengths and g scaled by 1000 (tolerances are relative to the cell size): the same
    trajectories to 1e-9 relative, through creases, walls, a rest in a valley and Coulomb."""
    Zm = separable_heights([0.3, -0.2, 0.1], [0.25, -0.3], 2, 1)
    Zm = Zm - Zm.min()
    out = []
    for f in (1.0, 1000.0):
        m = P.PlantModel(Grid(3, 2, 2.0 * f, 2.0 * f),
                         P.PlantParams(g=G * f, b=0.1, mu_s=0.05, mu_k=0.04))
        s = P.initial_state(m, [0.5 * f, 3.1 * f, 5.5 * f], [0.5 * f, 3.3 * f, 1.2 * f],
                            [1.0 * f, -2.0 * f, 0.3 * f], [0.2 * f, 1.5 * f, -1.0 * f])
        _run(m, s, Zm * f, 10.0, 0.5)
        out.append((np.concatenate([s.x, s.y]) / f, s.events))
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=1e-9, atol=1e-9 * 6)
    assert out[0][1] == out[1][1] and out[0][1] > 10


def test_cell_edges_next_to_absent_cells_are_inside_and_attributed_alike():
    """On the T, (0.5, 0.1) lies on the east edge of C(2,1) next to the absent C(3,1): inside,
    attributed to C(2,1) by the plant and counted in column 2 by the controller."""
    g = Grid(3, 2, 0.25, 0.25, T_MASK)
    x, y = np.array([0.5, 0.25, 0.375, 0.6]), np.array([0.1, 0.05, 0.25, 0.1])
    assert g.inside(x, y).tolist() == [True, True, True, False]
    m = P.PlantModel(g)
    s = P.initial_state(m, x[:3], y[:3])
    assert [(int(i), int(j)) for i, j in zip(s.ci, s.cj)] == [(1, 0), (1, 0), (1, 1)]
    cols, rows = occupied(g, x[:2], y[:2])
    assert cols.tolist() == [False, True, False] and rows.tolist() == [True, False]

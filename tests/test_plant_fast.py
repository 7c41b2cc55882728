"""The plant core's shortcuts (issue 21) against its vectorised event loop, bit for bit, over
random scenes.

``core.dispatch.SPEC_ONLY = True`` steps with the vectorised event loop alone (the code of 5e2f983, kept
as the specification); the default path adds the step cache, the closed form on level cells,
the rest test, the one-object passes and the memoised heights. Every scene is stepped both
ways and every state array, the height outputs and the event counters must agree in every
bit (tolerance: none). The scenes mix what the shortcuts must get right: flat, level, zero
(signed zeros) and warped cells, heights held for many steps or changing, objects on cell
lines, at rest (+0 and -0 velocities), against walls and in creases, exits, both models,
viscous and Coulomb friction, disks, moving surfaces, few objects (one-by-one passes) and many
(vectorised).
"""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import Grid
from fmus.surface_plant import core as P

FIELDS = ("x", "y", "vx", "vy", "ci", "cj", "active", "t_delivered", "fly", "z", "vz")


def _bits(a):
    a = np.asarray(a)
    return a.view(np.int64) if a.dtype == np.float64 else a


def _heights(rng, g, kind):
    n, m = g.n, g.m
    if kind == "warped":
        return rng.uniform(0.0, 1.0, (n + 1, m + 1))
    d1 = rng.choice([0.0, -0.0, 0.2, -0.3, 0.5], n) * rng.choice([1.0, rng.uniform(0.1, 1.0)])
    d2 = rng.choice([0.0, -0.0, 0.25, -0.2], m)
    zc = np.concatenate(([0.0], -np.cumsum(d1)))
    zr = np.concatenate(([0.0], -np.cumsum(d2)))
    Z = zc[:, None] + zr[None, :]
    if kind == "zero":
        Z[rng.random(Z.shape) < 0.5] *= 0.0          # zeros, with the sign of the value
        Z[rng.random(Z.shape) < 0.3] = -0.0
    return Z


def _scene(seed):
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 6)), int(rng.integers(1, 6))
    W = float(rng.choice([2.0, 0.3, 0.25, 1.7]))
    L = float(rng.choice([2.0, 0.3, 0.25, 1.1]))
    mask = None
    if n >= 3 and m >= 2 and rng.random() < 0.3:
        mask = np.ones((n, m), bool)
        mask[0, 0] = mask[-1, 0] = False
    g = Grid(n, m, W, L, mask)
    model_name = rng.choice(["paper", "paper", "physical"])
    coulomb = rng.random() < 0.2
    radius = float(rng.choice([0.0, 0.0, 0.0, 0.05])) * min(W, L)
    params = P.PlantParams(
        g=float(rng.choice([9.81, 981.0])), b=float(rng.choice([0.1, 0.0, 0.5])),
        mu_s=0.08 if coulomb else 0.0, mu_k=0.06 if coulomb else 0.0,
        h_max=float(rng.choice([1e-3, 4e-3])), model=str(model_name),
        restitution=float(rng.choice([1.0, 0.5])), radius=radius,
        moving_surface=bool(rng.random() < 0.3))
    exits = ()
    cells = g.cells
    I, J = cells[0]
    if rng.random() < 0.4 and not g.has_cell(I, J - 1):
        exits = (P.Exit(I, J, "S", 0.2, 0.8),)
    model = P.PlantModel(g, params, exits)
    K = int(rng.choice([1, 3, 12, 20, 40]))
    if model_name == "physical" and (coulomb or radius > 0):
        K = min(K, 12)  # Runge-Kutta on every object: keep the scene quick
    x, y = [], []
    for _ in range(K):
        ci, cj = cells[int(rng.integers(len(cells)))]
        u, v = rng.random(2)
        if rng.random() < 0.2:
            u = float(rng.choice([0.0, 1.0]))          # on a cell line
        if rng.random() < 0.2:
            v = float(rng.choice([0.0, 1.0]))
        x.append((ci - 1 + u) * W)
        y.append((cj - 1 + v) * L)
    vx = rng.normal(0.0, 0.5, K) * W
    vy = rng.normal(0.0, 0.5, K) * L
    rest = rng.random(K) < 0.3
    vx[rest] = rng.choice([0.0, -0.0])
    vy[rest] = rng.choice([0.0, -0.0])
    kind = rng.choice(["flat", "flat", "zero", "warped"])
    h = float(rng.choice([1 / 11, 1 / 55, 0.013]))
    steps, Zs = 30, []
    Z = _heights(rng, g, kind)
    for k in range(steps):
        if rng.random() < 0.1:          # mostly held: the caches and the rest test act
            Z = _heights(rng, g, kind)
        Zs.append(Z.copy())
    return model, (x, y, vx, vy), h, Zs


def _run(model, init, h, Zs, spec):
    P.dispatch.SPEC_ONLY = spec
    try:
        s = P.initial_state(model, *init)
        cache = None if spec else P.StepCache(model)
        out, Zp = [], None
        for k, Z in enumerate(Zs):
            try:
                P.step(model, s, Z, k * h, h, Zp if k else None, budget=P.StepBudget(passes=20000), cache=cache)
            except P.SimulationError as e:
                out.append(("error", str(e)))
                break
            zs = P.heights(model, Z, s, cache)
            out.append(tuple(_bits(getattr(s, f)).copy() for f in FIELDS) + (_bits(zs).copy(),)
                       + ((s.events, s.impacts, s.flights, s.collisions),))
            Zp = Z
        return out
    finally:
        P.dispatch.SPEC_ONLY = False


@pytest.mark.parametrize("seed", range(100))
def test_random_scene_steps_bit_identical_with_and_without_shortcuts(seed):
    model, init, h, Zs = _scene(seed)
    with np.errstate(all="ignore"):
        ref = _run(model, init, h, Zs, spec=True)
        fast = _run(model, init, h, Zs, spec=False)
    assert len(ref) == len(fast)
    for k, (a, b) in enumerate(zip(ref, fast)):
        if isinstance(a[0], str) or isinstance(b[0], str):
            assert a == b, f"step {k}: {a} vs {b}"
            continue
        for name, u, v in zip(FIELDS + ("heights", "counters"), a, b):
            assert np.array_equal(u, v), f"seed {seed} step {k}: {name} differs"


def test_the_one_object_root_finder_equals_the_vectorised_one():
    # 20000 random brackets, half of them with a root inside: the same time in every bit
    rng = np.random.default_rng(7)
    for _ in range(4000):
        k = 5
        c = float(rng.choice([0.0, 0.1, 1.0, 3.0]))
        p0 = rng.uniform(0, 2, k)
        v0 = rng.normal(0, 2, k) * 10 ** rng.uniform(-6, 1, k)
        a = rng.normal(0, 5, k)
        tb = rng.uniform(1e-4, 0.2, k)
        ta = np.zeros(k)
        pb = P._advance(p0, v0, a, c, rng.uniform(0, 1, k) * tb)[0]
        bound = np.where(rng.random(k) < 0.5, pb, pb + rng.normal(0, 1e-3, k))
        with np.errstate(all="ignore"):
            r1 = P._root(p0, v0, a, c, bound, ta, tb)
            r2 = P._root_v(p0, v0, a, c, bound, ta, tb)
        assert np.array_equal(r1.view(np.int64), r2.view(np.int64))

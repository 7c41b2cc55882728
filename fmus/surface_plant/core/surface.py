"""The surface: node heights over a step, the bilinear patch under an object (height,
gradient, vertical rate), and the public heights, accelerations and energy.
"""
from __future__ import annotations

import numpy as np

from ...common.geometry import patch_gradient, patch_height
from . import dispatch
from .model import PlantModel, PlantState


class _Surface:
    """Node heights over one step: Z(t) = Z0 + Zd·(t - t0) (Zd = 0: held)."""

    __slots__ = ("Z0", "Zd", "t0", "moving", "cell_moving")

    def __init__(self, Z0, Zd, t0):
        self.Z0, self.Zd, self.t0 = Z0, Zd, t0
        self.moving = Zd is not None
        if self.moving:
            r = Zd != 0.0
            self.cell_moving = r[:-1, :-1] | r[1:, :-1] | r[1:, 1:] | r[:-1, 1:]

    def corners(self, i, j, t):
        Z = self.Z0
        z = [Z[i, j], Z[i + 1, j], Z[i + 1, j + 1], Z[i, j + 1]]
        if self.moving:
            d = t - self.t0
            R = self.Zd
            z = [z[0] + R[i, j] * d, z[1] + R[i + 1, j] * d, z[2] + R[i + 1, j + 1] * d,
                 z[3] + R[i, j + 1] * d]
        return z

    def rates(self, i, j):
        R = self.Zd
        return R[i, j], R[i + 1, j], R[i + 1, j + 1], R[i, j + 1]


def _uv(model, x, y, i, j):
    g = model.grid
    return (x - i * g.W) / g.W, (y - j * g.L) / g.L


def _grad(model, surf, x, y, i, j, t):
    """Floor gradient of the patch under each object at time t, and whether its cell is warped."""
    g = model.grid
    z1, z2, z3, z4 = surf.corners(i, j, t)
    u, v = _uv(model, x, y, i, j)
    gx, gy = patch_gradient(z1, z2, z3, z4, u, v, g.W, g.L)
    return gx, gy, np.abs(z1 - z2 + z3 - z4) > model.flat_tol


def _rate_at(model, surf, x, y, i, j):
    """Vertical surface velocity f_t and its floor gradient under each object."""
    g = model.grid
    r1, r2, r3, r4 = surf.rates(i, j)
    u, v = _uv(model, x, y, i, j)
    gtx, gty = patch_gradient(r1, r2, r3, r4, u, v, g.W, g.L)
    return patch_height(r1, r2, r3, r4, u, v), gtx, gty


def surface_height(model: PlantModel, Z: np.ndarray, x, y, ci, cj) -> np.ndarray:
    """Surface height under floor points in cells (ci, cj), bilinear patch."""
    u, v = _uv(model, x, y, ci, cj)
    return patch_height(Z[ci, cj], Z[ci + 1, cj], Z[ci + 1, cj + 1], Z[ci, cj + 1], u, v)


def heights(model: PlantModel, Z: np.ndarray, state: PlantState, cache=None,
            out: np.ndarray | None = None) -> np.ndarray:
    """The height of every object: its own while it flies, else the surface's under it
    (:func:`surface_height`), into ``out``.

    With a ``cache`` whose table is that of ``Z`` the corners come from the table (the same
    arithmetic), and the result is remembered until Z or an object changes. Right after a
    :func:`_level_step` that left every object on a cell whose corners are all zeros the
    table's value is taken without the patch arithmetic: there every term of the patch is a
    zero with the corner's sign (the weights are >= +0 for a point inside its cell and not at
    -0, which that step checked), so the sum is -0 when all four corners are -0 and +0
    otherwise."""
    s = state
    if out is None:
        out = np.empty(s.x.shape)
    if cache is None or dispatch.SPEC_ONLY:
        out[:] = np.where(s.fly, s.z, surface_height(model, Z, s.x, s.y, s.ci, s.cj))
        return out
    zkey = Z.tobytes()
    if cache.clean is not None and cache.clean == cache.lkey and cache.clean[0] == zkey \
            and cache.clean[1] == s.ci.tobytes() + s.cj.tobytes() and cache.all_zero:
        # right after a _level_step: every object inside its cell, none at -0, none flying
        out[:] = cache.zval_c
        return out
    # the heights are a function of these: the same bytes, the same heights
    key = zkey + s.P.tobytes() + s.ci.tobytes() + s.cj.tobytes() + s.fly.tobytes() + s.z.tobytes()
    if key == cache.hkey:
        out[:] = cache.hval
        return out
    fly = bool(np.count_nonzero(s.fly))
    if cache.zkey == zkey:
        # surface_height with the table's corners: one gather per corner, the same arithmetic
        c = cache.cells(s)
        K = s.x.size
        uv = (s.P - cache.org_c) / cache.wl_c
        u, v = uv[:K], uv[K:]
        z1, z2, z3, z4 = (zc[c] for zc in cache.corners)
        out[:] = z1 * (1 - u) * (1 - v) + z2 * u * (1 - v) + z3 * u * v + z4 * (1 - u) * v
    else:
        out[:] = surface_height(model, Z, s.x, s.y, s.ci, s.cj)
    if fly:
        out[s.fly] = s.z[s.fly]
    cache.hkey, cache.hval = key, out.copy()
    return out


def accelerations(model: PlantModel, Z: np.ndarray, state: PlantState):
    """Gravity accelerations (ax, ay) of all objects at their current positions (eq. 14),
    without friction, curvature or surface motion: -g·∇z/(1 + |∇z|²), equal to
    g·cosθ·cos²φ·sinθ and -g·cosθ·cosφ·sinφ on a flat cell."""
    gx, gy, _ = _grad(model, _Surface(Z, None, 0.0), state.x, state.y, state.ci, state.cj, 0.0)
    den = 1.0 + gx * gx + gy * gy
    return -model.params.g * gx / den, -model.params.g * gy / den


def energy(model: PlantModel, Z: np.ndarray, state: PlantState) -> np.ndarray:
    """Mechanical energy per unit mass of each object on a static surface: ½|v|² (with ż) + g·z
    (a flying object's own height and vertical velocity)."""
    gx, gy, _ = _grad(model, _Surface(Z, None, 0.0), state.x, state.y, state.ci, state.cj, 0.0)
    vz = np.where(state.fly, state.vz, gx * state.vx + gy * state.vy)
    z = np.where(state.fly, state.z, surface_height(model, Z, state.x, state.y, state.ci, state.cj))
    return 0.5 * (state.vx ** 2 + state.vy ** 2 + vz ** 2) + model.params.g * z


class _Patch:
    """The patches under a set of objects over one step: corner heights at the step's start,
    corner rates (None: static), cell origins; evaluated at any time without re-indexing."""

    __slots__ = ("z", "r", "x0", "y0", "W", "L", "t0")

    def __init__(self, model, surf, i, j, z=None, r=None):
        g = model.grid
        self.W, self.L, self.t0 = g.W, g.L, surf.t0
        self.x0, self.y0 = i * g.W, j * g.L
        Z = surf.Z0
        self.z = z if z is not None else (Z[i, j], Z[i + 1, j], Z[i + 1, j + 1], Z[i, j + 1])
        self.r = r if r is not None else (surf.rates(i, j) if surf.moving else None)

    def take(self, q):
        out = object.__new__(_Patch)
        out.W, out.L, out.t0 = self.W, self.L, self.t0
        out.x0, out.y0 = self.x0[q], self.y0[q]
        out.z = tuple(c[q] for c in self.z)
        out.r = None if self.r is None else tuple(c[q] for c in self.r)
        return out

    def corners(self, T):
        if self.r is None:
            return self.z
        d = T - self.t0
        return tuple(zc + rc * d for zc, rc in zip(self.z, self.r))


def _grad1(model, surf, x, y, i, j, t):
    """Floor gradient (gx, gy) of cell (i, j)'s patch at one point and time, on Python floats
    (an event touches one object: size-1 numpy expressions cost ~1 µs an operation)."""
    g = model.grid
    Z = surf.Z0
    z1, z2, z3, z4 = float(Z[i, j]), float(Z[i + 1, j]), float(Z[i + 1, j + 1]), float(Z[i, j + 1])
    if surf.moving:
        R = surf.Zd
        d = t - surf.t0
        z1 += float(R[i, j]) * d
        z2 += float(R[i + 1, j]) * d
        z3 += float(R[i + 1, j + 1]) * d
        z4 += float(R[i, j + 1]) * d
    u = (x - i * g.W) / g.W
    v = (y - j * g.L) / g.L
    return (((z2 - z1) * (1 - v) + (z3 - z4) * v) / g.W,
            ((z4 - z1) * (1 - u) + (z3 - z2) * u) / g.L)


def _point_grad(model, surf, k, s, i, j, t):
    return np.array(_grad1(model, surf, float(s.x[k]), float(s.y[k]), int(i), int(j), float(t)))

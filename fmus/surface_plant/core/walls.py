"""The outline: exits, an object put on its cell's bound, and the impact on a vertical wall.
"""
from __future__ import annotations

import numpy as np

from .surface import _point_grad


def _open(model, i, j, axis, side, x, y) -> bool:
    g = model.grid
    r = model.params.radius
    if axis == 0:
        return model.is_exit(i, j, "E" if side > 0 else "W", (y - j * g.L) / g.L, r / g.L)
    return model.is_exit(i, j, "N" if side > 0 else "S", (x - i * g.W) / g.W, r / g.W)


def _reach_line(model, s, k, axis, side):
    """Put object k exactly on the bound (axis, side) of its cell C(i, j), count the event,
    and return (i, j) with the neighbour (ni, nj) across that bound."""
    s.events += 1
    i, j = int(s.ci[k]), int(s.cj[k])
    lo_x, hi_x, lo_y, hi_y = model.bounds
    if axis == 0:
        s.x[k] = hi_x[i, j] if side > 0 else lo_x[i, j]
        return i, j, i + side, j
    s.y[k] = hi_y[i, j] if side > 0 else lo_y[i, j]
    return i, j, i, j + side


def _wall(model, s, surf, k, axis, t):
    """Impact on a vertical wall: the in-plane velocity component normal to the wall's line in
    the surface is reversed and scaled by the restitution (3-D); the paper model and flying
    objects reverse the horizontal normal component."""
    s.impacts += 1
    e = model.params.restitution
    if model.params.paper or s.fly[k]:
        vel = s.vx if axis == 0 else s.vy
        vel[k] = -e * vel[k]
        return
    g = _point_grad(model, surf, k, s, int(s.ci[k]), int(s.cj[k]), t)
    n = np.zeros(2)
    n[axis] = 1.0
    i, j = int(s.ci[k]), int(s.cj[k])
    side = 1.0 if (s.x[k] if axis == 0 else s.y[k]) >= (i + 0.5) * model.grid.W * (axis == 0) + \
        (j + 0.5) * model.grid.L * (axis == 1) else -1.0
    if side * (s.vx[k] if axis == 0 else s.vy[k]) <= 0.0:
        return  # moving away already (a grazing event): nothing to reverse
    gn = n - g * (g @ n) / (1.0 + g @ g)  # G⁻¹n, G = I + ∇f∇fᵀ the surface metric
    v = np.array([s.vx[k], s.vy[k]])
    v = v - (1.0 + e) * (n @ v) / (n @ gn) * gn
    s.vx[k], s.vy[k] = v

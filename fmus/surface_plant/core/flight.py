"""Flight and landing: lift-off, the ballistic flight to landing or a cell line, the landing
impulse, and the impulse of a change of the surface's vertical velocity at a step boundary.
"""
from __future__ import annotations

import math

import numpy as np

from ...common.geometry import patch_height
from .surface import _grad, _point_grad, _rate_at, _uv, surface_height
from .walls import _open, _reach_line, _wall


def _launch(model, s, surf, k, t):
    """Object k leaves the surface with its 3-D velocity (over a ridge, or g_eff <= 0)."""
    a = np.array
    i, j = int(s.ci[k]), int(s.cj[k])
    g = _point_grad(model, surf, k, s, i, j, t)
    z1, z2, z3, z4 = surf.corners(a([i]), a([j]), a([t]))
    u, v = _uv(model, s.x[k], s.y[k], i, j)
    s.z[k] = patch_height(z1, z2, z3, z4, u, v)[0]
    ft = _rate_at(model, surf, a([s.x[k]]), a([s.y[k]]), a([i]), a([j]))[0][0] if surf.moving else 0.0
    s.vz[k] = g @ np.array([s.vx[k], s.vy[k]]) + ft
    s.fly[k] = True
    s.flights += 1


def _fly(model, s, surf, k, t0, el, rem):
    """Ballistic flight to the next event: landing on the patch, a cell line, or the end of
    the step. Along a straight horizontal path the height of a bilinear patch whose corners
    move linearly in time is a cubic in time, so the landing is the first root at which the
    gap closes (exact; a quadratic over a static cell)."""
    p = model.params
    gr = model.grid
    i, j = int(s.ci[k]), int(s.cj[k])
    tau = rem[k]
    t = t0 + el[k]
    lo_x, hi_x, lo_y, hi_y = model.bounds
    x, y, z, vx, vy, vz = s.x[k], s.y[k], s.z[k], s.vx[k], s.vy[k], s.vz[k]
    a = np.array
    z1, z2, z3, z4 = (float(c[0]) for c in surf.corners(a([i]), a([j]), a([t])))
    if surf.moving:
        r1, r2, r3, r4 = (float(c) for c in surf.rates(i, j))
    else:
        r1 = r2 = r3 = r4 = 0.0
    X0, Y0 = (x - i * gr.W) / gr.W, (y - j * gr.L) / gr.L
    dX, dY = vx / gr.W, vy / gr.L
    B, C, w = z2 - z1, z4 - z1, z1 - z2 + z3 - z4
    rB, rC, rw = r2 - r1, r4 - r1, r1 - r2 + r3 - r4
    cross = X0 * dY + Y0 * dX
    F0 = z1 + B * X0 + C * Y0 + w * X0 * Y0
    F1 = r1 + B * dX + rB * X0 + C * dY + rC * Y0 + w * cross + rw * X0 * Y0
    F2 = rB * dX + rC * dY + w * dX * dY + rw * cross
    F3 = rw * dX * dY
    q0, q1, q2, q3 = z - F0, vz - F1, -0.5 * p.g - F2, -F3
    tol = model.rest_length
    vtol = np.sqrt(2.0 * p.g * tol)
    t_land = np.inf
    if not math.isfinite(q0 + q1 + q2 + q3):
        t_land = 0.0  # diverged: land and let the outputs say it is not finite
    elif q0 < -tol or (q0 <= tol and q1 < -vtol):
        t_land = 0.0  # below the surface (it rose) or touching it and moving into it
    else:
        roots = np.roots([q3, q2, q1, q0])  # leading zeros are dropped
        for r in sorted(np.real(rt) for rt in roots if abs(np.imag(rt)) <= 1e-12):
            if r > 0 and q1 + r * (2 * q2 + 3 * q3 * r) < 0:  # crossing the surface downwards
                t_land = r
                break
    tx = ((hi_x[i, j] - x) / vx if vx > 0 else (lo_x[i, j] - x) / vx if vx < 0 else np.inf)
    ty = ((hi_y[i, j] - y) / vy if vy > 0 else (lo_y[i, j] - y) / vy if vy < 0 else np.inf)
    te = min(t_land, tx, ty, tau)
    s.x[k] = x + vx * te
    s.y[k] = y + vy * te
    s.z[k] = z + vz * te - 0.5 * p.g * te * te
    s.vz[k] = vz - p.g * te
    el[k] += te
    rem[k] -= te
    if te == t_land:
        _land(model, s, surf, k, t0 + el[k])
    elif te == tx or te == ty:
        axis = 0 if te == tx else 1
        side = int(np.sign(vx if axis == 0 else vy))
        _fly_line(model, s, surf, k, axis, side, t0 + el[k])
    if not s.active[k]:
        rem[k] = 0.0


def _fly_line(model, s, surf, k, axis, side, t):
    """A flying object reaches a cell line: it flies on over a present neighbour, leaves
    through an exit, or bounces off the (vertical) wall."""
    i, j, ni, nj = _reach_line(model, s, k, axis, side)
    if model.pad[ni + 1, nj + 1]:
        s.ci[k], s.cj[k] = ni, nj
    elif _open(model, i, j, axis, side, s.x[k], s.y[k]):
        s.active[k] = False
        s.t_delivered[k] = t
    else:
        _wall(model, s, surf, k, axis, t)


def _land(model, s, surf, k, t):
    """Landing: the velocity relative to the surface loses its normal part (restitution
    ``landing_restitution`` bounces it back; a rebound lower than rest_length is not started);
    Coulomb friction takes μ_k times the normal impulse from the tangential speed."""
    p = model.params
    a = np.array
    i, j = int(s.ci[k]), int(s.cj[k])
    g = _point_grad(model, surf, k, s, i, j, t)
    ft = _rate_at(model, surf, a([s.x[k]]), a([s.y[k]]), a([i]), a([j]))[0][0] if surf.moving else 0.0
    N = np.array([-g[0], -g[1], 1.0]) / np.sqrt(1.0 + g @ g)
    w = np.array([s.vx[k], s.vy[k], s.vz[k] - ft])
    vn = w @ N
    wt = w - vn * N
    if p.coulomb and vn < 0:
        sp = np.sqrt(wt @ wt)
        if sp > 0:
            wt *= max(0.0, 1.0 - p.mu_k * (1.0 + p.landing_restitution) * (-vn) / sp)
    rebound = -p.landing_restitution * min(vn, 0.0)
    if rebound * rebound > 2.0 * p.g * model.rest_length:
        w = wt + rebound * N
        s.vx[k], s.vy[k], s.vz[k] = w[0], w[1], w[2] + ft
        s.impacts += 1
        return
    s.vx[k], s.vy[k] = wt[0], wt[1]
    s.fly[k] = False
    s.z[k] = 0.0
    s.vz[k] = 0.0


def _surface_impulse(model, s, surf, t0, h) -> bool:
    """A change Δ of the surface's vertical velocity f_t at a step boundary (the heights are
    linear within a step, so their acceleration acts here): where the surface can carry the
    object (Δ/h > -g) the normal impulse changes its horizontal velocity by
    -Δ·∇f/(1 + |∇f|²) and Coulomb friction takes μ_k of it; a faster drop starts a flight.
    Returns False when there was none to apply."""
    p = model.params
    prev = s.zdot if s.zdot is not None else np.zeros_like(surf.Zd)
    dR = surf.Zd - prev
    if not np.any(dR) or not s.active.any():
        return False
    k = np.flatnonzero(s.active & ~s.fly)
    if k.size == 0:
        return False
    x, y, i, j = s.x[k], s.y[k], s.ci[k], s.cj[k]
    u, v = _uv(model, x, y, i, j)
    d = patch_height(dR[i, j], dR[i + 1, j], dR[i + 1, j + 1], dR[i, j + 1], u, v)
    gx, gy, _ = _grad(model, surf, x, y, i, j, np.full(k.size, t0))
    den = 1.0 + gx * gx + gy * gy
    # contact holds while the surface's mean vertical acceleration over the step, Δ/h,
    # stays above -g (the object can follow it); below, the object lifts off
    fly = d <= -p.g * h
    stay = ~fly & (d != 0)
    if stay.any():
        q = k[stay]
        dvx = -d[stay] * gx[stay] / den[stay]
        dvy = -d[stay] * gy[stay] / den[stay]
        vx, vy = s.vx[q] + dvx, s.vy[q] + dvy
        if p.coulomb:
            sx, sy = gx[stay], gy[stay]
            vz = sx * vx + sy * vy
            sp = np.sqrt(vx * vx + vy * vy + vz * vz)
            jn = np.abs(d[stay]) / np.sqrt(den[stay])
            f = np.where(sp > 0, np.maximum(0.0, 1.0 - p.mu_k * jn / np.where(sp > 0, sp, 1.0)), 0.0)
            vx, vy = vx * f, vy * f
        s.vx[q], s.vy[q] = vx, vy
    for q in k[fly]:
        # the object keeps its vertical velocity (that of the surface before the change)
        s.vz[q] = gx[k == q][0] * s.vx[q] + gy[k == q][0] * s.vy[q]
        r1 = prev
        uu, vv = _uv(model, s.x[q], s.y[q], s.ci[q], s.cj[q])
        ii, jj = s.ci[q], s.cj[q]
        s.vz[q] += patch_height(r1[ii, jj], r1[ii + 1, jj], r1[ii + 1, jj + 1], r1[ii, jj + 1], uu, vv)
        s.z[q] = surface_height(model, surf.Z0, s.x[q:q + 1], s.y[q:q + 1], s.ci[q:q + 1],
                                s.cj[q:q + 1])[0]
        s.fly[q] = True
        s.flights += 1
    return True

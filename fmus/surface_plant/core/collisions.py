"""Collisions between disks: the broad phase (a time before which no two can touch) and the
impulses along the line of centres in the surface metric.
"""
from __future__ import annotations

import math

import numpy as np

from .surface import _point_grad

#: collisions are resolved at the end of chunks of at most this fraction of h_max
_COLLIDE_CHUNK = 0.1


def _steepest_slope(model, surf):
    """The steepest floor slope of any present cell of a static surface (a bilinear patch's
    gradient is largest at a corner)."""
    Z, g = surf.Z0, model.grid
    m = g.mask
    sx = np.maximum(np.abs(Z[1:, :-1] - Z[:-1, :-1]), np.abs(Z[1:, 1:] - Z[:-1, 1:]))[m] / g.W
    sy = np.maximum(np.abs(Z[:-1, 1:] - Z[:-1, :-1]), np.abs(Z[1:, 1:] - Z[1:, :-1]))[m] / g.L
    return float(np.max(np.hypot(sx, sy))) if sx.size else 0.0


def _free_time(model, s, smax, tmax):
    """A time in [0, tmax] before which no two disks can touch (broad phase of collisions).

    On a static surface the normal force does no work, walls and creases do not raise the
    3-D speed (restitution <= 1, flight is free fall) and friction only slows, so an object
    of 3-D speed V moves at most V·τ + g·τ²/2 horizontally in τ; two disks with a gap D
    between their rims cannot meet before (V_a + V_b)·τ + g·τ² = D. ``smax`` is the steepest
    slope of the surface (:func:`_steepest_slope`), None for a moving surface: that does work
    on the objects, so there is no bound, 0 (collisions are checked every chunk)."""
    if smax is None:
        return 0.0
    idx = np.flatnonzero(s.active)
    if idx.size < 2:
        return tmax
    p = model.params
    vx, vy, vz = s.vx[idx], s.vy[idx], s.vz[idx]
    V = np.where(s.fly[idx], np.sqrt(vx * vx + vy * vy + vz * vz),
                 np.hypot(vx, vy) * math.sqrt(1.0 + smax * smax))
    V = 1.01 * V + 1e-12  # margin against round-off and the integrators' errors
    x, y = s.x[idx], s.y[idx]
    dx = x[None, :] - x[:, None]
    dy = y[None, :] - y[:, None]
    gap = np.sqrt(dx * dx + dy * dy) - 2.0 * p.radius
    Vs = V[None, :] + V[:, None]
    gg = 1.01 * p.g
    tau = 2.0 * gap / (Vs + np.sqrt(Vs * Vs + 4.0 * gg * np.maximum(gap, 0.0)))
    np.fill_diagonal(tau, np.inf)
    t = float(np.min(tau))
    if not math.isfinite(t):
        return 0.0 if math.isnan(t) else tmax
    return min(max(t, 0.0), tmax)


def _collide(model, s, surf, t, dt):
    """Disks closer than 2r and approaching: rewound along their straight paths to contact,
    exchange momentum along the line of centres (equal masses, restitution), moved on.

    Distances and impulses use the surface metric G = I + ∇f∇fᵀ of the pair's mean gradient,
    so on a common plane they are the 3-D ones (energy conserved at restitution 1)."""
    p = model.params
    r2 = 2.0 * p.radius
    idx = np.flatnonzero(s.active & ~s.fly)
    if idx.size < 2:
        return
    x, y = s.x[idx], s.y[idx]
    dx = x[None, :] - x[:, None]
    dy = y[None, :] - y[:, None]
    near = (dx * dx + dy * dy) < (r2 * 1.05) ** 2
    np.fill_diagonal(near, False)
    if not near.any():
        return
    lo_x, hi_x, lo_y, hi_y = model.bounds
    for a_, b_ in zip(*np.nonzero(np.triu(near))):
        ka, kb = int(idx[a_]), int(idx[b_])
        d = np.array([s.x[kb] - s.x[ka], s.y[kb] - s.y[ka]])
        va = np.array([s.vx[ka], s.vy[ka]])
        vb = np.array([s.vx[kb], s.vy[kb]])
        g = 0.5 * (_point_grad(model, surf, ka, s, int(s.ci[ka]), int(s.cj[ka]), t)
                   + _point_grad(model, surf, kb, s, int(s.ci[kb]), int(s.cj[kb]), t))
        G = np.eye(2) + np.outer(g, g)
        vr = vb - va
        dd = d @ G @ d
        if dd >= r2 * r2 or d @ G @ vr >= 0:
            continue
        # rewind both along straight lines to the contact |d - vr·σ|_G = 2r, σ in [0, dt]
        A, B, C = vr @ G @ vr, d @ G @ vr, dd - r2 * r2
        disc = B * B - A * C
        sig = (B + np.sqrt(max(disc, 0.0))) / A if A > 0 else 0.0
        sig = min(max(sig, 0.0), dt)
        pa = np.array([s.x[ka], s.y[ka]]) - va * sig
        pb = np.array([s.x[kb], s.y[kb]]) - vb * sig
        n = pb - pa
        J = -(1.0 + p.restitution) / 2.0 * (n @ G @ vr) / (n @ G @ n)
        va2, vb2 = va - J * n, vb + J * n
        pa = pa + va2 * sig
        pb = pb + vb2 * sig
        for k_, pk, vk in ((ka, pa, va2), (kb, pb, vb2)):
            i, j = s.ci[k_], s.cj[k_]
            s.x[k_] = min(max(pk[0], lo_x[i, j]), hi_x[i, j])
            s.y[k_] = min(max(pk[1], lo_y[i, j]), hi_y[i, j])
            s.vx[k_], s.vy[k_] = vk
        s.collisions += 1

"""Events and crossings: the exact crossing pass on flat cells (closed form), and what happens
when an object reaches a cell line (a crease, an exit or a wall).
"""
from __future__ import annotations

import math

import numpy as np

from .closed import _advance, _crossing
from .flight import _launch
from .friction import _stop
from .surface import _grad1
from .walls import _open, _reach_line, _wall


def _closed(model, s, surf, live, x, y, vx, vy, i, j, ax, ay, capped, t0, el, rem):
    """Constant gravity acceleration, viscous decay: exact crossing times (both axes at once)."""
    p = model.params
    c = p.c
    K = live.size
    lo_x, hi_x, lo_y, hi_y = model.bounds
    tau = rem[live]
    if capped.any():
        tau = np.where(capped, np.minimum(tau, p.h_max), tau)
    P0 = np.concatenate((x, y))
    V0 = np.concatenate((vx, vy))
    A = np.concatenate((ax, ay))
    LO = np.concatenate((lo_x[i, j], lo_y[i, j]))
    HI = np.concatenate((hi_x[i, j], hi_y[i, j]))
    TAU = np.concatenate((tau, tau))
    tc, sd = _crossing(P0, V0, A, c, LO, HI, TAU)
    tx, ty = tc[:K], tc[K:]
    te = np.minimum(np.minimum(tx, ty), tau)
    Pn, Vn = _advance(P0, V0, A, c, np.concatenate((te, te)))
    Pn = np.minimum(np.maximum(Pn, LO), HI)  # keep inside the cell against round-off
    if p.coulomb:
        Vn[:K], Vn[K:] = _stop(vx, vy, Vn[:K], Vn[K:])
    s.x[live], s.y[live] = Pn[:K], Pn[K:]
    s.vx[live], s.vy[live] = Vn[:K], Vn[K:]
    el[live] += te
    rem[live] -= te
    ev_x = (tx <= te) & (tx <= ty)
    ev_y = (ty <= te) & ~ev_x
    # a capped step continues; only an uncapped step without an event has used up its time
    rem[live[~(ev_x | ev_y) & ~capped]] = 0.0
    for ev, sides, axis in ((ev_x, sd[:K], 0), (ev_y, sd[K:], 1)):
        for q in np.flatnonzero(ev):
            k = int(live[q])
            _on_line(model, s, surf, k, axis, int(sides[q]), t0 + el[k])
            if not s.active[k]:
                rem[k] = 0.0


def _on_line(model, s, surf, k, axis, side, t):
    """Object k reached a bound of its cell: cross a crease, leave through an exit, or bounce."""
    i, j, ni, nj = _reach_line(model, s, k, axis, side)
    if model.pad[ni + 1, nj + 1]:
        if not model.params.paper:
            _crease(model, s, surf, k, axis, side, ni, nj, t)
        s.ci[k], s.cj[k] = ni, nj
        return
    if _open(model, i, j, axis, side, s.x[k], s.y[k]):
        s.active[k] = False
        s.t_delivered[k] = t
        return
    _wall(model, s, surf, k, axis, t)


def _crease(model, s, surf, k, axis, side, ni, nj, t):
    """3-D crossing of the line between cell A (current) and B = (ni, nj).

    The velocity component along the line is kept. At a ridge (B bends down) an object whose
    normal speed off B would lift it by more than rest_length flies; otherwise the component
    across the line turns into B keeping its size ("smooth", a fillet's limit; also for a
    ridge too flat to fly over) or loses its part normal to B ("inelastic", concave only)."""
    i, j = int(s.ci[k]), int(s.cj[k])
    x, y, t = float(s.x[k]), float(s.y[k]), float(t)
    gA = _grad1(model, surf, x, y, i, j, t)
    gB = _grad1(model, surf, x, y, int(ni), int(nj), t)
    v = [float(s.vx[k]), float(s.vy[k])]
    convex = side * (gB[axis] - gA[axis]) < 0
    nB = 1.0 + gB[0] * gB[0] + gB[1] * gB[1]
    dz = (gA[0] - gB[0]) * v[0] + (gA[1] - gB[1]) * v[1]  # relative vertical speed over plane B
    if convex:
        vn = dz / math.sqrt(nB)  # speed off plane B, > 0
        if vn * vn > 2.0 * model.params.g * model.rest_length:
            _launch(model, s, surf, k, t)
            return
    elif model.params.crease == "inelastic":
        s.vx[k], s.vy[k] = v[0] + dz * gB[0] / nB, v[1] + dz * gB[1] / nB
        return
    # n = side·e_axis (across the line), tau = e_other (along it)
    o = 1 - axis
    nA = 1.0 + gA[0] * gA[0] + gA[1] * gA[1]
    sl = gA[o]  # the line's slope, shared by both cells
    rs = math.sqrt(1.0 + sl * sl)
    alpha = (v[o] + (gA[0] * v[0] + gA[1] * v[1]) * sl) / rs
    # nu = n - g(g·n)/(1 + |g|²): the in-plane direction across the line, n·nu = 1 - g_a²/(1 + |g|²)
    beta = side * v[axis] / math.sqrt(1.0 - gA[axis] * gA[axis] / nA)
    cB = side * gB[axis] / nB
    nuB = [-gB[0] * cB, -gB[1] * cB]
    nuB[axis] += side
    fB = beta / math.sqrt(1.0 - gB[axis] * gB[axis] / nB)
    out = [fB * nuB[0], fB * nuB[1]]
    out[o] += alpha / rs
    s.vx[k], s.vy[k] = out

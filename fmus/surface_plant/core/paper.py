"""The paper model's pass on a held surface with viscous friction (the per-cell table).
"""
from __future__ import annotations

import math

import numpy as np

from . import dispatch
from .closed import _EG, _advance, _closed_form, _crossing1, _eg, _turn_time
from .crossings import _closed, _on_line
from .friction import _rest, _rest1


def _paper_pass(model, s, surf, live, t0, el, rem, cache):
    """:func:`_slide`'s paper-model pass on a held surface with viscous friction, with the
    per-cell table of the cache and both axes at once: the gradient, the resting contacts,
    the closed form at the end of the pass and at a turn, computed once each. Objects that
    leave their cell in the pass go on to :func:`_closed` (which finds the crossing)."""
    p = model.params
    c = p.c
    n = live.size
    K = s.x.size
    if dispatch.per_object("paper", n):
        keep = _paper_scalar(model, s, surf, cache, live, t0, el, rem)
        if not keep:
            return
        live = np.array(keep, dtype=np.intp)
        n = live.size
    call = cache.cells(s)
    if n == K:
        cl, q2 = call, None
        P0, V0 = s.P.copy(), s.V.copy()
        LO, HI = cache.lo, cache.hi
    else:
        cl = call[live]
        q2 = np.concatenate((live, live + K))
        P0, V0 = s.P[q2], s.V[q2]
        LO, HI = cache.lo[q2], cache.hi[q2]
    c2 = np.concatenate((cl, cl + cache.ncell))
    wl = cache.wl.get(n)
    if wl is None:
        wl = cache.wl[n] = np.concatenate((np.full(n, cache.W), np.full(n, cache.L)))
    uv = (P0 - cache.org[c2]) / wl                      # [u; v]
    vu = np.concatenate((uv[n:], uv[:n]))              # [v; u]
    G = (cache.ac[c2] * (1 - vu) + cache.bd[c2] * vu) / wl   # [gx; gy] (patch_gradient)
    GG = G * G
    den = 1.0 + GG[:n] + GG[n:]
    A = -p.g * G / np.concatenate((den, den))
    # resting contacts (:func:`_rest`) of the objects on a cell line
    rl = model.rest_length
    on = (np.abs(P0 - LO) <= rl) | (np.abs(P0 - HI) <= rl)
    if np.count_nonzero(on):
        k = np.flatnonzero(on[:n] | on[n:])
        x, y, vx, vy = P0[k], P0[k + n], V0[k], V0[k + n]
        ax, ay = A[k], A[k + n]
        hold = _rest(model, surf, x, y, s.ci[live[k]], s.cj[live[k]], vx, vy, ax, ay,
                     t0 + el[live[k]])
        P0[k], P0[k + n], V0[k], V0[k + n] = x, y, vx, vy
        if np.count_nonzero(hold):
            A[k] = np.where(hold & 1, 0.0, ax)
            A[k + n] = np.where(hold & 2, 0.0, ay)
    capped = cache.nonflat[cl]
    tau = rem[live]
    if np.count_nonzero(capped):
        tau = np.where(capped, np.minimum(tau, p.h_max), tau)
    TAU = np.concatenate((tau, tau))
    # _crossing's tests, with the closed form at the end of the pass kept for the step
    E, Gc = _EG(c, TAU)
    Pe, Ve = _closed_form(P0, V0, A, c, E, Gc)
    out = (Pe < LO) | (Pe > HI)
    ts = _turn_time(V0, A, c)
    turn = ts < TAU
    if np.count_nonzero(turn):
        tsc = np.where(turn, ts, TAU)
        Ps = np.where(turn, _advance(P0, V0, A, c, tsc)[0], Pe)
        out |= (Ps < LO) | (Ps > HI)
    leave = out[:n] | out[n:]
    if np.count_nonzero(leave):
        stay = ~leave
        q = np.flatnonzero(leave)
        _closed(model, s, surf, live[q], P0[q], P0[q + n], V0[q], V0[q + n], s.ci[live[q]],
                s.cj[live[q]], A[q], A[q + n], capped[q], t0, el, rem)
        if not np.count_nonzero(stay):
            return
        st2 = np.concatenate((stay, stay))
        ls = live[stay]
        q2 = np.concatenate((ls, ls + K))
        Pe, Ve, LO, HI = Pe[st2], Ve[st2], LO[st2], HI[st2]
        tau, capped = tau[stay], capped[stay]
    else:
        ls = live
    Pn = np.minimum(np.maximum(Pe, LO), HI)  # keep inside the cell against round-off
    if q2 is None:
        s.P[:] = Pn
        s.V[:] = Ve
    else:
        s.P[q2] = Pn
        s.V[q2] = Ve
    el[ls] += tau
    rem[ls] -= tau
    rem[ls[~capped]] = 0.0


def _paper_scalar(model, s, surf, cache, live, t0, el, rem):
    """The paper-model pass of :func:`_paper_pass` object by object on Python floats: the
    same operations in the same order, numpy's choice where two operands tie (np.maximum and
    np.minimum take the second), numpy's transcendental functions. Returns the objects it
    leaves to the vectorised pass (a value that is not finite), unchanged."""
    p = model.params
    g, c, h_max, rl = p.g, p.c, p.h_max, model.rest_length
    K = s.x.size
    W, L, m = cache.W, cache.L, cache.m
    rec = cache.rec_l
    Pl, Vl = s.P.tolist(), s.V.tolist()
    cil, cjl = s.ci.tolist(), s.cj.tolist()
    reml, ell = rem.tolist(), el.tolist()
    left = []
    tau_eg = None
    for k in live.tolist():
        x, y, vx, vy = Pl[k], Pl[k + K], Vl[k], Vl[k + K]
        if not math.isfinite(x + y + vx + vy):
            left.append(k)
            continue
        i, j = cil[k], cjl[k]
        a1, b1, a2, b2, lo_x, hi_x, lo_y, hi_y, capped, x0, y0 = rec[i * m + j]
        u = (x - x0) / W
        v = (y - y0) / L
        gx = (a1 * (1 - v) + b1 * v) / W
        gy = (a2 * (1 - u) + b2 * u) / L
        den = 1.0 + gx * gx + gy * gy
        ax = -g * gx / den
        ay = -g * gy / den
        if abs(x - lo_x) <= rl or abs(x - hi_x) <= rl or abs(y - lo_y) <= rl or abs(y - hi_y) <= rl:
            hold, x, y, vx, vy = _rest1(model, surf, x, y, vx, vy, ax, ay, i, j, lo_x, hi_x, lo_y,
                                        hi_y, t0 + ell[k])
            if hold & 1:
                ax = 0.0
            if hold & 2:
                ay = 0.0
        tau = reml[k]
        if capped:
            tau = tau if tau < h_max else h_max
        if tau != tau_eg:
            tau_eg = tau
            E_t, G_t = _eg(cache, c, tau)
        # _crossing1 inline for the common case: no turn within tau and the end inside
        xe, vxe = _closed_form(x, vx, ax, c, E_t, G_t)
        ye, vye = _closed_form(y, vy, ay, c, E_t, G_t)
        if (vx * ax < 0 or vy * ay < 0 or xe < lo_x or xe > hi_x or ye < lo_y or ye > hi_y):
            tx, sx = _crossing1(cache, x, vx, ax, c, lo_x, hi_x, tau)
            ty, sy = _crossing1(cache, y, vy, ay, c, lo_y, hi_y, tau)
            if tx is None or ty is None:
                left.append(k)
                continue
            te = tx if tx < ty else ty   # np.minimum: a tie takes the second
            te = te if te < tau else tau
        else:
            te, tx, ty, sx, sy = tau, math.inf, math.inf, 0, 0
        if te == tau:
            xn, yn, vxn, vyn = xe, ye, vxe, vye
        else:
            E, G = _eg(cache, c, te)
            xn, vxn = _closed_form(x, vx, ax, c, E, G)
            yn, vyn = _closed_form(y, vy, ay, c, E, G)
        if not math.isfinite(xn + yn + vxn + vyn):
            left.append(k)
            continue
        xn = xn if xn > lo_x else lo_x   # np.maximum, then np.minimum: a tie takes the bound
        xn = xn if xn < hi_x else hi_x
        yn = yn if yn > lo_y else lo_y
        yn = yn if yn < hi_y else hi_y
        Pl[k], Pl[k + K], Vl[k], Vl[k + K] = xn, yn, vxn, vyn
        e = ell[k] + te
        ell[k] = e
        ev_x = tx <= te and tx <= ty
        ev_y = ty <= te and not ev_x
        reml[k] = 0.0 if not (ev_x or ev_y) and not capped else reml[k] - te
        if ev_x or ev_y:
            # the event functions work on the state's arrays: hand this object over and back
            s.P[k], s.P[k + K], s.V[k], s.V[k + K] = xn, yn, vxn, vyn
            _on_line(model, s, surf, k, 0 if ev_x else 1, sx if ev_x else sy, t0 + e)
            Pl[k], Pl[k + K], Vl[k], Vl[k + K] = (float(s.P[k]), float(s.P[k + K]),
                                                  float(s.V[k]), float(s.V[k + K]))
            cil[k], cjl[k] = int(s.ci[k]), int(s.cj[k])
            if not s.active[k]:
                reml[k] = 0.0
    s.P[:] = Pl
    s.V[:] = Vl
    rem[:] = reml
    el[:] = ell
    return left

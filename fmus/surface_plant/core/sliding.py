"""The sliding pass: which objects take the closed form, which the capped Runge-Kutta steps.
"""
from __future__ import annotations

import math

import numpy as np

from . import dispatch
from .closed import _hermite_root
from .crossings import _closed, _on_line
from .flight import _launch
from .friction import _accel, _accel1, _coulomb_3d, _coulomb_paper, _normal_force, _rest, _rest1, _rk4_1, _rk4_any, _stop
from .paper import _paper_pass
from .surface import _grad, _Patch


def _slide(model, s, surf, live, t0, el, rem, cache=None):
    """Advance sliding objects to their next event: closed form on flat static cells with
    viscous friction, otherwise capped Runge-Kutta (physical) or frozen accelerations (paper).

    With a ``cache`` of the held surface, the paper model with viscous friction takes
    :func:`_paper_pass` (the same arithmetic)."""
    p = model.params
    if cache is not None and p.paper and cache.closed_form:
        _paper_pass(model, s, surf, live, t0, el, rem, cache)
        return
    x, y = s.x[live], s.y[live]
    vx, vy = s.vx[live], s.vy[live]
    i, j = s.ci[live], s.cj[live]
    t = t0 + el[live]
    if p.paper:
        gx, gy, nonflat = _grad(model, surf, x, y, i, j, t)
        den = 1.0 + gx * gx + gy * gy
        ax, ay = -p.g * gx / den, -p.g * gy / den
        if p.coulomb:
            ax, ay = _coulomb_paper(p, gx, gy, ax, ay, vx, vy)
        hold = _rest(model, surf, x, y, i, j, vx, vy, ax, ay, t)
        if hold.any():
            ax = np.where(hold & 1, 0.0, ax)
            ay = np.where(hold & 2, 0.0, ay)
        capped = nonflat | p.coulomb
        _closed(model, s, surf, live, x, y, vx, vy, i, j, ax, ay, capped, t0, el, rem)
        return
    if dispatch.per_object("slide3d", live.size) and _slide_few(model, s, surf, live, t0, el, rem):
        return
    P = _Patch(model, surf, i, j)
    ax, ay, geff = _accel(model, P, x, y, vx, vy, t, None)
    # the surface curves or accelerates away faster than gravity: a normal force below
    # -1e-6·g lifts the object off (within that band contact holds: the gap it would open
    # over a step is far below rest_length)
    lift = geff < -1e-6 * p.g
    if lift.any():
        for q in np.flatnonzero(lift):
            _launch(model, s, surf, int(live[q]), t[q])
    hold = _rest(model, surf, x, y, i, j, vx, vy, ax, ay, t)
    if hold.any():
        ax, ay, _ = _accel(model, P, x, y, vx, vy, t, hold)
    else:
        hold = None
    z1, z2, z3, z4 = P.corners(t)
    rough = np.abs(z1 - z2 + z3 - z4) > model.flat_tol
    if p.coulomb:
        rough[:] = True
    if surf.moving:
        rough |= surf.cell_moving[i, j]
    rough &= ~lift
    closed = ~rough & ~lift
    if closed.all():
        _closed(model, s, surf, live, x, y, vx, vy, i, j, ax, ay, np.zeros(live.size, bool),
                t0, el, rem)
        return
    if closed.any():
        q = np.flatnonzero(closed)
        _closed(model, s, surf, live[q], x[q], y[q], vx[q], vy[q], i[q], j[q], ax[q], ay[q],
                np.zeros(q.size, bool), t0, el, rem)
    if rough.any():
        q = np.flatnonzero(rough)
        _rough(model, s, surf, P.take(q), live[q], x[q], y[q], vx[q], vy[q], i[q], j[q],
               None if hold is None else hold[q], t[q], el, rem, t0)


def _slide_few(model, s, surf, live, t0, el, rem) -> bool:
    """:func:`_slide`'s 3-D pass for the few objects of :func:`.dispatch.per_object` that all lift off or take the
    Runge-Kutta path (:func:`_rough1`, which reads the state itself): the gradient, normal
    force, Coulomb friction, resting contacts and the path's choice on Python floats, the same
    operations as :func:`_accel`, :func:`_coulomb_3d` and :func:`_rest`. False, with nothing
    changed, when an object would take the closed form (or a value is not finite): the
    vectorised pass then runs."""
    p, g = model.params, model.grid
    W, L = g.W, g.L
    Z, R = surf.Z0, surf.Zd if surf.moving else None
    lo_x, hi_x, lo_y, hi_y = model.bounds
    rl = model.rest_length
    plan = []
    for k in live.tolist():
        x, y, vx, vy = float(s.x[k]), float(s.y[k]), float(s.vx[k]), float(s.vy[k])
        t = t0 + float(el[k])
        if not math.isfinite(x + y + vx + vy + t):
            return False
        i, j = int(s.ci[k]), int(s.cj[k])
        zs = [float(Z[i, j]), float(Z[i + 1, j]), float(Z[i + 1, j + 1]), float(Z[i, j + 1])]
        rs = None if R is None else [float(R[i, j]), float(R[i + 1, j]), float(R[i + 1, j + 1]),
                                     float(R[i, j + 1])]
        d = t - surf.t0
        z1, z2, z3, z4 = zs if rs is None else [zc + rc * d for zc, rc in zip(zs, rs)]
        # _accel (hold None)
        gx, gy, w, geff = _normal_force(p.g, W, L, (z1, z2, z3, z4), rs, (x - i * W) / W,
                                        (y - j * L) / L, vx, vy)
        den = 1.0 + gx * gx + gy * gy
        q = geff / den
        ax, ay = -q * gx, -q * gy
        if p.coulomb:
            ax, ay = _coulomb_3d(p, gx, gy, den, geff, vx, vy, ax, ay)
        lift = geff < -1e-6 * p.g
        rough = abs(w) > model.flat_tol or p.coulomb
        if R is not None:
            rough = rough or bool(surf.cell_moving[i, j])
        if not (lift or rough):
            return False  # the closed form: the vectorised pass
        if not math.isfinite(ax + ay + geff):
            return False
        hold = 0
        lx, hx, ly, hy = float(lo_x[i, j]), float(hi_x[i, j]), float(lo_y[i, j]), float(hi_y[i, j])
        if abs(x - lx) <= rl or abs(x - hx) <= rl or abs(y - ly) <= rl or abs(y - hy) <= rl:
            # on this object's copies (the Runge-Kutta pass reads the state itself)
            hold = _rest1(model, surf, x, y, vx, vy, ax, ay, i, j, lx, hx, ly, hy, t)[0]
        plan.append((k, lift, hold, t, i, j, zs, rs))
    for k, lift, hold, t, i, j, zs, rs in plan:
        if lift:
            _launch(model, s, surf, k, t)
    for k, lift, hold, t, i, j, zs, rs in plan:
        if not lift:
            P = object.__new__(_Patch)
            P.W, P.L, P.t0 = W, L, surf.t0
            P.x0, P.y0 = [i * W], [j * L]
            P.z = tuple([z] for z in zs)
            P.r = None if rs is None else tuple([r] for r in rs)
            _rough1(model, s, surf, P, 0, k, hold, t, el, rem, t0)
    return True


def _rough(model, s, surf, P, live, x, y, vx, vy, i, j, hold, t, el, rem, t0):
    """Capped RK4 steps; a step that leaves the cell is cut at the crossing (Hermite root)."""
    p = model.params
    lo_x, hi_x, lo_y, hi_y = model.bounds
    if dispatch.per_object("rk4", live.size):
        for q in range(live.size):
            _rough1(model, s, surf, P, q, int(live[q]), 0 if hold is None else int(hold[q]),
                    float(t[q]), el, rem, t0)
        return
    dt = np.minimum(rem[live], p.h_max)
    xn, yn, vxn, vyn = _rk4_any(model, P, x, y, vx, vy, t, dt, hold)
    LX, HX, LY, HY = lo_x[i, j], hi_x[i, j], lo_y[i, j], hi_y[i, j]
    out = (xn < LX) | (xn > HX) | (yn < LY) | (yn > HY)
    ev_axis = np.full(live.size, -1)
    ev_side = np.zeros(live.size, dtype=int)
    if out.any():
        frac = np.ones(live.size)
        for q in np.flatnonzero(out):
            best = (1.0, -1, 0)
            for axis, p0, v0, p1, v1, lo, hi in ((0, x[q], vx[q], xn[q], vxn[q], LX[q], HX[q]),
                                                 (1, y[q], vy[q], yn[q], vyn[q], LY[q], HY[q])):
                for side, bnd in ((-1, lo), (1, hi)):
                    if (p1 - bnd) * side > 0:
                        f = _hermite_root(p0, v0, p1, v1, dt[q], bnd)
                        if f < best[0] or best[1] < 0:
                            best = (f, axis, side)
            frac[q], ev_axis[q], ev_side[q] = best
        q = np.flatnonzero(out)
        dq = dt[q] * frac[q]
        xn[q], yn[q], vxn[q], vyn[q] = _rk4_any(model, P.take(q), x[q], y[q], vx[q], vy[q], t[q], dq,
                                           None if hold is None else hold[q])
        dt[q] = dq
    if p.coulomb:
        vxn, vyn = _stop(vx, vy, vxn, vyn)
    s.x[live] = np.minimum(np.maximum(xn, LX), HX)
    s.y[live] = np.minimum(np.maximum(yn, LY), HY)
    s.vx[live], s.vy[live] = vxn, vyn
    el[live] += dt
    rem[live] -= dt
    rem[live[rem[live] <= 1e-15 * np.maximum(1.0, np.abs(t0))]] = 0.0
    for q in np.flatnonzero(ev_axis >= 0):
        k = int(live[q])
        _on_line(model, s, surf, k, int(ev_axis[q]), int(ev_side[q]), t0 + el[k])
        if not s.active[k]:
            rem[k] = 0.0


def _rough1(model, s, surf, P, q, k, hold, t, el, rem, t0, max_sub=20):
    """:func:`_rough` for one object on Python floats: up to ``max_sub`` substeps (one while
    held on a line, where the hold must be re-decided), stopping at a crossing or at lift-off."""
    p = model.params
    lo_x, hi_x, lo_y, hi_y = model.bounds
    i, j = int(s.ci[k]), int(s.cj[k])
    LX, HX, LY, HY = float(lo_x[i, j]), float(hi_x[i, j]), float(lo_y[i, j]), float(hi_y[i, j])
    x, y, vx, vy = float(s.x[k]), float(s.y[k]), float(s.vx[k]), float(s.vy[k])
    r = float(rem[k])
    e = float(el[k])
    n = 1 if hold else max_sub
    ev = None
    for _ in range(n):
        if r <= 0.0:
            break
        dt = min(r, p.h_max)
        stop = False
        if p.coulomb and (vx != 0.0 or vy != 0.0):
            # friction brings it to rest within this substep: end the substep there
            zq = tuple(float(c[q]) for c in P.z)
            rq = None if P.r is None else tuple(float(c[q]) for c in P.r)
            ax, ay = _accel1(p, P.W, P.L, zq, rq, x - float(P.x0[q]), y - float(P.y0[q]), vx, vy,
                             t - P.t0, hold)
            sp = math.hypot(vx, vy)
            apar = (ax * vx + ay * vy) / sp
            if apar < 0 and sp < -apar * dt:
                dt = sp / -apar
                stop = True
        xn, yn, vxn, vyn = _rk4_1(model, P, q, x, y, vx, vy, t, dt, hold)
        if stop:
            vxn = vyn = 0.0
        if xn < LX or xn > HX or yn < LY or yn > HY:
            best = (2.0, -1, 0)
            for axis, p0, v0, p1, v1, lo, hi in ((0, x, vx, xn, vxn, LX, HX), (1, y, vy, yn, vyn, LY, HY)):
                for side, bnd in ((-1, lo), (1, hi)):
                    if (p1 - bnd) * side > 0:
                        f = _hermite_root(p0, v0, p1, v1, dt, bnd)
                        if f < best[0]:
                            best = (f, axis, side)
            dt = dt * best[0]
            xn, yn, vxn, vyn = _rk4_1(model, P, q, x, y, vx, vy, t, dt, hold)
            ev = best[1:]
        if p.coulomb and vx * vxn + vy * vyn < 0:
            vxn, vyn = 0.0, 0.0
        x, y = min(max(xn, LX), HX), min(max(yn, LY), HY)
        vx, vy = vxn, vyn
        t += dt
        e += dt
        r -= dt
        if r <= 1e-15 * max(1.0, abs(t0)):
            r = 0.0
        if ev is not None:
            break
        if p.coulomb and vx == 0.0 and vy == 0.0:
            break  # stopped: stiction is decided again by the caller
        if (2.0 / (P.W * P.L)) * (P.z[0][q] - P.z[1][q] + P.z[2][q] - P.z[3][q]) * vx * vy \
                < -0.5 * p.g:
            break  # nearing lift-off on a saddle: let the caller check g_eff
    s.x[k], s.y[k], s.vx[k], s.vy[k] = x, y, vx, vy
    el[k] = e
    rem[k] = r
    if ev is not None:
        _on_line(model, s, surf, k, ev[0], ev[1], t0 + e)
        if not s.active[k]:
            rem[k] = 0.0

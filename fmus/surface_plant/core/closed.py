"""Closed forms on one cell: constant acceleration with viscous decay, its turn time, the
time it reaches a cell line (safeguarded Newton), and the Hermite root of a Runge-Kutta step.
"""
from __future__ import annotations

import math

import numpy as np

from . import dispatch

# Callers run under np.errstate(all="ignore"): infinities from vanishing accelerations are
# filtered explicitly.
_SERIES = 1e-2  # below c·t = 0.01 the series of G is used (5 terms: error < 1e-14 relative)


def _series(t, ct):
    """G(t) by its series, for c·t below _SERIES."""
    return t * t * (0.5 - ct * (1 / 6 - ct * (1 / 24 - ct * (1 / 120 - ct / 720))))


def _EG(c: float, t):
    """E(t) = (1 - exp(-c t)) / c and G(t) = ∫0^t E = (t - E) / c (t and t²/2 when c = 0), of
    one time (a Python float: E and G are floats) or of an array of times.

    A float takes numpy's expm1 too (libm's differs in the last bit), so one time gives the
    bits the array gives it."""
    if c == 0.0:
        return t, 0.5 * t * t
    ct = c * t
    if not isinstance(ct, np.ndarray):
        E = -float(np.expm1(-ct)) / c
        return E, (_series(t, ct) if ct < _SERIES else (t - E) / c)
    E = -np.expm1(-ct) / c
    if ct.size and ct.max() < _SERIES:
        return E, _series(t, ct)
    G = (t - E) / c
    small = ct < _SERIES
    if small.any():
        G[small] = _series(t[small], ct[small])
    return E, G


def _closed_form(p0, v0, a, c, E, G):
    """Position and velocity under constant a and viscous decay c, given E and G of the time
    (:func:`_EG`); floats or arrays."""
    return p0 + v0 * E + a * G, v0 * (1.0 - c * E) + a * E


def _advance(p0, v0, a, c, t):
    """Position and velocity after time t (a float or an array) under constant a and viscous
    decay c (floats or arrays)."""
    return _closed_form(p0, v0, a, c, *_EG(c, t))


def _turn_time(v0, a, c):
    """Time > 0 at which the velocity component reverses, +inf if it never does."""
    opposite = (v0 * a) < 0
    t = -v0 / a if c == 0.0 else np.log1p(-c * v0 / a) / c
    return np.where(opposite & np.isfinite(t) & (t > 0), t, np.inf)


# The one-object forms below (the per-object passes of dispatch.per_object) perform the same
# IEEE operations in the same order as the array forms and reproduce numpy's choices where
# operations tie: they give the array forms' results to the bit (tests/test_plant_fast.py).
def _root1(p0: float, v0: float, a: float, c: float, bound: float, ta: float, tb: float):
    """:func:`_root` of one object, on Python floats; None where it needs the vectorised
    one (a value that is not finite)."""
    lo, hi = ta, tb
    fa = _advance(p0, v0, a, c, lo)[0] - bound
    fb = _advance(p0, v0, a, c, hi)[0] - bound
    if not math.isfinite(fa + fb + lo + hi):
        return None
    sgn = 1.0 if fb > 0 else (-1.0 if fb < 0 else 0.0)
    done = fa * sgn >= 0
    denom = fb - fa
    t = lo if (done or denom == 0) else lo - fa * (hi - lo) / denom
    # np.clip with array bounds: a tie takes the bound
    t = t if t > lo else lo
    t = t if t < hi else hi
    for _ in range(60):
        if done:
            break
        p, v = _advance(p0, v0, a, c, t)
        f = (p - bound) * sgn
        if f >= 0:   # at or past the bound -> root <= t
            hi = t
        else:
            lo = t
        tn = t - (p - bound) / v if v != 0.0 else math.inf
        if not (math.isfinite(tn) and lo < tn < hi):
            tn = 0.5 * (lo + hi)
        scale = abs(t) if abs(t) > 1.0 else 1.0
        if not math.isfinite(scale + tn):
            return None
        exact = f == 0
        done = exact or abs(tn - t) <= 1e-15 * scale or hi - lo <= 1e-15 * scale
        if not exact:
            t = tn
    return t


def _root(p0, v0, a, c, bound, ta, tb):
    """First time in [ta, tb] where p(t) = bound, p monotone on [ta, tb] (vectorised).

    Safeguarded Newton on the closed form, started from the secant of the bracket. A few
    objects are solved one by one (:func:`_root1`, the same result)."""
    if dispatch.per_object("root", p0.size):
        out = np.empty(p0.size)
        for q in range(p0.size):
            r = _root1(float(p0[q]), float(v0[q]), float(a[q]), c, float(bound[q]), float(ta[q]),
                       float(tb[q]))
            out[q] = r if r is not None else _root_v(p0[q:q + 1], v0[q:q + 1], a[q:q + 1], c,
                                                      bound[q:q + 1], ta[q:q + 1], tb[q:q + 1])[0]
        return out
    return _root_v(p0, v0, a, c, bound, ta, tb)


def _root_v(p0, v0, a, c, bound, ta, tb):
    """:func:`_root` on arrays."""
    lo = ta.copy()
    hi = tb.copy()
    fa = _advance(p0, v0, a, c, lo)[0] - bound
    fb = _advance(p0, v0, a, c, hi)[0] - bound
    sgn = np.sign(fb)  # side reached at tb
    done = fa * sgn >= 0  # already at or past the bound at ta
    denom = fb - fa
    t = np.where(done | (denom == 0), lo, lo - fa * (hi - lo) / np.where(denom == 0, 1.0, denom))
    t = np.clip(t, lo, hi)
    for _ in range(60):
        if done.all():
            break
        p, v = _advance(p0, v0, a, c, t)
        f = (p - bound) * sgn
        past = f >= 0  # at or past the bound -> root <= t
        hi = np.where(~done & past, t, hi)
        lo = np.where(~done & ~past, t, lo)
        tn = t - (p - bound) / v
        ok = np.isfinite(tn) & (tn > lo) & (tn < hi)
        tn = np.where(ok, tn, 0.5 * (lo + hi))
        scale = np.maximum(1.0, np.abs(t))
        exact = f == 0  # t is the root: keep it
        conv = exact | (np.abs(tn - t) <= 1e-15 * scale) | (hi - lo <= 1e-15 * scale)
        t = np.where(done | exact, t, tn)
        done = done | conv
    return t


def _crossing(p0, v0, a, c, lo_b, hi_b, tau):
    """Earliest time in [0, tau] at which p leaves [lo_b, hi_b] and the side (-1, +1; 0 none)."""
    K = p0.shape[0]
    t_cross = np.full(K, np.inf)
    side = np.zeros(K, dtype=np.int8)
    ts = _turn_time(v0, a, c)
    has_turn = ts < tau
    ts_c = np.where(has_turn, ts, tau)
    p_e, _ = _advance(p0, v0, a, c, tau)
    p_s = np.where(has_turn, _advance(p0, v0, a, c, ts_c)[0], p_e) if has_turn.any() else p_e
    out_s = (p_s < lo_b) | (p_s > hi_b)
    out_e = (p_e < lo_b) | (p_e > hi_b)
    if not (out_s.any() or out_e.any()):
        return t_cross, side
    # case 1: leaves before (or without) the turn -> root in [0, ts_c]
    # case 2: inside at the turn, out at the end -> root in [ts, tau]
    c2 = ~out_s & out_e & has_turn
    for sel, ta, tb, pref in ((out_s, np.zeros(K), ts_c, p_s), (c2, ts_c, tau, p_e)):
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        sd = np.where(pref[idx] > hi_b[idx], 1, -1).astype(np.int8)
        bound = np.where(sd > 0, hi_b[idx], lo_b[idx])
        t_cross[idx] = _root(p0[idx], v0[idx], a[idx], c, bound, ta[idx], tb[idx])
        side[idx] = sd
    return t_cross, side


def _hermite_root(p0, v0, p1, v1, dt, bound):
    """First s in [0, 1] where the cubic Hermite interpolant of a step reaches ``bound``."""
    a0, b0 = p0 - bound, p1 - bound  # h00 + h01 = 1: the shift moves both end values
    c3 = 2 * a0 + dt * v0 - 2 * b0 + dt * v1
    c2 = -3 * a0 - 2 * dt * v0 + 3 * b0 - dt * v1
    c1 = dt * v0
    if not math.isfinite(c3 + c2 + c1 + a0):
        return 1.0  # a diverged state: no crossing to find (the outputs say it is not finite)
    r = np.roots([c3, c2, c1, a0]) if c3 != 0 else np.roots([c2, c1, a0])
    # a start on the bound moving inwards is no crossing: only later roots count then
    lo = 1e-9 if a0 == 0.0 else -1e-12
    r = r.real[(np.abs(r.imag) <= 1e-9) & (r.real > lo) & (r.real <= 1 + 1e-12)]
    return float(min(max(r.min(), 0.0), 1.0)) if r.size else 1.0


def _turn1(v0: float, a: float, c: float) -> float:
    """:func:`_turn_time` of one velocity component."""
    if not v0 * a < 0:
        return math.inf
    t = -v0 / a if c == 0.0 else float(np.log1p(-c * v0 / a)) / c
    return t if (math.isfinite(t) and t > 0) else math.inf


def _far_turn(cache, c: float, tau: float) -> float:
    """A bound above which log1p(z)/c, computed, exceeds tau: expm1(c·tau)·(1 + 1e-9) (the
    turn time's rounding is some 1e-16 of it), remembered per tau."""
    b = cache.far.get(tau)
    if b is None:
        if len(cache.far) > 64:
            cache.far.clear()
        b = cache.far[tau] = math.expm1(c * tau) * (1.0 + 1e-9)
    return b


def _crossing1(cache, p0, v0, a, c, lo, hi, tau):
    """:func:`_crossing` of one axis of one object: (time, side), None where it needs the
    vectorised one."""
    if c != 0.0 and v0 * a < 0 and -c * v0 / a > _far_turn(cache, c, tau):
        ts = math.inf  # the velocity turns after tau: no need of the turn time itself
    else:
        ts = _turn1(v0, a, c)
    turn = ts < tau
    tsc = ts if turn else tau
    pe = _closed_form(p0, v0, a, c, *_eg(cache, c, tau))[0]
    if turn:
        ps = _closed_form(p0, v0, a, c, *_eg(cache, c, tsc))[0]
    else:
        ps = pe
    if ps < lo or ps > hi:
        sd = 1 if ps > hi else -1
        r = _root1(p0, v0, a, c, hi if sd > 0 else lo, 0.0, tsc)
    elif turn and (pe < lo or pe > hi):
        sd = 1 if pe > hi else -1
        r = _root1(p0, v0, a, c, hi if sd > 0 else lo, tsc, tau)
    else:
        return math.inf, 0
    return (None, 0) if r is None else (r, sd)


def _eg(cache, c: float, t: float):
    """:func:`_EG` of one time, remembered per time (most passes use the whole step)."""
    r = cache.eg.get(t)
    if r is None:
        if len(cache.eg) > 64:
            cache.eg.clear()
        r = cache.eg[t] = _EG(c, t)
    return r

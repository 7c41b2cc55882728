"""The step: the step cache, the shortcuts of a held surface and the event loop.
"""
from __future__ import annotations

import time

import numpy as np

from . import dispatch
from .closed import _EG
from .collisions import _COLLIDE_CHUNK, _collide, _free_time, _steepest_slope
from .flight import _fly, _surface_impulse
from .model import DEFAULT_BUDGET, PlantModel, PlantState, StepBudget, StepBudgetError
from .sliding import _slide
from .surface import _Surface


def _over_budget(model, state, live, rem, t, budget, started, passes):
    """Raise StepBudgetError if the live objects' remaining motion exceeds the budget."""
    speed = np.abs(state.vx[live]) + np.abs(state.vy[live])
    lines = speed * rem[live] / min(model.grid.W, model.grid.L)
    q = int(np.argmax(lines))
    k = int(live[q])
    over = not lines[q] <= budget.crossings  # NaN too
    if not over and passes < budget.passes and time.monotonic() - started <= budget.seconds:
        return
    what = (f"obj[{k + 1}] at ({state.x[k]:.6g}, {state.y[k]:.6g}) moves at speed "
            f"({state.vx[k]:.3g}, {state.vy[k]:.3g}) (length unit per s)")
    if over:
        raise StepBudgetError(
            f"{what}: it would cross about {lines[q]:.3g} cell lines in the {rem[k]:.6g} s left "
            f"of the step at t = {t!r}, more than the step budget of {budget.crossings:g}")
    raise StepBudgetError(
        f"{what}: the step at t = {t!r} has taken {passes} event passes and "
        f"{time.monotonic() - started:.3g} s, past the step budget of {budget.passes} passes "
        f"or {budget.seconds:g} s (crossings and walls {state.events}, impacts "
        f"{state.impacts}, flights {state.flights}, collisions {state.collisions} so far)")


def _budget_first(model, state, live, h, t, budget, started):
    """The budget's check before a step's first pass, of objects that all have h to go: a
    bound on the largest speed settles it in two operations; near the budget the exact one."""
    V = state.V
    if 2.0 * float(np.abs(V).max()) * h <= budget.crossings * min(model.grid.W, model.grid.L):
        return
    _over_budget(model, state, live, np.full(state.x.size, h), t, budget, started, 0)


_NEG_ZERO = np.int64(-2 ** 63)  # the bits of -0.0 read as an int64 (no other float has them)


class StepCache:
    """What a plant keeps from one step to the next so as not to redo it (issue 21).

    :func:`step` gives the same results, to the bit, with or without one (without, each call
    makes its own). It holds the per-cell table of a held surface (keyed by the heights' bytes,
    so that a change of any bit, the sign of a zero included, rebuilds it), each object's cell
    bounds (keyed by the cells), and the objects found at rest (:func:`_rest_after`).
    """

    def __init__(self, model: PlantModel):
        g = model.grid
        self.model = model
        self.m = g.m
        lo_x, hi_x, lo_y, hi_y = model.bounds
        self.lo_x, self.hi_x = lo_x.ravel(), hi_x.ravel()
        self.lo_y, self.hi_y = lo_y.ravel(), hi_y.ravel()
        i = np.repeat(np.arange(g.n), g.m)
        j = np.tile(np.arange(g.m), g.n)
        # on cells where u = (x - i·W)/W stays <= 1 (so 1 - u >= 0, v likewise) the patch
        # weights all have the sign +: a cell whose corners are zeros has the height +0
        # unless all four are -0 (see heights())
        self.unit = ((self.hi_x - i * g.W) / g.W <= 1.0) & ((self.hi_y - j * g.L) / g.L <= 1.0)
        self.ncell = g.n * g.m
        self.org = np.concatenate((i * g.W, j * g.L))  # cell origins [x0; y0], as _uv has them
        self.org_l = self.org.tolist()
        self.bounds_l = (self.lo_x.tolist(), self.hi_x.tolist(), self.lo_y.tolist(), self.hi_y.tolist())
        self.W, self.L = g.W, g.L
        self.wl = {}  # n -> [W]*n + [L]*n
        self.eg = {}  # t -> (E(t), G(t)) on floats (closed._EG)
        self.far = {}  # tau -> a bound on the turn times beyond tau (_far_turn)
        self.closed_form = not model.params.coulomb
        self.flat_tol = model.flat_tol
        self.zkey = None
        self.ckey = None
        self.quiet = None
        self.quiet_key = None
        self.lkey = None     # (zkey, ckey, active, fly) that ``all_level`` is for
        self.clean = None    # lkey after a :func:`_level_step` (see heights())
        self.vkey = None     # (V after a _level_step, h, budget): its budget check holds on
        self.work = None     # [x; y; vx; vy] of the next step
        self.hkey = None     # what the last heights() result was computed from
        self.decay = {}      # h -> (E(h), 1 - c·E(h)) of the viscous decay

    def surface(self, Z: np.ndarray) -> None:
        """Keep the held heights Z (by their bytes: a change of any bit, the sign of a zero
        included, is a new table); the per-cell table below is made on first use."""
        key = Z.tobytes()
        if key == self.zkey:
            return
        self.zkey = key
        self._Z = Z.copy()
        self._tab = {}

    def _table(self, name):
        t = self._tab
        if name in t:
            return t[name]
        Z = self._Z
        if "corners" not in t:
            t["corners"] = (Z[:-1, :-1].ravel(), Z[1:, :-1].ravel(), Z[1:, 1:].ravel(),
                            Z[:-1, 1:].ravel())
        z1, z2, z3, z4 = t["corners"]
        if name == "level":     # four equal corners: the gradient is a zero
            t[name] = (z1 == z2) & (z1 == z3) & (z1 == z4)
        elif name in ("ac", "bd"):
            # the patch gradient's factors, as _grad forms them per object: gx from (z2 - z1,
            # z3 - z4) and v, gy from (z4 - z1, z3 - z2) and u
            t["ac"] = np.concatenate((z2 - z1, z4 - z1))
            t["bd"] = np.concatenate((z3 - z4, z3 - z2))
        elif name == "nonflat":
            t[name] = np.abs(z1 - z2 + z3 - z4) > self.flat_tol
        elif name == "rec":
            # the same as Python floats, for the one-object pass (_paper_scalar): per cell
            # (gx's factors, gy's factors, bounds, capped, origin)
            ac, bd, nc = self._table("ac").tolist(), self._table("bd").tolist(), self.ncell
            t[name] = list(zip(ac[:nc], bd[:nc], ac[nc:], bd[nc:], *self.bounds_l,
                               self._table("nonflat").tolist(), self.org_l[:nc], self.org_l[nc:]))
        elif name == "zero":    # every corner a zero, on a cell of unit
            t[name] = self._table("level") & (z1 == 0.0) & self.unit
        elif name == "zval":    # the height there: -0 when all four corners are -0
            neg = np.signbit(z1) & np.signbit(z2) & np.signbit(z3) & np.signbit(z4)
            t[name] = np.where(neg, -0.0, 0.0)
        return t[name]

    level = property(lambda self: self._table("level"))
    corners = property(lambda self: self._table("corners"))
    ac = property(lambda self: self._table("ac"))
    bd = property(lambda self: self._table("bd"))
    nonflat = property(lambda self: self._table("nonflat"))
    rec_l = property(lambda self: self._table("rec"))
    zero = property(lambda self: self._table("zero"))
    zval = property(lambda self: self._table("zval"))

    def level_cells(self, s: "PlantState") -> bool:
        """True when every object slides (active, not flying) on a level cell of the table
        (and, memoised with it, the zero-cell heights of the objects' cells)."""
        c = self.cells(s)
        key = (self.zkey, self.ckey, s.active.tobytes(), s.fly.tobytes())
        if self.lkey != key:
            self.all_level = bool(self.level[c].all() and s.active.all() and not s.fly.any())
            # what heights() reads after a level step
            self.all_zero = self.all_level and bool(self.zero[c].all())
            self.zval_c = self.zval[c] if self.all_zero else None
            self.lkey = key
        return self.all_level

    def decay_of(self, c: float, h: float):
        """(E(h), 1 - c·E(h)) as :func:`_EG` and :func:`_advance` compute them."""
        d = self.decay.get(h)
        if d is None:
            E = _EG(c, h)[0]
            d = (E, 1.0 - c * E)
            if len(self.decay) > 8:
                self.decay.clear()
            self.decay[h] = d
        return d

    def cells(self, s: "PlantState") -> np.ndarray:
        """Flat cell index i·m + j of every object; keeps their bounds [x; y] in lo, hi."""
        key = s.ci.tobytes() + s.cj.tobytes()
        if key != self.ckey:
            c = s.ci * self.m + s.cj
            self.c = c
            self.lo = np.concatenate((self.lo_x[c], self.lo_y[c]))
            self.hi = np.concatenate((self.hi_x[c], self.hi_y[c]))
            self.org_c = self.org[np.concatenate((c, c + self.ncell))]
            K = c.size
            self.wl_c = np.concatenate((np.full(K, self.W), np.full(K, self.L)))
            self.ckey = key
        return self.c


def step(model: PlantModel, state: PlantState, Z: np.ndarray, t0: float, h: float,
         Z0: np.ndarray | None = None, budget: StepBudget = DEFAULT_BUDGET,
         cache: StepCache | None = None) -> PlantState:
    """Advance all objects from t0 to t0 + h; ``Z`` are the node heights at t0 + h.

    With ``Z0`` (the heights at t0) and ``moving_surface`` the heights move linearly from Z0
    to Z over the step (physical model); otherwise ``Z`` is held over the whole step. Modifies
    ``state`` in place and returns it. Heights have shape (n+1, m+1); values of nodes that do
    not exist are never read. A step that would cost more than ``budget`` raises
    :class:`StepBudgetError` (the state is then partly advanced). ``cache`` (a
    :class:`StepCache` of this model, passed at every step; default: one the state keeps)
    saves work from step to step; the results are the same without it.
    """
    if not h > 0:
        raise ValueError(f"step size must be > 0, got {h!r}")
    p = model.params
    h = float(h)
    if dispatch.SPEC_ONLY:
        cache = None
    else:
        if cache is None:  # the state keeps one for callers that pass none
            cache = state.__dict__.get("_cache")
            if cache is None or cache.model is not model:
                cache = state._cache = StepCache(model)
        cache.clean = None
    held = Z0 is None or not p.moving_surface or p.paper
    if cache is not None and not np.count_nonzero(state.active):
        # every object delivered: only the surface's rate is still state
        state.zdot = None if held else (np.asarray(Z, float) - Z0) / h
        return state
    if cache is not None and held and cache.closed_form and (p.radius == 0.0 or state.x.size == 1) \
            and _level_step(model, state, np.asarray(Z, float), h, t0, budget, cache):
        return state
    with np.errstate(all="ignore"):
        impulse = False
        if not held:
            surf = _Surface(np.asarray(Z0, float), (np.asarray(Z, float) - Z0) / h, t0)
            impulse = _surface_impulse(model, state, surf, t0, h)
            state.zdot = surf.Zd
            if not surf.cell_moving.any():
                surf = _Surface(np.asarray(Z, float), None, t0)
        else:
            surf = _Surface(np.asarray(Z, float), None, t0)
            state.zdot = None
        K = state.x.size
        collide = p.radius > 0 and K > 1
        static = cache is not None and not surf.moving and not impulse
        if static:
            cache.surface(surf.Z0)
        if collide:
            # collisions are resolved at the end of chunks of at most h_max/10 (the error
            # of that, ~2·a·chunk in velocity a collision, drives the chatter of queued
            # disks: at h_max the sized scenario A means moved by ~20 %); a stretch in which
            # no two disks can reach each other (_free_time) is one chunk
            if cache is not None:
                cache.quiet = None
            hc = h / max(1, int(np.ceil(h / (_COLLIDE_CHUNK * p.h_max) - 1e-9)))
            smax = None if surf.moving else _steepest_slope(model, surf)
            t, end = t0, t0 + h
            started = time.monotonic()
            while True:
                tau = max(_free_time(model, state, smax, end - t), hc)
                last = tau >= end - t - 1e-9 * hc
                tb = end if last else t + tau
                _run(model, state, surf, t, tb - t, budget, started, cache if static else None)
                _collide(model, state, surf, tb, tb - t)
                if last:
                    break
                t = tb
        elif static and (p.paper or not (p.coulomb or cache.nonflat.any())):
            # objects at rest are left out only where every pass treats each object on its
            # own: the 3-D model's Runge-Kutta pass (Coulomb friction, warped cells) chooses
            # its method by the number of objects it steps (_rough: a few one by one, dispatch.FEW["rk4"])
            key = (cache.zkey, h)
            skip = cache.quiet if cache.quiet_key == key else None
            before = _rest_before(state, skip)
            _run(model, state, surf, t0, h, budget, time.monotonic(), cache, skip)
            cache.quiet = _rest_after(state, skip, before)
            cache.quiet_key = key
        else:
            if cache is not None:
                cache.quiet = None
            _run(model, state, surf, t0, h, budget, time.monotonic(), cache if static else None)
    return state


def _level_step(model, s, Z, h, t0, budget, cache) -> bool:
    """The whole step when every object slides on a level cell of held heights Z and stays
    inside it, viscous friction only: :func:`_level_pass` for all of them at once (objects at
    rest included: a zero velocity stays a zero there). False, with nothing changed, when that
    is not the case; the event loop then steps them."""
    cache.surface(Z)
    if not cache.level_cells(s):
        return False
    K = s.x.size
    PV = s.PV
    if cache.vkey != (s.V.tobytes(), h, budget):
        # after a level step |V| only shrank (1 - c·E(h) is in [0, 1]): its check still holds
        _budget_first(model, s, np.arange(K), h, t0, budget, time.monotonic())
    E, k = cache.decay_of(model.params.c, h)
    W = cache.work
    if W is None or W.size != PV.size:
        W = cache.work = np.empty(PV.size)
    Pn, Vn = W[:2 * K], W[2 * K:]
    np.multiply(s.V, E, out=Pn)
    Pn += s.P
    np.multiply(s.V, k, out=Vn)
    # outside the cell, or a -0 (whose sign the zero acceleration would decide): not here
    if np.count_nonzero((Pn < cache.lo) | (Pn > cache.hi)) \
            or np.count_nonzero(W.view(np.int64) == _NEG_ZERO):
        return False
    PV[:] = W
    s.zdot = None
    cache.quiet = None
    cache.clean = cache.lkey
    cache.vkey = (Vn.tobytes(), h, budget)
    return True


def _rest_before(s, skip):
    """Objects that may be at rest (sliding, both velocities 0) and their state before a step
    on a held surface: (indices, state, event counters), None if there are none."""
    K = s.x.size
    if np.count_nonzero(s.V) == 2 * K:
        return None  # no velocity component is 0
    zero = s.V == 0.0
    cand = zero[:K] & zero[K:]
    if not np.count_nonzero(cand):
        return None
    cand &= s.active & ~s.fly
    if skip is not None:
        cand &= ~skip
    k = np.flatnonzero(cand)
    if k.size == 0:
        return None
    k2 = np.concatenate((k, k + K))
    return (k, s.P[k2].view(np.int64), s.V[k2].view(np.int64), s.ci[k], s.cj[k],
            (s.events, s.impacts, s.flights, s.collisions))


def _rest_after(s, skip, before):
    """The objects at rest after a step on a held surface (the exact rest test).

    An object is at rest when its velocity was 0 and a whole step, with no event anywhere,
    left every bit of its state as it was: its acceleration is then exactly 0 (the closed form
    gave v = a·E(h) = 0, Runge-Kutta v = h·Σa/6 = 0) and every later step with the same
    heights and step size, and no collisions, leaves it so again; such steps skip it. The
    surface's heights (by bytes) and the step size are the cache's key for this."""
    quiet = skip
    if before is not None and before[5] == (s.events, s.impacts, s.flights, s.collisions):
        k, P0, V0, ci, cj, _ = before
        K = s.x.size
        k2 = np.concatenate((k, k + K))
        same = (s.P[k2].view(np.int64) == P0) & (s.V[k2].view(np.int64) == V0)
        same = same[:k.size] & same[k.size:] & (s.ci[k] == ci) & (s.cj[k] == cj) & s.active[k]
        if same.any():
            quiet = np.zeros(K, bool) if skip is None else skip.copy()
            quiet[k[same]] = True
    return quiet


def _run(model, state, surf, t0, h, budget, started, cache=None, skip=None):
    """The event loop: each pass advances every live object to its next event or cap.

    With a ``cache`` (a held surface) objects on level cells take their step in closed form
    first (:func:`_level_pass`); ``skip`` marks objects at rest, which are not stepped."""
    act = state.active if skip is None else state.active & ~skip
    rem = np.where(act, h, 0.0)
    el = np.zeros_like(rem)
    live0 = np.flatnonzero(rem > 0.0)
    if live0.size:
        # the budget's first check, on every object to step (as before the first pass)
        _budget_first(model, state, live0, h, t0, budget, started)
    if cache is not None and cache.closed_form and not (model.params.paper and dispatch.per_object("paper", state.x.size)):
        _level_pass(model, state, cache, act, h, el, rem)
    for it in range(budget.passes + 1):
        live = np.flatnonzero(rem > 0.0)
        if live.size == 0:
            return
        if it % 64 == 0 and it:
            _over_budget(model, state, live, rem, t0, budget, started, it)
        if it % 64 == 63:
            # a diverged object (overflowing inputs) stops here; its outputs are not finite
            v = np.abs(state.vx[live]) + np.abs(state.vy[live]) + np.abs(state.vz[live])
            bad = ~np.isfinite(state.x[live] + state.y[live] + v) | (v > 1e150)
            if bad.any():
                state.x[live[bad]] = np.nan
                rem[live[bad]] = 0.0
                continue
        fly = state.fly[live]
        if fly.any():
            for k in live[fly]:
                _fly(model, state, surf, int(k), t0, el, rem)
            live = live[~fly]
            if live.size == 0:
                continue
        _slide(model, state, surf, live, t0, el, rem, cache)
    live = np.flatnonzero(rem > 0.0)
    if live.size:
        _over_budget(model, state, live, rem, t0, budget, started, budget.passes)


def _level_pass(model, s, cache, act, h, el, rem):
    """The whole step of the sliding objects on level cells of a held surface, viscous
    friction only, that stay inside their cell: the pass :func:`_slide` gives them, in fewer
    operations.

    On a level cell the gradient is a zero, so the acceleration a is +0 or -0 (in both models;
    no hold, no lift-off, no cap) and :func:`_closed` advances p + v·E(h) + a·G(h),
    v·(1 - c·E(h)) + a·E(h) with no crossing when that end point is inside the cell. Adding a
    zero changes no bit of a sum except when the sum is -0: objects whose new position or
    velocity is -0 are left to :func:`_slide`, which knows a's sign."""
    c = cache.cells(s)
    lev = cache.level[c] & act & ~s.fly
    if not lev.any():
        return
    E, k = cache.decay_of(model.params.c, h)
    K = s.x.size
    P, V = s.P, s.V
    if lev.all():
        Pn = P + V * E
        Vn = V * k
        bad = (Pn < cache.lo) | (Pn > cache.hi) | (np.minimum(Pn.view(np.int64), Vn.view(np.int64)) == _NEG_ZERO)
        if not bad.any():
            P[:] = Pn
            V[:] = Vn
            el += h
            rem -= h
            return
        ok = ~(bad[:K] | bad[K:])
        q = np.flatnonzero(ok)
        q2 = np.concatenate((q, q + K))
        P[q2] = Pn[q2]
        V[q2] = Vn[q2]
    else:
        q = np.flatnonzero(lev)
        q2 = np.concatenate((q, q + K))
        Pn = P[q2] + V[q2] * E
        Vn = V[q2] * k
        bad = (Pn < cache.lo[q2]) | (Pn > cache.hi[q2]) | (np.minimum(Pn.view(np.int64), Vn.view(np.int64)) == _NEG_ZERO)
        ok = ~(bad[:q.size] | bad[q.size:])
        if not ok.all():
            q = q[ok]
            ok2 = np.concatenate((ok, ok))
            q2, Pn, Vn = q2[ok2], Pn[ok2], Vn[ok2]
        P[q2] = Pn
        V[q2] = Vn
    el[q] += h
    rem[q] -= h

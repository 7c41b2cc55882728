"""Object dynamics on the morphing surface (paper §3.2, DESIGN.md §2): pure numpy core.

Point masses under a = -g·∇z/(1 + |∇z|²) - (b/m)·v on the bilinear patch of each cell (the
paper's plane on a flat cell), elastic barriers along the outline of the present cells,
exit segments, optional Coulomb friction with stiction. Integration is event-driven: on a
flat cell the motion between cell-line crossings has a closed form, crossing times are found
by bracketed Newton, so the result is exact (to round-off) at any communication step and no
object can tunnel through a barrier.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..common.geometry import GeometryError, Grid, patch_gradient, patch_height

__all__ = ["PlantParams", "Exit", "PlantModel", "PlantState", "initial_state", "step",
           "accelerations", "surface_height", "energy"]

_SIDES = {"W": (0, -1), "E": (0, +1), "S": (1, -1), "N": (1, +1)}


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the objects (all objects share them).

    Parameters
    ----------
    g : float
        Gravity [length/s²] (9.81 in SI; the paper's runs used 9.81 with lengths in cm).
    b : float
        Viscous friction coefficient [kg/s] (the paper's b_f); acceleration term (b/m)·v.
    mass : float
        Object mass [kg].
    mu_s, mu_k : float
        Static and kinetic Coulomb friction coefficients; 0 disables Coulomb friction.
    h_max : float
        Largest internal step [s] where the closed form is not exact (non-flat cells,
        Coulomb friction); flat cells with viscous friction use the whole step.
    flat_tol : float
        A cell counts as flat when |Z1 - Z2 + Z3 - Z4| <= flat_tol [length].
    rest_length : float
        An object on a wall or in a crease between cells whose next excursion v²/(2|a|)
        would be shorter than this [length] comes to rest there (ends Zeno bouncing).
    """

    g: float = 9.81
    b: float = 0.1
    mass: float = 1.0
    mu_s: float = 0.0
    mu_k: float = 0.0
    h_max: float = 1e-3
    flat_tol: float = 1e-9
    rest_length: float = 1e-9

    def __post_init__(self):
        for name in ("g", "mass", "h_max"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("b", "mu_s", "mu_k", "flat_tol", "rest_length"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.mu_k > self.mu_s:
            raise ValueError(f"mu_k ({self.mu_k}) must not exceed mu_s ({self.mu_s})")

    @property
    def c(self) -> float:
        """Viscous decay rate b/m [1/s]."""
        return self.b / self.mass

    @property
    def coulomb(self) -> bool:
        return self.mu_s > 0 or self.mu_k > 0


@dataclass(frozen=True)
class Exit:
    """An open segment of the outline: side ``side`` ('W', 'E', 'S', 'N') of cell C(I, J),
    from fraction ``lo`` to ``hi`` of its length (measured from the south or west end)."""

    I: int
    J: int
    side: str
    lo: float = 0.0
    hi: float = 1.0


@dataclass(frozen=True, eq=False)
class PlantModel:
    """Structure and parameters of a plant: grid, physics, exits (validated)."""

    grid: Grid
    params: PlantParams = PlantParams()
    exits: tuple[Exit, ...] = ()
    _exit_table: dict = field(init=False, repr=False)
    pad: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        table: dict[tuple[int, int, str], list[tuple[float, float]]] = {}
        pad = self.grid.padded_mask()
        object.__setattr__(self, "pad", pad)
        for k, e in enumerate(self.exits):
            if e.side not in _SIDES:
                raise GeometryError(f"exits[{k}].side must be one of W, E, S, N, got {e.side!r}")
            self.grid.check_cell(e.I, e.J, what=f"exits[{k}] cell")
            if not (0.0 <= e.lo < e.hi <= 1.0):
                raise GeometryError(f"exits[{k}] needs 0 <= lo < hi <= 1, got {e.lo}, {e.hi}")
            axis, d = _SIDES[e.side]
            ni, nj = (e.I + d, e.J) if axis == 0 else (e.I, e.J + d)
            if pad[ni, nj]:
                raise GeometryError(
                    f"exits[{k}]: side {e.side} of C({e.I},{e.J}) is not on the outline "
                    f"(C({ni},{nj}) is a present cell)")
            table.setdefault((e.I - 1, e.J - 1, e.side), []).append((e.lo, e.hi))
        object.__setattr__(self, "_exit_table", table)

    def is_exit(self, i: int, j: int, side: str, frac: float) -> bool:
        """True if the point at fraction ``frac`` of side ``side`` of 0-based cell (i, j) is open."""
        return any(lo <= frac <= hi for lo, hi in self._exit_table.get((i, j, side), ()))


@dataclass
class PlantState:
    """Object states, arrays of length K. ``ci``/``cj`` are the 0-based cell each object is in
    (kept explicitly, so an object on a cell line is never ambiguous)."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ci: np.ndarray
    cj: np.ndarray
    active: np.ndarray
    t_delivered: np.ndarray
    events: int = 0
    impacts: int = 0

    def copy(self) -> "PlantState":
        return PlantState(*(getattr(self, f).copy() for f in
                            ("x", "y", "vx", "vy", "ci", "cj", "active", "t_delivered")),
                          events=self.events, impacts=self.impacts)


def initial_state(model: PlantModel, x, y, vx=None, vy=None) -> PlantState:
    """Objects at floor positions (x, y), at rest unless velocities are given.

    Raises GeometryError naming the object when a position is not on a present cell.
    """
    x = np.array(x, dtype=float, ndmin=1)
    y = np.array(y, dtype=float, ndmin=1)
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same length, got {x.shape} and {y.shape}")
    vx = np.zeros_like(x) if vx is None else np.array(vx, dtype=float, ndmin=1)
    vy = np.zeros_like(x) if vy is None else np.array(vy, dtype=float, ndmin=1)
    for name, a in (("x", x), ("y", y), ("vx", vx), ("vy", vy)):
        if not np.all(np.isfinite(a)):
            k = int(np.flatnonzero(~np.isfinite(a))[0]) + 1
            raise ValueError(f"obj[{k}].{name} is not finite")
    g = model.grid
    bad = np.flatnonzero(~g.inside(x, y))
    if bad.size:
        k = int(bad[0])
        raise GeometryError(
            f"obj[{k + 1}] at ({x[k]:g}, {y[k]:g}) is not on a present cell of S({g.n},{g.m})")
    ci, cj = g.locate(x, y)
    # a point on the line between a present and an absent cell belongs to the present one
    for k in np.flatnonzero(~g.mask[ci, cj]):
        for i2 in {ci[k], min(max(int(np.ceil(x[k] / g.W)) - 1, 0), g.n - 1)}:
            for j2 in {cj[k], min(max(int(np.ceil(y[k] / g.L)) - 1, 0), g.m - 1)}:
                if g.mask[i2, j2]:
                    ci[k], cj[k] = i2, j2
    return PlantState(x, y, vx, vy, ci.astype(np.intp), cj.astype(np.intp),
                      np.ones(x.shape, dtype=bool), np.full(x.shape, np.nan))


# --- closed form on one cell ------------------------------------------------------------------
# Callers run under np.errstate(all="ignore"): infinities from vanishing accelerations are
# filtered explicitly.
_SERIES = 1e-2  # below c·t = 0.01 the series of G is used (5 terms: error < 1e-14 relative)


def _EG(c: float, t):
    """E(t) = (1 - exp(-c t)) / c and G(t) = ∫0^t E = (t - E) / c (t and t²/2 when c = 0)."""
    if c == 0.0:
        return t, 0.5 * t * t
    ct = c * t
    E = -np.expm1(-ct) / c
    if ct.size and ct.max() < _SERIES:
        G = t * t * (0.5 - ct * (1 / 6 - ct * (1 / 24 - ct * (1 / 120 - ct / 720))))
    else:
        G = (t - E) / c
        small = ct < _SERIES
        if small.any():
            cs, ts = ct[small], t[small]
            G[small] = ts * ts * (0.5 - cs * (1 / 6 - cs * (1 / 24 - cs * (1 / 120 - cs / 720))))
    return E, G


def _advance(p0, v0, a, c, t):
    """Position and velocity after time t under constant a and viscous decay c."""
    E, G = _EG(c, t)
    return p0 + v0 * E + a * G, v0 * (1.0 - c * E) + a * E


def _turn_time(v0, a, c):
    """Time > 0 at which the velocity component reverses, +inf if it never does."""
    opposite = (v0 * a) < 0
    t = -v0 / a if c == 0.0 else np.log1p(-c * v0 / a) / c
    return np.where(opposite & np.isfinite(t) & (t > 0), t, np.inf)


def _root(p0, v0, a, c, bound, ta, tb):
    """First time in [ta, tb] where p(t) = bound, p monotone on [ta, tb] (vectorised).

    Safeguarded Newton on the closed form, started from the secant of the bracket."""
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


# --- accelerations ----------------------------------------------------------------------------
def surface_height(model: PlantModel, Z: np.ndarray, x, y, ci, cj) -> np.ndarray:
    """Surface height under floor points in cells (ci, cj), bilinear patch."""
    g = model.grid
    u = (x - ci * g.W) / g.W
    v = (y - cj * g.L) / g.L
    return patch_height(Z[ci, cj], Z[ci + 1, cj], Z[ci + 1, cj + 1], Z[ci, cj + 1], u, v)


def _gradient(model: PlantModel, Z, x, y, ci, cj):
    g = model.grid
    z1, z2, z3, z4 = Z[ci, cj], Z[ci + 1, cj], Z[ci + 1, cj + 1], Z[ci, cj + 1]
    u = (x - ci * g.W) / g.W
    v = (y - cj * g.L) / g.L
    gx, gy = patch_gradient(z1, z2, z3, z4, u, v, g.W, g.L)
    nonflat = np.abs(z1 - z2 + z3 - z4) > model.params.flat_tol
    return gx, gy, nonflat


def accelerations(model: PlantModel, Z: np.ndarray, state: PlantState):
    """Gravity accelerations (ax, ay) of all objects at their current positions (eq. 14),
    without friction. Equal to g·cosθ·cos²φ·sinθ and -g·cosθ·cosφ·sinφ on a flat cell."""
    gx, gy, _ = _gradient(model, Z, state.x, state.y, state.ci, state.cj)
    den = 1.0 + gx * gx + gy * gy
    return -model.params.g * gx / den, -model.params.g * gy / den


def energy(model: PlantModel, Z: np.ndarray, state: PlantState) -> np.ndarray:
    """Mechanical energy per unit mass of each object: ½|v|² (with ż) + g·z."""
    gx, gy, _ = _gradient(model, Z, state.x, state.y, state.ci, state.cj)
    vz = gx * state.vx + gy * state.vy
    z = surface_height(model, Z, state.x, state.y, state.ci, state.cj)
    return 0.5 * (state.vx ** 2 + state.vy ** 2 + vz ** 2) + model.params.g * z


# --- the step ---------------------------------------------------------------------------------
def step(model: PlantModel, state: PlantState, Z: np.ndarray, t0: float, h: float,
         max_events: int = 100000) -> PlantState:
    """Advance all objects from t0 to t0 + h on the surface with node heights Z (held).

    Modifies ``state`` in place and returns it. Heights ``Z`` have shape (n+1, m+1); values of
    nodes that do not exist are never read.
    """
    if not h > 0:
        raise ValueError(f"step size must be > 0, got {h!r}")
    with np.errstate(all="ignore"):
        _step(model, state, Z, t0, float(h), max_events)
    return state


def _step(model: PlantModel, state: PlantState, Z, t0: float, h: float, max_events: int):
    g = model.grid
    p = model.params
    c = p.c
    W, L = g.W, g.L
    pad = model.pad
    rem = np.where(state.active, h, 0.0)
    elapsed = np.zeros_like(rem)
    for _ in range(max_events):
        live = np.flatnonzero(rem > 0.0)
        K = live.size
        if K == 0:
            return
        x, y = state.x[live], state.y[live]
        vx, vy = state.vx[live], state.vy[live]
        i, j = state.ci[live], state.cj[live]
        x_lo, y_lo = i * W, j * L
        gx, gy, nonflat = _gradient(model, Z, x, y, i, j)
        den = 1.0 + gx * gx + gy * gy
        ax = -p.g * gx / den
        ay = -p.g * gy / den
        tau = rem[live]
        capped = nonflat
        if p.coulomb:
            ax, ay, vx, vy = _coulomb(p, gx, gy, ax, ay, vx, vy)
            capped = np.ones_like(nonflat)
        if capped.any():
            tau = np.where(capped, np.minimum(tau, p.h_max), tau)
        _rest(model, Z, pad, x, y, i, j, vx, vy, ax, ay)
        # both axes at once: positions, velocities, accelerations and bounds stacked
        P0 = np.concatenate((x, y))
        V0 = np.concatenate((vx, vy))
        A = np.concatenate((ax, ay))
        LO = np.concatenate((x_lo, y_lo))
        HI = LO + np.concatenate((np.full(K, W), np.full(K, L)))
        TAU = np.concatenate((tau, tau))
        tc, sd = _crossing(P0, V0, A, c, LO, HI, TAU)
        tx, ty = tc[:K], tc[K:]
        te = np.minimum(np.minimum(tx, ty), tau)
        Pn, Vn = _advance(P0, V0, A, c, np.concatenate((te, te)))
        Pn = np.minimum(np.maximum(Pn, LO), HI)  # keep inside the cell against round-off
        if p.coulomb:
            Vn[:K], Vn[K:] = _coulomb_stop(vx, vy, Vn[:K], Vn[K:])
        state.x[live], state.y[live] = Pn[:K], Pn[K:]
        state.vx[live], state.vy[live] = Vn[:K], Vn[K:]
        elapsed[live] += te
        rem[live] -= te
        ev_x = (tx <= te) & (tx <= ty)
        ev_y = (ty <= te) & ~ev_x
        # a step capped at h_max (warped cell, Coulomb friction) continues; only an
        # uncapped step without an event has used up its time
        rem[live[~(ev_x | ev_y) & ~capped]] = 0.0
        for ev, sides, axis in ((ev_x, sd[:K], 0), (ev_y, sd[K:], 1)):
            for q in np.flatnonzero(ev):
                k = int(live[q])
                _cross(model, state, pad, k, axis, int(sides[q]), t0 + elapsed[k])
                if not state.active[k]:
                    rem[k] = 0.0
    raise RuntimeError(f"more than {max_events} events in one step of {h} s at t = {t0}")


def _open(model, i, j, axis, side, x, y) -> bool:
    g = model.grid
    if axis == 0:
        return model.is_exit(i, j, "E" if side > 0 else "W", (y - j * g.L) / g.L)
    return model.is_exit(i, j, "N" if side > 0 else "S", (x - i * g.W) / g.W)


def _cross(model: PlantModel, s: PlantState, pad, k: int, axis: int, side: int, t: float):
    """Object k reached a cell line: enter the neighbour, leave through an exit, or bounce."""
    g = model.grid
    s.events += 1
    i, j = int(s.ci[k]), int(s.cj[k])
    if axis == 0:
        s.x[k] = (i + (side > 0)) * g.W
        ni, nj = i + side, j
    else:
        s.y[k] = (j + (side > 0)) * g.L
        ni, nj = i, j + side
    if pad[ni + 1, nj + 1]:
        s.ci[k], s.cj[k] = ni, nj
        return
    if _open(model, i, j, axis, side, s.x[k], s.y[k]):
        s.active[k] = False
        s.t_delivered[k] = t
        return
    s.impacts += 1
    vel = s.vx if axis == 0 else s.vy
    vel[k] = -vel[k]


def _rest(model: PlantModel, Z, pad, x, y, i, j, vx, vy, ax, ay):
    """Resting contact, in place: an object on a cell line whose normal acceleration pushes it
    out, with too little normal speed to leave by more than ``rest_length``, stays on the line
    when the other side is a wall or pushes back (a crease). Prevents zero-time event loops."""
    g = model.grid
    on_line = (x == i * g.W) | (x == (i + 1) * g.W) | (y == j * g.L) | (y == (j + 1) * g.L)
    if not on_line.any():
        return
    rl = model.params.rest_length
    for axis, pos, vel, acc, size, base in ((0, x, vx, ax, g.W, i), (1, y, vy, ay, g.L, j)):
        for side in (-1, +1):
            bnd = (base + (side > 0)) * size
            at = (pos == bnd) & (acc * side > 0) & (vel * vel <= 2.0 * np.abs(acc) * rl)
            if not at.any():
                continue
            k = np.flatnonzero(at)
            ni = i[k] + (side if axis == 0 else 0)
            nj = j[k] + (side if axis == 1 else 0)
            present = pad[ni + 1, nj + 1]
            hold = np.zeros(k.size, dtype=bool)
            # wall (not an exit): rest against it
            for q in np.flatnonzero(~present):
                hold[q] = not _open(model, int(i[k[q]]), int(j[k[q]]), axis, side,
                                    x[k[q]], y[k[q]])
            # neighbour cell pushing back: rest in the crease
            if present.any():
                kp = k[present]
                gxn, gyn, _ = _gradient(model, Z, x[kp], y[kp], ni[present], nj[present])
                hold[np.flatnonzero(present)] = (gxn if axis == 0 else gyn) * side > 0
            acc[k[hold]] = 0.0
            vel[k[hold]] = 0.0


def _coulomb(p: PlantParams, gx, gy, ax, ay, vx, vy):
    """Add kinetic Coulomb friction (frozen over the internal step) and stiction."""
    slope = np.sqrt(gx * gx + gy * gy)
    cos_a = 1.0 / np.sqrt(1.0 + slope * slope)
    speed = np.hypot(vx, vy)
    moving = speed > 0
    fk = p.mu_k * p.g * cos_a
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(moving, vx / speed, 0.0)
        uy = np.where(moving, vy / speed, 0.0)
        amag = np.hypot(ax, ay)
        sx = np.where(amag > 0, ax / amag, 0.0)
        sy = np.where(amag > 0, ay / amag, 0.0)
    stuck = ~moving & (slope <= p.mu_s)
    start = ~moving & ~stuck
    ax = np.where(moving, ax - fk * ux, np.where(start, ax - fk * sx, 0.0))
    ay = np.where(moving, ay - fk * uy, np.where(start, ay - fk * sy, 0.0))
    return ax, ay, vx, vy


def _coulomb_stop(vx0, vy0, vx1, vy1):
    """An object whose velocity turned against its direction of motion has stopped."""
    rev = (vx0 * vx1 + vy0 * vy1) < 0
    return np.where(rev, 0.0, vx1), np.where(rev, 0.0, vy1)

"""Object dynamics on the morphing surface (paper §3.2; docs/physics.md): pure numpy core.

Point masses (optionally disks of a radius) on the bilinear patch of each cell, in 3-D:
gravity with the surface's curvature and vertical motion in the normal force, viscous and
Coulomb friction along the 3-D sliding velocity, walls and creases handled in 3-D with a
stated restitution, flight over ridges, exits. ``PlantParams(model="paper")`` gives the
paper's horizontal model. One event loop calls a small function per effect.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..common import params as table
from ..common.geometry import GeometryError, Grid, patch_gradient, patch_height

__all__ = ["SimulationError", "StepBudgetError", "StepBudget", "DEFAULT_BUDGET", "PlantParams", "Exit",
           "PlantModel", "PlantState", "StepCache", "initial_state", "step", "heights",
           "accelerations", "surface_height", "energy", "MODELS", "CREASES"]

_SIDES = {"W": (0, -1), "E": (0, +1), "S": (1, -1), "N": (1, +1)}
#: plant models: "physical" (3-D, this module's default) and "paper" (eq. 14 as published)
MODELS = tuple(sorted(table.codes("plant.model"), key=table.codes("plant.model").get))
#: concave-crease laws: "smooth" (limit of a small fillet: speed kept, energy conserved),
#: "inelastic" (the velocity component normal to the new cell is lost)
CREASES = tuple(sorted(table.codes("plant.crease"), key=table.codes("plant.crease").get))


class SimulationError(RuntimeError):
    """A step the plant cannot simulate (more events than its limit); the message names why."""


class StepBudgetError(SimulationError):
    """A step that would cost more than its :class:`StepBudget`; names the object and its speed."""


# --- the cost of one step ----------------------------------------------------------------------
@dataclass(frozen=True)
class StepBudget:
    """What one call of :func:`step` may cost before it gives up with :class:`StepBudgetError`.

    The event loop takes one pass per event of the busiest object, so a step's cost grows with
    the cell lines an object crosses: ``|vx| + |vy|`` times the time left, over the smaller
    cell side. That estimate is checked before the first pass and every 64 passes (the speed
    may grow within a step), and refused above ``crossings``. ``passes`` caps the passes
    outright (Zeno-like chatter at one line) and ``seconds`` the wall time of the step, a
    last resort against anything the other two miss (the only machine-dependent one).
    """

    crossings: float = 1000.0
    passes: int = 100000
    seconds: float = 30.0


DEFAULT_BUDGET = StepBudget()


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


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the objects (all objects share them).

    Parameters
    ----------
    g : float
        Gravity [length/s²] (9.81 in SI; the paper's runs used 9.81 with lengths in cm).
    b : float
        Viscous friction coefficient [kg/s] (the paper's b_f): force -b·v along the sliding
        velocity, acceleration term (b/m)·v.
    mass : float
        Object mass [kg].
    mu_s, mu_k : float
        Static and kinetic Coulomb friction coefficients; 0 disables Coulomb friction.
    h_max : float
        Largest internal step [s] where the motion has no closed form (warped or moving
        cells, Coulomb friction, flight); flat static cells with viscous friction use the
        whole step.
    flat_tol : float
        A cell counts as flat when |Z1 - Z2 + Z3 - Z4| <= flat_tol·max(W, L) (relative).
    rest_length : float
        Relative to min(W, L): an object on a wall or in a crease whose next excursion
        v²/(2|a|) would be shorter than rest_length·min(W, L) comes to rest there (ends Zeno
        bouncing); a flight or rebound lower than that is not started.
    model : str
        "physical" (default) or "paper": the paper's eq. 14 with Coulomb friction along the
        horizontal velocity, walls that flip one horizontal component, crossings that keep
        the horizontal velocity, no curvature term, no flight, heights held over a step.
    restitution : float
        Normal restitution of wall impacts and object collisions (1: elastic, the paper's
        barrier; energy is conserved at 1).
    landing_restitution : float
        Normal restitution when a flying object lands (0: it lands and slides).
    crease : str
        Concave-crease law, one of :data:`CREASES` (physical model only).
    radius : float
        Object radius [length]; 0: points. Disks collide with walls at their radius, with
        each other (restitution ``restitution``), and leave only through exits they fit.
    moving_surface : bool
        Physical model: heights are interpolated linearly within a step from the start and
        end heights given to :func:`step`, so the surface's vertical velocity and its
        changes act on the objects. False: the end heights are held over the step.
    """

    # defaults and ranges of the parameters: the table (fmus/common/params.py)
    g: float = table.start("plant", "g")
    b: float = table.start("plant", "b")
    mass: float = table.start("plant", "mass")
    mu_s: float = table.start("plant", "mu_s")
    mu_k: float = table.start("plant", "mu_k")
    h_max: float = table.start("plant", "h_max")
    flat_tol: float = 1e-11
    rest_length: float = 1e-6
    model: str = table.default("plant.model")
    restitution: float = table.start("plant", "restitution")
    landing_restitution: float = table.start("plant", "landing_restitution")
    crease: str = table.default("plant.crease")
    radius: float = table.start("plant", "radius")
    moving_surface: bool = table.start("plant", "moving_surface") == 1

    def __post_init__(self):
        for name in ("g", "b", "mass", "mu_s", "mu_k", "h_max", "restitution", "landing_restitution",
                     "radius"):
            table.check("plant", name, getattr(self, name))
        for name in ("flat_tol", "rest_length"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.mu_k > self.mu_s:
            raise ValueError(f"mu_k ({self.mu_k}) must not exceed mu_s ({self.mu_s})")
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.crease not in CREASES:
            raise ValueError(f"crease must be one of {CREASES}, got {self.crease!r}")

    @property
    def c(self) -> float:
        """Viscous decay rate b/m [1/s]."""
        return self.b / self.mass

    @property
    def coulomb(self) -> bool:
        return self.mu_s > 0 or self.mu_k > 0

    @property
    def paper(self) -> bool:
        return self.model == "paper"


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
    """Structure and parameters of a plant: grid, physics, exits (validated).

    Holds the absolute tolerances (scaled to the cell size) and, per cell, the bounds an
    object's centre may reach: the cell lines, moved inwards by the radius on the outline.
    """

    grid: Grid
    params: PlantParams = PlantParams()
    exits: tuple[Exit, ...] = ()
    _exit_table: dict = field(init=False, repr=False)
    pad: np.ndarray = field(init=False, repr=False)
    bounds: tuple = field(init=False, repr=False)
    flat_tol: float = field(init=False, repr=False)
    rest_length: float = field(init=False, repr=False)

    def __post_init__(self):
        table: dict[tuple[int, int, str], list[tuple[float, float]]] = {}
        g = self.grid
        pad = g.padded_mask()
        object.__setattr__(self, "pad", pad)
        r = self.params.radius
        if r > 0 and 2 * r >= min(g.W, g.L):
            raise GeometryError(f"radius ({r:g}) must be less than half the cell size "
                                f"min(W, L) = {min(g.W, g.L):g}")
        for k, e in enumerate(self.exits):
            if e.side not in _SIDES:
                raise GeometryError(f"exits[{k}].side must be one of W, E, S, N, got {e.side!r}")
            g.check_cell(e.I, e.J, what=f"exits[{k}] cell")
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
        i = np.arange(g.n)[:, None] * np.ones((1, g.m))
        j = np.ones((g.n, 1)) * np.arange(g.m)[None, :]
        core = pad[1:-1, 1:-1]
        lo_x = i * g.W + r * ~pad[:-2, 1:-1]
        hi_x = (i + 1) * g.W - r * ~pad[2:, 1:-1]
        lo_y = j * g.L + r * ~pad[1:-1, :-2]
        hi_y = (j + 1) * g.L - r * ~pad[1:-1, 2:]
        del core
        object.__setattr__(self, "bounds", (lo_x, hi_x, lo_y, hi_y))
        object.__setattr__(self, "flat_tol", self.params.flat_tol * max(g.W, g.L))
        object.__setattr__(self, "rest_length", self.params.rest_length * min(g.W, g.L))

    def is_exit(self, i: int, j: int, side: str, frac: float, margin: float = 0.0) -> bool:
        """True if the point at fraction ``frac`` of side ``side`` of 0-based cell (i, j) is
        open, with ``margin`` (a fraction of the side) free on both sides of it."""
        return any(lo <= frac - margin and frac + margin <= hi
                   for lo, hi in self._exit_table.get((i, j, side), ()))


@dataclass
class PlantState:
    """Object states, arrays of length K. ``ci``/``cj`` are the 0-based cell each object is in
    (kept explicitly, so an object on a cell line is never ambiguous). A flying object
    (``fly``) has its own height ``z`` and vertical velocity ``vz``; ``zdot`` holds the node
    rates of the last step (the surface's vertical velocity), None before the first."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ci: np.ndarray
    cj: np.ndarray
    active: np.ndarray
    t_delivered: np.ndarray
    fly: np.ndarray = None
    z: np.ndarray = None
    vz: np.ndarray = None
    zdot: np.ndarray | None = None
    events: int = 0
    impacts: int = 0
    flights: int = 0
    collisions: int = 0

    def __post_init__(self):
        if self.fly is None:
            self.fly = np.zeros(self.x.shape, dtype=bool)
        if self.z is None:
            self.z = np.zeros(self.x.shape)
        if self.vz is None:
            self.vz = np.zeros(self.x.shape)
        # positions and velocities live in one packed array PV = [x; y; vx; vy] (P = [x; y],
        # V = [vx; vy]): the closed form steps both axes at once, and a block binds it to its
        # outputs
        self.bind(np.concatenate((self.x, self.y, self.vx, self.vy)).astype(float, copy=False),
                  copy=False)

    def bind(self, PV: np.ndarray, copy: bool = True) -> None:
        """Keep positions and velocities in ``PV`` = [x; y; vx; vy] (an array of 4K, e.g. a
        view of a block's output buffer), copying the current values there first."""
        K = self.x.shape[0]
        if copy:
            PV[:K], PV[K:2 * K], PV[2 * K:3 * K], PV[3 * K:] = self.x, self.y, self.vx, self.vy
        self.PV, self.P, self.V = PV, PV[:2 * K], PV[2 * K:]
        self.x, self.y, self.vx, self.vy = PV[:K], PV[K:2 * K], PV[2 * K:3 * K], PV[3 * K:]

    def __getstate__(self):
        d = dict(self.__dict__)
        d.pop("_cache", None)  # a step cache (see step()) is not state
        return d

    def __setstate__(self, d):
        # pickled views come back as copies: x, y, vx, vy are views of PV again
        self.__dict__.update(d)
        self.bind(self.PV, copy=False)

    def copy(self) -> "PlantState":
        return PlantState(*(getattr(self, f).copy() for f in
                            ("x", "y", "vx", "vy", "ci", "cj", "active", "t_delivered", "fly",
                             "z", "vz")),
                          zdot=None if self.zdot is None else self.zdot.copy(),
                          events=self.events, impacts=self.impacts, flights=self.flights,
                          collisions=self.collisions)


def initial_state(model: PlantModel, x, y, vx=None, vy=None) -> PlantState:
    """Objects at floor positions (x, y), at rest unless velocities are given.

    Raises GeometryError naming the object when a position is not on a present cell. Disks
    (radius > 0) closer than their radius to the outline are moved inwards to touch it.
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
    ci, cj = g.locate_present(x, y)
    lo_x, hi_x, lo_y, hi_y = model.bounds
    x = np.clip(x, lo_x[ci, cj], hi_x[ci, cj])
    y = np.clip(y, lo_y[ci, cj], hi_y[ci, cj])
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


# Scalar twins of the closed form, for the few objects an event concerns: numpy's per-call
# cost (~1 µs) makes a size-1 array expression dearer than the same Python float arithmetic.
# They perform the same IEEE operations in the same order, take numpy's expm1 (libm's
# differs in the last bit), and reproduce numpy's choices where operations tie: they give
# the vectorised functions' results to the bit (tests/test_plant_fast.py).
def _eg1(c: float, t: float):
    """:func:`_EG` of one finite time."""
    if c == 0.0:
        return t, 0.5 * t * t
    ct = c * t
    E = -float(np.expm1(-ct)) / c
    if ct < _SERIES:
        return E, t * t * (0.5 - ct * (1 / 6 - ct * (1 / 24 - ct * (1 / 120 - ct / 720))))
    return E, (t - E) / c


def _advance1(p0: float, v0: float, a: float, c: float, t: float):
    """:func:`_advance` of one finite time."""
    E, G = _eg1(c, t)
    return p0 + v0 * E + a * G, v0 * (1.0 - c * E) + a * E


def _root1(p0: float, v0: float, a: float, c: float, bound: float, ta: float, tb: float):
    """:func:`_root` of one object, on Python floats; None where it needs the vectorised
    one (a value that is not finite)."""
    lo, hi = ta, tb
    fa = _advance1(p0, v0, a, c, lo)[0] - bound
    fb = _advance1(p0, v0, a, c, hi)[0] - bound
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
        p, v = _advance1(p0, v0, a, c, t)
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
    if p0.size <= 8 and not SPEC_ONLY:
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


# --- accelerations ----------------------------------------------------------------------------


# --- the surface over one step ----------------------------------------------------------------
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


def heights(model: PlantModel, Z: np.ndarray, state: PlantState, cache: "StepCache | None" = None,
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
    if cache is None or SPEC_ONLY:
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


# --- accelerations while sliding --------------------------------------------------------------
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


def _accel(model, P, x, y, vx, vy, T, hold):
    """Horizontal acceleration without the viscous term, and the effective gravity.

    Physical model: the normal force carries g_eff = g + vᵀHv + 2∇f_t·v (curvature of the
    patch, surface motion), so a = -g_eff·∇f/(1 + |∇f|²); Coulomb friction μN along the 3-D
    sliding velocity (v, ∇f·v). ``hold`` (bit 1: on an x-line, bit 2: on a y-line) puts the
    object on a line: only the line's slope acts along it (on both: at rest in a corner)."""
    p = model.params
    z1, z2, z3, z4 = P.corners(T)
    u = (x - P.x0) / P.W
    v = (y - P.y0) / P.L
    w = z1 - z2 + z3 - z4
    gx = ((z2 - z1) + w * v) / P.W
    gy = ((z4 - z1) + w * u) / P.L
    geff = p.g + (2.0 / (P.W * P.L)) * w * vx * vy
    if P.r is not None:
        r1, r2, r3, r4 = P.r
        wr = r1 - r2 + r3 - r4
        geff = geff + 2.0 * (((r2 - r1) + wr * v) / P.W * vx + ((r4 - r1) + wr * u) / P.L * vy)
    if hold is not None:
        gx = np.where(hold & 1, 0.0, gx)
        gy = np.where(hold & 2, 0.0, gy)
    den = 1.0 + gx * gx + gy * gy
    q = geff / den
    ax = -q * gx
    ay = -q * gy
    if p.coulomb:
        ax, ay = _coulomb_3d(p, gx, gy, den, geff, vx, vy, ax, ay)
    return ax, ay, geff


def _coulomb_3d(p, sx, sy, den, geff, vx, vy, ax, ay):
    """Kinetic friction μ_k·N along the 3-D sliding velocity (N = g_eff·cosα per unit mass,
    horizontal part μ_k·N·v/|v_3D|); from rest stiction holds while the slope <= μ_s."""
    vz = sx * vx + sy * vy
    sp = np.sqrt(vx * vx + vy * vy + vz * vz)
    moving = sp > 0
    N = geff / np.sqrt(den)
    f = np.where(moving, p.mu_k * N / np.where(moving, sp, 1.0), 0.0)
    slope = np.sqrt(sx * sx + sy * sy)
    stuck = ~moving & (slope <= p.mu_s)
    start = ~moving & ~stuck
    # from rest: friction opposes the fall line, horizontal part μ_k·g_eff/(1 + s²)
    fs = np.where(start, p.mu_k * geff / den / np.where(slope > 0, slope, 1.0), 0.0)
    ax = np.where(stuck, 0.0, ax - f * vx + fs * sx)
    ay = np.where(stuck, 0.0, ay - f * vy + fs * sy)
    return ax, ay


def _coulomb_paper(p: PlantParams, gx, gy, ax, ay, vx, vy):
    """The paper model's Coulomb friction: μ_k·g·cosα along the horizontal velocity."""
    slope = np.sqrt(gx * gx + gy * gy)
    cos_a = 1.0 / np.sqrt(1.0 + slope * slope)
    speed = np.hypot(vx, vy)
    moving = speed > 0
    fk = p.mu_k * p.g * cos_a
    ux = np.where(moving, vx / np.where(moving, speed, 1.0), 0.0)
    uy = np.where(moving, vy / np.where(moving, speed, 1.0), 0.0)
    amag = np.hypot(ax, ay)
    sx = np.where(amag > 0, ax / np.where(amag > 0, amag, 1.0), 0.0)
    sy = np.where(amag > 0, ay / np.where(amag > 0, amag, 1.0), 0.0)
    stuck = ~moving & (slope <= p.mu_s)
    start = ~moving & ~stuck
    ax = np.where(moving, ax - fk * ux, np.where(start, ax - fk * sx, 0.0))
    ay = np.where(moving, ay - fk * uy, np.where(start, ay - fk * sy, 0.0))
    return ax, ay


def _stop(vx0, vy0, vx1, vy1):
    """Coulomb: an object whose velocity turned against its direction of motion has stopped."""
    rev = (vx0 * vx1 + vy0 * vy1) < 0
    return np.where(rev, 0.0, vx1), np.where(rev, 0.0, vy1)


def _rk4(model, P, x, y, vx, vy, t, dt, hold):
    """One classical Runge-Kutta step of the sliding motion on fixed cells (vectorised)."""
    c = model.params.c

    def f(X, Y, VX, VY, T):
        ax, ay, _ = _accel(model, P, X, Y, VX, VY, T, hold)
        return ax - c * VX, ay - c * VY

    a1x, a1y = f(x, y, vx, vy, t)
    h2 = 0.5 * dt
    v2x, v2y = vx + h2 * a1x, vy + h2 * a1y
    a2x, a2y = f(x + h2 * vx, y + h2 * vy, v2x, v2y, t + h2)
    v3x, v3y = vx + h2 * a2x, vy + h2 * a2y
    a3x, a3y = f(x + h2 * v2x, y + h2 * v2y, v3x, v3y, t + h2)
    v4x, v4y = vx + dt * a3x, vy + dt * a3y
    a4x, a4y = f(x + dt * v3x, y + dt * v3y, v4x, v4y, t + dt)
    s = dt / 6.0
    xn = x + s * (vx + 2 * v2x + 2 * v3x + v4x)
    yn = y + s * (vy + 2 * v2y + 2 * v3y + v4y)
    vxn = vx + s * (a1x + 2 * a2x + 2 * a3x + a4x)
    vyn = vy + s * (a1y + 2 * a2y + 2 * a3y + a4y)
    return xn, yn, vxn, vyn


def _accel1(p, W, L, z, r, x, y, vx, vy, d, hold):
    """:func:`_accel` plus the viscous term for one object, on Python floats (a size-1 numpy
    expression costs ~1 µs an operation; this whole function costs about as much)."""
    z1, z2, z3, z4 = z
    if r is not None:
        z1, z2, z3, z4 = z1 + r[0] * d, z2 + r[1] * d, z3 + r[2] * d, z4 + r[3] * d
    u, v = x / W, y / L
    w = z1 - z2 + z3 - z4
    gx = ((z2 - z1) + w * v) / W
    gy = ((z4 - z1) + w * u) / L
    geff = p.g + 2.0 / (W * L) * w * vx * vy
    if r is not None:
        wr = r[0] - r[1] + r[2] - r[3]
        geff += 2.0 * (((r[1] - r[0]) + wr * v) / W * vx + ((r[3] - r[0]) + wr * u) / L * vy)
    if hold & 1:
        gx = 0.0
    if hold & 2:
        gy = 0.0
    den = 1.0 + gx * gx + gy * gy
    q = geff / den
    ax, ay = -q * gx, -q * gy
    if p.coulomb:
        vz = gx * vx + gy * vy
        sp = math.sqrt(vx * vx + vy * vy + vz * vz)
        if sp > 0:
            f = p.mu_k * geff / math.sqrt(den) / sp
            ax -= f * vx
            ay -= f * vy
        else:
            slope = math.hypot(gx, gy)
            if slope <= p.mu_s:
                return 0.0, 0.0
            fs = p.mu_k * geff / den / slope
            ax += fs * gx
            ay += fs * gy
    c = p.c
    return ax - c * vx, ay - c * vy


def _rk4_1(model, P, q, x, y, vx, vy, t, dt, hold):
    """:func:`_rk4` for object q of the patch set P, on Python floats (cell-local coordinates)."""
    p = model.params
    z = tuple(float(c[q]) for c in P.z)
    r = None if P.r is None else tuple(float(c[q]) for c in P.r)
    x0, y0 = float(P.x0[q]), float(P.y0[q])
    x, y, d = x - x0, y - y0, t - P.t0
    W, L = P.W, P.L
    a1x, a1y = _accel1(p, W, L, z, r, x, y, vx, vy, d, hold)
    h2 = 0.5 * dt
    v2x, v2y = vx + h2 * a1x, vy + h2 * a1y
    a2x, a2y = _accel1(p, W, L, z, r, x + h2 * vx, y + h2 * vy, v2x, v2y, d + h2, hold)
    v3x, v3y = vx + h2 * a2x, vy + h2 * a2y
    a3x, a3y = _accel1(p, W, L, z, r, x + h2 * v2x, y + h2 * v2y, v3x, v3y, d + h2, hold)
    v4x, v4y = vx + dt * a3x, vy + dt * a3y
    a4x, a4y = _accel1(p, W, L, z, r, x + dt * v3x, y + dt * v3y, v4x, v4y, d + dt, hold)
    s = dt / 6.0
    return (x0 + x + s * (vx + 2 * v2x + 2 * v3x + v4x), y0 + y + s * (vy + 2 * v2y + 2 * v3y + v4y),
            vx + s * (a1x + 2 * a2x + 2 * a3x + a4x), vy + s * (a1y + 2 * a2y + 2 * a3y + a4y))


_SCALAR = 4  # up to this many objects on rough cells, RK4 runs on Python floats
#: collisions are resolved at the end of chunks of at most this fraction of h_max
_COLLIDE_CHUNK = 0.1


def _rk4_any(model, P, x, y, vx, vy, t, dt, hold):
    """RK4 over a set of objects: vectorised, or object by object on floats for a few."""
    n = x.size
    if n > _SCALAR:
        return _rk4(model, P, x, y, vx, vy, t, dt, hold)
    out = np.empty((4, n))
    for q in range(n):
        out[:, q] = _rk4_1(model, P, q, float(x[q]), float(y[q]), float(vx[q]), float(vy[q]),
                           float(t[q]), float(dt[q]), 0 if hold is None else int(hold[q]))
    return out[0], out[1], out[2], out[3]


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


# --- the step ---------------------------------------------------------------------------------
#: True: step with the vectorised event loop alone (no step cache, no closed-form shortcuts,
#: no one-object passes), the code the shortcuts are held to bit for bit (tests/test_plant_fast.py)
SPEC_ONLY = False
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
        self.eg = {}  # t -> (E(t), G(t)) on floats (_eg1)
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
            if c == 0.0:
                d = (h, 1.0)
            else:
                E = -np.expm1(-(c * h)) / c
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
    if SPEC_ONLY:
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
            # its method by the number of objects it steps (_rough: up to _SCALAR one by one)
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
    if cache is not None and cache.closed_form and not (model.params.paper and state.x.size <= _ONE_BY_ONE):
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
    if live.size <= _SCALAR and not SPEC_ONLY and _slide_few(model, s, surf, live, t0, el, rem):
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
    """:func:`_slide`'s 3-D pass for up to _SCALAR objects that all lift off or take the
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
        u = (x - i * W) / W
        v = (y - j * L) / L
        w = z1 - z2 + z3 - z4
        gx = ((z2 - z1) + w * v) / W
        gy = ((z4 - z1) + w * u) / L
        geff = p.g + (2.0 / (W * L)) * w * vx * vy
        if rs is not None:
            r1, r2, r3, r4 = rs
            wr = r1 - r2 + r3 - r4
            geff = geff + 2.0 * (((r2 - r1) + wr * v) / W * vx + ((r4 - r1) + wr * u) / L * vy)
        den = 1.0 + gx * gx + gy * gy
        q = geff / den
        ax, ay = -q * gx, -q * gy
        if p.coulomb:
            # _coulomb_3d
            vz = gx * vx + gy * vy
            sp = math.sqrt(vx * vx + vy * vy + vz * vz)
            moving = sp > 0
            N = geff / math.sqrt(den)
            f = p.mu_k * N / sp if moving else 0.0
            slope = math.sqrt(gx * gx + gy * gy)
            stuck = not moving and slope <= p.mu_s
            fs = p.mu_k * geff / den / (slope if slope > 0 else 1.0) if (not moving and not stuck) else 0.0
            if stuck:
                ax = ay = 0.0
            else:
                ax, ay = ax - f * vx + fs * gx, ay - f * vy + fs * gy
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


def _rest1(model, surf, x, y, vx, vy, ax, ay, i, j, lo_x, hi_x, lo_y, hi_y, t):
    """:func:`_rest` of one object on Python floats (the same tests in the same order, each
    side's snap seen by the next): (hold bits, x, y, vx, vy)."""
    rl = model.rest_length
    hold = 0
    for axis in (0, 1):
        for side in (-1, 1):
            if axis == 0:
                pos, vel, acc, bnd = x, vx, ax, (hi_x if side > 0 else lo_x)
            else:
                pos, vel, acc, bnd = y, vy, ay, (hi_y if side > 0 else lo_y)
            if not (abs(pos - bnd) <= rl and acc * side > 0 and vel * vel <= 2.0 * abs(acc) * rl):
                continue
            ni, nj = (i + side, j) if axis == 0 else (i, j + side)
            if not model.pad[ni + 1, nj + 1]:   # a wall (not an exit): rest against it
                held = not _open(model, i, j, axis, side, x, y)
            else:                                # a neighbour pushing back: rest in the crease
                held = _grad1_patch(model, surf, x, y, ni, nj, t)[axis] * side > 0
            if held:
                if axis == 0:
                    x, vx = bnd, 0.0
                else:
                    y, vy = bnd, 0.0
                hold |= 1 << axis
    return hold, x, y, vx, vy


def _grad1_patch(model, surf, x, y, i, j, t):
    """:func:`_grad` of one point on Python floats: patch_gradient of cell (i, j)'s corners at
    time t (the same operations; :func:`_grad1` groups them otherwise)."""
    g = model.grid
    Z = surf.Z0
    z = [float(Z[i, j]), float(Z[i + 1, j]), float(Z[i + 1, j + 1]), float(Z[i, j + 1])]
    if surf.moving:
        R, d = surf.Zd, t - surf.t0
        z = [z[0] + float(R[i, j]) * d, z[1] + float(R[i + 1, j]) * d,
             z[2] + float(R[i + 1, j + 1]) * d, z[3] + float(R[i, j + 1]) * d]
    z1, z2, z3, z4 = z
    u = (x - i * g.W) / g.W
    v = (y - j * g.L) / g.L
    return (((z2 - z1) * (1 - v) + (z3 - z4) * v) / g.W,
            ((z4 - z1) * (1 - u) + (z3 - z2) * u) / g.L)


def _paper_pass(model, s, surf, live, t0, el, rem, cache):
    """:func:`_slide`'s paper-model pass on a held surface with viscous friction, with the
    per-cell table of the cache and both axes at once: the gradient, the resting contacts,
    the closed form at the end of the pass and at a turn, computed once each. Objects that
    leave their cell in the pass go on to :func:`_closed` (which finds the crossing)."""
    p = model.params
    c = p.c
    n = live.size
    K = s.x.size
    if n <= _ONE_BY_ONE:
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
    Pe = P0 + V0 * E + A * Gc
    Ve = V0 * (1.0 - c * E) + A * E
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


#: up to this many objects a pass of the paper model runs object by object (_paper1): a numpy
#: operation costs 1-2 µs whatever its size, Python float arithmetic ~50 ns
_ONE_BY_ONE = 32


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
    pe = p0 + v0 * _eg(cache, c, tau)[0] + a * _eg(cache, c, tau)[1]
    if turn:
        E, G = _eg(cache, c, tsc)
        ps = p0 + v0 * E + a * G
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
    """:func:`_eg1`, remembered per time (most passes use the whole step)."""
    r = cache.eg.get(t)
    if r is None:
        if len(cache.eg) > 64:
            cache.eg.clear()
        r = cache.eg[t] = _eg1(c, t)
    return r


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
        xe = x + vx * E_t + ax * G_t
        ye = y + vy * E_t + ay * G_t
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
            E, G = E_t, G_t
            xn, yn = xe, ye
        else:
            E, G = _eg(cache, c, te)
            xn, yn = x + vx * E + ax * G, y + vy * E + ay * G
        vxn, vyn = vx * (1.0 - c * E) + ax * E, vy * (1.0 - c * E) + ay * E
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


def _rough(model, s, surf, P, live, x, y, vx, vy, i, j, hold, t, el, rem, t0):
    """Capped RK4 steps; a step that leaves the cell is cut at the crossing (Hermite root)."""
    p = model.params
    lo_x, hi_x, lo_y, hi_y = model.bounds
    if live.size <= _SCALAR:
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


def _rest(model, surf, x, y, i, j, vx, vy, ax, ay, t):
    """Resting contact, in place: an object on a cell line whose normal acceleration pushes it
    out, with too little normal speed to leave by more than ``rest_length``, stays on the line
    when the other side is a wall or pushes back (a crease). Prevents zero-time event loops.
    Returns the lines each object is held on (bit 1: an x-line, bit 2: a y-line)."""
    hold = np.zeros(x.shape, dtype=np.int8)
    lo_x, hi_x, lo_y, hi_y = model.bounds
    bx = (lo_x[i, j], hi_x[i, j])
    by = (lo_y[i, j], hi_y[i, j])
    rl = model.rest_length
    # within rest_length of a line counts as on it (integrated positions land a round-off
    # or an RK4 error away from the line they slide along)
    on_line = ((np.abs(x - bx[0]) <= rl) | (np.abs(x - bx[1]) <= rl) | (np.abs(y - by[0]) <= rl)
               | (np.abs(y - by[1]) <= rl))
    if not on_line.any():
        return hold
    pad = model.pad
    for axis, pos, vel, acc, b in ((0, x, vx, ax, bx), (1, y, vy, ay, by)):
        for side in (-1, +1):
            bnd = b[side > 0]
            at = (np.abs(pos - bnd) <= rl) & (acc * side > 0) & (vel * vel <= 2.0 * np.abs(acc) * rl)
            if not at.any():
                continue
            k = np.flatnonzero(at)
            ni = i[k] + (side if axis == 0 else 0)
            nj = j[k] + (side if axis == 1 else 0)
            present = pad[ni + 1, nj + 1]
            held = np.zeros(k.size, dtype=bool)
            # wall (not an exit): rest against it
            for q in np.flatnonzero(~present):
                held[q] = not _open(model, int(i[k[q]]), int(j[k[q]]), axis, side,
                                    x[k[q]], y[k[q]])
            # neighbour cell pushing back: rest in the crease
            if present.any():
                kp = k[present]
                gxn, gyn, _ = _grad(model, surf, x[kp], y[kp], ni[present], nj[present], t[kp])
                held[np.flatnonzero(present)] = (gxn if axis == 0 else gyn) * side > 0
            vel[k[held]] = 0.0
            pos[k[held]] = bnd[k[held]]
            hold[k[held]] |= 1 << axis
    return hold


# --- events on a cell line --------------------------------------------------------------------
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


# --- flight -----------------------------------------------------------------------------------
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


# --- the surface's motion between steps -------------------------------------------------------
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


# --- collisions between disks -----------------------------------------------------------------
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

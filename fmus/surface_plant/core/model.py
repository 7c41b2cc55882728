"""The plant's parameters, structure and state (paper §3.2): PlantParams, Exit, PlantModel,
PlantState, initial_state, the step budget and the errors of a step.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...common import params as table
from ...common.errors import MorphsurfError
from ...common.geometry import GeometryError, Grid

_SIDES = {"W": (0, -1), "E": (0, +1), "S": (1, -1), "N": (1, +1)}


#: plant models: "physical" (3-D, the default) and "paper" (eq. 14 as published)
MODELS = tuple(sorted(table.codes("plant.model"), key=table.codes("plant.model").get))


#: concave-crease laws: "smooth" (limit of a small fillet: speed kept, energy conserved),
#: "inelastic" (the velocity component normal to the new cell is lost)
CREASES = tuple(sorted(table.codes("plant.crease"), key=table.codes("plant.crease").get))


class SimulationError(MorphsurfError, RuntimeError):
    """A step the plant cannot simulate (more events than its limit); the message names why."""


class StepBudgetError(SimulationError):
    """A step that would cost more than its :class:`StepBudget`; names the object and its speed."""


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

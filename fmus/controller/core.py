"""Control laws of the morphing surface (paper §3.3, §5; DESIGN.md §3): pure numpy core.

Multicell laws allocate the n+m height differences and rebuild node heights with the
separable update law (reference cell level at 0, tips in [0, l]); the single-cell law is the
saturated reference-point feedback of eq. 17 with the sign corrected, optionally with
velocity feedback. :class:`Sampler` holds a command for one sample period.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common.geometry import Grid, separable_heights

__all__ = ["LAWS", "ControlParams", "occupied", "funnel", "distributed", "wave", "blend",
           "single_cell", "command", "Sampler"]

#: law name -> integer code used by the FMU parameter ``law``
LAWS = {"funnel": 0, "distributed": 1, "wave": 2, "single_cell": 3, "blend": 4}
_SIDES = {0: None, 1: "W", 2: "E", 3: "S", 4: "N"}


@dataclass(frozen=True)
class ControlParams:
    """Controller parameters.

    Parameters
    ----------
    law : str
        One of :data:`LAWS`.
    Ir, Jr : int
        Reference cell C(Ir, Jr), 1-based.
    stroke : float
        Actuator stroke l [length].
    a : float
        Share of the stroke given to x (columns); rows get b = 1 - a.
    Kx, Ky, Mx, My, Dx, Dy : float
        Single-cell law: dZ1 = -Kx·sat_Mx(x - xr) - Dx·vx (likewise y) [1], [length], [s].
    xr, yr : float
        Single-cell reference point [length].
    exit_side : int
        0: none; 1..4: W, E, S, N side of the reference cell holds an exit, and the reference
        cell is tilted towards it by ``exit_tilt``·l (the surface is then shifted so that its
        lowest node is at 0).
    exit_tilt : float
        Share of the stroke used to tilt the reference cell towards its exit, in [0, 1).
    predict : float
        Beyond the paper: horizon [s] over which distributed, wave and blend look ahead: a
        column/row counts as occupied where an object will be at x + predict·vx (y likewise).
        Matching it to the actuator lag keeps the dynamic laws settling under lag; 0 is the
        paper's law.
    blend : float
        Law 'blend' (beyond the paper): share beta of each side's stroke laid out as the
        static funnel, the rest (1 - beta) as the wave. The funnel part keeps a restoring slope
        on every column and row at all times, which lagging actuators cannot take away.
    """

    law: str = "wave"
    Ir: int = 1
    Jr: int = 1
    stroke: float = 1.0
    a: float = 0.5
    Kx: float = 0.25
    Ky: float = 0.25
    Mx: float = 1.0
    My: float = 1.0
    Dx: float = 0.0
    Dy: float = 0.0
    xr: float = 0.5
    yr: float = 0.5
    exit_side: int = 0
    exit_tilt: float = 0.0
    blend: float = 0.5
    predict: float = 0.0

    def validate(self, grid: Grid) -> None:
        """Raise ValueError naming the parameter that is out of range for ``grid``."""
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {sorted(LAWS)}, got {self.law!r}")
        grid.check_cell(int(self.Ir), int(self.Jr), what="reference cell (Ir, Jr)")
        if not np.isfinite(self.stroke) or self.stroke <= 0:
            raise ValueError(f"stroke l must be finite and > 0, got {self.stroke!r}")
        if not (0.0 <= self.a <= 1.0):
            raise ValueError(f"a must be in [0, 1] (b = 1 - a), got {self.a!r}")
        for name in ("Kx", "Ky", "Mx", "My", "Dx", "Dy"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if int(self.exit_side) not in _SIDES:
            raise ValueError(f"exit_side must be 0 (none) or 1..4 (W, E, S, N), got {self.exit_side!r}")
        if not (0.0 <= self.exit_tilt < 1.0):
            raise ValueError(f"exit_tilt must be in [0, 1), got {self.exit_tilt!r}")
        if not (np.isfinite(self.predict) and self.predict >= 0.0):
            raise ValueError(f"predict must be finite and >= 0, got {self.predict!r}")
        if not (0.0 <= self.blend <= 1.0):
            raise ValueError(f"blend must be in [0, 1], got {self.blend!r}")
        if self.law == "single_cell" and (grid.n, grid.m) != (1, 1):
            raise ValueError(f"law 'single_cell' needs an S(1,1) grid, got S({grid.n},{grid.m})")


def occupied(grid: Grid, x, y, active=None) -> tuple[np.ndarray, np.ndarray]:
    """Boolean occupancy of columns (n,) and rows (m,) by the active objects."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if active is not None:
        act = np.asarray(active, bool)
        x, y = x[act], y[act]
    ci, cj = grid.locate(x, y)
    cols = np.zeros(grid.n, dtype=bool)
    rows = np.zeros(grid.m, dtype=bool)
    cols[ci] = True
    rows[cj] = True
    return cols, rows


def funnel(grid: Grid, p: ControlParams):
    """Static funnel: every column left of Ir gets a·l/(Ir-1), right of it -a·l/(n-Ir);
    rows likewise with b = 1 - a. Returns (dz1, dz2)."""
    dz1 = _static(grid.n, p.Ir, p.a * p.stroke)
    dz2 = _static(grid.m, p.Jr, (1.0 - p.a) * p.stroke)
    return dz1, dz2


def _static(count, r, total):
    d = np.zeros(count)
    idx = np.arange(1, count + 1)
    if r > 1:
        d[idx < r] = total / (r - 1)
    if r < count:
        d[idx > r] = -total / (count - r)
    return d


def distributed(grid: Grid, p: ControlParams, cols, rows):
    """Distributed allocation (eq. 33): only occupied columns/rows incline, the share of each
    side split evenly among its occupied ones. Returns (dz1, dz2)."""
    return (_allocate(cols, p.Ir, p.a * p.stroke),
            _allocate(rows, p.Jr, (1.0 - p.a) * p.stroke))


def _allocate(occ, r, total):
    idx = np.arange(1, occ.shape[0] + 1)
    left = occ & (idx < r)
    right = occ & (idx > r)
    d = np.zeros(occ.shape[0])
    if left.any():
        d[left] = total / left.sum()
    if right.any():
        d[right] = -total / right.sum()
    return d


def wave(grid: Grid, p: ControlParams, cols, rows):
    """Wave: the whole share on the outermost occupied column/row of each side,
    dz1 = a·l at min(C_l), -a·l at max(C_r) (rows: min(R_d), max(R_u))."""
    return (_outermost(cols, p.Ir, p.a * p.stroke),
            _outermost(rows, p.Jr, (1.0 - p.a) * p.stroke))


def _outermost(occ, r, total):
    idx = np.arange(1, occ.shape[0] + 1)
    d = np.zeros(occ.shape[0])
    left = np.flatnonzero(occ & (idx < r))
    right = np.flatnonzero(occ & (idx > r))
    if left.size:
        d[left[0]] = total
    if right.size:
        d[right[-1]] = -total
    return d


def blend(grid: Grid, p: ControlParams, cols, rows):
    """beta·funnel + (1 - beta)·wave, beta = ``p.blend``: still separable with the reference
    cell level, and each side's total stays a·l (b·l), so tips stay in [0, l]."""
    f1, f2 = funnel(grid, p)
    w1, w2 = wave(grid, p, cols, rows)
    return p.blend * f1 + (1.0 - p.blend) * w1, p.blend * f2 + (1.0 - p.blend) * w2


def _sat(e, M):
    return np.clip(e, -M, M)


def single_cell(p: ControlParams, x, y, vx, vy, active=None) -> np.ndarray:
    """Reference-point law on S(1,1): dZ1 = -Kx·sat(e_x) - Dx·vx, dZ2 likewise, each bounded
    by l/2, tips Z1 = l/2 + dZ1/2 + dZ2/2, Z2 = l/2 - dZ1/2 + dZ2/2, Z3 = l/2 - dZ1/2 - dZ2/2,
    Z4 = l/2 + dZ1/2 - dZ2/2 (the paper's Z4 typo corrected). The errors are averaged over
    the active objects (one object is the paper's case). Returns node heights (2, 2)."""
    act = np.ones(np.shape(x), bool) if active is None else np.asarray(active, bool)
    half = 0.5 * p.stroke
    if not act.any():
        return np.full((2, 2), half)
    ex = np.mean(np.asarray(x)[act]) - p.xr
    ey = np.mean(np.asarray(y)[act]) - p.yr
    ux = np.mean(np.asarray(vx)[act])
    uy = np.mean(np.asarray(vy)[act])
    d1 = float(np.clip(-p.Kx * _sat(ex, p.Mx) - p.Dx * ux, -half, half))
    d2 = float(np.clip(-p.Ky * _sat(ey, p.My) - p.Dy * uy, -half, half))
    Z = np.empty((2, 2))
    Z[0, 0] = half + d1 / 2 + d2 / 2   # Z1 node (1,1)
    Z[1, 0] = half - d1 / 2 + d2 / 2   # Z2 node (2,1)
    Z[1, 1] = half - d1 / 2 - d2 / 2   # Z3 node (2,2)
    Z[0, 1] = half + d1 / 2 - d2 / 2   # Z4 node (1,2)
    return Z


def command(grid: Grid, p: ControlParams, x, y, vx=None, vy=None, active=None):
    """Node height command (n+1, m+1) and the height differences (dz1, dz2) of law ``p.law``."""
    if p.law == "single_cell":
        zero = np.zeros(np.shape(x))
        Z = single_cell(p, x, y, zero if vx is None else vx, zero if vy is None else vy, active)
        return Z, np.array([Z[0, 0] - Z[1, 0]]), np.array([Z[0, 0] - Z[0, 1]])
    scale = 1.0 - (p.exit_tilt if p.exit_side else 0.0)
    q = p if scale == 1.0 else _scaled(p, scale)
    if p.law == "funnel":
        dz1, dz2 = funnel(grid, q)
    else:
        if p.predict > 0 and vx is not None and vy is not None:
            # occupancy where the objects will be one actuator lag ahead
            xs = np.clip(np.asarray(x) + p.predict * np.asarray(vx), 0.0, grid.n * grid.W)
            ys = np.clip(np.asarray(y) + p.predict * np.asarray(vy), 0.0, grid.m * grid.L)
            cols, rows = occupied(grid, xs, ys, active)
        else:
            cols, rows = occupied(grid, x, y, active)
        law = {"distributed": distributed, "wave": wave, "blend": blend}[p.law]
        dz1, dz2 = law(grid, q, cols, rows)
    side = _SIDES[int(p.exit_side)]
    if side is not None:
        tilt = p.exit_tilt * p.stroke
        if side == "W":
            dz1[p.Ir - 1] = -tilt
        elif side == "E":
            dz1[p.Ir - 1] = tilt
        elif side == "S":
            dz2[p.Jr - 1] = -tilt
        else:
            dz2[p.Jr - 1] = tilt
    Z = separable_heights(dz1, dz2, p.Ir, p.Jr)
    if side is not None:
        Z = Z - Z[grid.node_mask].min()
    return Z, dz1, dz2


def _scaled(p: ControlParams, s: float) -> ControlParams:
    from dataclasses import replace
    return replace(p, stroke=p.stroke * s)


class Sampler:
    """Zero-order hold at a fixed sample period: sample k is due at time k·period.

    ``due(t)`` is True once per sample instant reached by a step starting at t, within
    ``TOL`` of the period: hosts round time (libcosim's integer nanoseconds make 1/11 s a
    step of 90909090 ns, 0.9 ns short, so the k-th step starts k·0.9 ns before instant k),
    and a step that starts just before an instant must take that sample, not the next one."""

    #: tolerance as a fraction of the period: 1e-3 covers 10^5 steps of 1 ns rounding each
    TOL = 1e-3

    def __init__(self, period: float, start: float = 0.0):
        if not np.isfinite(period) or period <= 0:
            raise ValueError(f"sample period must be finite and > 0, got {period!r}")
        self.period = float(period)
        self.start = float(start)
        self.k = 0

    def due(self, t: float) -> bool:
        if t + self.TOL * self.period >= self.start + self.k * self.period:
            # skip to the next instant after t (a step longer than a period samples once)
            self.k = int(np.floor((t - self.start) / self.period + self.TOL)) + 1
            return True
        return False

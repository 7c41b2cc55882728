"""What the camera sees, in world coordinates: cells, exits and ArUco markers on the fixed frame.

World frame: x east and y north on the floor (the plant's floor coordinates, mm), z up; node
heights are the actuator tip heights. The exact ray-surface intersection lives here too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fmus.common.errors import MorphsurfError
from fmus.common.geometry import Grid

__all__ = ["VisionError", "Marker", "ExitSegment", "SurfaceGeometry", "intersect_surface"]


class VisionError(MorphsurfError):
    """A camera, calibration or tracking problem; the message names what is wrong."""


@dataclass(frozen=True)
class Marker:
    """A square ArUco marker lying flat on the fixed frame.

    Parameters
    ----------
    id : int
        Marker id in the dictionary of :class:`SurfaceGeometry`.
    x, y : float
        Centre on the floor [mm].
    size : float
        Side of the black square (the ArUco outline) [mm].
    z : float
        Height of the frame plane that carries it [mm].
    """

    id: int
    x: float
    y: float
    size: float
    z: float = 0.0

    def corners(self) -> np.ndarray:
        """The 4 corners (4, 3) in ArUco order: top-left, top-right, bottom-right, bottom-left,
        the marker's top facing north (+y)."""
        h = self.size / 2.0
        return np.array([[self.x - h, self.y + h, self.z], [self.x + h, self.y + h, self.z],
                         [self.x + h, self.y - h, self.z], [self.x - h, self.y - h, self.z]])


_SIDE_NORMAL = {"W": (-1.0, 0.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "N": (0.0, 1.0)}


@dataclass(frozen=True)
class ExitSegment:
    """Open part of the outline: side ``side`` of cell C(I, J) from fraction lo to hi
    (measured from its south or west end), as in the scenario's ``surface.exits``."""

    I: int
    J: int
    side: str
    lo: float = 0.0
    hi: float = 1.0

    def endpoints(self, W: float, L: float) -> tuple[np.ndarray, np.ndarray]:
        """Floor end points (2,), (2,) of the open segment [mm]."""
        x0, y0 = (self.I - 1) * W, (self.J - 1) * L
        if self.side in ("W", "E"):
            x = x0 + (W if self.side == "E" else 0.0)
            return np.array([x, y0 + self.lo * L]), np.array([x, y0 + self.hi * L])
        y = y0 + (L if self.side == "N" else 0.0)
        return np.array([x0 + self.lo * W, y]), np.array([x0 + self.hi * W, y])

    @property
    def normal(self) -> np.ndarray:
        """Outward unit normal on the floor."""
        return np.array(_SIDE_NORMAL[self.side])


@dataclass(frozen=True, eq=False)
class SurfaceGeometry:
    """The prototype as the tracker and the virtual camera need it.

    Parameters
    ----------
    grid : Grid
        Columns, rows, cell size W x L [mm] and mask of present cells.
    stroke : float
        Actuator stroke [mm] (node heights lie in [0, stroke]).
    exits : tuple of ExitSegment
        Open segments of the outline (delivery).
    markers : tuple of Marker
        ArUco markers on the fixed frame (world points known, independent of the actuators).
    dictionary : int
        ``cv2.aruco`` predefined dictionary id of the markers (default DICT_4X4_50 = 0).
    """

    grid: Grid
    stroke: float
    exits: tuple = ()
    markers: tuple = ()
    dictionary: int = 0
    _nodes: tuple = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "exits", tuple(self.exits))
        object.__setattr__(self, "markers", tuple(self.markers))
        ids = [mk.id for mk in self.markers]
        if len(set(ids)) != len(ids):
            raise VisionError(f"marker ids must be unique, got {ids}")
        for k, e in enumerate(self.exits):
            if e.side not in _SIDE_NORMAL:
                raise VisionError(f"exits[{k}].side must be one of W, E, S, N, got {e.side!r}")
            if not self.grid.has_cell(e.I, e.J):
                raise VisionError(f"exits[{k}] cell C({e.I},{e.J}) is not a present cell")
        object.__setattr__(self, "_nodes", self.grid.node_index)

    # --- constructors ------------------------------------------------------------------------
    @classmethod
    def from_grid(cls, grid: Grid, stroke: float, exits=(), markers=None, *,
                  marker_size: float = 60.0, marker_gap: float = 80.0) -> "SurfaceGeometry":
        """Geometry of a grid; markers default to :meth:`default_markers`.

        ``exits`` are :class:`ExitSegment` or mappings with keys I, J, side[, lo, hi].
        """
        ex = tuple(e if isinstance(e, ExitSegment) else
                   ExitSegment(int(e["I"]), int(e["J"]), str(e["side"]), float(e.get("lo", 0.0)),
                               float(e.get("hi", 1.0))) for e in exits)
        if markers is None:
            markers = cls.default_markers(grid, marker_size, marker_gap)
        return cls(grid, float(stroke), ex, tuple(markers))

    @classmethod
    def from_scenario(cls, sc, **kw) -> "SurfaceGeometry":
        """Geometry of a loaded scenario (``orchestrator.scenarios.schema.load``): its grid, stroke
        and exits, with the default markers unless ``markers=`` is given (the default marker
        size and gap are in mm: give them for a scenario in another length unit)."""
        return cls.from_grid(sc.grid(), sc["surface.stroke"], sc["surface.exits"], **kw)

    @classmethod
    def from_prototype(cls, proto, length_unit: str = "mm", **kw) -> "SurfaceGeometry":
        """Geometry of the prototype definition (``hardware.prototype.load_prototype()``): its
        grid in ``length_unit``, stroke and exits, default markers unless ``markers=`` is given
        (marker sizes and gaps are then in ``length_unit`` too)."""
        f = proto.grid("mm").W / proto.grid(length_unit).W
        if "marker_size" not in kw and "markers" not in kw:
            kw["marker_size"] = 60.0 / f
        if "marker_gap" not in kw and "markers" not in kw:
            kw["marker_gap"] = 80.0 / f
        return cls.from_grid(proto.grid(length_unit), proto.stroke_mm / f, proto.exits, **kw)

    @staticmethod
    def default_markers(grid: Grid, size: float = 60.0, gap: float = 80.0) -> tuple:
        """Markers on the fixed frame (z = 0): one beyond each corner of the bounding box,
        one beyond the middle of the north and south sides, and one at the centre of every
        absent cell inside the bounding box (free frame there), ids from 0.

        ``gap`` is the clear distance between a marker's edge and the outline [mm]; wide
        enough that cells raised by a full stroke do not hide the markers behind them from
        a camera above the opposite side."""
        X, Y = grid.size
        d = gap + size / 2.0
        pts = [(-d, -d), (X + d, -d), (X + d, Y + d), (-d, Y + d), (X / 2, Y + d), (X / 2, -d)]
        for j in range(grid.m):
            for i in range(grid.n):
                if not grid.mask[i, j]:
                    pts.append(((i + 0.5) * grid.W, (j + 0.5) * grid.L))
        return tuple(Marker(k, float(x), float(y), float(size)) for k, (x, y) in enumerate(pts))

    # --- heights -------------------------------------------------------------------------------
    def node_heights(self, heights) -> np.ndarray:
        """Node heights as the (n+1, m+1) array indexed [Ia-1, Ja-1].

        Accepts that array, or a vector in the order of ``grid.nodes`` (row-major over the
        present nodes, Ja then Ia: the FMUs' ``z[Ia,Ja]`` order); absent nodes are set to 0."""
        h = np.asarray(heights, dtype=float)
        g = self.grid
        if h.shape == (g.n + 1, g.m + 1):
            return h
        ia, ja = self._nodes
        if h.shape == (ia.size,):
            Z = np.zeros((g.n + 1, g.m + 1))
            Z[ia, ja] = h
            return Z
        raise VisionError(f"heights must have shape ({g.n + 1}, {g.m + 1}) or ({ia.size},) "
                          f"(node order), got {h.shape}")

    def surface_height(self, x, y, heights) -> np.ndarray:
        """Height of the surface (bilinear patch of the cell under each point) [mm]."""
        Z = self.node_heights(heights)
        g = self.grid
        ci, cj = g.locate(x, y)
        u = np.asarray(x, float) / g.W - ci
        v = np.asarray(y, float) / g.L - cj
        z1, z2, z3, z4 = Z[ci, cj], Z[ci + 1, cj], Z[ci + 1, cj + 1], Z[ci, cj + 1]
        return z1 * (1 - u) * (1 - v) + z2 * u * (1 - v) + z3 * u * v + z4 * (1 - u) * v

    def marker_object_points(self, ids) -> np.ndarray:
        """World corners (4·len(ids), 3) of the given marker ids, in ArUco corner order."""
        table = {mk.id: mk for mk in self.markers}
        return np.concatenate([table[int(i)].corners() for i in ids]).astype(np.float64)

    def exit_near(self, p, reach: float) -> int:
        """Index of the first exit segment within ``reach`` of floor point p, else -1."""
        p = np.asarray(p, float)
        for k, e in enumerate(self.exits):
            a, b = e.endpoints(self.grid.W, self.grid.L)
            ab = b - a
            f = float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
            if np.hypot(*(p - (a + f * ab))) <= reach:
                return k
        return -1

    def exit_crossed(self, p0, p1) -> int:
        """Index of the exit segment that the floor path p0 -> p1 crosses outward, else -1."""
        p0 = np.asarray(p0, float)
        p1 = np.asarray(p1, float)
        d = p1 - p0
        for k, e in enumerate(self.exits):
            a, b = e.endpoints(self.grid.W, self.grid.L)
            nrm = e.normal
            den = float(d @ nrm)
            if den <= 0.0:
                continue  # moving parallel or inward
            s = float((a - p0) @ nrm) / den
            if not 0.0 <= s <= 1.0:
                continue
            hit = p0 + s * d
            ab = b - a
            f = float((hit - a) @ ab) / float(ab @ ab)
            if 0.0 <= f <= 1.0:
                return k
        return -1


def intersect_surface(geom: SurfaceGeometry, origin, dirs, heights, lift: float = 0.0):
    """Exact intersection of camera rays with the surface at the given node heights.

    Each present cell is the bilinear patch through its corner heights (a plane when the cell
    is flat), so a ray meets it where a quadratic in the ray parameter vanishes. The nearest
    hit inside a present cell wins. ``lift`` raises the surface by that much [mm] (the height
    of the tracked feature above the surface).

    Parameters
    ----------
    origin : array (3,)
        Camera centre in world coordinates [mm].
    dirs : array (k, 3)
        Ray directions in world coordinates (any length).
    heights : array
        Node heights, see :meth:`SurfaceGeometry.node_heights`.

    Returns
    -------
    points : ndarray (k, 3)
        Hit points; rays that miss every cell hit the plane z = lift instead.
    cell : ndarray (k, 2) of int
        1-based (I, J) of the cell hit, (0, 0) for a miss.
    """
    g = geom.grid
    Z = geom.node_heights(heights) + lift
    o = np.asarray(origin, float).reshape(3)
    d = np.atleast_2d(np.asarray(dirs, float))
    ci, cj = g.cell_index                      # present cells, 0-based
    z1, z2, z3, z4 = Z[ci, cj], Z[ci + 1, cj], Z[ci + 1, cj + 1], Z[ci, cj + 1]
    a = z1 - z2 + z3 - z4                      # non-planarity (0 on a flat cell)
    # local coordinates along the ray: u = u0 + s du, v = v0 + s dv   (rays k x cells c)
    u0 = (o[0] - ci * g.W) / g.W
    v0 = (o[1] - cj * g.L) / g.L
    du = d[:, :1] / g.W
    dv = d[:, 1:2] / g.L
    A = -a * du * dv
    B = d[:, 2:3] - (z2 - z1) * du - (z4 - z1) * dv - a * (u0 * dv + v0 * du)
    C = o[2] - z1 - (z2 - z1) * u0 - (z4 - z1) * v0 - a * u0 * v0
    C = np.broadcast_to(C, A.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = np.abs(A) < 1e-12 * np.maximum(np.abs(B), 1e-300)
        s_lin = -C / B
        disc = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
        q = -0.5 * (B + np.copysign(disc, B))  # numerically stable roots q/A and C/q
        r1 = np.where(lin, s_lin, q / A)
        r2 = np.where(lin, s_lin, C / q)
        ok_disc = lin | (B * B - 4 * A * C >= 0)
    best = np.full(d.shape[0], np.inf)
    cell = np.zeros((d.shape[0], 2), dtype=int)
    eps = 1e-9
    for r in (r1, r2):
        u = u0 + r * du
        v = v0 + r * dv
        ok = ok_disc & (r > 0) & (u >= -eps) & (u <= 1 + eps) & (v >= -eps) & (v <= 1 + eps)
        r = np.where(ok, r, np.inf)
        k = np.argmin(r, axis=1)
        rk = r[np.arange(r.shape[0]), k]
        better = rk < best
        best = np.where(better, rk, best)
        cell[better] = np.stack([ci[k[better]] + 1, cj[k[better]] + 1], axis=1)
    miss = ~np.isfinite(best)
    if miss.any():
        with np.errstate(divide="ignore", invalid="ignore"):
            best[miss] = (lift - o[2]) / d[miss, 2]
    return o + best[:, None] * d, cell

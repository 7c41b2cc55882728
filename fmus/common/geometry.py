"""Surface geometry S(n, m) with a mask of present cells (docs/model.md).

Pure numpy; no FMI imports. Node heights are arrays of shape (n+1, m+1) indexed [Ia-1, Ja-1];
cells are indexed [I-1, J-1]; object positions are floor coordinates x in [0, nW], y in [0, mL].
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MorphsurfError

__all__ = [
    "GeometryError",
    "Grid",
    "separable_heights",
    "height_differences",
    "separable_matrix",
    "cell_corners",
    "cell_angles",
    "non_planarity",
    "patch_gradient",
    "patch_height",
    "clip",
]


class GeometryError(MorphsurfError, ValueError):
    """A surface structure or geometric argument is invalid; the message names the parameter."""


@dataclass(frozen=True, eq=False)
class Grid:
    """A rectangular grid of n columns (x) by m rows (y) with a mask of present cells.

    Parameters
    ----------
    n, m : int
        Number of columns (index I, along x) and rows (index J, along y), both >= 1.
    W, L : float
        Cell width along x and length along y [length unit of the scenario], > 0.
    mask : array of bool, shape (n, m), optional
        ``mask[I-1, J-1]`` is True where cell C(I, J) exists. Default: all cells present.
    """

    n: int
    m: int
    W: float = 1.0
    L: float = 1.0
    mask: np.ndarray | None = None
    node_mask: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        for name in ("n", "m"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise GeometryError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("W", "L"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise GeometryError(f"{name} must be a finite length > 0, got {v!r}")
        if self.mask is None:
            mask = np.ones((self.n, self.m), dtype=bool)
        else:
            mask = np.asarray(self.mask, dtype=bool)
            if mask.shape != (self.n, self.m):
                raise GeometryError(
                    f"mask must have shape (n, m) = ({self.n}, {self.m}), got {mask.shape}")
        if not mask.any():
            raise GeometryError("mask has no present cell")
        mask = mask.copy()
        mask.setflags(write=False)
        object.__setattr__(self, "mask", mask)
        nodes = np.zeros((self.n + 1, self.m + 1), dtype=bool)
        for di in (0, 1):
            for dj in (0, 1):
                nodes[di:di + self.n, dj:dj + self.m] |= mask
        nodes.setflags(write=False)
        object.__setattr__(self, "node_mask", nodes)

    # --- indexing -------------------------------------------------------------------------
    @property
    def cells(self) -> list[tuple[int, int]]:
        """Present cells as 1-based (I, J), ordered by J then I."""
        return [(i + 1, j + 1) for j in range(self.m) for i in range(self.n) if self.mask[i, j]]

    @property
    def nodes(self) -> list[tuple[int, int]]:
        """Existing actuator nodes as 1-based (Ia, Ja), ordered by Ja then Ia (row-major)."""
        return [(i + 1, j + 1) for j in range(self.m + 1) for i in range(self.n + 1)
                if self.node_mask[i, j]]

    @property
    def node_index(self) -> tuple[np.ndarray, np.ndarray]:
        """0-based (Ia-1, Ja-1) index arrays of the existing nodes, in :attr:`nodes` order."""
        ia = np.array([a - 1 for a, _ in self.nodes], dtype=np.intp)
        ja = np.array([b - 1 for _, b in self.nodes], dtype=np.intp)
        return ia, ja

    @property
    def cell_index(self) -> tuple[np.ndarray, np.ndarray]:
        """0-based (I-1, J-1) index arrays of the present cells, in :attr:`cells` order."""
        i = np.array([a - 1 for a, _ in self.cells], dtype=np.intp)
        j = np.array([b - 1 for _, b in self.cells], dtype=np.intp)
        return i, j

    @property
    def size(self) -> tuple[float, float]:
        """Bounding-box extent (n·W, m·L)."""
        return self.n * self.W, self.m * self.L

    def has_cell(self, I: int, J: int) -> bool:
        """True if 1-based cell C(I, J) is inside the grid and present."""
        return 1 <= I <= self.n and 1 <= J <= self.m and bool(self.mask[I - 1, J - 1])

    def check_cell(self, I: int, J: int, what: str = "reference cell") -> None:
        """Raise GeometryError naming ``what`` unless C(I, J) is a present cell."""
        if not (1 <= I <= self.n and 1 <= J <= self.m):
            raise GeometryError(
                f"{what} C({I},{J}) is outside the grid S({self.n},{self.m})")
        if not self.mask[I - 1, J - 1]:
            raise GeometryError(f"{what} C({I},{J}) is not a present cell of the mask")

    def locate(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """0-based cell indices (I-1, J-1) of floor points, clipped to the grid."""
        # np.minimum/np.maximum: np.clip on integers checks its bounds' dtype at every call
        ci = np.minimum(np.maximum(np.floor(np.asarray(x, float) / self.W).astype(np.intp), 0), self.n - 1)
        cj = np.minimum(np.maximum(np.floor(np.asarray(y, float) / self.L).astype(np.intp), 0), self.m - 1)
        return ci, cj

    def locate_present(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """0-based cell indices of floor points, preferring a present cell on a cell line.

        A point on the line between a present and an absent cell (or on a corner shared with
        one) belongs to the present cell; elsewhere this is :meth:`locate`. The plant and the
        controller both attribute objects with this rule, so their occupancies agree.
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        ci, cj = self.locate(x, y)
        bad = ~self.mask[ci, cj]
        if bad.any():
            # candidates: the cells whose closure holds the point (floor and ceil - 1 indices)
            ci2 = np.minimum(np.maximum(np.ceil(x / self.W).astype(np.intp) - 1, 0), self.n - 1)
            cj2 = np.minimum(np.maximum(np.ceil(y / self.L).astype(np.intp) - 1, 0), self.m - 1)
            for a, b in ((ci2, cj), (ci, cj2), (ci2, cj2)):
                fix = bad & self.mask[a, b]
                ci = np.where(fix, a, ci)
                cj = np.where(fix, b, cj)
                bad &= ~fix
        return ci, cj

    def inside(self, x, y) -> np.ndarray:
        """True where a floor point lies on a present cell (closed cells: a point on the edge
        of a present cell is inside, also where the other side is an absent cell)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        ci, cj = self.locate_present(x, y)
        in_box = (x >= 0) & (x <= self.n * self.W) & (y >= 0) & (y <= self.m * self.L)
        return in_box & self.mask[ci, cj]

    def padded_mask(self) -> np.ndarray:
        """Mask with a one-cell border of absent cells, shape (n+2, m+2), index [I, J]."""
        p = np.zeros((self.n + 2, self.m + 2), dtype=bool)
        p[1:-1, 1:-1] = self.mask
        return p


# --- separable surfaces (eqs. 26-35) ---------------------------------------------------------
def separable_heights(dz1, dz2, Ir: int, Jr: int) -> np.ndarray:
    """Node heights of the separable surface with the given n+m height differences.

    ``dz1[I-1] = Z1 - Z2`` of column I, ``dz2[J-1] = Z1 - Z4`` of row J; node (Ir, Jr), the
    south-west corner of the reference cell, is anchored at 0 and z(Ia, Ja) = zc(Ia) + zr(Ja).
    With ``dz1[Ir-1] = dz2[Jr-1] = 0`` (the reference cell level) this is exactly the update
    law of eqs. 34-35 (left sum k = Ia..Ir-1, right sum k = Ir+1..Ia-1).

    Returns
    -------
    ndarray, shape (n+1, m+1)
    """
    zc = _profile(np.asarray(dz1, float), Ir)
    zr = _profile(np.asarray(dz2, float), Jr)
    return zc[:, None] + zr[None, :]


def _profile(d: np.ndarray, r: int) -> np.ndarray:
    n = d.shape[0]
    z = np.zeros(n + 1)
    # Ia < Ir: sum_{k=Ia}^{Ir-1} d[k]   (0-based slice d[Ia-1 : Ir-1])
    z[: r - 1] = np.cumsum(d[: r - 1][::-1])[::-1]
    # Ia > Ir: -sum_{k=Ir}^{Ia-1} d[k]  (0-based slice d[Ir-1 : Ia-1])
    z[r:] = -np.cumsum(d[r - 1:])
    return z


def height_differences(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column and row height differences dZ1[I] = Z1 - Z2, dZ2[J] = Z1 - Z4 of every cell.

    Returns arrays of shape (n, m) each (for a separable surface every row of dz1 and
    every column of dz2 is constant).
    """
    Z = np.asarray(Z, float)
    return Z[:-1, :-1] - Z[1:, :-1], Z[:-1, :-1] - Z[:-1, 1:]


def separable_matrix(n: int, m: int, Ir: int, Jr: int) -> np.ndarray:
    """Linear map from [dz1 (n); dz2 (m)] to flattened node heights, shape ((n+1)(m+1), n+m).

    The matrix of :func:`separable_heights`; its rank n+m says the n+m differences are
    independent degrees of freedom (the common height is the anchor).
    """
    cols = []
    for k in range(n + m):
        e = np.zeros(n + m)
        e[k] = 1.0
        cols.append(separable_heights(e[:n], e[n:], Ir, Jr).ravel())
    return np.array(cols).T


# --- cells -----------------------------------------------------------------------------------
def cell_corners(Z: np.ndarray):
    """Corner heights (Z1, Z2, Z3, Z4) of every cell, each of shape (n, m), CCW from SW."""
    Z = np.asarray(Z, float)
    return Z[:-1, :-1], Z[1:, :-1], Z[1:, 1:], Z[:-1, 1:]


def non_planarity(Z: np.ndarray) -> np.ndarray:
    """|Z1 - Z2 + Z3 - Z4| of every cell, shape (n, m): zero for a flat cell (eq. 3)."""
    z1, z2, z3, z4 = cell_corners(Z)
    return np.abs(z1 - z2 + z3 - z4)


def cell_angles(Z: np.ndarray, W: float, L: float) -> tuple[np.ndarray, np.ndarray]:
    """Pitch theta and roll phi of every cell from its Z1, Z2, Z4 corners (eqs. 8-9).

    tan(theta) = dZ1/W, tan(phi) = -(dZ2/L)·cos(theta).
    """
    z1, z2, _, z4 = cell_corners(Z)
    theta = np.arctan((z1 - z2) / W)
    phi = np.arctan(-((z1 - z4) / L) * np.cos(theta))
    return theta, phi


def patch_height(z1, z2, z3, z4, u, v):
    """Bilinear patch through the four corners at local coordinates u, v in [0, 1]."""
    return z1 * (1 - u) * (1 - v) + z2 * u * (1 - v) + z3 * u * v + z4 * (1 - u) * v


def patch_gradient(z1, z2, z3, z4, u, v, W: float, L: float):
    """Floor gradient (dz/dx, dz/dy) of the bilinear patch at local coordinates u, v.

    For a flat cell it is the plane's gradient (-dZ1/W, -dZ2/L) everywhere.
    """
    gx = ((z2 - z1) * (1 - v) + (z3 - z4) * v) / W
    gy = ((z4 - z1) * (1 - u) + (z3 - z2) * u) / L
    return gx, gy


def clip(x, lo: float, hi: float):
    """np.clip(x, lo, hi) with scalar bounds, bit for bit (a tie keeps x, NaN stays NaN),
    without np.clip's per-call checks of its bounds (~5 µs a call on this machine)."""
    return np.minimum(hi, np.maximum(lo, x))

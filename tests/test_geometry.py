"""Tier 1, geometry core (docs/model.md): separable surfaces, cell angles, bilinear patch, grid.

Tolerances: exact where the arithmetic is exact (indexing, counts, ranks), 1e-12 on sums of a
few O(1) numbers, 1e-15 relative on single elementary-function evaluations.
"""
from __future__ import annotations

import numpy as np
import pytest

from fmus.common.geometry import (
    GeometryError,
    Grid,
    cell_angles,
    cell_corners,
    height_differences,
    non_planarity,
    patch_gradient,
    patch_height,
    separable_heights,
    separable_matrix,
)
from tests.conftest import T_MASK


@pytest.mark.parametrize("n, m, Ir, Jr", [(1, 1, 1, 1), (5, 6, 3, 1), (1, 10, 1, 10),
                                          (3, 2, 2, 1), (4, 4, 4, 4), (7, 3, 1, 2)])
def test_separable_matrix_has_rank_n_plus_m(n, m, Ir, Jr):
    A = separable_matrix(n, m, Ir, Jr)
    assert A.shape == ((n + 1) * (m + 1), n + m)
    assert np.linalg.matrix_rank(A) == n + m  # exact integer reference


@pytest.mark.parametrize("seed", range(5))
def test_separable_heights_round_trip_and_flat(seed):
    rng = np.random.default_rng(seed)
    n, m = rng.integers(1, 8, size=2)
    Ir, Jr = rng.integers(1, n + 1), rng.integers(1, m + 1)
    dz1, dz2 = rng.uniform(-1, 1, n), rng.uniform(-1, 1, m)
    Z = separable_heights(dz1, dz2, Ir, Jr)
    assert Z.shape == (n + 1, m + 1)
    assert Z[Ir - 1, Jr - 1] == 0.0  # the anchor node, exactly
    d1, d2 = height_differences(Z)
    # every row of d1 is dz1 and every column of d2 is dz2 (sums of <= 16 terms of O(1))
    np.testing.assert_allclose(d1, np.repeat(dz1[:, None], m, 1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(d2, np.repeat(dz2[None, :], n, 0), rtol=0, atol=1e-12)
    assert non_planarity(Z).max() <= 1e-12
    # the matrix form gives the same heights
    A = separable_matrix(n, m, Ir, Jr)
    np.testing.assert_allclose(A @ np.concatenate([dz1, dz2]), Z.ravel(), rtol=0, atol=1e-12)


def test_separable_heights_hand_computed_update_law():
    # n = 4, Ir = 2: zc(1) = dz1[1]; zc(2) = 0; zc(3) = -dz1[2]; zc(4) = -(dz1[2] + dz1[3]);
    # zc(5) = -(dz1[2] + dz1[3] + dz1[4]); m = 2, Jr = 2: zr(1) = dz2[1], zr(2) = 0, zr(3) = -dz2[2]
    Z = separable_heights([1.0, 2.0, 4.0, 8.0], [16.0, 32.0], 2, 2)
    zc = np.array([1.0, 0.0, -2.0, -6.0, -14.0])
    zr = np.array([16.0, 0.0, -32.0])
    np.testing.assert_array_equal(Z, zc[:, None] + zr[None, :])  # small integers: exact


def test_non_planarity_of_a_warped_cell():
    Z = np.array([[0.0, 0.0], [0.0, 0.3]])  # Z1 = Z2 = Z4 = 0, Z3 = 0.3
    assert non_planarity(Z)[0, 0] == pytest.approx(0.3, abs=1e-15)
    z1, z2, z3, z4 = cell_corners(Z)
    assert (z1[0, 0], z2[0, 0], z3[0, 0], z4[0, 0]) == (0.0, 0.0, 0.3, 0.0)


def test_cell_angles_eqs_8_9():
    W, L = 2.0, 1.5
    Z = separable_heights([0.4], [0.3], 1, 1)  # Z1 - Z2 = 0.4, Z1 - Z4 = 0.3
    theta, phi = cell_angles(Z, W, L)
    th_ref = np.arctan(0.4 / W)
    ph_ref = np.arctan(-(0.3 / L) * np.cos(th_ref))
    assert theta[0, 0] == pytest.approx(th_ref, rel=1e-15)
    assert phi[0, 0] == pytest.approx(ph_ref, rel=1e-15)


def test_patch_interpolates_corners_and_flat_gradient():
    W, L = 2.0, 0.5
    z1, z2, z3, z4 = 0.1, 0.4, 0.9, 0.6  # flat: z3 = z2 + z4 - z1
    for (u, v), zc in (((0, 0), z1), ((1, 0), z2), ((1, 1), z3), ((0, 1), z4)):
        assert patch_height(z1, z2, z3, z4, u, v) == pytest.approx(zc, abs=1e-15)
    for u, v in ((0.0, 0.0), (0.3, 0.7), (1.0, 0.2)):
        gx, gy = patch_gradient(z1, z2, z3, z4, u, v, W, L)
        assert gx == pytest.approx(-(z1 - z2) / W, abs=1e-15)
        assert gy == pytest.approx(-(z1 - z4) / L, abs=1e-15)
    # warped cell: gradient is the bilinear one, checked against a central difference (1e-9)
    z3w = 1.2
    u, v, e = 0.3, 0.6, 1e-6
    gx, gy = patch_gradient(z1, z2, z3w, z4, u, v, W, L)
    fd_x = (patch_height(z1, z2, z3w, z4, u + e, v) - patch_height(z1, z2, z3w, z4, u - e, v)) / (2 * e * W)
    fd_y = (patch_height(z1, z2, z3w, z4, u, v + e) - patch_height(z1, z2, z3w, z4, u, v - e)) / (2 * e * L)
    assert gx == pytest.approx(fd_x, abs=1e-9)
    assert gy == pytest.approx(fd_y, abs=1e-9)


def test_t_prototype_nodes_and_cells():
    g = Grid(3, 2, 0.25, 0.25, T_MASK)
    assert g.cells == [(2, 1), (1, 2), (2, 2), (3, 2)]
    # 10 actuators; row-major over existing nodes (Ja, then Ia); (1,1) and (4,1) do not exist
    assert g.nodes == [(2, 1), (3, 1), (1, 2), (2, 2), (3, 2), (4, 2), (1, 3), (2, 3), (3, 3), (4, 3)]
    assert g.inside([0.375, 0.125, 0.74, 0.8], [0.125, 0.125, 0.3, 0.3]).tolist() == [True, False, True, False]
    assert g.has_cell(2, 1) and not g.has_cell(1, 1) and not g.has_cell(4, 1)


@pytest.mark.parametrize("kwargs, word", [
    (dict(n=0, m=2), "n"), (dict(n=2, m=0), "m"), (dict(n=2, m=2, W=0.0), "W"),
    (dict(n=2, m=2, L=-1.0), "L"), (dict(n=2, m=2, mask=np.zeros((2, 2), bool)), "mask"),
    (dict(n=2, m=2, mask=np.ones((3, 2), bool)), "mask")])
def test_bad_grid_names_the_parameter(kwargs, word):
    with pytest.raises(GeometryError, match=rf"\b{word}\b"):
        Grid(**kwargs)


def test_check_cell_outside_and_absent():
    g = Grid(3, 2, mask=T_MASK)
    with pytest.raises(GeometryError, match="outside the grid"):
        g.check_cell(4, 1)
    with pytest.raises(GeometryError, match="not a present cell"):
        g.check_cell(1, 1)

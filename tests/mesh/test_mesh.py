"""The array helpers every stage uses: they must give exactly what the slower spelling gives."""
from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from cm_mitsuba.mesh.core import (Surface, _canonical_rotation, corner_sums, isin, row_norms, stable_order, unique_rows,
                                  unique_values, winding_numbers, within)


@pytest.mark.parametrize("rows", [
    np.random.default_rng(0).integers(0, 1000, (5000, 2)),            # edges: packed into one key
    np.random.default_rng(1).integers(-5, 5, (800, 3)),               # negative ids
    np.random.default_rng(2).integers(0, 2 ** 40, (600, 3)),          # too wide to pack: lexsorted
    np.random.default_rng(3).random((900, 3)).round(1),               # float positions with repeats
    np.random.default_rng(4).random((700, 3)).view(np.uint64),        # position bits
    np.array([[0.0, 1.0], [-0.0, 1.0], [0.0, 1.0]]),                  # -0.0 equals 0.0, as in numpy
    np.zeros((0, 3), np.int64),
], ids=["edges", "negative", "wide", "floats", "bits", "signed-zero", "empty"])
def test_unique_rows_matches_numpy(rows):
    for flags in [(False, False, False), (True, True, True), (False, True, False), (True, False, True)]:
        ours = unique_rows(rows, *flags)
        theirs = np.unique(rows, axis=0, return_index=flags[0], return_inverse=flags[1], return_counts=flags[2])
        ours, theirs = (ours, theirs) if isinstance(ours, tuple) else ((ours,), (theirs,))
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            assert np.array_equal(a, np.asarray(b).reshape(np.shape(a))), flags


def test_within_matches_a_full_nearest_neighbour_query():
    rng = np.random.default_rng(5)
    points, centres = rng.random((4000, 3)) * 10, rng.random((50, 3)) * 10
    expected = cKDTree(centres).query(points)[0] < 1.5
    assert 0 < expected.sum() < len(points)
    assert np.array_equal(within(points, centres, 1.5), expected)
    assert not within(points, np.zeros((0, 3)), 1.0).any() and within(np.zeros((0, 3)), centres, 1.0).shape == (0,)


def test_surface_answers_like_a_one_off_query():
    s = trimesh.creation.icosphere(3)
    v, f = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    p = np.random.default_rng(6).normal(size=(500, 3)) * 1.5
    surface = Surface(v, f)
    for ours, theirs in zip(surface.closest(p), igl.point_mesh_squared_distance(p, v, f)):
        assert np.array_equal(ours, theirs)
    assert np.allclose(surface.distance(p), np.abs(np.linalg.norm(p, axis=1) - 1.0), atol=0.02)
    assert "faces=1280" in repr(surface)


def test_surface_along_a_normal_field_keeps_points_above_a_convex_edge_apart():
    """Points outside a cube's edge all have the edge as their closest point; moved along a smooth
    field of directions (a rounded edge's normals, their centre inside the cube) they land on the
    two faces, in order, where the line meets the surface."""
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    surface = Surface(box.vertices, box.faces)
    theta = np.radians(np.linspace(35.0, 55.0, 9))
    direction = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
    p = np.array([0.9, 0.9, 0.25]) + 0.2 * direction
    assert np.ptp(surface.closest(p)[2][:, :2], axis=0).max() < 1e-12      # all collapse onto the edge
    q = surface.along(p, direction)
    assert surface.distance(q).max() < 1e-7
    assert np.all(np.diff(q[:, 1] - q[:, 0]) > 0.004)                        # apart, in order
    assert np.allclose(np.cross(q - p, direction), 0.0, atol=1e-7)          # on each point's line
    far = surface.along(np.array([[3.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert np.allclose(far, [[1.0, 0.0, 0.0]])                               # misses: the closest point


def test_winding_numbers_match_libigl_inside_outside_and_in_a_cavity():
    """A shell with a cavity (the inner sphere wound inward): ~1 in the wall, ~0 in the hole and outside."""
    outer = trimesh.creation.icosphere(3, radius=1.0)
    inner = trimesh.creation.icosphere(2, radius=0.5)
    v = np.vstack([outer.vertices, inner.vertices])
    f = np.vstack([outer.faces, inner.faces[:, ::-1] + len(outer.vertices)])
    points = np.array([[0.75, 0, 0], [0, 0.1, 0], [0, 0, 1.5], [-0.3, 0.6, 0.2], [0.99, 0, 0]])
    ours = winding_numbers(v, f, points)
    assert np.allclose(ours, igl.winding_number(v, f, points), atol=1e-12)
    assert np.allclose(ours, [1, 0, 0, 1, 1], atol=0.05)
    assert winding_numbers(v, f, np.zeros((0, 3))).shape == (0,)


def test_isin_matches_numpy():
    rng = np.random.default_rng(7)
    values, test = rng.integers(0, 2 ** 40, (300, 3)), rng.integers(0, 2 ** 40, 500)
    test[:100] = values.ravel()[:100]
    for v, t in [(values, test), (values, test[:0]), (values[:0], test), (np.arange(10) - 5, np.array([-3, 4, 99]))]:
        assert np.array_equal(isin(v, t), np.isin(v, t))


def test_stable_order_is_numpys_stable_argsort():
    rng = np.random.default_rng(8)
    for keys, span in [(rng.integers(0, 50, 5000), 50),                  # many ties: the index breaks them
                       (rng.integers(-40, 60, 3000), 60),                # negative keys
                       (rng.integers(0, 2 ** 40, 2000), 2 ** 40),        # too wide to carry the index: numpy's
                       (np.array([3]), 4), (np.zeros(0, np.int64), 1)]:
        assert np.array_equal(stable_order(keys, span), np.argsort(keys, kind="stable"))


def test_unique_values_matches_numpy():
    rng = np.random.default_rng(9)
    for values in [rng.integers(0, 300, (400, 3)), rng.integers(-2 ** 50, 2 ** 50, 1000), np.zeros(0, np.int64)]:
        assert np.array_equal(unique_values(values), np.unique(values))


def test_corner_sums_add_in_np_add_at_order():
    """Vertex normals are summed from face normals: the same bits as np.add.at over corners 0, 1, 2."""
    rng = np.random.default_rng(10)
    f = rng.integers(0, 300, (1000, 3))
    values = rng.normal(size=(1000, 3)) * 10.0 ** rng.integers(-6, 6, (1000, 1))
    expected = np.zeros((310, 3))
    for k in range(3):
        np.add.at(expected, f[:, k], values)
    assert np.array_equal(corner_sums(f, values, 310), expected)


def test_row_norms_are_numpys_bit_for_bit():
    rng = np.random.default_rng(11)
    for shape in [(2000, 3), (40, 5, 3), (300, 2), (0, 3), (50, 6)]:
        x = rng.normal(size=shape) * 10.0 ** rng.integers(-8, 8, shape)
        assert np.array_equal(row_norms(x), np.linalg.norm(x, axis=-1))
        assert np.array_equal(row_norms(x, keepdims=True), np.linalg.norm(x, axis=-1, keepdims=True))
    x32 = rng.normal(size=(100, 3)).astype(np.float32)
    assert row_norms(x32).dtype == np.float32 and np.array_equal(row_norms(x32), np.linalg.norm(x32, axis=-1))
    assert np.array_equal(row_norms(np.array([[3, 4, 0]])), [5.0])
    z = rng.normal(size=(20, 3)) + 1j * rng.normal(size=(20, 3))
    assert np.array_equal(row_norms(z), np.linalg.norm(z, axis=-1))           # complex: numpy's own
    assert np.array_equal(row_norms(np.zeros((4, 0))), np.zeros(4))


def test_canonical_rotation_is_the_lexicographically_smallest_rotation():
    rng = np.random.default_rng(12)
    ids = np.vstack([rng.integers(0, 1000, (500, 3)), rng.integers(0, 3, (300, 3))])   # the second: ties
    canonical, shift = _canonical_rotation(ids)
    for row, c, r in zip(ids, canonical, shift):
        rotations = [tuple(np.roll(row, -k)) for k in range(3)]
        assert tuple(c) == min(rotations) and rotations.index(tuple(c)) == r


def test_box_pairs_finds_every_overlapping_pair_once():
    """The grid broad phase against all pairs tested directly: small and big boxes, with and without
    boxes of interest, boxes that only touch within the tolerance."""
    from cm_mitsuba.mesh.checks import box_pairs

    rng = np.random.default_rng(13)
    lo = rng.random((700, 3)) * 10
    size = np.where(rng.random((700, 1)) < 0.03, 4.0, 0.4) * rng.random((700, 3))
    hi = lo + size
    lo[1], hi[1] = hi[0] + [1e-10, -0.1, -0.1], hi[0] + [0.3, 0.1, 0.1]   # touches box 0 within tol
    tol = 1e-9
    overlap = np.all((lo[:, None] <= hi[None] + tol) & (lo[None] <= hi[:, None] + tol), axis=2)
    for interest in [None, rng.random(700) < 0.1]:
        keep = np.triu(overlap, 1)
        if interest is not None:
            keep &= interest[:, None] | interest[None]
        expected = set(zip(*np.nonzero(keep)))
        found = [(int(a), int(b)) for i, j in box_pairs(lo, hi, tol, interest) for a, b in zip(i, j)]
        assert len(found) == len(set(found)) and set(found) == expected
    assert overlap[0, 1]


def test_manifold_vertices_answers_like_libigl():
    from cm_mitsuba.mesh.checks import manifold_vertices

    rng = np.random.default_rng(6)
    seen = set()
    for _ in range(1500):    # random face soups: bowties, fans, open fans, non-manifold edges
        n = int(rng.integers(3, 9))
        f = rng.integers(0, n, size=(int(rng.integers(1, 10)), 3))
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        if len(f):
            ours = manifold_vertices(f, n)
            theirs = np.ones(n, bool)
            theirs[:f.max() + 1] = igl.is_vertex_manifold(f)
            theirs |= np.bincount(f.ravel(), minlength=n) == 0
            assert np.array_equal(ours, theirs), f.tolist()
            seen.add(bool(ours.all()))
    assert seen == {True, False}
    sphere = trimesh.creation.icosphere(3)
    assert manifold_vertices(sphere.faces, len(sphere.vertices) + 2).all()      # unused vertices count as fine
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])
    assert manifold_vertices(bowtie, 5).tolist() == [False, True, True, True, True]

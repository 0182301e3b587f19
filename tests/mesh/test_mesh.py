"""The array helpers every stage uses: they must give exactly what the slower spelling gives."""
from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from cm_mitsuba.mesh.core import Surface, isin, unique_rows, winding_numbers, within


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

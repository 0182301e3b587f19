"""Intersection regions M_t^in, M_t^opt, M_e^in around V_in, and submesh extraction."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist

from cm_mitsuba.geometry.boolean import boolean_merge
from cm_mitsuba.geometry.region import (EPS0_FRACTION, EPS1_FRACTION, RegionError, distance_to_seam,
                               intersection_regions, submesh)


@pytest.fixture(scope="module")
def merged():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    cylinder = trimesh.creation.cylinder(radius=0.3, height=3.0, sections=32)
    return boolean_merge(sphere, cylinder, "union")


@pytest.fixture(scope="module")
def reference():
    # Stand-in for the edited reference mesh M_e: a denser, slightly larger sphere.
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.02)
    return np.array(s.vertices), np.array(s.faces)


def test_distance_to_seam_matches_brute_force(merged):
    pts = np.random.default_rng(0).normal(size=(200, 3))
    assert np.allclose(distance_to_seam(pts, merged.seam_points), cdist(pts, merged.seam_points).min(axis=1))


def test_default_regions_follow_the_paper(merged, reference):
    r = intersection_regions(merged.vertices, merged.faces, *reference, merged.seam_points)
    diag = np.linalg.norm(np.ptp(merged.vertices, axis=0))
    assert r.eps0 == pytest.approx(EPS0_FRACTION * diag) and r.eps1 == pytest.approx(EPS1_FRACTION * diag)
    d_t = cdist(merged.vertices, merged.seam_points).min(axis=1)
    d_e = cdist(reference[0], merged.seam_points).min(axis=1)
    assert np.array_equal(r.t_in, d_t < r.eps0)
    assert np.array_equal(r.t_opt, d_t < r.eps1)
    assert np.array_equal(r.e_in, d_e < r.eps0)
    assert r.t_opt[merged.seam_vertices].all()
    assert not (r.t_opt & ~r.t_in).any() and r.t_in.sum() > r.t_opt.sum() > 0
    assert 0 < r.e_in.sum() < len(reference[0])
    # face_rule 'all': a face is in a region iff all its vertices are.
    assert np.array_equal(r.t_in_faces, r.t_in[merged.faces].all(axis=1))
    assert np.array_equal(r.e_in_faces, r.e_in[reference[1]].all(axis=1))
    assert "eps0=" in repr(r)


def test_overrides_and_any_rule(merged, reference):
    r = intersection_regions(merged.vertices, merged.faces, *reference, merged.seam_points,
                             eps0=0.3, eps1=0.1, face_rule="any")
    assert (r.eps0, r.eps1) == (0.3, 0.1)
    assert np.array_equal(r.t_opt_faces, r.t_opt[merged.faces].any(axis=1))
    assert (r.t_opt_faces.sum() > intersection_regions(
        merged.vertices, merged.faces, *reference, merged.seam_points, eps0=0.3, eps1=0.1).t_opt_faces.sum())


@pytest.mark.parametrize("eps0, eps1, message", [
    (0.1, 0.1, r"eps1 \(0.1\) must be smaller than eps0 \(0.1\)"),
    (0.1, 0.2, "must be smaller than eps0"),
    (-1.0, None, "positive and finite"),
    (0.2, float("nan"), "positive and finite"),
])
def test_bad_eps_is_refused(merged, reference, eps0, eps1, message):
    with pytest.raises(RegionError, match=message):
        intersection_regions(merged.vertices, merged.faces, *reference, merged.seam_points, eps0, eps1)


def test_empty_seam_is_refused(merged, reference):
    with pytest.raises(RegionError, match="seam_points must be a non-empty"):
        intersection_regions(merged.vertices, merged.faces, *reference, np.zeros((0, 3)))


def test_submesh_is_compact_and_maps_back(merged, reference):
    r = intersection_regions(merged.vertices, merged.faces, *reference, merged.seam_points)
    sub = submesh(merged.vertices, merged.faces, r.t_in_faces)
    assert len(sub.faces) == r.t_in_faces.sum()
    assert np.array_equal(np.unique(sub.faces), np.arange(len(sub.vertices)))   # no unused vertex
    assert np.array_equal(sub.vertices, merged.vertices[sub.vertex_index])
    assert np.array_equal(sub.vertex_index[sub.faces], merged.faces[sub.face_index])
    assert r.t_in[sub.vertex_index].all()
    with pytest.raises(RegionError, match="face_mask must be a bool array"):
        submesh(merged.vertices, merged.faces, r.t_in)

"""Band remeshing: target edge length inside the band, bit-identical mesh outside it, valid topology."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cm_mitsuba.mesh.checks import surface_defects as mesh_defects
from cm_mitsuba.mesh.remesh import BandRemesher, edge_lengths, project_to_sdf, remesh_band, unique_edges, valences
from cm_mitsuba.parallel import Beside


def _sphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _onto_unit_sphere(p: np.ndarray) -> np.ndarray:
    sdf = lambda q: np.linalg.norm(q, axis=1) - 1.0                      # noqa: E731
    grad = lambda q: q / np.linalg.norm(q, axis=1, keepdims=True)        # noqa: E731
    return project_to_sdf(p, sdf, grad, steps=3)


def _free_edge_lengths(r) -> np.ndarray:
    e = unique_edges(r.faces)
    both = r.free_mask[e].all(1)
    return np.linalg.norm(r.vertices[e[both, 0]] - r.vertices[e[both, 1]], axis=1)


def _assert_outside_untouched(v, f, mask, r):
    frozen = np.flatnonzero(~mask)
    assert (r.old_to_new[frozen] >= 0).all()
    np.testing.assert_array_equal(r.vertices[r.old_to_new[frozen]], v[frozen])   # bit-identical
    all_frozen = np.flatnonzero(~mask[f].any(1))
    assert np.isin(all_frozen, r.kept_faces).all()
    np.testing.assert_array_equal(r.faces[:len(r.kept_faces)], r.old_to_new[f[r.kept_faces]])
    # ...and the band never reuses a frozen triangle, nor adds one made of frozen vertices only.
    band = r.faces[len(r.kept_faces):]
    assert r.free_mask[band].any(1).all()


@pytest.mark.parametrize("scale", [0.5, 2.0])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_band_reaches_target_and_keeps_the_rest(scale, dtype):
    v, f = _sphere(3)
    v = v.astype(dtype)
    mask = v[:, 2] > 0.3
    target = scale * np.median(edge_lengths(v, f))
    v_before, f_before = v.copy(), f.copy()
    r = remesh_band(v, f, mask, target, iterations=3, project=_onto_unit_sphere)

    np.testing.assert_array_equal(v, v_before)                               # inputs untouched
    np.testing.assert_array_equal(f, f_before)
    assert r.vertices.dtype == dtype
    assert abs(np.median(_free_edge_lengths(r)) / target - 1) < 0.25
    assert (r.n_splits > 0) if scale < 1 else (r.n_collapses > 0)
    _assert_outside_untouched(v, f, mask, r)
    assert mesh_defects(r.vertices, r.faces) == []
    # Orientation stays outward: a consistently oriented closed sphere has positive volume.
    assert trimesh.Trimesh(r.vertices, r.faces, process=False).volume > 0
    free = np.flatnonzero(r.free_mask)
    tol = 1e-6 if dtype == np.float64 else 1e-6 + 2 * np.finfo(np.float32).eps
    assert np.abs(np.linalg.norm(r.vertices[free].astype(np.float64), axis=1) - 1).max() < tol
    assert f"splits={r.n_splits}" in repr(r)


def test_one_band_remeshed_toward_two_fields_is_each_fields_own_remeshing():
    """The first pass, made once (here in another thread), is shared; each field's result is the one a
    remesh_band of its own gives, bit for bit, in whatever order the fields come."""
    v, f = _sphere(3)
    mask = v[:, 2] > 0.3
    target = 0.6 * np.median(edge_lengths(v, f))
    onto = {r: (lambda p, r=r: project_to_sdf(p, lambda q: np.linalg.norm(q, axis=1) - r,
                                              lambda q: q / np.linalg.norm(q, axis=1, keepdims=True)))
            for r in (1.0, 1.05)}
    remesher = BandRemesher(v, f, mask, target)
    Beside(remesher.prepare).result()
    ours = [remesher.remeshed(3, onto[r]) for r in (1.05, 1.0, 1.05)]
    for r, got in zip((1.05, 1.0, 1.05), ours):
        own = remesh_band(v, f, mask, target, iterations=3, project=onto[r])
        for name in ("vertices", "faces", "free_mask", "old_to_new", "kept_faces"):
            np.testing.assert_array_equal(getattr(got, name), getattr(own, name))
        assert (got.n_splits, got.n_collapses, got.n_flips) == (own.n_splits, own.n_collapses, own.n_flips)
    assert not np.array_equal(ours[0].vertices, ours[1].vertices)
    assert remesher.serves(v, f, mask, target) and not remesher.serves(v, f, mask & (v[:, 0] > 0), target)
    assert not remesher.serves(v.copy(), f, mask, target)


def test_flips_raise_the_share_of_valence_six():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(600, 3))
    hull = trimesh.convex.convex_hull(p / np.linalg.norm(p, axis=1, keepdims=True))
    v, f = np.asarray(hull.vertices), np.asarray(hull.faces)
    assert not mesh_defects(v, f)
    mask = v[:, 2] > -0.5
    share = lambda ff, m: (valences(ff, len(m))[m] == 6).mean()              # noqa: E731
    before = share(f, mask)
    r = remesh_band(v, f, mask, np.median(edge_lengths(v, f)), iterations=2, project=_onto_unit_sphere)
    assert r.n_flips > 0
    assert share(r.faces, r.free_mask) > before + 0.15, (before, share(r.faces, r.free_mask))
    assert mesh_defects(r.vertices, r.faces) == []
    _assert_outside_untouched(v, f, mask, r)
    # The flip phase on its own (no split, collapse or relaxation) already does most of it.
    from cm_mitsuba.mesh.remesh import _Band
    band = _Band(v, f, np.ones(len(v), bool), np.zeros((0, 3), np.int64), np.zeros(len(v), bool),
                 float(np.median(edge_lengths(v, f))), None)
    all_free = np.ones(len(v), bool)
    assert band.flip_to_valence() > 0
    np.testing.assert_array_equal(band.P, v)
    assert mesh_defects(v, band.F) == []
    assert share(band.F, all_free) > share(f, all_free) + 0.15


def test_empty_band_returns_the_identical_mesh():
    v, f = _sphere(2)
    r = remesh_band(v, f, np.zeros(len(v), bool), 0.1, project=_onto_unit_sphere)
    np.testing.assert_array_equal(r.vertices, v)
    np.testing.assert_array_equal(r.faces, f)
    np.testing.assert_array_equal(r.old_to_new, np.arange(len(v)))
    assert (r.n_splits, r.n_collapses, r.n_flips) == (0, 0, 0)


def test_open_mesh_keeps_its_boundary():
    grid = trimesh.creation.box().subdivide().subdivide()
    v, f = np.asarray(grid.vertices), np.asarray(grid.faces)
    top = v[:, 2] > 0.49                              # drop the top: an open box
    keep = ~top[f].all(1)
    f = f[keep]
    mask = np.ones(len(v), bool)
    r = remesh_band(v, f, mask, 0.5 * np.median(edge_lengths(v, f)), iterations=2)
    edges, uses = np.unique(np.sort(np.c_[f.ravel(), f[:, [1, 2, 0]].ravel()], 1), axis=0, return_counts=True)
    boundary = np.unique(edges[uses == 1])
    assert len(boundary) > 0
    np.testing.assert_array_equal(r.vertices[r.old_to_new[boundary]], v[boundary])
    assert mesh_defects(r.vertices, r.faces, closed=False) == []
    assert mesh_defects(r.vertices, r.faces, closed=True) != []


def test_feature_edges_keep_the_cube_sharp():
    cube = trimesh.creation.box().subdivide().subdivide()
    v, f = np.asarray(cube.vertices), np.asarray(cube.faces)
    mask = v[:, 0] > -0.3                             # most of the cube, the x = -0.5 side frozen
    target = 0.5 * np.median(edge_lengths(v, f))
    on_cube = lambda r: np.abs(np.abs(r.vertices).max(1) - 0.5).max()        # noqa: E731
    kept = remesh_band(v, f, mask, target, iterations=3, feature_tol=45)
    assert on_cube(kept) < 1e-12
    assert mesh_defects(kept.vertices, kept.faces) == []
    _assert_outside_untouched(v, f, mask, kept)
    # Without feature edges, relaxation rounds the creases off: the check above can fail.
    assert on_cube(remesh_band(v, f, mask, target, iterations=3)) > 1e-3


def test_mesh_defects_names_the_problem():
    v, f = _sphere(1)
    assert mesh_defects(v, f) == []
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert "inconsistent face orientation" in mesh_defects(v, flipped)
    assert any("boundary" in d for d in mesh_defects(v, f[1:]))
    degenerate = np.r_[f, [[0, 0, 1]]]
    assert any("degenerate" in d for d in mesh_defects(v, degenerate))


@pytest.mark.parametrize("change, error", [
    (dict(free_vertex_mask=np.ones(5, bool)), ValueError),
    (dict(free_vertex_mask=np.ones(42, int)), TypeError),
    (dict(target_length=0.0), ValueError),
    (dict(target_length=-1.0), ValueError),
    (dict(target_length=float("nan")), ValueError),
    (dict(vertices="nan"), ValueError),
    (dict(faces=np.array([[0, 1, 42]])), ValueError),
    (dict(iterations=-1), ValueError),
    (dict(project=lambda p: p[:1]), ValueError),
    (dict(project=3), TypeError),
    (dict(feature_tol=200), ValueError),
])
def test_bad_input_gets_a_clear_error(change, error):
    v, f = _sphere(1)                                 # 42 vertices
    args = dict(vertices=v, faces=f, free_vertex_mask=v[:, 2] > 0, target_length=0.2, project=None)
    args.update(change)
    if isinstance(args["vertices"], str):
        args["vertices"] = v.copy()
        args["vertices"][3, 1] = np.nan
    with pytest.raises(error, match="remesh_band"):
        remesh_band(**args)


def test_non_manifold_band_is_refused():
    v, f = _sphere(1)
    twice = np.r_[f, f[:1]]                           # a third face on three edges
    with pytest.raises(ValueError, match="non-manifold"):
        remesh_band(v, twice, np.ones(len(v), bool), 0.2)


def test_project_to_sdf_reaches_the_surface():
    p = np.random.default_rng(0).normal(size=(100, 3)) * 0.3 + 1.0
    q = _onto_unit_sphere(p)
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-6
    with pytest.raises(ValueError, match="project_to_sdf"):
        project_to_sdf(p, lambda x: x[:, 0][:3], lambda x: x)

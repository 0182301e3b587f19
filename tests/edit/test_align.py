"""Similarity alignment of a generated, edited, re-tessellated mesh onto the original.

The bodies carry a distinctive feature present in both meshes (otherwise the rounded
box / ellipsoid symmetries make the rotation unobservable); the edit (an inserted
cylinder, a deleted bump) exists on one side only and must be ignored.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.edit.align import Alignment, AlignmentError, align_similarity


def _box_insert():
    box = objects.rounded_box((1.6, 1.2, 1.0), radius=0.2)
    body = procedural.insertion(box.vertices, box.faces, "sphere", direction=(0.6, 0.4, 1.0), size=0.12,
                                resolution=64).reference
    return procedural.insertion(*body, "cylinder", direction=(-0.5, 0.2, -1.0), size=0.15, resolution=64)


def _ellipsoid_delete():
    ball = objects.sphere(subdivisions=4)
    body = procedural.insertion(ball.vertices * [1.0, 0.7, 0.5], ball.faces, "cylinder", direction=(0.8, 0.5, 0.6),
                                size=0.12, resolution=64).reference
    return procedural.deletion(*body, "sphere", direction=(-0.5, 0.3, -0.8), size=0.08, resolution=64)


CASES = {"box_insert": _box_insert, "ellipsoid_delete": _ellipsoid_delete}


@pytest.fixture(scope="module")
def edits():
    return {name: make() for name, make in CASES.items()}


def _check_recovers(edit, seed: int) -> Alignment:
    """Align M_e moved by a random similarity back onto M_o and check the acceptance bounds."""
    (ov, of), (ev, ef) = edit.original, edit.reference
    diag = procedural.bounding_diagonal(ov)
    moved = procedural.random_similarity(seed, max_rotation_deg=45, scale_range=(0.5, 2),
                                         max_translation_frac=0.5, diagonal=diag)
    source = procedural.apply_transform(ev, moved)
    source_copy = source.copy()
    a = align_similarity(source, ef, ov, of, seed=seed)
    assert np.array_equal(source, source_copy)  # inputs untouched

    truth = np.linalg.inv(moved)
    true_scale = np.cbrt(np.linalg.det(truth[:3, :3]))
    rotation_error = np.degrees(Rotation.from_matrix(a.rotation @ (truth[:3, :3] / true_scale).T).magnitude())
    assert rotation_error <= 1.0
    assert abs(a.scale / true_scale - 1) <= 0.01
    assert np.linalg.norm(a.translation - truth[:3, 3]) <= 0.005 * diag
    # The recovered map puts every vertex of M_e back where it was generated.
    assert np.abs(a.apply(source) - ev).max() <= 0.005 * diag
    assert a.rms <= 0.002 * diag and a.inlier_fraction > 0.9
    return a


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("seed", [1, 2])
def test_recovers_random_similarity(edits, name, seed):
    _check_recovers(edits[name], seed)


def test_recovers_similarity_on_spot(shared_meshes):
    mesh = trimesh.load(shared_meshes / "spot" / "spot_triangulated.obj", force="mesh")
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # weld the UV seams
    edit = procedural.insertion(mesh.vertices, mesh.faces, "cylinder", direction=(0.2, 1.0, 0.3), size=0.12,
                                resolution=80)
    _check_recovers(edit, seed=3)


def test_matrix_apply_and_repr():
    box = objects.rounded_box((1.6, 1.2, 1.0), radius=0.2)
    feature = procedural.insertion(box.vertices, box.faces, "sphere", direction=(0.6, 0.4, 1.0), size=0.12,
                                   resolution=48).reference
    a = align_similarity(*feature, *feature, n_starts=4)
    assert isinstance(a, Alignment)
    np.testing.assert_allclose(a.matrix[:3, :3], a.scale * a.rotation)
    np.testing.assert_allclose(a.matrix[:3, 3], a.translation)
    pts = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(a.apply(pts), pts @ a.matrix[:3, :3].T + a.matrix[:3, 3])
    np.testing.assert_allclose(a.apply(feature[0]), feature[0], atol=1e-3)
    assert "scale=" in repr(a) and "rotation=" in repr(a) and "rms=" in repr(a)


def test_unrelated_shapes_raise():
    box = objects.rounded_box((1.6, 1.2, 1.0), radius=0.2)
    torus = trimesh.creation.torus(1.0, 0.3)
    with pytest.raises(AlignmentError, match="does not overlap the original after alignment"):
        align_similarity(torus.vertices, torus.faces, box.vertices, box.faces, n_starts=8, samples=5000)


def test_bad_input_raises():
    box = objects.rounded_box((1.0, 1.0, 1.0), radius=0.2, resolution=8)
    v, f = box.vertices, box.faces
    with pytest.raises(AlignmentError, match="empty"):
        align_similarity(np.zeros((0, 3)), np.zeros((0, 3), int), v, f)
    bad = v.copy()
    bad[3] = np.nan
    with pytest.raises(AlignmentError, match="NaN"):
        align_similarity(bad, f, v, f)
    with pytest.raises(AlignmentError, match=r"\(V,3\)"):
        align_similarity(v[:, :2], f, v, f)
    with pytest.raises(AlignmentError, match="out of range"):
        align_similarity(v, f + len(v), v, f)
    with pytest.raises(AlignmentError, match="trim"):
        align_similarity(v, f, v, f, trim=0.05)
    with pytest.raises(AlignmentError, match=r"\(N,3\)"):
        align_similarity(v, f, v, f, n_starts=1).apply(np.zeros(3))

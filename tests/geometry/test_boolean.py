"""Boolean merge: provenance, bit-exact original coordinates, seams, input hygiene, clear errors."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cm_mitsuba.geometry.boolean import CREATED, CUT, ORIGINAL, REGION, BooleanMergeError, boolean_merge
from cm_mitsuba.mesh.checks import MeshDefectError, clean_mesh, mesh_defects, self_intersecting_face_pairs
from cm_mitsuba.mesh.core import signed_volume
from meshes import ball, box

CYL_RADIUS, CYL_SECTIONS = 0.3, 32


@pytest.fixture
def sphere():
    # Jitter by ~1e-9 so the coordinates are not float32-representable: a float32
    # round trip anywhere in the Boolean would show up as a changed bit.
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = s.vertices + np.random.default_rng(1).normal(scale=1e-9, size=s.vertices.shape)
    assert (v.astype(np.float32).astype(np.float64) != v).all()
    return v, np.array(s.faces)


@pytest.fixture
def cylinder():
    c = trimesh.creation.cylinder(radius=CYL_RADIUS, height=3.0, sections=CYL_SECTIONS)
    return np.array(c.vertices), np.array(c.faces)






def _assert_preserved_exactly(result, source_vertices, source):
    sel = result.vertex_source == source
    assert sel.any()
    got = result.vertices[sel]
    want = np.asarray(source_vertices)[result.source_index[sel]]
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))


# ----------------------------------------------------------------------------
#  Operations
# ----------------------------------------------------------------------------

def test_union_sphere_cylinder(sphere, cylinder):
    before = [a.copy() for a in (*sphere, *cylinder)]
    r = boolean_merge(sphere, cylinder, "union")
    assert all(np.array_equal(a, b) for a, b in zip(before, (*sphere, *cylinder)))  # inputs untouched
    assert r.vertices.dtype == np.float64 and r.faces.dtype == np.int64
    assert mesh_defects(r.vertices, r.faces) == []
    assert set(np.unique(r.face_source)) == {ORIGINAL, REGION}
    assert "insert" in repr(r) and "seam_vertices" in repr(r)

    # V_in: the two circles where the cylinder leaves the sphere (z = +-sqrt(1 - r^2)).
    p = r.seam_points
    assert len(p) >= 2 * CYL_SECTIONS
    radial = np.hypot(p[:, 0], p[:, 1])
    assert np.all(radial <= CYL_RADIUS + 1e-9)
    assert np.all(radial >= CYL_RADIUS * np.cos(np.pi / CYL_SECTIONS) - 1e-9)   # on the polygon
    assert np.all(np.abs(np.linalg.norm(p, axis=1) - 1.0) < 0.01)              # on the icosphere
    assert {1, -1} == set(np.sign(p[:, 2]).astype(int))
    assert np.isin(np.flatnonzero(r.vertex_source == CREATED), r.seam_vertices).all()

    # Original vertices survive bit for bit; those clearly outside the cylinder all survive.
    _assert_preserved_exactly(r, sphere[0], ORIGINAL)
    _assert_preserved_exactly(r, cylinder[0], REGION)
    outside = np.flatnonzero(np.hypot(sphere[0][:, 0], sphere[0][:, 1]) > CYL_RADIUS + 1e-6)
    assert np.isin(outside, r.original_index).all()


def test_difference_box_corner(sphere):
    cube = box([1.0, 1.0, 1.0], [0.8, 0.8, 0.8])         # covers [0.3, 1.3]^3
    r = boolean_merge(sphere, cube, "difference")
    assert mesh_defects(r.vertices, r.faces) == []
    assert 0 < signed_volume(r.vertices, r.faces) < signed_volume(*sphere)
    p = r.seam_points
    assert np.all(np.abs(p - 0.3).min(axis=1) < 1e-9)        # on a face of the box
    assert np.all(np.abs(np.linalg.norm(p, axis=1) - 1.0) < 0.01)
    assert not np.all(r.vertices > 0.3 + 1e-9, axis=1).any()  # nothing left inside the box
    _assert_preserved_exactly(r, sphere[0], ORIGINAL)


def test_difference_cylinder_hole(sphere, cylinder):
    r = boolean_merge(sphere, cylinder, "difference")
    assert mesh_defects(r.vertices, r.faces) == []
    assert np.all(np.hypot(r.vertices[:, 0], r.vertices[:, 1]) >= CYL_RADIUS * np.cos(np.pi / CYL_SECTIONS) - 1e-9)
    # The hole's wall comes from the cylinder and faces the axis.
    wall = r.faces[r.face_source == REGION]
    centre = r.vertices[wall].mean(axis=1)
    normal = np.cross(*(r.vertices[wall[:, k]] - r.vertices[wall[:, 0]] for k in (1, 2)))
    assert np.all(np.einsum("ij,ij->i", normal[:, :2], centre[:, :2]) < 0)
    _assert_preserved_exactly(r, sphere[0], ORIGINAL)


def test_replace_cut_then_new_part(sphere):
    cut = box([1.0, 1.0, 1.0], [0.8, 0.8, 0.8])
    new = ball(0.4, [0.55, 0.55, 0.55])
    r = boolean_merge(sphere, (cut, new), "replace")
    assert r.operation == "replace"
    assert mesh_defects(r.vertices, r.faces) == []
    assert {ORIGINAL, REGION} <= set(np.unique(r.face_source))
    assert set(np.unique(r.face_source)) <= {ORIGINAL, REGION, CUT}
    _assert_preserved_exactly(r, sphere[0], ORIGINAL)
    _assert_preserved_exactly(r, new[0], REGION)
    with pytest.raises(TypeError, match=r"region=\(cut, new\)"):
        boolean_merge(sphere, cut, "replace")
    with pytest.raises(BooleanMergeError, match="new part does not touch"):
        boolean_merge(sphere, (cut, ball(0.2, [0.7, 0.7, 0.7])), "replace")


# ----------------------------------------------------------------------------
#  Hygiene and validation
# ----------------------------------------------------------------------------

def test_clean_mesh_welds_duplicates_and_drops_degenerate_faces(sphere):
    v, f = sphere
    # Split every vertex into two copies, as a texture seam would, and use both.
    v2 = np.vstack([v, v])
    f2 = f.copy()
    f2[::2] += len(v)
    f2 = np.vstack([f2, [[0, 0, 5]], [[1, 1 + len(v), 7]]])     # repeated index / coincident corners
    cv, cf = clean_mesh(v2, f2)
    assert len(cv) == len(v) and len(cf) == len(f)
    assert np.array_equal(cv, v) and np.array_equal(cf, f)

    r = boolean_merge((v2, f2), ball(0.3, [0.0, 0.0, 1.0]), "union")
    assert mesh_defects(r.vertices, r.faces) == []
    _assert_preserved_exactly(r, v2, ORIGINAL)              # indices refer to the caller's arrays


@pytest.mark.parametrize("mesh, message", [
    ("open_box", r"open boundary: a hole of 3 boundary edges at \(-0.5, .* from the edit"),
    ("nan", r"non-finite coordinates: 1 vertices"),
    ("empty", r"empty mesh"),
    ("inverted", r"negative volume"),
    ("self_intersecting", r"self-intersection: \d+ pairs"),
    ("nonmanifold", r"non-manifold edges"),
])
def test_bad_original_is_refused_with_named_defect(mesh, message, cylinder):
    v, f = box([1, 1, 1], [0, 0, 0])
    if mesh == "open_box":
        f = f[1:]
    elif mesh == "nan":
        v = v.copy()
        v[3, 1] = np.nan
    elif mesh == "empty":
        v, f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    elif mesh == "inverted":
        f = f[:, ::-1]
    elif mesh == "self_intersecting":
        v2, f2 = box([1, 1, 1], [0.5, 0.3, 0.2])
        v, f = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    elif mesh == "nonmanifold":
        # Three fins on one edge: two boxes glued along an edge share it four times.
        v2, f2 = box([1, 1, 1], [1, 1, 0])
        v, f = clean_mesh(np.vstack([v, v2]), np.vstack([f, f2 + len(v)]))
    with pytest.raises(MeshDefectError, match=message) as err:
        boolean_merge((v, f), cylinder, "union")
    assert str(err.value).startswith("original cannot enter a Boolean") or mesh == "empty"


def test_self_intersection_check_finds_overlapping_shells_only():
    a, b = ball(1.0, [0, 0, 0], 3), ball(1.0, [1.0, 0, 0], 3)
    v, f = np.vstack([a[0], b[0]]), np.vstack([a[1], b[1] + len(a[0])])
    pairs = self_intersecting_face_pairs(v, f)
    assert len(pairs) > 0
    assert np.all((pairs[:, 0] < len(a[1])) & (pairs[:, 1] >= len(a[1])))  # always one face per shell
    assert len(self_intersecting_face_pairs(*a)) == 0


@pytest.mark.parametrize("region, operation, message", [
    (ball(0.2, [3, 0, 0]), "union", "does not touch the original"),
    (ball(0.2, [0, 0, 0]), "union", "lies entirely inside the original"),
    (ball(3.0, [0, 0, 0]), "union", "encloses the whole original"),
    (ball(0.2, [3, 0, 0]), "difference", "difference equals the input"),
    (ball(0.2, [0, 0, 0]), "difference", "internal cavity"),
    (ball(3.0, [0, 0, 0]), "difference", "difference is empty"),
    (ball(0.2, [0, 0, 1]), "intersect", "operation 'intersect' is not one of insert, delete, replace, drag"),
])
def test_ill_posed_boolean_is_refused(sphere, region, operation, message):
    with pytest.raises(BooleanMergeError, match=message):
        boolean_merge(sphere, region, operation)


# ----------------------------------------------------------------------------
#  Real meshes
# ----------------------------------------------------------------------------

def test_spot_union_small_sphere(shared_meshes):
    spot = trimesh.load(shared_meshes / "spot" / "spot_triangulated.obj", process=False, force="mesh")
    v, f = np.array(spot.vertices), np.array(spot.faces)
    assert len(np.unique(v, axis=0)) < len(v)                 # texture seams split vertices
    centre, radius = v[100], 0.08
    r = boolean_merge((v, f), ball(radius, centre), "union")
    assert mesh_defects(r.vertices, r.faces) == []
    dist = np.linalg.norm(r.seam_points - centre, axis=1)     # on the ball's faces (sag < 3%)
    assert np.all((dist <= radius + 1e-9) & (dist > 0.97 * radius))
    _assert_preserved_exactly(r, v, ORIGINAL)
    far = np.linalg.norm(v - centre, axis=1) > 1.5 * radius
    kept = np.unique(v[r.original_index[r.original_index >= 0]], axis=0)
    assert len(kept) >= len(np.unique(v[far], axis=0))


def test_open_demosthenes_gets_clear_error(shared_meshes):
    bust = trimesh.load(shared_meshes / "od_demosthenes" / "demosthenes-low-res.obj",
                        process=False, force="mesh")
    with pytest.raises(MeshDefectError, match=r"original cannot enter a Boolean: open boundary: \d+"):
        boolean_merge(bust, ball(0.1, np.array(bust.vertices[0])), "union")

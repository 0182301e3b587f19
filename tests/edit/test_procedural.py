"""Procedural edits with ground truth (cm_mitsuba.edit.shapes) and built-in objects."""
from __future__ import annotations

import functools

import manifold3d
import numpy as np
import pytest
import trimesh

from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as P

INSERT_CASES = ("sphere_cylinder_insert", "sphere_cone_insert", "sphere_handle_insert", "box_sphere_insert")


@functools.lru_cache(maxsize=None)
def case(name: str) -> P.ProceduralEdit:
    return P.builtin_case(name)


def assert_closed(mesh, what):
    v, f = mesh
    assert v.dtype == np.float64 and f.dtype == np.int64, what
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent, what
    assert P.signed_volume(v, f) > 0, f"{what} is inward-oriented"
    P.check_closed_mesh(v, f, what)  # edge-manifold, oriented, finite


def manifold(mesh) -> manifold3d.Manifold:
    return manifold3d.Manifold(manifold3d.Mesh(np.asarray(mesh[0], np.float32), np.asarray(mesh[1], np.uint32)))


def two_sided_far(edit, a, b):
    """Distances |a -> b| and |b -> a| for vertices outside the edit ball, over the diagonal."""
    centre, r = edit.seam_hint.point, edit.edit_radius
    pa = a[0][np.linalg.norm(a[0] - centre, axis=1) > r]
    pb = b[0][np.linalg.norm(b[0] - centre, axis=1) > r]
    assert len(pa) > 100 and len(pb) > 100
    return (np.abs(np.concatenate([P.mesh_signed_distance(*b, pa), P.mesh_signed_distance(*a, pb)]))
            / edit.diagonal)


def new_vertices(result: manifold3d.Manifold, *inputs) -> int:
    """How many vertices of a Boolean result are on none of the inputs (the intersection curve)."""
    known = {tuple(x) for m in inputs for x in np.asarray(m[0], np.float32)}
    return sum(tuple(x) not in known for x in result.to_mesh().vert_properties[:, :3])


def assert_exact_field(e, grid_level=None):
    """``e.exact`` is the field M_e was meshed from: M_e lies within half a cell of its zero set
    and, with ``grid_level``, the grid holds its values (less that level) wherever it is exact."""
    g = e.reference_sdf
    assert np.abs(e.exact(e.reference[0])).max() < 0.5 * g.spacing
    if grid_level is not None:
        values = g.values.ravel()
        exact_there = np.flatnonzero(np.abs(values) < 0.5 * g.band)
        pick = exact_there[:: max(1, len(exact_there) // 2000)]
        np.testing.assert_allclose(e.exact(g.points()[pick]), values[pick] - grid_level, rtol=0, atol=1e-9 * e.diagonal)


# --- built-in objects -------------------------------------------------------------------

@pytest.mark.parametrize("make", [lambda: objects.sphere(3), lambda: objects.capsule(),
                                  lambda: objects.rounded_box((1.6, 1.2, 1.0), 0.2),
                                  lambda: objects.textured_rounded_cube(resolution=12)])
def test_objects_closed(make):
    m = make()
    assert_closed((m.vertices, m.faces), repr(m))


def test_textured_cube_uv_and_texture():
    m = objects.textured_rounded_cube(resolution=12, texture_size=64)
    assert m.texture.shape == (128, 192, 3) and m.texture.dtype == np.float32
    assert 0.0 <= m.texture.min() and m.texture.max() <= 1.0 and m.texture.std() > 0.1
    v, f, uv = m.per_vertex_uv()
    assert len(v) == len(uv) > len(m.vertices) and len(f) == len(m.faces)
    assert (uv > 0).all() and (uv < 1).all()
    np.testing.assert_allclose(v[f], m.vertices[m.faces])  # same triangles, seams split
    corners = uv[f]
    (ax, ay), (bx, by) = (corners[:, 1] - corners[:, 0]).T, (corners[:, 2] - corners[:, 0]).T
    area = ax * by - ay * bx
    assert (area > 0).all()  # no triangle mirrored or folded in the atlas
    assert "uv=indexed" in repr(m) and "texture=128x192" in repr(m)


def test_textured_mesh_copies_and_checks():
    v = np.zeros((3, 3))
    m = objects.TexturedMesh(v, [[0, 1, 2]])
    v[0, 0] = 5.0
    assert m.vertices[0, 0] == 0.0
    with pytest.raises(ValueError, match="per-vertex uv"):
        objects.TexturedMesh(v, [[0, 1, 2]], uv=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="radius"):
        objects.rounded_box((1, 1, 1), radius=0.6)


# --- primitives and surface points -------------------------------------------------------

@pytest.mark.parametrize("kind", P.KINDS)
def test_primitive_sdf_matches_its_mesh(kind):
    ball = objects.sphere(3)
    at = P.surface_point(ball.vertices, ball.faces, direction=(0.3, -0.2, 1.0))
    prim = P.place_primitive(kind, ball.vertices, ball.faces, at, 0.6)
    mesh = prim.mesh()
    assert_closed(mesh, kind)
    pts = np.random.default_rng(1).uniform(mesh[0].min(0) - 0.1, mesh[0].max(0) + 0.1, (2000, 3))
    err = np.abs(prim.signed_distance(pts) - P.mesh_signed_distance(*mesh, pts))
    assert err.max() < 0.03 * 0.6, f"{kind}: analytic SDF disagrees with its mesh by {err.max():.4f}"
    assert (P.mesh_signed_distance(ball.vertices, ball.faces, prim.anchor_points()) < 0).all()
    assert (P.mesh_signed_distance(ball.vertices, ball.faces, prim.tip_points()) > 0).all()
    np.testing.assert_allclose(P.mesh_signed_distance(*mesh, prim.tip_points()), 0, atol=0.01)


def test_surface_point():
    ball = objects.sphere(4)
    sp = P.surface_point(ball.vertices, ball.faces, direction=(0, 0, 2))
    np.testing.assert_allclose(sp.point, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(sp.normal, [0, 0, 1], atol=1e-9)
    a, b = (P.surface_point(ball.vertices, ball.faces, seed=5) for _ in range(2))
    np.testing.assert_array_equal(a.point, b.point)
    assert abs(P.mesh_signed_distance(ball.vertices, ball.faces, a.point[None])[0]) < 1e-9
    assert a.normal @ a.point > 0.99


# --- built-in insertion cases ------------------------------------------------------------

@pytest.mark.parametrize("name", INSERT_CASES)
def test_insertion_case(name):
    e = case(name)
    assert e.operation == "insert" and e.mismatch["mode"] == "none"
    for what in ("original", "region", "reference"):
        assert_closed(getattr(e, what), f"{name}.{what}")
    # A generator-like re-tessellation: new vertex count, (almost) no vertex kept.
    vo, ve = e.original[0], e.reference[0]
    assert abs(len(ve) - len(vo)) > 0.2 * len(vo)
    shared = len({tuple(x) for x in vo} & {tuple(x) for x in ve})
    assert shared < 0.01 * len(vo)
    # Same geometry away from the edit, the inserted part present at the edit.
    far = two_sided_far(e, e.original, e.reference)
    assert far.max() < 0.004 and far.mean() < 0.001, (far.max(), far.mean())
    assert np.abs(e.reference_sdf.sample(ve)).max() < 0.05 * e.reference_sdf.spacing  # M_e = its grid's zero set
    assert_exact_field(e, grid_level=0.0)
    tip = np.abs(P.mesh_signed_distance(*e.reference, e.part.tip_points()))
    assert tip.max() < 1.5 * e.reference_sdf.spacing, tip
    assert P.mesh_signed_distance(*e.original, e.part.tip_points()).min() > 0.1 * e.part.height
    # The Boolean union is one piece that really intersects (new vertices on the seam).
    o, r = manifold(e.original), manifold(e.region)
    union = o + r
    assert len(union.decompose()) == 1
    assert o.volume() < union.volume() < o.volume() + r.volume() - 1e-4
    assert new_vertices(union, e.original, e.region) >= 16
    assert union.genus() == (1 if e.part.kind == "handle" else 0)


def test_insertion_is_deterministic_and_leaves_input():
    ball = objects.sphere(3)
    v0 = ball.vertices.copy()
    a = P.insertion(ball.vertices, ball.faces, "sphere", seed=3, resolution=48)
    b = P.insertion(ball.vertices, ball.faces, "sphere", seed=3, resolution=48)
    np.testing.assert_array_equal(a.reference[0], b.reference[0])
    np.testing.assert_array_equal(ball.vertices, v0)
    a.original[0][:] = 0.0  # the edit owns copies, never the caller's arrays
    np.testing.assert_array_equal(ball.vertices, v0)


# --- deletion ----------------------------------------------------------------------------

def test_bump_delete():
    e = case("bump_delete")
    assert e.operation == "delete"
    for what in ("original", "region", "reference"):
        assert_closed(getattr(e, what), f"bump_delete.{what}")
    ball = objects.sphere(4)
    tip = e.part.tip_points()
    # M_o carries the bump, M_e (the ground truth) does not: it is the sphere again.
    assert abs(P.mesh_signed_distance(*e.original, tip)).max() < 1.5 * e.reference_sdf.spacing
    assert P.mesh_signed_distance(*e.reference, tip).min() > 0.7 * e.part.height
    to_ball = np.abs(P.mesh_signed_distance(ball.vertices, ball.faces, e.reference[0]))
    assert to_ball.max() < 0.003 * e.diagonal
    # M_r encloses every part of M_o that stands off the body, and cuts it off in one piece.
    off = e.original[0][np.abs(P.mesh_signed_distance(ball.vertices, ball.faces, e.original[0])) > 0.003 * e.diagonal]
    assert len(off) > 50 and (P.mesh_signed_distance(*e.region, off) < 0).all()
    o, r = manifold(e.original), manifold(e.region)
    cut = o - r
    assert len(cut.decompose()) == 1 and cut.volume() < o.volume()
    assert new_vertices(cut, e.original, e.region) >= 16
    shared = len({tuple(x) for x in e.original[0]} & {tuple(x) for x in e.reference[0]})
    assert shared < 0.01 * len(e.reference[0])
    assert_exact_field(e)       # the body's exact distance (M_e is re-meshed from a shifted resampling)


# --- mismatched references ---------------------------------------------------------------

@pytest.mark.parametrize("name", ["mismatched_insert", "mismatched_scale_insert"])
def test_mismatched_reference(name):
    e, base = case(name), case("sphere_cylinder_insert")
    assert e.mismatch["offset_frac"] == 0.01 and e.mismatch["mode"] in ("offset", "scale")
    assert_closed(e.reference, name)
    # Away from the edit, M_e sits ~1% of the diagonal outside M_o (and its own unperturbed self).
    far = two_sided_far(e, e.original, e.reference)
    np.testing.assert_allclose(np.median(far), 0.01, rtol=0.1)
    shift = P.mesh_signed_distance(*base.reference, e.reference[0]) / e.diagonal
    np.testing.assert_allclose(np.median(shift), 0.01, rtol=0.1)
    assert (shift > 0.005).mean() > 0.9
    # the exact field moves with M_e: offset (its grid re-extracted at that level) or scaled
    assert_exact_field(e, grid_level=e.mismatch["offset"] if e.mismatch["mode"] == "offset" else None)
    assert np.median(np.abs(base.exact(e.reference[0]))) > 0.005 * e.diagonal


def test_mismatched_rejects_bad_arguments():
    e = case("sphere_cylinder_insert")
    with pytest.raises(P.ProceduralError, match="mode"):
        P.mismatched(e, 0.01, mode="twist")
    with pytest.raises(P.ProceduralError, match="offset_frac"):
        P.mismatched(e, 0.2)
    with pytest.raises(P.ProceduralError, match="ProceduralEdit"):
        P.mismatched(e.reference, 0.01)


# --- random similarities -----------------------------------------------------------------

def test_random_similarity_bounds_and_determinism():
    for seed in range(50):
        t = P.random_similarity(seed, max_rotation_deg=30, scale_range=(0.8, 1.5), max_translation_frac=0.25,
                                diagonal=2.0)
        np.testing.assert_array_equal(t, P.random_similarity(seed, 30, (0.8, 1.5), 0.25, 2.0))
        s = np.cbrt(np.linalg.det(t[:3, :3]))
        rot = t[:3, :3] / s
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
        assert angle <= 30 + 1e-9 and 0.8 - 1e-12 <= s <= 1.5 + 1e-12
        assert np.linalg.norm(t[:3, 3]) <= 0.5 + 1e-12
        np.testing.assert_array_equal(t[3], [0, 0, 0, 1])
    assert not np.allclose(P.random_similarity(0), P.random_similarity(1))
    v = np.random.default_rng(0).normal(size=(10, 3))
    t = P.random_similarity(7)
    np.testing.assert_allclose(P.apply_transform(v, t), (np.c_[v, np.ones(10)] @ t.T)[:, :3])
    with pytest.raises(P.ProceduralError, match="4x4"):
        P.apply_transform(v, np.eye(3))
    with pytest.raises(P.ProceduralError, match="scale_range"):
        P.random_similarity(0, scale_range=(2.0, 1.0))


# --- a real mesh -------------------------------------------------------------------------

def load_closed(path):
    m = trimesh.load(path, process=False, force="mesh")
    m.merge_vertices(merge_tex=True, merge_norm=True)  # weld the UV seams of the OBJ
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_insertion_and_deletion_on_penguin(shared_meshes):
    path = shared_meshes / "od_penguin" / "penguin.obj"
    if not path.exists():
        pytest.skip(f"{path} missing")
    v, f = load_closed(path)
    e = P.insertion(v, f, "cylinder", seed=0)
    for what in ("original", "region", "reference"):
        assert_closed(getattr(e, what), f"penguin.{what}")
    np.testing.assert_array_equal(e.original[0], v)
    far = two_sided_far(e, e.original, e.reference)
    assert np.median(far) < 0.001
    union = manifold(e.original) + manifold(e.region)
    assert len(union.decompose()) == 1 and new_vertices(union, e.original, e.region) >= 16
    d = P.deletion(v, f, seed=3)
    for what in ("original", "region", "reference"):
        assert_closed(getattr(d, what), f"penguin deletion.{what}")
    assert P.mesh_signed_distance(*d.reference, d.part.tip_points()).min() > 0.5 * d.part.height


# --- bad input ---------------------------------------------------------------------------

def test_bad_input_is_rejected_clearly():
    ball = objects.sphere(2)
    v, f = ball.vertices, ball.faces
    with pytest.raises(P.ProceduralError, match="open"):
        P.insertion(v, f[1:])
    with pytest.raises(P.ProceduralError, match="empty"):
        P.insertion(np.zeros((0, 3)), np.zeros((0, 3), int))
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(P.ProceduralError, match="NaN"):
        P.insertion(bad, f)
    with pytest.raises(P.ProceduralError, match="integer"):
        P.insertion(v, f.astype(float))
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    with pytest.raises(P.ProceduralError, match="oriented"):
        P.insertion(v, flipped)
    with pytest.raises(P.ProceduralError, match="out of range"):
        P.insertion(v, f + 1)
    with pytest.raises(P.ProceduralError, match="kind"):
        P.insertion(v, f, kind="teapot")
    with pytest.raises(P.ProceduralError, match="size"):
        P.insertion(v, f, size=0)
    with pytest.raises(P.ProceduralError, match="direction"):
        P.surface_point(v, f, direction=(0, 0, 0))
    with pytest.raises(P.ProceduralError, match="built-in"):
        P.builtin_case("nope")
    # An inward-oriented (but otherwise fine) mesh is accepted and flipped, not mutated.
    inward = f[:, ::-1].copy()
    fv, ff = P.check_closed_mesh(v, inward)
    assert P.signed_volume(fv, ff) > 0 and (inward == f[:, ::-1]).all()

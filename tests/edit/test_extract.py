"""Extraction of the edited-region mesh M_r from an aligned generated mesh.

Ground truth comes from :mod:`cm_mitsuba.edit.shapes`, compared by manifold3d volumes:

* insertion: the parts outside M_o, ``M_r - M_o`` against ``primitive - M_o`` (M_e's
  smooth-union fillet is not in the primitive, so it counts against us);
* deletion: the removed volume ``M_o - M_e`` within the edit radius around the edit
  point; outside it M_o and M_e differ only by their tessellations, a shell thinner
  than 0.1% of the diagonal that belongs to no edit.
"""
from __future__ import annotations

import manifold3d
import numpy as np
import pytest
import trimesh

from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.edit.align import align_similarity
from cm_mitsuba.geometry.boolean import boolean_merge
from cm_mitsuba.mesh.checks import mesh_defects
from cm_mitsuba.edit.extract import Extraction, ExtractionError, _arrays, extract_region


def _solid(v, f) -> manifold3d.Manifold:
    return manifold3d.Manifold(manifold3d.Mesh64(np.asarray(v, np.float64), np.asarray(f, np.uint64)))


def _iou(a: manifold3d.Manifold, b: manifold3d.Manifold) -> float:
    return (a ^ b).volume() / (a + b).volume()


@pytest.fixture(scope="module")
def cylinder_insert():
    return procedural.builtin_case("sphere_cylinder_insert")


@pytest.fixture(scope="module")
def bump_delete():
    return procedural.builtin_case("bump_delete")


def _check_solid(x: Extraction) -> None:
    assert mesh_defects(x.vertices, x.faces, check_self_intersections=False) == []
    assert x.volume > 0


def test_insertion_matches_the_primitive(cylinder_insert):
    e = cylinder_insert
    reference_copy = e.reference[0].copy()
    x = extract_region(*e.reference, *e.original, "insert")
    assert np.array_equal(e.reference[0], reference_copy)
    _check_solid(x)
    mo, mr = _solid(*e.original), _solid(x.vertices, x.faces)
    assert _iou(mr - mo, _solid(*e.region) - mo) >= 0.9
    # M_r sinks into M_o, so the union has a proper intersection curve ...
    assert (mr ^ mo).volume() > 0.02 * mr.volume()
    merged = boolean_merge(e.original, (x.vertices, x.faces), "union")
    assert len(merged.seam_vertices) > 20
    # ... and M_o ∪ M_r reproduces the generated mesh.
    assert _iou(_solid(merged.vertices, merged.faces), _solid(*e.reference)) >= 0.98
    # Changed vertices: many, and all of them at the edit.
    changed = e.reference[0][x.changed_mask]
    assert x.changed_mask.shape == (len(e.reference[0]),) and len(changed) > 100
    assert np.linalg.norm(changed - e.seam_hint.point, axis=1).max() <= e.edit_radius
    assert "insert" in repr(x) and "pieces=1" in repr(x)


def test_deletion_matches_the_removed_volume(bump_delete):
    e = bump_delete
    x = extract_region(*e.reference, *e.original, "delete")
    _check_solid(x)
    mo, me, mr = _solid(*e.original), _solid(*e.reference), _solid(x.vertices, x.faces)
    near_edit = manifold3d.Manifold.sphere(e.edit_radius, 64).translate(tuple(e.seam_hint.point))
    removed = (mo - me) ^ near_edit
    assert _iou(mr, removed) >= 0.9
    # Slightly larger than the removed part: the difference leaves (almost) nothing of it.
    assert (removed - mr).volume() <= 0.03 * removed.volume()
    merged = boolean_merge(e.original, (x.vertices, x.faces), "difference", check_self_intersections=False)
    assert len(merged.seam_vertices) > 20
    assert _iou(_solid(merged.vertices, merged.faces), me) >= 0.99


def test_align_then_extract_on_spot(shared_meshes):
    mesh = trimesh.load(shared_meshes / "spot" / "spot_triangulated.obj", force="mesh")
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # weld the UV seams
    e = procedural.insertion(mesh.vertices, mesh.faces, "cylinder", direction=(0.2, 1.0, 0.3), size=0.12,
                             resolution=80)
    diag = procedural.bounding_diagonal(e.original[0])
    generated = procedural.apply_transform(e.reference[0], procedural.random_similarity(3, diagonal=diag))
    a = align_similarity(generated, e.reference[1], *e.original)
    x = extract_region(a.apply(generated), e.reference[1], *e.original, "insert")
    _check_solid(x)
    mo = _solid(*e.original)
    assert _iou(_solid(x.vertices, x.faces) - mo, _solid(*e.region) - mo) >= 0.9


@pytest.mark.parametrize("operation", ["insert", "delete"])
def test_no_change_raises(operation):
    ball = objects.sphere(subdivisions=3)
    finer = trimesh.remesh.subdivide(ball.vertices, ball.faces)  # same surface, new tessellation
    with pytest.raises(ExtractionError, match="matches the original: nothing to extract"):
        extract_region(*finer, ball.vertices, ball.faces, operation)


def test_bad_input_raises(cylinder_insert):
    (ev, ef), (ov, of) = cylinder_insert.reference, cylinder_insert.original
    with pytest.raises(ExtractionError, match="is not one of insert, delete"):
        extract_region(ev, ef, ov, of, "sideways")
    with pytest.raises(ExtractionError, match="is not one of insert, delete"):
        extract_region(ev, ef, ov, of, "replace")        # a replace extracts a delete, then an insert
    with pytest.raises(ExtractionError, match="watertight"):
        extract_region(ev, ef[1:], ov, of, "insert")
    bad = ov.copy()
    bad[0] = np.nan
    with pytest.raises(ExtractionError, match="NaN"):
        extract_region(ev, ef, bad, of, "insert")
    with pytest.raises(ExtractionError, match="empty"):
        extract_region(np.zeros((0, 3)), np.zeros((0, 3), int), ov, of, "insert")
    with pytest.raises(ExtractionError, match="tau"):
        extract_region(ev, ef, ov, of, "insert", tau=-1.0)


def _sheets_over(surface, merged, tau: float, near: np.ndarray, radius: float) -> np.ndarray:
    """How many times the merged surface is crossed along each of ``surface``'s vertex normals,
    from tau / 2 under the surface to 3 tau above it, at vertices within ``radius`` of ``near``."""
    from cm_mitsuba.mesh.core import vertex_normals
    from cm_mitsuba.render.passes import ray_cast

    v, f = surface
    at = np.linalg.norm(v - near, axis=1) < radius
    n = vertex_normals(v, f)[at]
    origin, left = v[at] - 0.5 * tau * n, np.full(int(at.sum()), 3.5 * tau)
    count = np.zeros(len(origin), int)
    for _ in range(8):
        hits, hit = ray_cast(*merged, origin, n)
        t = np.einsum("ij,ij->i", hits - origin, n)
        hit &= t < left
        if not hit.any():
            break
        count += hit
        step = np.where(hit, t + 1e-4 * tau, left)
        origin, left = origin + step[:, None] * n, left - step
    return count


@pytest.mark.parametrize("name", ["sphere_cylinder_insert", "sphere_cone_insert", "box_sphere_insert"])
def test_insertion_leaves_no_flap_over_the_original(name):
    """The fillet's thin outer edge is cut off, not kept as a flap hovering over M_o.

    M_e's smooth-union fillet meets M_o tangentially, so its outer edge lies between tau and
    2 tau above M_o over a wide ring. Kept in M_r, it became a sheet hovering over M_o with a
    slot under it (three surfaces along M_o's normal where M_e has one), which the geometry
    blend cannot lay onto M_e and folds; the fidelity suite's spot-5 had such a flap over 35%
    of M_o's surface around the seam.
    """
    e = procedural.builtin_case(name)
    x = extract_region(*e.reference, *e.original, "insert")
    merged = boolean_merge(e.original, (x.vertices, x.faces), "union")
    sheets = _sheets_over(e.original, (merged.vertices, merged.faces), x.tau, e.seam_hint.point, e.edit_radius)
    assert len(sheets) > 50
    assert (sheets >= 3).mean() <= 0.01, np.bincount(sheets)
    # ... while M_o ∪ M_r still reproduces the generated mesh
    assert _iou(_solid(merged.vertices, merged.faces), _solid(*e.reference)) >= 0.98


def test_cavities_that_the_union_would_close_are_filled():
    """Where M_r closes over a thin part of M_o and leaves the shell carved around it empty,
    M_o ∪ M_r would hold a sealed cavity; M_r takes it in. M_o's own cavities stay."""
    from cm_mitsuba.edit.extract import _new_voids

    cube = manifold3d.Manifold.cube((1.0, 1.0, 1.0), True)
    hood = manifold3d.Manifold.cube((0.6, 0.6, 0.6), True).translate((0.5, 0.5, 0.5))
    hood = hood - manifold3d.Manifold.cube((0.4, 0.4, 0.4), True).translate((0.5, 0.5, 0.5))   # hollow
    assert [s.volume() < 0 for s in (cube + hood).decompose()].count(True) == 1
    filled = (cube + hood) + _new_voids(cube, hood, 0.02)
    assert all(s.volume() > 0 for s in filled.decompose())
    assert len(filled.decompose()) == 1
    # what was empty is now solid, and nothing else grew beyond half a node
    assert filled.volume() == pytest.approx((cube + hood).volume() + 0.4 ** 3 - 0.2 ** 3, rel=0.01)
    hollow = cube - manifold3d.Manifold.cube((0.3, 0.3, 0.3), True)
    assert _new_voids(hollow, hood, 0.02).volume() > 0           # the hood's cavity is new ...
    kept = (hollow + hood) + _new_voids(hollow, hood, 0.02)
    assert [s.volume() < 0 for s in kept.decompose()].count(True) == 1   # ... the cube's own one stays


def test_a_thin_part_swallowed_by_the_edit_leaves_no_tunnel():
    """A ball swallowing the middle of a thin fin. M_r is M_e minus a coarse offset of M_o, which
    round the fin is wider than the plug's lift; testing the lifted points against the piece left
    that carved shell open where the fin leaves the ball, and M_o ∪ M_r had two handles M_e has
    not (fish-1's and penguin-5's breaks in the fidelity suite). Against M_e it is refilled."""
    body = manifold3d.Manifold.sphere(1.0, 96)
    fin = manifold3d.Manifold.cube((0.01, 0.8, 0.5), True).translate((0, 0, 1.05))
    mo, me = body + fin, body + fin + manifold3d.Manifold.sphere(0.25, 64).translate((0, 0, 1.2))
    x = extract_region(*_arrays(me), *_arrays(mo), "insert")
    edited = mo + _solid(x.vertices, x.faces)
    assert me.genus() == 0 and edited.genus() == 0 and x.extra_genus == 0 and "extra_genus" not in repr(x)
    assert _iou(edited, me) >= 0.99


def test_extra_genus_counts_handles_the_reference_lacks():
    """The count compares with M_e, not with zero: a handle M_e has is not counted (the handle
    insert), one that M_o ∪ M_r has and M_e not is (here M_o's own ring, which the generated mesh
    dropped)."""
    handle = procedural.builtin_case("sphere_handle_insert")
    y = extract_region(*handle.reference, *handle.original, "insert")
    assert _solid(*handle.reference).genus() == 1 and y.extra_genus == 0
    body = manifold3d.Manifold.sphere(1.0, 96)
    ring = (manifold3d.Manifold.cylinder(0.2, 0.5, 0.5, 64) - manifold3d.Manifold.cylinder(0.2, 0.3, 0.3, 64)
            ).translate((0, 0, -0.1)).rotate((90, 0, 0)).translate((1.3, 0, 0))
    mo = body + ring
    me = body + manifold3d.Manifold.cylinder(0.6, 0.2, 0.2, 48).translate((0, 0, 0.8))
    x = extract_region(*_arrays(me), *_arrays(mo), "insert")
    assert mo.genus() == 1 and me.genus() == 0 and x.extra_genus == 1 and "extra_genus=1" in repr(x)

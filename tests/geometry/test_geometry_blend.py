"""Poisson geometry blending on the built-in cases: a seamless seam, and nothing else moves."""
from __future__ import annotations

import numpy as np
import pytest

from cm_mitsuba.geometry import blend as geometry_blend
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.geometry.boolean import BooleanMergeError
from cm_mitsuba.mesh.checks import MeshDefectError
from cm_mitsuba.config import GeometryConfig
from cm_mitsuba.geometry.blend import fuse_geometry
from cm_mitsuba.geometry.outputs import geometry_report, save_geometry_outputs
from cm_mitsuba.geometry.metrics import identical_vertex_mask

# The acceptance runs use the default settings but fewer iterations than the benchmark's 1000,
# to keep the suite within its time budget; the criteria hold from ~300 iterations on.
ITERATIONS = 400


def _run(case: str, iterations: int = ITERATIONS):
    edit = procedural.builtin_case(case)
    boolean, blend = fuse_geometry(edit.original, edit.region, edit.reference, edit.operation,
                                   GeometryConfig(iterations=iterations, progress=False))
    return edit, boolean, blend, geometry_report(boolean, blend, edit.reference, edit.original)


@pytest.fixture(scope="module")
def insertion():
    return _run("sphere_cylinder_insert")


@pytest.fixture(scope="module")
def deletion():
    return _run("bump_delete")


@pytest.fixture(scope="module")
def mismatched():
    return _run("mismatched_insert")


def _frozen_checks(edit, boolean, blend):
    fused = blend.vertices
    outside = ~blend.band_mask
    # every vertex outside M_t^opt is a Boolean vertex, bit for bit
    assert identical_vertex_mask(fused[outside], boolean.vertices).all()
    # every vertex of M_o farther than eps0 from V_in is still there, bit for bit (but for those a
    # deletion removes: they lie inside the cut)
    from cm_mitsuba.geometry.region import distance_to_seam
    far = distance_to_seam(edit.original[0], boolean.seam_points) >= blend.regions.eps0
    if edit.operation == "delete":
        from cm_mitsuba.edit.shapes import mesh_signed_distance
        far &= mesh_signed_distance(*edit.region, edit.original[0]) > 0
    assert far.sum() > 0.5 * len(far)
    assert identical_vertex_mask(edit.original[0][far], fused).all()


@pytest.mark.parametrize("name", ["insertion", "deletion", "mismatched"])
def test_outside_the_band_is_bit_identical_and_output_valid(name, request):
    edit, boolean, blend, report = request.getfixturevalue(name)
    _frozen_checks(edit, boolean, blend)
    fused = report["fused"]
    assert fused["watertight"] and fused["edge_manifold"] and fused["vertex_manifold"]
    assert fused["consistently_oriented"] and fused["positive_volume"]
    assert fused["self_intersecting_pairs"] == 0 and fused["degenerate_faces"] == 0


@pytest.mark.parametrize("name", ["insertion", "deletion"])
def test_seam_becomes_smooth_and_follows_the_reference(name, request):
    _, _, _, report = request.getfixturevalue(name)
    fused, plain = report["fused"], report["boolean"]
    assert fused["dihedral_band_p95"] <= 15.0
    # 0.6x, not 0.5x: on the deletion the warm start is kept (band Chamfer 0.03x the Boolean's,
    # seam max 15.1 deg of 29.1) over the optimised band (0.17x, 13.3 deg): seam_score weighs both
    assert fused["dihedral_seam_max"] < 0.6 * plain["dihedral_seam_max"]
    assert fused["chamfer_band_to_reference"] <= 0.3 * plain["chamfer_band_to_reference"]


def test_insertion_removes_the_boolean_crease(insertion):
    _, _, _, report = insertion
    assert report["boolean"]["dihedral_seam_p95"] > 60  # the plain union's crease
    assert report["fused"]["dihedral_seam_p95"] < 25


def test_mismatched_reference_leaves_no_step(mismatched):
    edit, boolean, blend, report = mismatched
    assert report["fused"]["step_max_rel"] <= 0.002
    # copying M_e^in verbatim instead (free vertices snapped onto M_e) leaves the ~1% step
    import igl
    from cm_mitsuba.geometry.metrics import boundary_step
    naive = boolean.vertices.copy()
    free = blend.boolean_free
    _, _, closest = igl.point_mesh_squared_distance(naive[free], *edit.reference)
    naive[free] = closest
    step = boundary_step(naive, boolean.faces, free).max() / report["fused"]["diagonal"]
    assert step > 0.005 and step > 4 * report["fused"]["step_max_rel"]


def test_outputs_are_written(insertion, tmp_path):
    edit, boolean, blend, _ = insertion
    report = save_geometry_outputs(tmp_path, boolean, blend, edit.reference, edit.original, views=2)
    for name in ("fused.ply", "fused.obj", "fused.glb", "boolean.ply", "loss_curve.png", "geometry.json",
                 "views/view0_n_p.png", "views/view1_n_hat.png", "views/view0_mask.png"):
        assert (tmp_path / name).is_file(), name
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()]  # no temporary files left
    import trimesh
    back = trimesh.load(tmp_path / "fused.ply", process=False)
    assert np.array_equal(np.asarray(back.faces), blend.faces)
    assert report["fused"]["band_vertices"] == int(blend.band_mask.sum())


def test_interrupt_keeps_the_best_mesh(monkeypatch):
    edit = procedural.builtin_case("sphere_cylinder_insert")

    class Bar:
        calls = 0

        def update(self, n):
            Bar.calls += 1
            if Bar.calls == 25:
                raise KeyboardInterrupt

        def set_postfix(self, **kw):
            pass

        def close(self):
            pass

    monkeypatch.setattr(geometry_blend, "_progress", lambda cfg: Bar())
    boolean, blend = fuse_geometry(edit.original, edit.region, edit.reference, "union",
                                   GeometryConfig(iterations=200, bind_every=10, image_size=48, grid_resolution=40))
    # the 25th iteration finished, then Ctrl-C: no further tries; the best band so far is kept
    assert blend.interrupted and blend.attempts[-1]["iterations"] == 25
    assert sum(a["kept"] for a in blend.attempts) == 1
    report = geometry_report(boolean, blend, edit.reference)
    assert report["fused"]["watertight"]


def test_bad_input_gets_one_clear_error():
    edit = procedural.builtin_case("sphere_cylinder_insert")
    v, f = edit.original
    far = (edit.region[0] + 10.0, edit.region[1])
    with pytest.raises(BooleanMergeError, match="(?i)intersect|touch"):
        fuse_geometry(edit.original, far, edit.reference, "union", GeometryConfig(iterations=0))
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(MeshDefectError, match="(?i)nan"):
        fuse_geometry((bad, f), edit.region, edit.reference, "union", GeometryConfig(iterations=0))
    with pytest.raises(MeshDefectError, match="(?i)empty"):
        fuse_geometry((np.zeros((0, 3)), np.zeros((0, 3), int)), edit.region, edit.reference, "union",
                      GeometryConfig(iterations=0))
    with pytest.raises(BooleanMergeError, match="(?i)operation"):
        fuse_geometry(edit.original, edit.region, edit.reference, "subtract", GeometryConfig(iterations=0))
    # a region that crosses itself is refused by name, before it is refined (refinement keeps the
    # shape, so the small unrefined mesh is what gets the self-intersection test)
    rv, rf = edit.region
    twice = (np.vstack([rv, rv + 0.3 * (rv.max(0) - rv.min(0))]), np.vstack([rf, rf + len(rv)]))
    with pytest.raises(MeshDefectError, match=r"region cannot enter a Boolean: self-intersection: \d+ pairs"):
        fuse_geometry(edit.original, twice, edit.reference, "union", GeometryConfig(iterations=0))


def test_inputs_are_not_modified():
    edit = procedural.builtin_case("sphere_cylinder_insert")
    copies = [a.copy() for a in (*edit.original, *edit.region, *edit.reference)]
    fuse_geometry(edit.original, edit.region, edit.reference, "union",
                  GeometryConfig(iterations=5, image_size=32, grid_resolution=32, progress=False))
    for a, b in zip((*edit.original, *edit.region, *edit.reference), copies):
        assert np.array_equal(a, b)


# The fish gets its part on the flank: near its thin fins the 64³ band grid cannot separate the two
# sheets and the bound band can cross the other one (a known limit, see the README).
@pytest.mark.parametrize("folder, name, direction", [("spot", "spot_triangulated.obj", None),
                                                     ("bob", "bob_tri.obj", None),
                                                     ("od_fish", "fish.obj", (1.0, 0.0, 0.0)),
                                                     ("od_penguin", "penguin.obj", None)])
def test_real_meshes(shared_meshes, folder, name, direction):
    from cm_mitsuba.mesh.checks import clean_mesh
    from cm_mitsuba.io.files import load_mesh

    mesh = load_mesh(shared_meshes / folder / name)
    v, f = clean_mesh(mesh.vertices, mesh.faces)
    edit = procedural.insertion(v, f, "cylinder", size=0.12, seed=1, direction=direction)
    boolean, blend = fuse_geometry(edit.original, edit.region, edit.reference, "union",
                                   GeometryConfig(iterations=120, image_size=64, progress=False))
    _frozen_checks(edit, boolean, blend)
    report = geometry_report(boolean, blend, edit.reference, edit.original)["fused"]
    assert report["watertight"] and report["edge_manifold"] and report["self_intersecting_pairs"] == 0
    assert report["dihedral_seam_max"] < geometry_report(boolean, blend, edit.reference)["boolean"]["dihedral_seam_max"]


def test_open_photoscan_is_refused_clearly(shared_meshes):
    from cm_mitsuba.io.files import load_mesh

    mesh = load_mesh(shared_meshes / "od_demosthenes" / "demosthenes-low-res.obj")
    ball = procedural.objects.sphere(2, radius=0.05, center=mesh.vertices[0])
    with pytest.raises(MeshDefectError, match="open boundary"):
        fuse_geometry((mesh.vertices, mesh.faces), (ball.vertices, ball.faces), (ball.vertices, ball.faces), "union")


def _slab(thickness: float, z: float = 0.0, subdivisions: int = 3):
    import trimesh

    mesh = trimesh.creation.box(extents=(0.6, 0.6, thickness))
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    return mesh.vertices + [0.0, 0.0, z], np.asarray(mesh.faces, np.int64)


def test_mesh_blend_field_keeps_parts_a_grid_rounds_off():
    """The warm start's field evaluated from the meshes is exact where a grid is not: a slab a
    voxel of a 64^3 grid holds two and a half of, its distance, gradient and projection to 1e-9."""
    from cm_mitsuba.mesh.remesh import project_to_sdf
    from cm_mitsuba.fields.sdfgrid import SDFGrid

    half = 0.0025
    v, f = _slab(2 * half)
    lo, hi = np.full(3, -0.4), np.full(3, 0.4)
    field = geometry_blend.MeshBlendField((v, f), (v, f), np.ones(len(v), bool), 0.1, (lo, hi))
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-0.2, 0.2, (400, 2)), rng.uniform(-0.03, 0.03, 400)]
    exact = np.abs(p[:, 2]) - half
    assert np.abs(field.sdf(p) - exact).max() < 1e-9
    assert np.allclose(field.grad(p), np.c_[np.zeros((400, 2)), np.sign(p[:, 2])], atol=1e-9)
    on = project_to_sdf(p, field.sdf, field.grad, steps=2)
    assert np.abs(np.abs(on[:, 2]) - half).max() < 1e-9
    grid = SDFGrid.from_mesh(v, f, 64, bbox=(lo, hi))
    assert float(grid.voxel_size.min()) > 2 * (2 * half)
    grid_sdf, _ = geometry_blend.numpy_field(grid)
    assert np.abs(grid_sdf(p) - exact).max() > 1e-3


def test_mesh_blend_field_fades_from_the_boolean_to_the_reference():
    """Near frozen vertices the field is the Boolean's distance, deep in the band the reference's,
    in between their blend; projection along its gradient (the blend of the two normals) reaches
    the zero set there too."""
    from cm_mitsuba.mesh.remesh import project_to_sdf

    v_t, f_t = _slab(0.05)
    v_e, f_e = _slab(0.05, z=0.01)
    free = v_t[:, 0] > 0.0
    lo, hi = v_t.min(0) - 0.1, v_t.max(0) + 0.1
    field = geometry_blend.MeshBlendField((v_t, f_t), (v_e, f_e), free, 0.1, (lo, hi))
    frozen_side = np.array([[-0.2, 0.0, 0.03], [-0.25, 0.1, -0.04]])
    free_side = np.array([[0.2, 0.0, 0.04], [0.25, -0.1, -0.02]])
    assert np.allclose(field.sdf(frozen_side), np.abs(frozen_side[:, 2]) - 0.025, atol=1e-9)
    assert np.allclose(field.sdf(free_side), np.abs(free_side[:, 2] - 0.01) - 0.025, atol=1e-9)
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0.02, 0.12, 300), rng.uniform(-0.2, 0.2, 300), rng.uniform(0.03, 0.06, 300)]
    w = geometry_blend.freedom(*(tree.query(p)[0] for tree in field._trees), field.ramp)
    assert ((w > 0) & (w < 1)).mean() > 0.5              # the fade is where these points are
    assert np.allclose(field.sdf(p), (1 - w) * (p[:, 2] - 0.025) + w * (p[:, 2] - 0.035), atol=1e-9)
    assert np.allclose(field.grad(p), [0.0, 0.0, 1.0], atol=1e-9)
    on = project_to_sdf(p, field.sdf, field.grad, steps=6)
    assert np.abs(field.sdf(on)).max() < 1e-6
    assert np.all((on[:, 2] > 0.025 - 1e-9) & (on[:, 2] < 0.035 + 1e-9))   # between the two surfaces


def test_a_warm_start_whose_band_broke_is_bound_to_the_exact_field(monkeypatch):
    """Where the grid's band had to be given back to the Boolean, the warm start is bound to the
    meshes' exact distances too, once and as it is: a clean band from it is the candidate, a
    broken one is not (the grid's band stays), and the later settings do not try it again."""
    honest = geometry_blend.bind_valid_band
    calls = []
    breaks = {"SDFGrid": 50, "MeshBlendField": 0}

    def breaking(vertices, faces, free, field, target_edge, iterations, rounds=4, **shared):
        calls.append((type(field).__name__, rounds))
        v, f, band, frozen = honest(vertices, faces, free, field, target_edge, iterations, rounds, **shared)
        return v, f, band, frozen + breaks[type(field).__name__]

    monkeypatch.setattr(geometry_blend, "bind_valid_band", breaking)
    edit = procedural.builtin_case("sphere_cylinder_insert")

    def fuse(**settings):
        calls.clear()
        return fuse_geometry(edit.original, edit.region, edit.reference, edit.operation,
                             GeometryConfig(iterations=0, progress=False, **settings))

    boolean, blend = fuse()
    assert calls == [("SDFGrid", 4), ("MeshBlendField", 0)]
    kept = [a for a in blend.attempts if a["kept"]]
    assert kept[0]["field"] == "mesh" and kept[0]["refrozen"] == 0 and not blend.rejected
    assert len(blend.attempts) == 1                       # clean: no safer settings needed
    notes = geometry_report(boolean, blend, edit.reference, edit.original)["notes"]
    assert any("exact distances" in note for note in notes)

    breaks["MeshBlendField"] = 50                         # the exact field's band breaks too
    blend = fuse()[1]
    assert calls.count(("MeshBlendField", 0)) == 1 and len(calls) == 4      # three settings, one exact try
    assert [a["field"] for a in blend.attempts] == ["grid"] * 3
    assert {a["refrozen"] for a in blend.attempts} == {50}

    fuse(exact_rebind=False)
    assert all(name == "SDFGrid" for name, _ in calls)



def test_poisson_targets_take_the_reference_shape_inside_the_mask():
    """Γ's boundary is M_t^opt's edge, where M_e has rejoined M_o: inside mask^opt the target n_p
    is M_e's normal map, not pulled back toward the Boolean's. (With the mask cut at the faces
    frozen where M_e lies on M_o, it sat on the fillet's foot: 0.12 of the Boolean's deviation
    here, and on real meshes the optimisation moved away from M_e, finding 27.)"""
    edit = procedural.builtin_case("sphere_cylinder_insert")
    _, blend = fuse_geometry(edit.original, edit.region, edit.reference, edit.operation,
                             GeometryConfig(iterations=0, image_size=64, progress=False))
    to_target = to_boolean = 0.0
    for t in blend.targets:
        inside = t.mask_opt & t.weight
        to_target += float(np.square(t.n_e - t.n_p).sum(-1)[inside].mean())
        to_boolean += float(np.square(t.n_e - t.n_t).sum(-1)[inside].mean())
    assert to_boolean > 0.1                          # M_e and the Boolean do differ in the mask
    assert to_target < 0.06 * to_boolean             # measured 0.029


def _sphere(subdivisions: int):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)


@pytest.mark.parametrize("reference_subdivisions, offset, weight, moved", [
    (5, 0.001, 1.0, 1.0), (5, 0.001, 0.5, 0.5), (5, 0.001, 0.0, 0.0), (5, 0.01, 1.0, 0.0), (1, 0.001, 1.0, 0.0)])
def test_following_takes_the_reference_where_it_is_fine_and_near(reference_subdivisions, offset, weight, moved):
    """A band on a level set 0.1% of the diagonal off a fine reference (normals turning ~1 deg
    over a face) goes onto it, by its freedom; 1% off (beyond FOLLOW_GAP) it stays, and on a
    coarse reference (normals turning ~30 deg over a face: its facets are farther from its own
    smooth shape than the grid's rounding) it stays too."""
    from cm_mitsuba.mesh.core import Surface, vertex_normals

    v_e, f_e = _sphere(reference_subdivisions)
    v, f = _sphere(3)
    diag = float(np.linalg.norm(v_e.max(0) - v_e.min(0)))
    lifted = v * (1 + offset * diag)
    reference = Surface(v_e, f_e)
    out = geometry_blend.follow(lifted, np.ones(len(v), bool), reference, vertex_normals(v_e, f_e),
                                np.full(len(v), weight))
    before, after = reference.distance(lifted), reference.distance(out)
    assert np.median(1 - after / before) == pytest.approx(moved, abs=0.01)


def test_normal_deviation_reads_the_reference_normals_not_its_facets():
    """A band on the smooth sphere is closer to a fine icosphere's interpolated normals than the
    coarse band's own faceting: the figure the binding compares its two candidates by."""
    from cm_mitsuba.mesh.core import Surface, vertex_normals

    v_e, f_e = _sphere(4)
    reference = Surface(v_e, f_e)
    normals = vertex_normals(v_e, f_e)
    fine, coarse = _sphere(5), _sphere(2)
    figures = [geometry_blend.normal_deviation(v, f, np.ones(len(v), bool), reference, normals) for v, f in (fine, coarse)]
    assert figures[0][0] < 0.5 * figures[1][0] and figures[0][1] < 0.5 * figures[1][1]
    assert np.all(geometry_blend.normal_deviation(*fine, np.zeros(len(fine[0]), bool), reference, normals) == 0)


def test_a_band_bound_beside_a_fine_reference_follows_it_closer():
    """M_e at 160 marching-cubes cells is finer than the band's grid: bound to the warm start's
    level set, the band is rounded off it; following M_e where that brings the band closer to its
    normals (GeometryConfig.follow) lowers both band figures (measured 7.42 / 2.60 deg without,
    7.25 / 2.50 with), and the result is a valid blend either way."""
    from cm_mitsuba.geometry.metrics import band_faces, band_figures
    from cm_mitsuba.mesh import objects
    from cm_mitsuba.mesh.core import vertex_normals

    ball = objects.sphere(subdivisions=5)
    edit = procedural.insertion(ball.vertices, ball.faces, "sphere", direction=(0.25, 0.35, 1.0), size=0.15,
                                resolution=160)
    v_e, f_e = edit.reference
    figures = []
    for follow in (False, True):
        boolean, blend = fuse_geometry(edit.original, edit.region, edit.reference, edit.operation,
                                       GeometryConfig(iterations=0, image_size=48, progress=False, follow=follow))
        assert not blend.rejected
        band = band_faces(blend.vertices, blend.faces, boolean.seam_points, blend.regions.eps1)
        figures.append(band_figures(blend.vertices, blend.faces, band, (v_e, f_e, vertex_normals(v_e, f_e)),
                                    edit.original))
    off, on = figures
    assert on["normal_p95"] < off["normal_p95"] and on["normal_mean"] < off["normal_mean"]


@pytest.mark.parametrize("offset, kept", [(0.0003, 0.0), (0.0015, 0.6), (0.003, 1.0)])
def test_settling_hands_to_the_boolean_only_what_lies_on_it(offset, kept):
    """Band vertices on a reference 0.03% of the diagonal off M_t go onto M_t (the grid only
    approximates M_o); on one 0.3% off they stay. 0.15% off, a smooth union's tail, they keep
    more than half of the offset: settled from 0.2% on, the band went only part of the way to
    M_e there (finding 39)."""
    import trimesh
    from cm_mitsuba.mesh.core import Surface

    sphere = trimesh.creation.icosphere(subdivisions=4)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    lifted = v * (1 + offset * diag)                       # the free vertices, on M_e's level set
    free = np.ones(len(v), bool)
    far_seam = (np.array([[0.0, 0.0, -10.0]]), 0.01, 0.02)
    out = geometry_blend.settle(lifted, f, free, Surface(v, f), Surface(lifted, f), far_seam)
    share = (np.linalg.norm(out, axis=1) - 1) / (offset * diag)   # 0: on M_t, 1: on M_e
    if kept in (0.0, 1.0):
        assert np.median(share) == pytest.approx(kept, abs=0.02)
    else:
        assert np.median(share) > kept


@pytest.mark.parametrize("subdivisions, offset, tolerance, frozen", [
    (3, 0.0004, None, True), (6, 0.0004, None, True), (3, 0.001, None, False),
    (3, 0.0015, 0.002, True), (6, 0.0015, 0.002, False)])
def test_coincident_faces_stay_frozen_only_within_a_share_of_their_edge(subdivisions, offset, tolerance, frozen):
    """M_o's faces are left as they are where M_e lies on them: within FREEZE_GAP (0.05%) of the
    diagonal and a fifth of the local edge. A reference 0.04% off keeps them on a coarse sphere
    (edges 4% of the diagonal) and a fine one (0.5%); 0.1% off (a smooth union's tail) re-makes
    them (finding 39). With the bound at 0.2%, a reference 0.15% off is within it, so on the
    coarse sphere its faces stay; on the fine one freezing them would leave a step of 0.15% over
    one edge beside the re-made band, a 15 deg crease (finding 32), so they are re-made. An exact
    copy keeps them on both."""
    import trimesh
    from cm_mitsuba.geometry.boolean import BooleanResult, ORIGINAL
    from cm_mitsuba.spec import Operation

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    boolean = BooleanResult(v, f, np.full(len(f), ORIGINAL, np.int8), np.full(len(v), ORIGINAL, np.int8),
                            np.arange(len(v)), np.flatnonzero(v[:, 2] > 0.99), Operation.INSERT)
    among = v[:, 2] > 0.5
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    bound = {} if tolerance is None else {"tolerance": tolerance}
    kept = geometry_blend.coincident_original(boolean, (v * (1 + offset * diag), f), among, near_seam=0.05, **bound)
    same = geometry_blend.coincident_original(boolean, (v, f), among, near_seam=0.05, **bound)
    beyond = among & (v[:, 2] < 0.9)
    assert same[beyond].all() and not same[~among].any()
    assert kept[beyond].all() == frozen and kept[beyond].any() == frozen

"""Preservation measured against M_o itself: faces away from the edit come out verbatim, whatever
the Boolean library does, and defects of the inputs are handled where they are.

Every check compares the result with the *original* mesh (bit-exact positions, connectivity
and, in the GLB, UVs), never with the Boolean's own output.
"""
from __future__ import annotations

import json
import os
from dataclasses import replace
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import cm_mitsuba.geometry.boolean as boolean_module
from cm_mitsuba.config import GeometryConfig
from cm_mitsuba.geometry.boolean import BooleanMergeError, boolean_merge, new_defects, orient_outward
from cm_mitsuba.mesh.checks import MeshDefectError, clean_mesh, mesh_defects
from cm_mitsuba.mesh.core import signed_volume
from cm_mitsuba.io.files import load_object
from cm_mitsuba.mesh.core import verbatim_faces
from meshes import ball, cylinder

ROOT = Path(__file__).resolve().parents[2]






def _far_from(v, f, surface, rings=1.0):
    """(F,) faces whose every vertex lies outside the closed ``surface``, farther from it than
    ``rings`` of M_o's longest edges: faces a Boolean with that surface neither cuts nor removes.
    (The Boolean may re-make uncut faces next to the cut, where its region touches itself.)"""
    import igl

    margin = rings * float(np.linalg.norm(v[f] - np.roll(v[f], 1, axis=1), axis=2).max())
    d = np.sqrt(igl.point_mesh_squared_distance(v, *surface)[0])
    outside = igl.winding_number(*surface, v) < 0.5
    return ((d > margin) & outside)[f].all(axis=1)


def _retessellating(monkeypatch):
    """Make the Boolean behave like a library that re-tessellates every flat area (manifold3d 4.0
    without face IDs, and worse): reset provenance of faces, then simplify within tolerance."""
    plain = boolean_module._boolean

    def boolean(a, b, operation):
        result = plain(a, b, operation)
        box = np.array(result.bounding_box())
        diag = float(np.linalg.norm(box[3:] - box[:3]))
        return result.as_original().simplify(1e-7 * diag)

    monkeypatch.setattr(boolean_module, "_boolean", boolean)


@pytest.fixture
def cube():
    mesh = load_object("builtin:cube")
    return clean_mesh(mesh.vertices, mesh.faces)


@pytest.mark.parametrize("library", ["as installed", "re-tessellating"])
def test_flat_cube_keeps_every_untouched_face(cube, library, monkeypatch):
    """The case manifold3d 4 simplifies: large flat, regularly tessellated faces."""
    if library == "re-tessellating":
        _retessellating(monkeypatch)
    v, f = cube
    region = cylinder(0.2, 1.0, [0.1, 1.0, 0.05])
    r = boolean_merge((v, f), region, "union")
    assert mesh_defects(r.vertices, r.faces) == []
    match = verbatim_faces(r.vertices, r.faces, v, f)[0]
    far = _far_from(v, f, region)
    assert far.sum() > 0.95 * len(f)
    assert np.isin(np.flatnonzero(far), match).all()          # 100% of them, bit for bit
    assert np.unique(match[match >= 0]).size == (match >= 0).sum()


def test_difference_and_replace_keep_untouched_faces(cube, monkeypatch):
    _retessellating(monkeypatch)
    v, f = cube
    cut = ball(0.3, [1.0, 1.0, 1.0])
    for region, operation, surfaces in ((cut, "difference", [cut]),
                                        ((cut, ball(0.25, [0.9, 0.9, 0.9])), "replace",
                                         [cut, ball(0.25, [0.9, 0.9, 0.9])])):
        r = boolean_merge((v, f), region, operation)
        assert mesh_defects(r.vertices, r.faces) == []
        match = verbatim_faces(r.vertices, r.faces, v, f)[0]
        far = np.ones(len(f), bool)
        for s in surfaces:
            far &= _far_from(v, f, s)
        assert np.isin(np.flatnonzero(far), match).all()


def test_shared_mesh_keeps_untouched_faces(shared_meshes, monkeypatch):
    _retessellating(monkeypatch)
    bob = trimesh.load(shared_meshes / "bob" / "bob_tri.obj", process=False, force="mesh")
    v, f = clean_mesh(np.array(bob.vertices), np.array(bob.faces))
    top = v[np.argmax(v[:, 1])]
    region = ball(0.08, top)
    r = boolean_merge((v, f), region, "union")
    assert mesh_defects(r.vertices, r.faces) == []
    match = verbatim_faces(r.vertices, r.faces, v, f)[0]
    far = _far_from(v, f, region)
    assert np.isin(np.flatnonzero(far), match).all()


# ----------------------------------------------------------------------------
#  Inputs as generators and scanners produce them
# ----------------------------------------------------------------------------

def test_inverted_and_inconsistent_region_is_reoriented(cube):
    v, f = cube
    rv, rf = cylinder(0.2, 1.0, [0.1, 1.0, 0.05])
    expected = boolean_merge((v, f), (rv, rf), "union")
    inverted = boolean_merge((v, f), (rv, rf[:, ::-1]), "union")
    mixed_f = rf.copy()
    mixed_f[::3] = mixed_f[::3, ::-1]
    mixed = boolean_merge((v, f), (rv, mixed_f), "union")
    for r in (inverted, mixed):
        assert any("re-oriented" in note for note in r.notes)
        assert mesh_defects(r.vertices, r.faces) == []
        assert abs(signed_volume(r.vertices, r.faces) - signed_volume(expected.vertices, expected.faces)) < 1e-9
    assert expected.notes == ()
    oriented, flipped = orient_outward(rv, mixed_f)
    assert flipped == len(mixed_f[::3]) and signed_volume(rv, oriented) > 0


def _with_far_defect(v, f, kind):
    """The cube with a small defect on the side away from +y (where the edits go)."""
    if kind == "self-intersection":
        bv, bf = trimesh.creation.box(extents=[0.2, 0.2, 0.2]).vertices, trimesh.creation.box().faces
        bv = np.array(bv) + [0.0, -1.0, 0.0]        # a small box poking through the bottom face
        return np.vstack([v, bv]), np.vstack([f, np.array(bf) + len(v)])
    bottom = np.flatnonzero(v[f].mean(axis=1)[:, 1] < -0.999)
    return v, np.delete(f, bottom[len(bottom) // 2], axis=0)   # a one-face hole in the bottom


@pytest.mark.parametrize("kind", ["self-intersection", "hole"])
def test_defects_far_from_the_edit_are_kept_and_reported(cube, kind):
    v, f = _with_far_defect(*cube, kind)
    region = cylinder(0.2, 1.0, [0.1, 1.0, 0.05])
    r = boolean_merge((v, f), region, "union")
    assert any("far from the edit" in note for note in r.notes)
    assert new_defects(r.vertices, r.faces, v, f) == []        # nothing new is broken
    match = verbatim_faces(r.vertices, r.faces, v, f)[0]
    far = _far_from(v, f, region)
    assert np.isin(np.flatnonzero(far), match).all()            # the defect itself stays as it was
    if kind == "hole":
        assert "not watertight" in new_defects(r.vertices, r.faces, *cube)[0]


@pytest.mark.parametrize("kind, message", [
    ("self-intersection", r"self-intersection: \d+ pairs .* within .* of the edit \(e\.g\. faces \d+ and \d+ at \("),
    ("hole", r"open boundary: a hole of 3 boundary edges at \(.*from the edit"),
])
def test_defects_inside_the_edit_region_are_refused_with_where(cube, kind, message):
    v, f = _with_far_defect(*cube, kind)
    # the same defect, now under the edit
    region = cylinder(0.2, 1.0, [0.0, -1.0, 0.0]) if kind == "hole" else cylinder(0.3, 1.0, [0.3, -1.0, 0.0])
    with pytest.raises(MeshDefectError, match="original cannot enter a Boolean: " + message):
        boolean_merge((v, f), region, "union")


@pytest.mark.parametrize("defect", [True, False])
def test_a_boolean_that_failed_on_a_self_intersecting_original_names_the_self_intersection(cube, defect,
                                                                                           monkeypatch):
    """M_o's self-intersections are looked for beside the Boolean: when the Boolean fails and M_o
    crosses itself under the edit, that is the error named (it is the cause to fix); on a clean M_o
    the Boolean's own error comes through."""
    v, f = _with_far_defect(*cube, "self-intersection") if defect else cube

    def failing(*args, **kwargs):
        raise BooleanMergeError("the Boolean failed")

    monkeypatch.setattr(boolean_module, "_merged", failing)
    expected = (MeshDefectError, "self-intersection: .* within") if defect else (BooleanMergeError, "the Boolean failed")
    with pytest.raises(expected[0], match=expected[1]):
        boolean_merge((v, f), cylinder(0.3, 1.0, [0.3, -1.0, 0.0]), "union")


def test_a_fuse_refused_before_its_boolean_leaves_no_search_running(cube, monkeypatch):
    """M_o's self-intersection search starts before the region is checked: when the region is
    refused, the search has ended by the time the error reaches the caller."""
    import time

    from cm_mitsuba.geometry.blend import fuse_geometry

    ended = []

    def slow_search(vertices, faces, among=None):
        time.sleep(0.5)
        ended.append(len(faces))
        return np.zeros((0, 2), np.int64)

    monkeypatch.setattr(boolean_module, "self_intersecting_face_pairs", slow_search)
    monkeypatch.delenv("CM_MITSUBA_THREADS", raising=False)
    v_r, f_r = cylinder(0.3, 1.0, [0.3, -1.0, 0.0])
    with pytest.raises(MeshDefectError, match="open boundary"):
        fuse_geometry(cube, (v_r, f_r[1:]), cube, "union", GeometryConfig(iterations=0, progress=False))
    assert ended == [len(cube[1])]


def test_new_defects_ignores_what_the_original_already_had(cube):
    v, f = cube
    assert new_defects(v, f, v, f) == []
    assert "not watertight: 3 new boundary edges" in new_defects(v, f[1:], v, f)[0]
    moved = v.copy()
    moved[f[0, 0]] += 1e-3
    assert new_defects(moved, f[1:], v, f[1:])[0].startswith("not watertight")
    twice = np.vstack([v, v + [0.5, 0.3, 0.2]]), np.vstack([f, f + len(v)])
    assert "self-intersecting" in new_defects(*twice, v, f)[0]


# ----------------------------------------------------------------------------
#  Another version of the Boolean library
# ----------------------------------------------------------------------------

OTHER_MANIFOLD = os.environ.get("CM_MITSUBA_OTHER_MANIFOLD", "manifold3d==4.0.0")


@pytest.mark.slow
def test_core_geometry_tests_pass_with_the_other_manifold3d(tmp_path):
    """Run this module and the Boolean tests against the other major manifold3d release (installed
    into a scratch folder that shadows the locked one). Skipped when the registry is unreachable.
    The guard's tests (a monkeypatched blend, whatever the Boolean) are left out: a minute of the
    suite's budget that tests nothing about the library; so are the tests of the whole
    pipeline's run (marked ``pipeline``), whose only library-dependent part is the Boolean that
    the tests here check face by face (the blend freezes, and the GLB writes, what the Boolean
    kept verbatim, with any library)."""
    target = tmp_path / "site"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          "--no-deps", "--target", str(target), OTHER_MANIFOLD],
                         capture_output=True, text=True, timeout=300)
    if pip.returncode != 0:
        pytest.skip(f"cannot install {OTHER_MANIFOLD}: {pip.stderr.strip().splitlines()[-1:]}")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")]))
    probe = subprocess.run([sys.executable, "-c", "import manifold3d, importlib.metadata as m; "
                            "print(manifold3d.__file__, m.version('manifold3d'))"],
                           capture_output=True, text=True, env=env, cwd=tmp_path)
    assert str(target) in probe.stdout, probe.stdout + probe.stderr     # the scratch copy shadows the lock's
    assert probe.stdout.split()[-1] == OTHER_MANIFOLD.split("==")[-1]
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "-m", "not slow and not guard and not pipeline",
                          str(ROOT / "tests" / "geometry" / "test_preservation.py"), str(ROOT / "tests" / "geometry" / "test_boolean.py")],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and " failed" not in run.stdout


# ----------------------------------------------------------------------------
#  The whole pipeline, judged from the files it wrote
# ----------------------------------------------------------------------------

class _InsideOutLifter:
    """The procedural lifter, with its mesh turned inside out as image-to-3D models often do."""

    def __init__(self, inner):
        self.inner = inner

    def lift(self, image, spec, original):
        from cm_mitsuba.mesh.objects import TexturedMesh

        m = self.inner.lift(image, spec, original)
        return TexturedMesh(m.vertices, m.faces[:, ::-1].copy(), vertex_colors=m.vertex_colors)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The demo's edit (built-in textured cube), fast settings, with an inside-out reference mesh."""
    import cm_mitsuba.pipeline.run as pipeline
    from cm_mitsuba.edit.backends import make_lifter
    from cm_mitsuba.spec import Camera, EditSpec

    out = tmp_path_factory.mktemp("demo")
    spec = EditSpec(mesh="builtin:cube", operation="insert", camera=Camera(origin=(2.4, 2.0, 2.8), width=96, height=96),
                    fusion={"kind": "cylinder", "direction": [0.35, 1.0, 0.25], "size": 0.22})
    mp = pytest.MonkeyPatch()
    mp.setattr(pipeline, "make_lifter", lambda backend: _InsideOutLifter(make_lifter(backend)))
    try:
        result = pipeline.run_edit(spec, out, progress=False, fast=True)
    finally:
        mp.undo()
    return out, result


@pytest.mark.pipeline
def test_pipeline_preserves_every_far_face_in_ply_and_glb(demo_run):
    from cm_mitsuba.io.files import load_glb_parts, load_mesh
    from cm_mitsuba.texture.regions import corner_uv

    out, result = demo_run
    report = json.loads((out / "report.json").read_text())
    assert any("re-oriented" in n for n in report["stages"]["align"]["notes"])   # the inside-out M_e
    assert report["stages"]["extract"]["extra_genus"] == [0] and report["stages"]["extract"]["notes"] == []
    cube = load_object("builtin:cube")
    v, f = clean_mesh(cube.vertices, cube.faces)
    eps0 = json.loads((out / "geometry" / "geometry.json").read_text())["eps0"]
    seam = np.load(out / "geometry" / "seam_points.npy")
    from scipy.spatial import cKDTree

    far = (cKDTree(seam).query(v)[0] >= eps0)[f].all(axis=1)
    assert far.sum() > 0.5 * len(f)

    fused = load_mesh(out / "geometry" / "fused.ply")
    match = verbatim_faces(fused.vertices, fused.faces, v, f)[0]
    assert np.isin(np.flatnonzero(far), match).all()                # 100%, bit for bit, from the file
    assert new_defects(fused.vertices, fused.faces, v, f) == []
    stage = report["stages"]["geometry"]
    assert stage["output"] == "blend" and stage["original_faces_verbatim"] > 0.9 * len(f)

    # fused.glb, read back by glTF rules: float32 positions and UVs of the preserved material
    preserved = load_glb_parts(out / "fused.glb")["preserved"]
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
    match32, corner = verbatim_faces(f32(preserved.vertices), preserved.faces, f32(cube.vertices), cube.faces)
    far_raw = np.isin(np.arange(len(cube.faces)), _raw_faces(cube, v, f, far))
    assert np.isin(np.flatnonzero(far_raw), match32).all()
    got = preserved.uv[preserved.faces[match32 >= 0]]
    want = corner_uv(cube, match32[match32 >= 0])[np.arange((match32 >= 0).sum())[:, None], corner[match32 >= 0]]
    # same UVs (glTF flips v, so float32 1 - (1 - v) may differ in the last bit), hence same texels
    assert np.abs(got - want).max() < 1e-6
    assert np.array_equal(np.round(preserved.texture * 255), np.round(cube.texture.astype(np.float64) * 255))


def _raw_faces(mesh, v, f, selected):
    """Indices of the caller's faces (before welding) that are the welded faces ``f[selected]``."""
    match = verbatim_faces(mesh.vertices, mesh.faces, v, f[selected])[0]
    return np.flatnonzero(match >= 0)


@pytest.mark.guard
def test_invalid_blend_is_never_reported_as_success(tmp_path, capsys, monkeypatch):
    """A blend that breaks the mesh: the Boolean is written instead, exit 1, last line says so."""
    from cm_mitsuba.geometry import blend as geometry_blend
    from cm_mitsuba.edit import shapes as procedural
    from cm_mitsuba.cli import main
    from cm_mitsuba.io.files import load_mesh, write_mesh

    edit = procedural.builtin_case("sphere_cylinder_insert")
    paths = [write_mesh(tmp_path / f"{name}.ply", *mesh) for name, mesh in
             (("original", edit.original), ("region", edit.region), ("reference", edit.reference))]
    honest = geometry_blend.blend_geometry

    def broken(*args, **kwargs):
        result = honest(*args, **kwargs)
        for candidate in (result, result.warm):                           # the warm start too
            band_face = np.flatnonzero(candidate.band_mask[candidate.faces].all(axis=1))[0]
            candidate.faces = np.delete(candidate.faces, band_face, axis=0)   # a hole in the band
        return result

    monkeypatch.setattr(geometry_blend, "blend_geometry", broken)
    out = tmp_path / "out"
    code = main(["fuse", *map(str, paths), "--iterations", "20", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert "geometry blending produced an invalid mesh (not watertight: 3 new boundary edges" in err[-1]
    assert "plain Boolean result was written" in err[-1]
    written, plain = load_mesh(out / "fused.ply"), load_mesh(out / "boolean.ply")
    assert np.array_equal(written.vertices, plain.vertices) and np.array_equal(written.faces, plain.faces)
    report = json.loads((out / "geometry.json").read_text())
    assert report["output"] == "boolean" and report["rejected"]


def _small_case():
    from cm_mitsuba.edit import shapes as procedural

    edit = procedural.builtin_case("sphere_cylinder_insert")
    return edit.original, edit.region, edit.reference


@pytest.mark.guard
def test_blend_worse_than_the_boolean_is_refused(monkeypatch):
    """The guard compares the seam with the plain Boolean's: worse on any figure → retried, then refused."""
    from cm_mitsuba.geometry import blend as geometry_blend

    honest = geometry_blend.seam_figures
    calls = []

    def figures(vertices, faces, boolean, *args):
        out = honest(vertices, faces, boolean, *args)
        calls.append(len(vertices))
        if len(vertices) != len(boolean.vertices) or not np.array_equal(vertices, boolean.vertices):
            out = {**out, "band_normal_p95": 10.0 * out["band_normal_p95"] + 100.0}   # the blend made it worse
        return out

    monkeypatch.setattr(geometry_blend, "seam_figures", figures)
    boolean, blend = geometry_blend.fuse_geometry(*_small_case()[:2], _small_case()[2], "union",
                                                  GeometryConfig(iterations=20, progress=False))
    # every setting tried, each as its warm start bound as it is and as optimised
    assert len(blend.attempts) == 2 * len(geometry_blend.retry_settings(GeometryConfig(), 1.0))
    assert blend.attempts[0]["settings"] == {"iterations": 0} and not any(a["kept"] for a in blend.attempts)
    assert all("worse than the plain Boolean on band_normal_p95" in a["defects"][0] for a in blend.attempts)
    assert blend.rejected and np.array_equal(blend.vertices, boolean.vertices)          # the Boolean is the output


@pytest.mark.guard
def test_a_blend_that_gave_the_seam_back_tries_safer_settings(monkeypatch):
    """A valid blend whose band had to be refrozen is not the end: the next settings are tried and
    the best valid seam is kept."""
    from cm_mitsuba.geometry import blend as geometry_blend

    honest = geometry_blend.blend_geometry
    runs = []

    def first_refrozen(boolean, v, f, config, *args, **kwargs):
        result = honest(boolean, v, f, config, *args, **kwargs)
        runs.append(result)
        if len(runs) == 1:                     # the first setting: its optimised band and its warm start
            result.refrozen = result.warm.refrozen = 100
        return result

    monkeypatch.setattr(geometry_blend, "blend_geometry", first_refrozen)
    _, blend = geometry_blend.fuse_geometry(*_small_case()[:2], _small_case()[2], "union",
                                            GeometryConfig(iterations=20, progress=False))
    assert len(blend.attempts) >= 3 and blend.attempts[0]["refrozen"] == blend.attempts[1]["refrozen"] == 100
    assert sum(a["kept"] for a in blend.attempts) == 1
    assert not blend.rejected


@pytest.mark.guard
def test_an_optimisation_that_made_the_band_worse_keeps_the_warm_start(monkeypatch):
    """The warm start bound as it is competes with the optimised bands: when optimising moved the
    band off the reference, the warm start's band is what is written."""
    from cm_mitsuba.geometry import blend as geometry_blend

    honest = geometry_blend.blend_geometry
    warm = []

    def drifting(boolean, v, f, config, *args, **kwargs):
        result = honest(boolean, v, f, config, *args, **kwargs)
        warm.append(result.warm.vertices.copy())
        moved = result.vertices.copy()          # push the optimised band off the reference
        moved[result.band_mask] += 0.004 * np.array([1.0, 0.3, -0.2])
        return replace(result, vertices=moved)

    monkeypatch.setattr(geometry_blend, "blend_geometry", drifting)
    _, blend = geometry_blend.fuse_geometry(*_small_case()[:2], _small_case()[2], "union",
                                            GeometryConfig(iterations=20, progress=False))
    assert blend.attempts[0]["settings"] == {"iterations": 0} and blend.attempts[0]["kept"]
    assert not blend.rejected and np.allclose(blend.frame.to_unit(blend.vertices), warm[0], atol=1e-9)


@pytest.mark.pipeline
def test_the_demo_bake_is_not_speckled_at_the_foot(demo_run):
    """The texture report measures isolated dots of another colour in the albedo renders of the
    GLB (the bake's residual field left free between its samples at the inserted part's foot
    speckled the demo's cylinder: 0.0071 of the new material's pixels at full settings against
    0.0027 now, docs/texture_seam.md). At the test's fast settings the clean figure is ~0.012."""
    out, _ = demo_run
    texture = json.loads((out / "report.json").read_text())["stages"]["texture"]
    assert 0.0 <= texture["rendered_albedo_speckle"] < 0.015


@pytest.mark.pipeline
def test_the_demo_glb_writes_its_constant_roughness_as_the_factor(demo_run):
    """The demo's new material has roughness 0.6 and metallic 0 everywhere. A dozen of its faces
    (slivers and needles the band's remesher leaves) used to read empty texels of the atlas (0:
    black, roughness 0), so the channel was not constant and the GLB carried a texture under a
    roughnessFactor of 1.0, which viewers that ignore the texture show as fully rough."""
    from cm_mitsuba.io.glb import _chunks, constant_channel_problems, glb_problems

    out, _ = demo_run
    doc, _ = _chunks((out / "fused.glb").read_bytes())
    new = next(m for m in doc["materials"] if m["name"] == "new")["pbrMetallicRoughness"]
    assert "metallicRoughnessTexture" not in new
    assert (new["roughnessFactor"], new["metallicFactor"]) == pytest.approx((0.6, 0.0))
    assert glb_problems(out / "fused.glb") == [] and constant_channel_problems(out / "fused.glb") == []


@pytest.mark.guard
def test_candidates_bound_and_judged_side_by_side_are_the_ones_made_in_turn(monkeypatch):
    """The warm start is bound beside the optimised band and the candidates judged side by side
    (cm_mitsuba.parallel); its band and its guard figures are bit for bit the ones made one after
    the other. (The optimised band itself differs between any two runs in the last digits: the
    loop's multi-threaded sums.)"""
    from cm_mitsuba import parallel
    from cm_mitsuba.geometry import blend as geometry_blend

    honest = geometry_blend.blend_geometry
    runs = {}
    for alone in (True, False):
        warm = []

        def keeping_the_warm_start(boolean, v, f, config, *args, **kwargs):
            result = honest(boolean, v, f, config, *args, **kwargs)
            warm.append((result.warm.vertices.copy(), result.warm.faces.copy()))
            return result

        monkeypatch.setattr(geometry_blend, "blend_geometry", keeping_the_warm_start)
        monkeypatch.setattr(parallel, "serial", lambda alone=alone: alone)
        _, blend = geometry_blend.fuse_geometry(*_small_case()[:2], _small_case()[2], "union",
                                                GeometryConfig(iterations=20, progress=False))
        runs[alone] = warm[0], blend.attempts[0]
    (v_alone, f_alone), attempt_alone = runs[True]
    (v_side, f_side), attempt_side = runs[False]
    assert np.array_equal(v_alone, v_side) and np.array_equal(f_alone, f_side)
    assert attempt_alone["settings"] == {"iterations": 0}
    assert attempt_alone["figures"] == attempt_side["figures"] and attempt_alone["score"] == attempt_side["score"]

"""The fidelity suite and the batch runner: metrics read from files, failures isolated, Ray and not.

One case of the quick subset (fast settings) runs once for the module through
``bench/fidelity.py --quick --cases`` (so the batch runner, the metrics and the report all run
for real); the other tests reuse its case folder, copying it before corrupting anything. It is
Spot's (textured) where the shared meshes are there, else the built-in cube's: at fast settings
the cube's band folds at its rim and the guard's retries take ~50 s more (docs/geometry_fidelity.md,
round 16), which the retry tests of tests/geometry cover already.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cm_mitsuba.pipeline.batch import BatchConfig, ray_available, run_batch
from cm_mitsuba.fidelity import metrics as FM
from cm_mitsuba.fidelity.cases import QUICK, suite_cases
from cm_mitsuba.fidelity.report import value
from cm_mitsuba.io.files import load_glb_parts, load_mesh, load_object, write_json, write_mesh
from meshes import SHARED_MESHES

ROOT = Path(__file__).resolve().parents[2]
#: the quick subset's case this module runs (a textured one)
TESTED = ("spot-4",) if SHARED_MESHES.is_dir() else ("cube-0",)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("fidelity")
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "fidelity.py"), "--quick", "--fast", "--no-ray",
                          "--cases", *TESTED, "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    return out, json.loads(run.stdout.strip().splitlines()[-1])


def test_cases_cover_the_suite(shared_meshes):
    everything = suite_cases(shared_meshes)
    twins = [c for c in everything if "twin_of" in c.tags]
    cases = [c for c in everything if "twin_of" not in c.tags]
    assert len(cases) >= 40
    # every mesh has one fine-reference twin: its case's spec with M_e at more cells, nothing else
    assert sorted(c.mesh for c in twins) == sorted({c.mesh for c in cases})
    for twin in twins:
        case = next(c for c in cases if c.name == twin.tags["twin_of"])
        assert twin.name == case.name + "-fine" and twin.spec["lifter"]["options"]["resolution"] > 96
        assert {k: v for k, v in twin.spec.items() if k not in ("lifter", "prompt")} == \
            {k: v for k, v in case.spec.items() if k != "prompt"}
    assert [c.name for c in suite_cases(shared_meshes, quick=True)] == sorted(QUICK, key=[c.name for c in cases].index)
    assert set(TESTED) <= set(QUICK)
    assert {c.mesh for c in cases} >= {"spot", "bob", "fish", "torus", "penguin", "cube", "capsule"}
    assert {c.kind for c in cases if c.kind} == {"cylinder", "cone", "sphere", "box", "handle"}
    assert {c.spot for c in cases} >= {"convex", "concave", "thin", "seam", "protrusion"}
    assert sum(c.operation == "delete" for c in cases) >= 4 and any(c.mismatch for c in cases)
    assert abs(sum(c.camera for c in cases) - len(cases) / 2) <= 1          # half have no camera
    assert all("origin" not in c.spec["camera"] for c in cases if not c.camera)
    for mesh in {c.mesh for c in cases}:    # a mesh's spots are apart
        points = np.array([c.spec["fusion"]["point"] for c in cases if c.mesh == mesh])
        assert np.min(np.linalg.norm(points[:, None] - points[None], axis=2) + 1e9 * np.eye(len(points))) > 0


def test_quick_suite_writes_its_report(quick):
    out, result = quick
    assert result["cases"] == len(TESTED) and set(result["metrics"]) >= {"geometry.band_normal_p95", "texture.seam_de_median",
                                                              "quality.niqe_after", "peak_rss_mb"}
    summary = json.loads((out / "cases" / "summary.json").read_text())
    assert [r["name"] for r in summary["records"]] and {r["name"] for r in summary["records"]} == set(TESTED)
    page = (out / "cases" / "index.html").read_text()
    assert all(name in page for name in TESTED) and "<script>" in page and "fidelity_row.png" in page
    for record in summary["records"]:
        assert record["status"] in ("ok", "rejected"), record
        folder = Path(record["folder"])
        assert (folder / "fidelity_row.png").is_file() and (folder / "case.json").is_file()
        assert record["peak_rss_mb"] > 100 and record["seconds_total"] > 0
        assert set(record["stages"]) >= {"render", "geometry", "texture"}
        g = record["metrics"]["geometry"]
        assert g["verbatim_far"] == 1.0 and g["far_faces"] > 0
        assert 0 < g["exact_normal_mean"] <= g["exact_normal_p95"] < 45      # the procedural edit's floor
        assert 0 < g["exact_chamfer_ratio"] < 1
        # M_e's own facets against its smooth normals: above zero, and what "smooth in the band" reads
        assert 0 < g["reference_normal_mean"] <= g["reference_normal_p95"] < 45
        assert g["reference_smooth"] == (g["reference_normal_p95"] <= 8 and g["reference_normal_mean"] <= 3)
        assert g["boolean_band_normal_p95"] > g["band_normal_p95"] or record["status"] == "rejected"


def _copy(quick, name: str, tmp_path) -> Path:
    src = next(Path(r["folder"]) for r in json.loads((quick[0] / "cases" / "summary.json").read_text())["records"]
               if r["name"] == name)
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _original(folder: Path):
    return load_object(json.loads((folder / "report.json").read_text())["spec"]["mesh"])


def test_geometry_metrics_read_the_files(quick, tmp_path):
    folder = _copy(quick, TESTED[0], tmp_path)
    original = _original(folder)
    before = FM.geometry_metrics(FM.CaseFiles(folder), original)
    assert before["valid"] and before["self_intersecting_pairs"] == 0
    fused = load_mesh(folder / "geometry" / "fused.ply")
    # damage the file: a far vertex moved, and a band face crossing the seam duplicated and tilted
    v, f = fused.vertices.copy(), fused.faces.copy()
    seam = np.load(folder / "geometry" / "seam_points.npy")
    far = np.argmax(np.linalg.norm(v - seam.mean(0), axis=1))
    v[far] += 0.05
    near = np.argmin(np.linalg.norm(v[f].mean(1) - seam.mean(0), axis=1))
    tri = v[f[near]]
    c = tri.mean(0)
    spike = c + 1.5 * np.cross(tri[1] - tri[0], tri[2] - tri[0]) / np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
    v = np.vstack([v, c - (spike - c), spike, c + (tri[0] - c) * 2.0])
    f = np.vstack([f, [len(v) - 3, len(v) - 2, len(v) - 1]])
    write_mesh(folder / "geometry" / "fused.ply", v, f)
    after = FM.geometry_metrics(FM.CaseFiles(folder), original)
    assert after["verbatim_far"] < 1.0
    assert not after["valid"] and after["self_intersecting_pairs"] > 0
    assert after["band_normal_p95"] >= before["band_normal_p95"]
    # the Boolean as "result": its crease shows in every seam figure
    shutil.copy(folder / "geometry" / "boolean.ply", folder / "geometry" / "fused.ply")
    plain = FM.geometry_metrics(FM.CaseFiles(folder), original)
    assert plain["dihedral_seam_max"] == pytest.approx(before["boolean_dihedral_seam_max"])
    assert plain["dihedral_seam_max"] > before["dihedral_seam_max"] + 20
    assert plain["band_normal_p95"] > 2 * before["band_normal_p95"]


def test_a_copied_batch_folder_is_read_where_it_is(quick, tmp_path):
    """Records of a copied suite point at the copy: re-measuring it must not write into the original."""
    from cm_mitsuba.fidelity.report import load_records

    copy = tmp_path / "copy"
    shutil.copytree(quick[0] / "cases", copy)
    records = load_records(copy)
    assert records and all(Path(r["folder"]).parent == copy.resolve() for r in records)
    assert {Path(r["folder"]).name for r in records} == set(TESTED)


def test_texture_metrics_read_the_glb(quick, tmp_path):
    import trimesh

    folder = _copy(quick, TESTED[0], tmp_path)
    original = _original(folder)
    parts = load_glb_parts(folder / "fused.glb")
    seam = np.load(folder / "geometry" / "seam_points.npy")
    fused = load_mesh(folder / "geometry" / "fused.ply")
    views = FM.closeup_views(seam, fused.vertices, fused.faces, views=2, size=128)
    good = FM.seam_figures(FM.render_closeups(parts, original, views, spp=8))
    # The GLB as the exporter once wrote it (the demo's dark region): roughness and metallic in
    # a metallic-roughness texture, factors 1.0. Read by glTF's rules it looks as the GLB written
    # now does; a renderer that reads only the factors (metallic 1, roughness 1) shows it dark.
    new = parts["new"]
    mr = np.ones(new.texture.shape, np.float32) if new.metallic_roughness is None else new.metallic_roughness.copy()
    mr[..., 1] *= new.roughness             # the effective values: texture x factor
    mr[..., 2] *= new.metallic
    as_texture = type(new)(new.vertices, new.faces, uv=new.uv, texture=new.texture, roughness=1.0, metallic=1.0,
                           metallic_roughness=mr)
    factors_only = type(new)(new.vertices, new.faces, uv=new.uv, texture=new.texture, roughness=1.0, metallic=1.0)
    read = FM.seam_figures(FM.render_closeups(dict(parts, new=as_texture), original, views, spp=8))
    dark = FM.seam_figures(FM.render_closeups(dict(parts, new=factors_only), original, views, spp=8))
    # (the gap the edit added: on Spot the rings straddle its patches before any edit)
    assert abs(dark["ring_gap_added"]) > 10 and abs(good["ring_gap_added"]) < 5 and abs(read["ring_gap_added"]) < 5
    assert dark["seam_de_median"] > good["seam_de_median"]
    # and the figures come from the file: a GLB whose new texture is inverted measures differently
    scene = trimesh.load(folder / "fused.glb", force="scene", process=False)
    mat = scene.geometry["new"].visual.material
    from PIL import ImageOps

    mat.baseColorTexture = ImageOps.invert(mat.baseColorTexture.convert("RGB"))
    (folder / "fused.glb").write_bytes(scene.export(file_type="glb"))
    inverted = FM.seam_figures(FM.render_closeups(load_glb_parts(folder / "fused.glb"), original, views, spp=8))
    assert inverted["seam_de_median"] > good["seam_de_median"] + 5


def test_exact_figures_score_the_true_shape_against_the_reference():
    """The floor under the band figures: a shape's exact surface scored against re-meshings of it.
    A fine re-meshing of a sphere scores ~0; marching cubes round a box's edges, so against a
    coarse re-meshing even the true box is far off there, less against a finer one."""
    import trimesh
    from skimage import measure

    def box_distance(x):
        q = np.abs(x) - 1.0
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    def remeshed(distance, cells):
        axis = np.linspace(-1.5, 1.5, cells + 1)
        grid = distance(np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3))
        rv, rf, _, _ = measure.marching_cubes(grid.reshape((cells + 1,) * 3), 0.0, spacing=(3.0 / cells,) * 3)
        mesh = trimesh.Trimesh(rv - 1.5, rf)
        return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)

    ball = trimesh.creation.icosphere(subdivisions=5)
    sphere_ref = (np.asarray(ball.vertices), np.asarray(ball.faces), np.asarray(ball.vertex_normals))
    v, f = trimesh.creation.icosphere(subdivisions=3).vertices, trimesh.creation.icosphere(subdivisions=3).faces
    sphere = FM.exact_figures(np.asarray(v), np.asarray(f), np.ones(len(f), bool),
                              lambda x: np.linalg.norm(x, axis=1) - 1.0, sphere_ref, samples=4000)
    assert sphere["normal_p95"] < 0.5 and sphere["distance_mean"] < 1e-3

    box = trimesh.creation.box(extents=(2, 2, 2)).subdivide().subdivide().subdivide()
    v, f, band = np.asarray(box.vertices), np.asarray(box.faces), np.ones(len(box.faces), bool)
    coarse, fine = (FM.exact_figures(v, f, band, box_distance, remeshed(box_distance, n), samples=4000)
                    for n in (12, 48))
    assert coarse["normal_p95"] > 5.0 and coarse["normal_p95"] > fine["normal_p95"]
    assert coarse["normal_mean"] > fine["normal_mean"] and coarse["distance_mean"] > fine["distance_mean"] > 0
    assert np.isnan(FM.exact_figures(v, f, band, None, sphere_ref)["normal_p95"])


def test_missing_files_are_named(tmp_path):
    (tmp_path / "geometry").mkdir()
    with pytest.raises(ValueError, match="lacks geometry/fused.ply"):
        FM.CaseFiles(tmp_path)


# ----------------------------------------------------------------------------------------
# The batch runner
# ----------------------------------------------------------------------------------------

def _small_spec(folder: Path, name: str) -> Path:
    return write_json(folder / f"{name}.json", {
        "mesh": "builtin:cube", "operation": "insert", "camera": {"origin": [2.4, 2.0, 2.8], "width": 32, "height": 32},
        "fusion": {"kind": "cylinder", "direction": [0.3, 1.0, 0.2], "size": 0.2,
                   "geometry": {"iterations": 30}, "texture": {"iterations": 30}}})


@pytest.fixture
def crashing(tmp_path, monkeypatch):
    """Child processes (workers, Ray workers) segfault in run_case for specs named crash*.json."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(textwrap.dedent('''
        import builtins, os, signal, sys
        _real = builtins.__import__
        def _import(name, *args, **kwargs):
            module = _real(name, *args, **kwargs)
            batch = sys.modules.get("cm_mitsuba.pipeline.batch")
            if batch is not None and hasattr(batch, "run_case") and not getattr(batch, "_crash_hooked", False):
                batch._crash_hooked = True
                honest = batch.run_case
                def run_case(spec, *a, **k):
                    if os.path.basename(str(spec)).startswith("crash"):
                        os.kill(os.getpid(), signal.SIGSEGV)
                    return honest(spec, *a, **k)
                batch.run_case = run_case
            return module
        builtins.__import__ = _import
    '''))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")]))
    return tmp_path


def test_batch_without_ray_isolates_crashes_and_timeouts(crashing, tmp_path):
    specs = [_small_spec(tmp_path, "good"), _small_spec(tmp_path, "crash"), _small_spec(tmp_path, "slow")]
    out = tmp_path / "out"
    cfg = BatchConfig(fast=True, metrics=False, ray=False, progress=False, timeout=120)
    summary = run_batch(specs[:2], out, cfg)
    status = {r["name"]: r["status"] for r in summary["records"]}
    assert status == {"good": "ok", "crash": "crashed"} and summary["runner"] == "subprocess"
    crash = next(r for r in summary["records"] if r["name"] == "crash")
    assert "SIGSEGV" in crash["message"]
    # a re-run skips the finished case, retries the crashed one; a timeout is recorded, not waited out
    summary = run_batch(specs, out, BatchConfig(fast=True, metrics=False, ray=False, progress=False, timeout=3))
    assert summary["ran"] == 2 and summary["skipped"] == 1
    status = {r["name"]: r["status"] for r in summary["records"]}
    assert status == {"good": "ok", "crash": "crashed", "slow": "timeout"}
    assert (out / "index.html").is_file() and summary["failures"] == 2


@pytest.mark.skipif(not ray_available(), reason="Ray is not installed (pip install cm_mitsuba[cluster])")
def test_batch_on_local_ray(crashing, tmp_path):
    specs = [_small_spec(tmp_path, "good"), _small_spec(tmp_path, "crash")]
    cfg = BatchConfig(fast=True, metrics=False, ray=True, progress=False, timeout=300, cpus_per_task=1)
    summary = run_batch(specs, tmp_path / "out", cfg)
    status = {r["name"]: r["status"] for r in summary["records"]}
    assert summary["runner"] == "ray" and status == {"good": "ok", "crash": "crashed"}
    assert (tmp_path / "out" / "good" / "fused.glb").is_file()


def test_batch_cli_bad_input(tmp_path, capsys):
    from cm_mitsuba.cli import main

    assert main(["batch", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    assert value({"metrics": {"geometry": {"valid": True}}}, "geometry.valid") == 1.0


def test_compare_judges_two_runs_on_the_cases_both_measured():
    from cm_mitsuba.fidelity.report import compare, compare_table

    def rec(name, status, p95=None):
        return {"name": name, "status": status,
                "metrics": {} if p95 is None else {"geometry": {"band_normal_p95": p95}}}

    before = [rec("a", "ok", 20.0), rec("b", "ok", 40.0), rec("c", "timeout")]
    after = [rec("a", "ok", 10.0), rec("b", "failed"), rec("c", "ok", 1.0)]
    result = compare(before, after)
    assert result["common_cases"] == ["a"]          # b failed after, c never measured before
    assert result["status_before"] == {"ok": 2, "timeout": 1} and result["status_after"] == {"failed": 1, "ok": 2}
    m = result["metrics"]["geometry.band_normal_p95"]
    assert m["before"]["median"] == 20.0 and m["after"]["median"] == 10.0
    assert "| band normal dev p95 (deg) | 20 | 10 |" in compare_table(result)


def test_ring_gap_reads_the_seam_not_the_silhouette_or_the_texture():
    """A disc of new surface: its lower half meets the old surface (same depth: a seam), its upper
    half is a silhouette over a farther surface. The rings follow the seam only, and the gap the
    texture had there before the edit is taken off."""
    from cm_mitsuba.texture.seam import seam_figures, seam_rings

    n = 96
    y, x = np.mgrid[:n, :n]
    new = (x - 48) ** 2 + (y - 48) ** 2 < 20 ** 2
    depth = np.where(new | (y >= 48), 1.0, 3.0)           # behind the disc's upper half: far away
    covered = np.ones((n, n), bool)
    ring_in, ring_out = seam_rings(new, covered, depth)
    assert ring_in.any() and ring_out.any()
    assert (y[ring_in] >= 44).all() and (y[ring_out] >= 44).all()     # the seam half only
    grey = lambda v: np.full((n, n, 3), v, np.float32)   # noqa: E731
    flat = {"after_albedo": grey(0.5), "before_albedo": grey(0.5), "depth_before": depth}
    # the farther surface is dark (a silhouette's contrast), the seam itself invisible
    after = np.where((depth == 3.0)[..., None], grey(0.05), grey(0.5))
    fig = seam_figures([{"after": after, "before": grey(0.5), "new": new, "covered": covered, "depth": depth,
                         "covered_before": covered, **flat}])
    assert abs(fig["ring_gap"]) < 1e-6 and abs(fig["ring_gap_added"]) < 1e-6
    assert fig["seam_albedo_de_p95"] < 1e-6 and abs(fig["seam_albedo_ring_gap_added"]) < 1e-6
    # a texture whose two sides already differed: the gap is there before and after, nothing added
    patterned = np.where(new[..., None], grey(0.3), grey(0.6))
    fig = seam_figures([{"after": patterned, "before": patterned, "new": new, "covered": covered, "depth": depth,
                         "covered_before": covered, **flat}])
    assert fig["ring_gap"] < -10 and fig["ring_gap_original"] == pytest.approx(fig["ring_gap"])
    assert abs(fig["ring_gap_added"]) < 1e-6
    # the pattern's own step is in every pixel pair across the seam, before as after: nothing added
    assert fig["seam_de_p95"] > 10 and fig["seam_de_original_p95"] == pytest.approx(fig["seam_de_p95"])
    assert abs(fig["seam_de_added_median"]) < 1e-6 and abs(fig["seam_de_added_p95"]) < 1e-6
    # a dark halo the edit made inside the seam: added in full
    halo = np.where(new[..., None], grey(0.3), grey(0.6))
    fig = seam_figures([{"after": halo, "before": grey(0.6), "new": new, "covered": covered, "depth": depth,
                         "covered_before": covered, **flat}])
    assert fig["ring_gap_added"] < -10
    assert fig["seam_de_added_p95"] > 10 and fig["seam_de_original_p95"] < 1e-6
    assert abs(fig["seam_albedo_ring_gap_added"]) < 1e-6        # shading alone: the material is continuous
    fig = seam_figures([{"after": halo, "before": grey(0.6), "new": new, "covered": covered, "depth": depth,
                         "covered_before": covered, **dict(flat, after_albedo=halo, before_albedo=grey(0.6))}])
    assert fig["seam_albedo_ring_gap_added"] < -10 and fig["seam_albedo_de_p95"] > 10


def test_foot_figures_read_where_the_surface_leaves_the_original():
    """Where the result's surface is not M_o's (a part standing on it, nearer the camera), the foot
    figures measure across that line; a darker foot shows in albedo, a uniform result does not."""
    from cm_mitsuba.texture.seam import departed, seam_figures

    n = 96
    y, x = np.mgrid[:n, :n]
    part = (x - 48) ** 2 + (y - 48) ** 2 < 20 ** 2
    depth_before = np.full((n, n), 2.0)
    depth = np.where(part, 2.0 - 0.02 * np.clip(20 - np.sqrt((x - 48) ** 2 + (y - 48) ** 2), 0, None) / 20, 2.0)
    covered = np.ones((n, n), bool)
    grey = lambda v: np.full((n, n, 3), v, np.float32)   # noqa: E731
    render = {"new": part, "covered": covered, "depth": depth, "covered_before": covered,
              "depth_before": depth_before, "after": grey(0.5), "before": grey(0.5),
              "after_albedo": grey(0.5), "before_albedo": grey(0.5)}
    off = departed(render)
    assert off.any() and not off[~part].any() and off.sum() < part.sum()   # the part, not its rim on M_o
    assert abs(seam_figures([render])["foot_albedo_ring_gap_added"]) < 1e-6
    dark = np.where(off[..., None], grey(0.25), grey(0.5))      # the part darker from its foot on
    fig = seam_figures([dict(render, after_albedo=dark, after=dark)])
    assert fig["foot_albedo_ring_gap_added"] < -10 and fig["foot_pixel_pairs"] > 0


def test_speckle_share_sees_dots_not_edges():
    """A new region striped and checkered (edges, corners) scores near 0; the same with a few
    isolated dots of another colour (what a bake left free between its samples shows) scores
    their share."""
    from scipy import ndimage

    from cm_mitsuba.texture.seam import speckle_share

    n = 128
    y, x = np.mgrid[:n, :n]
    new = (x > 8) & (x < 120) & (y > 8) & (y < 120)
    checker = ((x // 16 + y // 16) % 2).astype(np.float32)
    clean = np.stack([0.2 + 0.6 * checker, 0.3 * np.ones_like(checker), 0.8 - 0.6 * checker], axis=-1)
    render = {"new": new, "covered": np.ones((n, n), bool), "after_albedo": clean}
    assert speckle_share([render]) < 0.005
    dotted = clean.copy()
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(12, 116, 40), rng.integers(12, 116, 40)
    dotted[rows, cols] = [1.0, 1.0, 0.0]                      # saturated yellow, one pixel each
    interior = ndimage.binary_erosion(new, np.ones((3, 3), bool))
    dots = len({(r, c) for r, c in zip(rows.tolist(), cols.tolist())})
    assert speckle_share([dict(render, after_albedo=dotted)]) == pytest.approx(dots / interior.sum(), rel=0.1)
    assert np.isnan(speckle_share([dict(render, new=np.zeros((n, n), bool))]))

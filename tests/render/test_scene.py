"""Scene edits: one object of a multi-object Mitsuba scene edited, the scene written back."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import cm_mitsuba  # noqa: F401  (selects libLLVM before Dr.Jit starts)
import mitsuba as mi

from cm_mitsuba.io.color import to_linear
from cm_mitsuba.io.files import read_image
from cm_mitsuba.pipeline.run import run_edit
from cm_mitsuba.render.scene import load_scene, object_mask, scene_object, shape_elements
from cm_mitsuba.spec import SpecError, load_spec, spec_from_dict
from meshes import SHARED_MESHES
from outputs import check_edit_outputs

SCENES = Path(__file__).resolve().parents[2] / "scenes"
ASSETS = SCENES / "assets"

SCENE = """<scene version="3.0.0">
    <default name="res" value="64"/>
    <default name="spp" value="16"/>
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective" id="camera">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="3.2, 2.6, 3.6" target="0.6, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/></film>
    </sensor>
    <emitter type="constant" id="sky"><rgb name="radiance" value="0.3"/></emitter>
    <emitter type="directional" id="sun">
        <vector name="direction" value="-0.4, -1, -0.5"/><rgb name="irradiance" value="2.5"/>
    </emitter>
    <bsdf type="diffuse" id="grey"><rgb name="reflectance" value="0.5"/></bsdf>
    <shape type="obj" id="cube">
        <string name="filename" value="assets/cube.obj"/>
        <transform name="to_world"><scale value="0.6"/><translate value="0, -0.4, 0"/></transform>
        <bsdf type="principled">
            <texture type="bitmap" name="base_color"><string name="filename" value="assets/cube.png"/></texture>
            <float name="roughness" value="0.7"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="ball">
        <point name="center" value="1.5, -0.5, 0.4"/><float name="radius" value="0.5"/>
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.8, 0.2, 0.1"/>
            <float name="alpha" value="0.09"/></bsdf>
    </shape>
    <shape type="rectangle" id="floor">
        <transform name="to_world"><rotate x="1" angle="-90"/><scale value="6"/><translate value="0, -1, 0"/></transform>
        <ref id="grey"/>
    </shape>
</scene>
"""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("scene")
    (folder / "assets").mkdir()
    for name in ("cube.obj", "cube.mtl", "cube.png"):
        shutil.copy(ASSETS / name, folder / "assets" / name)
    (folder / "scene.xml").write_text(SCENE)
    return folder


def test_the_object_is_its_mesh_and_material_in_world_space(scene_dir):
    obj = scene_object(scene_dir / "scene.xml", "cube")
    mesh = obj.mesh
    assert np.allclose(mesh.vertices.min(0), [-0.6, -1.0, -0.6], atol=1e-5)   # to_world applied
    import trimesh

    welded = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert welded.is_watertight and welded.volume > 0   # welded across the loader's UV seams
    assert np.abs(mesh.texture - read_image(ASSETS / "cube.png")[..., :3]).max() < 1e-6   # sRGB as on disk
    assert mesh.roughness == pytest.approx(0.7) and mesh.metallic == 0.0
    ball = scene_object(scene_dir / "scene.xml", "ball").mesh
    assert np.allclose(np.linalg.norm(ball.vertices - [1.5, -0.5, 0.4], axis=1), 0.5, atol=1e-4)
    assert trimesh.Trimesh(ball.vertices, ball.faces).is_watertight
    # Mitsuba's <rgb> is linear; the package's colours are display values
    assert np.allclose(to_linear(ball.vertex_colors[0]), [0.8, 0.2, 0.1], atol=2e-3)
    assert ball.roughness == pytest.approx(0.3)


def test_unknown_ids_and_open_primitives_are_refused_with_the_fix(scene_dir):
    with pytest.raises(SpecError, match="no shape with id 'teapot'; its shapes: ball, cube, floor"):
        scene_object(scene_dir / "scene.xml", "teapot")
    with pytest.raises(SpecError, match="'floor' is a 'rectangle', not a closed triangle mesh"):
        scene_object(scene_dir / "scene.xml", "floor")
    with pytest.raises(SpecError, match="give the scene file"):
        spec_from_dict({"object": "cube"})
    with pytest.raises(SpecError, match="either"):
        spec_from_dict({"object": "cube", "scene": "s.xml", "mesh": "builtin:cube"})


def test_the_mask_is_the_object_where_it_is_seen(scene_dir):
    scene = load_scene(scene_dir / "scene.xml")
    cube, ball = object_mask(scene, "cube"), object_mask(scene, "ball")
    assert cube.shape == (64, 64) and cube.sum() > 100 and ball.sum() > 50
    assert (cube * ball).sum() < 0.05 * ball.sum()      # one pixel sees one of them (edges aside)
    assert set(np.unique(cube)) <= {0.0, 0.25, 0.5, 0.75, 1.0}


def _without(text: str, start: int, end: int) -> str:
    return text[:start] + text[end:]


@pytest.mark.slow
def test_edit_one_object_of_a_scene_end_to_end(scene_dir, tmp_path, capsys):
    from cm_mitsuba.cli import main

    spec_path = scene_dir / "edit.json"
    spec_path.write_text(json.dumps({"scene": "scene.xml", "object": "cube", "operation": "insert",
                                     "fusion": {"kind": "cylinder", "direction": [0.3, 1.0, 0.4], "size": 0.2}}))
    before = {p: p.read_bytes() for p in scene_dir.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    assert main(["edit", str(spec_path), "--out", str(out), "--fast", "--quiet"]) == 0
    edited = out / "scene_edited.xml"
    assert f"edited scene: {edited}" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "ok" and report["scene_edited"] == str(edited)
    assert report["stages"]["render"]["object"] == "cube"
    assert {p: p.read_bytes() for p in scene_dir.rglob("*") if p.is_file()} == before   # inputs untouched

    # every element but the edited shape is byte-for-byte the input's
    source, written = (scene_dir / "scene.xml").read_text(), edited.read_text()
    old = shape_elements(source.encode())["cube"]
    new = shape_elements(written.encode())
    assert set(new) == {"cube", "cube_new", "ball", "floor"}
    path_element = written[written.index("<path"):written.index("/>", written.index("<path")) + 2]
    rest = _without(written, new["cube"].start, new["cube_new"].end).replace("\n    " + path_element, "")
    assert rest == _without(source, old.start, old.end)
    assert new["cube"].looks == old.looks          # the preserved part keeps the author's BSDF, verbatim

    # it loads and renders with Mitsuba alone; the other shapes, emitters and sensor are the input's
    a, b = mi.load_file(str(scene_dir / "scene.xml")), mi.load_file(str(edited))
    assert [s.id() for s in b.shapes() if s.id() != "cube_new"] == [s.id() for s in a.shapes()]
    for ident in ("ball", "floor"):
        pa = mi.traverse(next(s for s in a.shapes() if s.id() == ident))
        pb = mi.traverse(next(s for s in b.shapes() if s.id() == ident))
        assert all(np.array_equal(np.array(pa[k]), np.array(pb[k])) for k in pa.keys() if k.startswith("to_world"))
    assert len(a.emitters()) == len(b.emitters())
    assert np.array_equal(np.array(mi.traverse(a.sensors()[0])["to_world"].matrix),
                          np.array(mi.traverse(b.sensors()[0])["to_world"].matrix))
    image = np.array(mi.render(b))
    assert image.shape[:2] == (64, 64) and np.isfinite(image).all() and image.mean() > 0.02

    # the preserved part is M_o's surface, bit for bit; the new part carries the baked texture
    preserved = next(s for s in b.shapes() if s.id() == "cube")
    kept = np.array(mi.traverse(preserved)["vertex_positions"]).reshape(-1, 3)
    original = np.array(mi.traverse(next(s for s in a.shapes() if s.id() == "cube"))["vertex_positions"]).reshape(-1, 3)
    assert np.isin(kept.view("V12").ravel(), original.view("V12").ravel()).all()
    assert (out / "scene_edited" / "cube_new_base_color.png").is_file()
    # the pictures are the two scenes: the after render sees the new part where the reference saw the cube
    reference, after = read_image(out / "reference.png"), read_image(out / "after_reference.png")
    assert reference.shape == after.shape == (64, 64, 3)
    changed = np.abs(after - reference).mean(axis=2) > 0.1
    assert 10 < changed.sum() < 0.25 * changed.size       # the edit shows; the rest of the scene stays
    assert read_image(out / "mask.png").shape[:2] == (64, 64)

    # cm-mitsuba render renders the scene it wrote, through its sensor, with the scene's defaults overridden
    assert main(["render", str(edited), "--param", "res=32", "--spp", "4", "--out", str(tmp_path / "r")]) == 0
    assert read_image(tmp_path / "r" / "scene_edited.png").shape == (32, 32, 3)
    assert main(["render", str(edited), "--param", "res", "--out", str(tmp_path / "r")]) == 2


def test_example_scenes_load_and_name_their_objects():
    scenes = Path(__file__).resolve().parents[2] / "scenes"
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"{SHARED_MESHES} not found: the example scenes use the shared meshes")
    for name in ("spot_and_bob", "still_life"):
        spec = load_spec(scenes / name / "edit.json")
        obj = scene_object(spec.scene, spec.object, spec.scene_params)
        assert len(obj.mesh.faces) > 1000
        assert len(load_scene(spec.scene, spec.scene_params).shapes()) >= 3
    # Bob's material in the first scene is a bitmap inside a two-sided diffuse BSDF
    bob = scene_object(scenes / "spot_and_bob" / "scene.xml", "bob").mesh
    assert bob.texture is not None and bob.texture.shape[2] == 3 and bob.roughness == 1.0


@pytest.mark.parametrize("name", ["insert", "delete", "replace", "drag"])
def test_operation_scenes_load_by_themselves(name):
    scene = mi.load_file(str(SCENES / name / "scene.xml"), spp=1, res=16)
    assert np.isfinite(np.array(mi.render(scene))).all()


#: scenes/insert and scenes/drag run end to end in notebooks 01 and 04 (tests/test_notebooks.py checks
#: their outputs the same way); the scene XML's own path is the same for every operation
@pytest.mark.parametrize("name", ["delete", "replace"])
def test_scene_runs_end_to_end(name, tmp_path):
    """The scenes/ folder's edits, each a scene XML with its edit.json, through every stage."""
    before = {p: p.read_bytes() for p in ASSETS.iterdir()}
    run_edit(load_spec(SCENES / name / "edit.json"), tmp_path, fast=True, progress=False)
    check_edit_outputs(tmp_path)
    assert {p: p.read_bytes() for p in ASSETS.iterdir()} == before  # inputs untouched


def test_exr_textures_with_one_thread_are_refused_not_waited_on(tmp_path, monkeypatch):
    """Mitsuba 3.9 reads and writes OpenEXR through a thread pool that waits forever when Dr.Jit
    has one thread (``CM_MITSUBA_THREADS=1``, as the batch runner sets for one core per case):
    such a scene is refused with the fix instead."""
    import drjit as dr

    from cm_mitsuba.io.files import write_image

    write_image(tmp_path / "tex.exr", np.full((4, 4, 3), 0.5, np.float32), bits=32)
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
    <shape type="rectangle"><bsdf type="principled">
        <texture type="bitmap" name="base_color"><string name="filename" value="tex.exr"/></texture>
    </bsdf></shape>
</scene>""")
    assert load_scene(tmp_path / "scene.xml") is not None       # with the default threads it loads
    monkeypatch.setattr(dr, "thread_count", lambda: 1)
    with pytest.raises(SpecError, match=r"OpenEXR textures \(tex.exr\).*CM_MITSUBA_THREADS to 2"):
        load_scene(tmp_path / "scene.xml")

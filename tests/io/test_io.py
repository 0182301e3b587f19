"""Image and JSON files: round trips, atomic writes, clear errors."""
from __future__ import annotations

import numpy as np
import pytest

from cm_mitsuba.io.files import InputError, read_image, write_image, write_json


@pytest.mark.parametrize("suffix, bits, tol", [(".png", 8, 1 / 255), (".png", 16, 1 / 65535), (".exr", 32, 1e-7)])
def test_image_round_trip(tmp_path, suffix, bits, tol):
    img = np.random.default_rng(0).random((7, 9, 3)).astype(np.float32)
    path = write_image(tmp_path / f"a{suffix}", img, bits=bits)
    back = read_image(path)
    assert back.shape == img.shape
    assert np.abs(back - img).max() <= tol


def test_write_leaves_no_temporary_files(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((2, 2)))
    write_json(tmp_path / "r.json", {"x": np.float32(1.5), "y": np.arange(2)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "r.json"]


def test_failed_write_keeps_previous_file(tmp_path):
    target = tmp_path / "r.json"
    write_json(target, {"ok": 1})
    with pytest.raises(TypeError):
        write_json(target, {"bad": object()})
    assert target.read_text().strip().startswith("{") and '"ok": 1' in target.read_text()
    assert len(list(tmp_path.iterdir())) == 1


def test_read_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "missing.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot"):
        read_image(bad)


def test_obj_with_a_missing_texture_is_refused_clearly(tmp_path):
    from cm_mitsuba.io.files import load_mesh

    (tmp_path / "m.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd gone.png\n")
    (tmp_path / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                    "usemtl m\nf 1/1 2/2 3/3\n")
    with pytest.raises(InputError, match="gone.png.*missing"):
        load_mesh(tmp_path / "m.obj")


def test_mesh_round_trip_is_bit_exact(tmp_path):
    from cm_mitsuba.io.files import load_mesh, write_mesh

    v = np.random.default_rng(3).random((30, 3))
    f = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 0]])
    for suffix in (".ply", ".obj"):
        back = load_mesh(write_mesh(tmp_path / f"m{suffix}", v, f))
        assert np.array_equal(back.vertices, v) and np.array_equal(back.faces, f)


def test_glb_parts_shade_like_the_whole_mesh(tmp_path):
    """A GLB split into parts keeps its stored normals on read-back, so the package's render of
    the parts shows no crease at their border (as a glTF viewer, which uses the file's normals)."""
    import dataclasses

    import trimesh

    from cm_mitsuba.render.cameras import look_from
    from cm_mitsuba.io.files import load_glb_parts
    from cm_mitsuba.mesh.core import vertex_normals
    from cm_mitsuba.mesh.objects import sphere
    from cm_mitsuba.render.passes import mitsuba_mesh, render_pbr

    whole = sphere(3)
    normals = vertex_normals(whole.vertices, whole.faces)
    side = whole.vertices[whole.faces].mean(axis=1)[:, 0] > 0
    scene = trimesh.Scene()
    for name, keep in (("left", ~side), ("right", side)):
        used, faces = np.unique(whole.faces[keep], return_inverse=True)
        scene.add_geometry(trimesh.Trimesh(whole.vertices[used], faces.reshape(-1, 3), vertex_normals=normals[used],
                                           process=False), geom_name=name)
    path = tmp_path / "parts.glb"
    path.write_bytes(scene.export(file_type="glb", include_normals=True))
    parts = load_glb_parts(path)
    assert all(p.normals is not None for p in parts.values())
    view = look_from(whole.vertices, (0.0, 0.3, 1.0), resolution=64)
    want = render_pbr(mitsuba_mesh(whole), view, spp=8)["rgb"]
    got = render_pbr([mitsuba_mesh(p) for p in parts.values()], view, spp=8)["rgb"]
    assert np.abs(got - want).max() < 1e-3
    # the parts' own normals (what read-back gave before) put a crease at the border
    creased = render_pbr([mitsuba_mesh(dataclasses.replace(p, normals=None)) for p in parts.values()], view,
                         spp=8)["rgb"]
    assert np.abs(creased - want).max() > 0.01
    # a file without normals reads back without them (renders then use smooth normals)
    bare = tmp_path / "bare.glb"
    bare.write_bytes(trimesh.Scene(trimesh.creation.box()).export(file_type="glb", include_normals=False))
    assert all(p.normals is None for p in load_glb_parts(bare).values())

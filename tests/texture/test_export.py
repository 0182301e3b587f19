"""Baking the new region into an atlas, and the two-material PBR GLB: round trips through trimesh,
the raw glTF JSON, OpenImageIO side files and Mitsuba."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.geometry.boolean import boolean_merge
from cm_mitsuba.mesh.checks import clean_mesh
from cm_mitsuba.texture.bake import bake_new_region
from cm_mitsuba.texture.export import export_glb
from cm_mitsuba.io.files import load_glb_parts, load_mesh, read_image
from cm_mitsuba.render.passes import render_glb
from cm_mitsuba.mesh.objects import TexturedMesh
from cm_mitsuba.texture.regions import (GREY, TextureDataError, corner_uv, sample_texture, texture_regions,
                                        transfer_colors)


def _u8(image) -> np.ndarray:
    return np.round(np.asarray(image, np.float64) * 255).astype(np.uint8)


def _gltf_json(path: Path) -> dict:
    """The JSON chunk of a GLB file (header: magic, version, length; then chunk length, type)."""
    data = Path(path).read_bytes()
    magic, version, _ = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2
    length, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A  # 'JSON'
    return json.loads(data[20:20 + length])


def _linear_field(vertices):
    lo, hi = vertices.min(0), vertices.max(0)
    return lambda p: ((p - lo) / (hi - lo)).astype(np.float32)


def _split_patch(vertices, faces, centre, radius):
    """The mesh with faces near ``centre`` split at their centroids (like a re-meshed band):
    ``(vertices, faces, number of split faces)``; other faces keep their vertices bit for bit."""
    centroids = vertices[faces].mean(1)
    sel = np.linalg.norm(centroids - centre, axis=1) < radius
    k = np.arange(sel.sum()) + len(vertices)
    a, b, c = faces[sel].T
    split = np.concatenate([np.stack([a, b, k], 1), np.stack([b, c, k], 1), np.stack([c, a, k], 1)])
    return np.vstack([vertices, centroids[sel]]), np.concatenate([faces[~sel], split]), int(sel.sum())


@pytest.fixture(scope="module")
def cube_union():
    """An 8-bit textured cube with an 8-bit metallic-roughness map, and a cylinder united with it."""
    cube = objects.textured_rounded_cube(resolution=16, texture_size=64)
    cube.texture = _u8(cube.texture) / np.float32(255)
    mr = np.zeros_like(cube.texture)
    mr[..., 1] = np.linspace(0.2, 0.9, mr.shape[1])[None, :]
    mr[..., 2] = np.linspace(0.0, 1.0, mr.shape[0])[:, None]
    cube.metallic_roughness, cube.roughness, cube.metallic = _u8(mr) / np.float32(255), 0.8, 0.5
    at = procedural.surface_point(cube.vertices, cube.faces, direction=(0.3, 0.4, 1.0))
    region = procedural.place_primitive("cylinder", cube.vertices, cube.faces, at, 0.5).mesh(sections=24)
    r = boolean_merge((cube.vertices, cube.faces), region, "union")
    return cube, r, texture_regions(r.vertices, r.faces, cube)


# ----------------------------------------------------------------------------
#  Bake
# ----------------------------------------------------------------------------

def test_bake_fills_charts_and_samples_the_field(cube_union):
    _, r, reg = cube_union
    faces = r.faces[reg.new_faces]
    before = faces.copy()
    field = _linear_field(r.vertices)
    baked = bake_new_region(r.vertices, faces, field, texture_size=128, padding=4)
    assert np.array_equal(faces, before)
    assert baked.uv.shape == (len(faces), 3, 2) and baked.image.shape == (128, 128, 3)
    assert baked.uv.min() >= 0 and baked.uv.max() <= 1 and baked.charts >= 1 and "charts=" in repr(baked)
    # xatlas overshoots its target size and the atlas is scaled to fit: half a texel stays at the border
    assert (baked.uv * 128).min() >= 0.5 - 1e-4 and (baked.uv * 128).max() <= 127.5 + 1e-4
    # Every chart texel is filled; the gutter is filled beyond the charts; the rest is background.
    assert baked.chart_mask.sum() > 2000 and not (baked.chart_mask & ~baked.filled).any()
    assert baked.filled.sum() > 1.1 * baked.chart_mask.sum()
    assert np.isfinite(baked.image).all() and not baked.image[~baked.filled].any()
    # A position-linear field is reproduced by bilinear lookups anywhere on the faces.
    w = np.random.default_rng(0).dirichlet([1, 1, 1], (8, len(faces)))
    points = (w[..., None] * r.vertices[faces][None]).sum(2).reshape(-1, 3)
    uv = (w[..., None] * baked.uv[None]).sum(2).reshape(-1, 2)
    err = np.abs(sample_texture(baked.image, uv) - field(points)).max(1)
    assert np.median(err) < 1e-4 and err.max() < 5e-3
    # xatlas packs at another scale without padding: compare the fill beyond the charts per chart texel
    no_gutter = bake_new_region(r.vertices, faces, field, texture_size=128, padding=0)
    beyond = lambda b: (b.filled.sum() - b.chart_mask.sum()) / b.chart_mask.sum()  # noqa: E731
    assert beyond(no_gutter) < 0.5 * beyond(baked)


def test_xatlas_runs_in_a_child_that_never_destroys_an_atlas(cube_union, monkeypatch):
    """Destroying an xatlas atlas can wait forever on a worker thread that missed its wake-up (the
    suite hung there once): the bake charts in a child process that exits without destroying it,
    so this process never makes an atlas; a child that fails is named in one clear error."""
    import xatlas

    from cm_mitsuba.texture import bake

    _, r, reg = cube_union
    faces = r.faces[reg.new_faces]
    field = _linear_field(r.vertices)
    monkeypatch.setattr(xatlas, "Atlas", lambda *a, **k: pytest.fail("an xatlas atlas was made in this process"))
    baked = bake_new_region(r.vertices, faces, field, texture_size=128, padding=4)
    assert baked.charts >= 1 and baked.chart_mask.sum() > 2000
    monkeypatch.setattr(bake, "_XATLAS_CHILD", "import sys; sys.stderr.write('charting exploded\\n'); sys.exit(3)")
    with pytest.raises(TextureDataError, match=r"xatlas failed charting \d+ faces \(exit 3\): charting exploded"):
        bake_new_region(r.vertices, faces, field, texture_size=128, padding=4)


def test_bake_pbr_field_and_bad_inputs(cube_union):
    cube, r, reg = cube_union
    faces = r.faces[reg.new_faces]
    baked = bake_new_region(r.vertices, faces, lambda p: transfer_colors(p, cube, pbr=True), 64, 2)
    assert baked.image.shape == (64, 64, 5)
    rough = baked.image[baked.chart_mask][:, 3]
    assert rough.min() >= 0.8 * 0.2 - 1e-3 and rough.max() <= 0.8 * 0.9 + 1e-3

    def nan_field(p):
        out = np.zeros((len(p), 3), np.float32)
        out[::7] = np.nan
        return out
    with pytest.raises(TextureDataError, match="NaN"):
        bake_new_region(r.vertices, faces, nan_field, 64)
    with pytest.raises(TextureDataError, match=r"\(N, C\)"):
        bake_new_region(r.vertices, faces, lambda p: p[:, 0], 64)
    with pytest.raises(TypeError, match="callable"):
        bake_new_region(r.vertices, faces, np.zeros(3), 64)
    with pytest.raises(TextureDataError, match="texture_size"):
        bake_new_region(r.vertices, faces, _linear_field(r.vertices), 4)
    with pytest.raises(TextureDataError, match="faces index"):
        bake_new_region(r.vertices, faces + len(r.vertices), _linear_field(r.vertices), 64)
    with pytest.raises(TextureDataError, match=r"\(F, 3\)"):
        bake_new_region(r.vertices, faces[:, :2], _linear_field(r.vertices), 64)
    with pytest.raises(TextureDataError, match="zero area"):
        bake_new_region(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), [[0, 1, 2]], _linear_field(r.vertices), 64)


# ----------------------------------------------------------------------------
#  GLB round trips
# ----------------------------------------------------------------------------

def test_export_round_trip(cube_union, tmp_path):
    cube, r, reg = cube_union
    baked = bake_new_region(r.vertices, r.faces[reg.new_faces], lambda p: transfer_colors(p, cube, pbr=True), 128)
    out = export_glb(tmp_path / "fused.glb", r.vertices, r.faces, reg, cube, baked.uv, baked.image,
                     texture_format="png16")
    assert out.parts == {"preserved": len(reg.preserved_faces), "new": len(reg.new_faces)} and not out.quantised

    # The raw glTF: two meshes, two materials, each with both PBR textures as PNG images.
    gltf = _gltf_json(out.path)
    assert len(gltf["meshes"]) == 2 and len(gltf["materials"]) == 2
    for mat in gltf["materials"]:
        pbr = mat["pbrMetallicRoughness"]
        assert "baseColorTexture" in pbr and "metallicRoughnessTexture" in pbr
    assert {img["mimeType"] for img in gltf["images"]} == {"image/png"}

    back = load_glb_parts(out.path)
    pres, new = back["preserved"], back["new"]
    # Preserved: texels bit-identical, factors kept, geometry and UVs of every corner as before.
    assert np.array_equal(_u8(pres.texture), _u8(cube.texture))
    assert np.array_equal(_u8(pres.metallic_roughness), _u8(cube.metallic_roughness))
    assert (pres.roughness, pres.metallic) == (cube.roughness, cube.metallic)
    fused_faces = r.faces[reg.preserved_faces]
    assert np.array_equal(pres.vertices[pres.faces], r.vertices[fused_faces].astype(np.float32))
    rows = np.arange(len(fused_faces))[:, None]
    want_uv = corner_uv(cube, reg.original_faces)[rows, reg.corner_map]
    assert np.abs(pres.uv[pres.faces] - want_uv).max() < 1e-6
    corners = np.column_stack([fused_faces.reshape(-1), want_uv.reshape(-1, 2)])
    assert len(pres.vertices) == len(np.unique(corners, axis=0))     # one vertex per (position, UV)
    # New: the baked atlas, roughness/metallic from the bake with unit factors.
    assert len(new.faces) == len(reg.new_faces) and (new.roughness, new.metallic) == (1.0, 1.0)
    assert np.array_equal(_u8(new.texture), _u8(baked.image[..., :3]))
    assert np.array_equal(_u8(new.metallic_roughness[..., 1:]), _u8(baked.image[..., 3:]))
    assert np.abs(new.uv[new.faces] - baked.uv).max() < 1e-6

    # Side files: 16-bit PNGs through OpenImageIO.
    side = read_image(out.textures["new_base_color"])
    assert np.abs(side - np.clip(baked.image[..., :3], 0, 1)).max() <= 0.5 / 65535 + 1e-7
    assert set(out.textures) == {f"{p}_{k}" for p in ("preserved", "new") for k in ("base_color", "metallic_roughness")}

    image = render_glb(out.path, resolution=24, spp=2)
    assert image.shape == (24, 24, 3) and np.isfinite(image).all() and image.mean() > 0.05


@pytest.mark.parametrize("fmt", ["png8", "exr"])
def test_side_texture_formats(cube_union, tmp_path, fmt):
    cube, r, reg = cube_union
    baked = bake_new_region(r.vertices, r.faces[reg.new_faces], _linear_field(r.vertices), 32, 2)
    out = export_glb(tmp_path / "f.glb", r.vertices, r.faces, reg, cube, baked.uv, baked.image,
                     texture_format=fmt, texture_dir=tmp_path / "tex")
    side = out.textures["new_base_color"]
    assert side.parent == tmp_path / "tex" and side.suffix == (".exr" if fmt == "exr" else ".png")
    tol = 1e-7 if fmt == "exr" else 0.5 / 255 + 1e-7
    assert np.abs(read_image(side) - baked.image).max() <= tol


def _write_image(path: Path, pixels: np.ndarray) -> None:
    """Raw integer pixels through OpenImageIO; alpha is written as given (unassociated)."""
    import OpenImageIO as oiio

    fmt = oiio.UINT16 if pixels.dtype == np.uint16 else oiio.UINT8
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()


def _textured_obj(folder: Path, pixels: np.ndarray) -> Path:
    """The cube geometry with its UV atlas as OBJ + MTL pointing to a PNG of ``pixels``."""
    cube = objects.textured_rounded_cube(resolution=6, texture_size=16)
    _write_image(folder / "tex.png", pixels)
    (folder / "m.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex.png\n")
    lines = ["mtllib m.mtl", *("v " + " ".join(map(repr, p)) for p in cube.vertices.tolist()),
             *("vt " + " ".join(map(repr, t)) for t in cube.uv.tolist()), "usemtl m",
             *("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(fv, ft))
               for fv, ft in zip(cube.faces, cube.uv_faces))]
    (folder / "m.obj").write_text("\n".join(lines) + "\n")
    return folder / "m.obj"


@pytest.mark.parametrize("kind", ["gray8", "rgba8", "gray16", "rgb16"])
def test_source_texture_bit_depths(tmp_path, kind):
    rng = np.random.default_rng(3)
    channels, dtype = {"gray8": (1, np.uint8), "rgba8": (4, np.uint8),
                       "gray16": (1, np.uint16), "rgb16": (3, np.uint16)}[kind]
    pixels = rng.integers(0, np.iinfo(dtype).max + 1, (32, 48, channels)).astype(dtype)
    mesh = load_mesh(_textured_obj(tmp_path, pixels))
    v, f, n_split = _split_patch(mesh.vertices, mesh.faces, mesh.vertices[0], 0.4)
    reg = texture_regions(v, f, mesh)
    assert len(reg.new_faces) == 3 * n_split > 0 and len(reg.preserved_faces) == len(mesh.faces) - n_split
    baked = bake_new_region(v, f[reg.new_faces], lambda p: transfer_colors(p, mesh), 32, 2)
    out = export_glb(tmp_path / "o.glb", v, f, reg, mesh, baked.uv, baked.image)
    glb = _u8(load_glb_parts(out.path)["preserved"].texture)
    rgb = np.repeat(pixels, 3, axis=2) if channels == 1 else pixels[..., :3]
    if kind in ("gray8", "rgba8"):
        assert np.array_equal(glb, rgb) and not out.quantised            # alpha dropped, RGB exact
    elif kind == "gray16":
        # The GLB gets the nearest 8-bit values; the 16-bit texels survive in the side file.
        assert out.quantised == ["preserved_base_color"]
        assert np.array_equal(glb, np.round(rgb / 65535.0 * 255).astype(np.uint8))
        full = read_image(out.textures["preserved_base_color_full"])
        assert out.textures["preserved_base_color_full"].suffix == ".png"
        assert np.array_equal(np.round(full * 65535).astype(np.uint16), rgb)
    else:
        # io.load_mesh reads 16-bit RGB maps through PIL, which keeps the high bytes only.
        assert np.array_equal(glb, _u8(mesh.texture)) and np.array_equal(glb, (rgb >> 8).astype(np.uint8))


def test_vertex_color_and_constant_sources(tmp_path):
    box = objects.rounded_box(resolution=8)
    colors = _linear_field(box.vertices)(box.vertices)
    painted = TexturedMesh(box.vertices, box.faces, vertex_colors=colors, roughness=0.3, metallic=0.2)
    v, f, _ = _split_patch(box.vertices, box.faces, box.vertices[0], 0.3)
    reg = texture_regions(v, f, painted)
    baked = bake_new_region(v, f[reg.new_faces], lambda p: transfer_colors(p, painted), 64, 2)
    out = export_glb(tmp_path / "vc.glb", v, f, reg, painted, baked.uv, baked.image, bake_size=128)
    pres = load_glb_parts(out.path)["preserved"]
    # The preserved part was baked from its vertex colours (roughness/metallic in the texture).
    got = sample_texture(pres.texture, pres.uv)
    want = _linear_field(box.vertices)(pres.vertices.astype(np.float64))
    assert np.abs(got - want).max() < 0.02
    # constant roughness/metallic are written as the factors, with no texture (viewers that read only
    # factors show the same material)
    assert pres.metallic_roughness is None and (pres.roughness, pres.metallic) == pytest.approx((0.3, 0.2))

    plain = TexturedMesh(box.vertices, box.faces, roughness=0.25, metallic=0.5)
    out = export_glb(tmp_path / "c.glb", v, f, texture_regions(v, f, plain), plain, baked.uv, baked.image)
    parts = load_glb_parts(out.path)
    for part in parts.values():
        # Constant roughness/metallic: exact factors and no metallic-roughness texture.
        assert (part.roughness, part.metallic) == (0.25, 0.5) and part.metallic_roughness is None
    assert np.array_equal(_u8(parts["preserved"].texture), np.full((4, 4, 3), _u8(GREY)))


def test_export_bad_inputs(cube_union, tmp_path):
    cube, r, reg = cube_union
    baked = bake_new_region(r.vertices, r.faces[reg.new_faces], _linear_field(r.vertices), 32, 2)
    args = (r.vertices, r.faces, reg, cube)
    with pytest.raises(TextureDataError, match="new_uv and new_base_color"):
        export_glb(tmp_path / "a.glb", *args)
    with pytest.raises(TextureDataError, match="per corner"):
        export_glb(tmp_path / "a.glb", *args, baked.uv[:-1], baked.image)
    with pytest.raises(TextureDataError, match="NaN"):
        export_glb(tmp_path / "a.glb", *args, baked.uv, np.full((8, 8, 3), np.nan))
    with pytest.raises(TextureDataError, match=r"\(H, W, 3 or 5\)"):
        export_glb(tmp_path / "a.glb", *args, baked.uv, baked.image[..., :2])
    with pytest.raises(TextureDataError, match=".glb"):
        export_glb(tmp_path / "a.gltf", *args, baked.uv, baked.image)
    with pytest.raises(TextureDataError, match="texture_format"):
        export_glb(tmp_path / "a.glb", *args, baked.uv, baked.image, texture_format="jpeg")
    with pytest.raises(TextureDataError, match="regions must be"):
        export_glb(tmp_path / "a.glb", r.vertices, r.faces[:-1], reg, cube, baked.uv, baked.image)
    no_uv = TexturedMesh(cube.vertices, cube.faces, texture=cube.texture)
    with pytest.raises(TextureDataError, match="no UVs"):
        export_glb(tmp_path / "a.glb", r.vertices, r.faces, reg, no_uv, baked.uv, baked.image)
    assert not list(tmp_path.iterdir())                                  # nothing half-written


# ----------------------------------------------------------------------------
#  Shared meshes
# ----------------------------------------------------------------------------

def test_spot_insertion_export(shared_meshes, tmp_path):
    spot = load_mesh(shared_meshes / "spot" / "spot_triangulated.obj")
    v, f = clean_mesh(spot.vertices, spot.faces)
    at = procedural.surface_point(v, f, direction=(0.0, 1.0, 0.3))
    region = procedural.place_primitive("cylinder", v, f, at, 0.15 * np.linalg.norm(v.max(0) - v.min(0)))
    r = boolean_merge((spot.vertices, spot.faces), region.mesh(sections=24), "union", check_self_intersections=False)
    reg = texture_regions(r.vertices, r.faces, spot)
    assert len(reg.preserved_faces) > 0.9 * len(spot.faces) and len(reg.new_faces) > 0
    baked = bake_new_region(r.vertices, r.faces[reg.new_faces], lambda p: transfer_colors(p, spot, pbr=True), 128)
    out = export_glb(tmp_path / "spot.glb", r.vertices, r.faces, reg, spot, baked.uv, baked.image)
    back = load_glb_parts(out.path)
    source = read_image(shared_meshes / "spot" / "spot_texture.png")[..., :3]
    assert np.array_equal(_u8(back["preserved"].texture), _u8(source))
    rows = np.arange(len(reg.preserved_faces))[:, None]
    want_uv = corner_uv(spot, reg.original_faces)[rows, reg.corner_map]   # includes Spot's u < 0
    assert np.abs(back["preserved"].uv[back["preserved"].faces] - want_uv).max() < 1e-6
    assert render_glb(out.path, resolution=24, spp=2).mean() > 0.05


def test_avocado_patch_export(shared_meshes, tmp_path):
    # Avocado is open (not watertight), so no Boolean: a split patch stands in for a re-meshed band.
    avocado = load_mesh(shared_meshes / "avocado" / "Avocado.gltf")
    diag = np.linalg.norm(avocado.vertices.max(0) - avocado.vertices.min(0))
    v, f, n_split = _split_patch(avocado.vertices, avocado.faces, avocado.vertices[0], 0.15 * diag)
    reg = texture_regions(v, f, avocado)
    assert len(reg.new_faces) == 3 * n_split > 0
    field = lambda p: transfer_colors(p, avocado, pbr=True)  # noqa: E731
    baked = bake_new_region(v, f[reg.new_faces], field, 256)
    out = export_glb(tmp_path / "avocado.glb", v, f, reg, avocado, baked.uv, baked.image)
    back = load_glb_parts(out.path)
    assert np.array_equal(_u8(back["preserved"].texture), _u8(avocado.texture))
    assert (back["preserved"].roughness, back["preserved"].metallic) == (1.0, 1.0)  # glTF defaults carried
    new = back["new"]
    centroids = v[f[reg.new_faces]].mean(1)
    got = sample_texture(new.texture, baked.uv.mean(1))
    # The source texture has detail finer than the bake's texels: compare loosely.
    assert np.median(np.abs(got - field(centroids)[:, :3]).max(1)) < 0.05
    assert render_glb(out.path, resolution=24, spp=2).mean() > 0.02


def test_slivers_sample_the_colour_beside_them_and_constants_stay_factors():
    """xatlas leaves (near-)zero-area faces without a chart, all corners on the atlas' first texel:
    they sampled the background (an error of 0.25 on this field before), and that one empty texel
    made a constant roughness a texture with factor 1.0. They now sample their neighbour's texel."""
    from cm_mitsuba.texture.export import pbr_factors

    box = objects.rounded_box(resolution=6)
    v, f = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)
    a, b, c = f[10]
    other = next(i for i, t in enumerate(f) if i != 10 and a in t and b in t)
    x = next(q for q in f[other] if q not in (a, b))
    k = len(v)                                # a vertex on edge (a, b), a millionth of it from a
    v = np.vstack([v, v[a] + 1e-6 * (v[b] - v[a])])
    f = f.copy()
    f[10], f[other] = [k, b, c], [b, k, x]
    f = np.vstack([f, [[a, k, c], [k, a, x]]])            # the two slivers; still closed
    field = lambda p: np.c_[0.5 * p + 0.5, np.full(len(p), 0.6), np.zeros(len(p))]  # noqa: E731
    baked = bake_new_region(v, f, field, 128, 4)
    err = np.abs(sample_texture(baked.image, baked.uv.mean(axis=1))[:, :3] - field(v[f].mean(axis=1))[:, :3])
    assert err.max() < 0.06                                   # measured 0.028 (the neighbour's centroid)
    mr = np.concatenate([np.zeros_like(baked.image[..., :1]), baked.image[..., 3:5]], axis=2)
    image, rough, metal = pbr_factors(mr, baked.uv, 1.0, 1.0)
    assert image is None and (rough, metal) == pytest.approx((0.6, 0.0))


def test_structural_check_finds_a_constant_channel_under_a_factor_of_one(cube_union, tmp_path, monkeypatch):
    """A roughness of 0.6 everywhere, written as a texture under roughnessFactor 1.0, is what a
    viewer that ignores the texture shows as fully rough: the GLB check names it, so an exporter
    that wrote it fails instead of putting the file in place; the exporter's own file (the
    constant as the factor) passes."""
    from cm_mitsuba.errors import Failure
    from cm_mitsuba.io.glb import constant_channel_problems, glb_problems
    from cm_mitsuba.texture import export

    cube, r, reg = cube_union
    field = lambda p: np.c_[0.5 * p + 0.5, np.full(len(p), 0.6), np.zeros(len(p))]  # noqa: E731
    baked = bake_new_region(r.vertices, r.faces[reg.new_faces], field, 128)
    flat = TexturedMesh(cube.vertices, cube.faces, uv=cube.uv, uv_faces=cube.uv_faces, texture=cube.texture)
    good = export_glb(tmp_path / "good.glb", r.vertices, r.faces, reg, flat, baked.uv, baked.image)
    assert glb_problems(good.path) == [] and constant_channel_problems(good.path) == []
    # An original whose own texture is constant under factors of 1 is written with the factors too.
    constant = TexturedMesh(cube.vertices, cube.faces, uv=cube.uv, uv_faces=cube.uv_faces, texture=cube.texture,
                            metallic_roughness=np.full_like(cube.texture, 0.6), roughness=1.0, metallic=1.0)
    theirs = export_glb(tmp_path / "theirs.glb", r.vertices, r.faces, reg, constant, baked.uv, baked.image)
    preserved = load_glb_parts(theirs.path)["preserved"]
    assert (preserved.roughness, preserved.metallic) == pytest.approx((0.6, 0.6), abs=1e-6)
    assert constant_channel_problems(theirs.path) == []
    monkeypatch.setattr(export, "pbr_factors", lambda image, uv, rough, metal: (image, rough, metal))
    with pytest.raises(Failure, match="roughness 0.6 everywhere .* write roughnessFactor 0.6"):
        export_glb(tmp_path / "bad.glb", r.vertices, r.faces, reg, flat, baked.uv, baked.image)
    assert not (tmp_path / "bad.glb").exists()


def test_surface_that_is_the_originals_shades_with_its_normals(tmp_path):
    """The GLB's normals: M_o's own at the preserved faces (the file's where it has them), M_o's
    interpolated ones on new surface lying on M_o (re-made faces a few degrees off, whose own
    normals shaded a darker ring beside the material boundary), the fused mesh's own where the new
    surface leaves M_o."""
    import trimesh

    from cm_mitsuba.mesh.core import vertex_normals
    from cm_mitsuba.texture.export import shading_normals
    from cm_mitsuba.texture.regions import closest_surface_points

    ball = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(ball.vertices, np.float64), np.asarray(ball.faces, np.int64)
    cap = np.flatnonzero(v[f].mean(axis=1)[:, 2] > 0.75)
    fv, ff = trimesh.remesh.subdivide(v, f, face_index=cap)     # midpoints on M_o's flat faces
    fv = np.array(fv)
    top = len(v) + int(np.argmax(fv[len(v):, 2]))
    fv[top] *= 1.1                                             # one new vertex well off M_o
    rng = np.random.default_rng(0)
    authored = vertex_normals(v, f) + 0.05 * rng.normal(size=v.shape)
    authored /= np.linalg.norm(authored, axis=1, keepdims=True)
    for file_normals in (None, authored):
        original = TexturedMesh(v, f, normals=file_normals)
        theirs = vertex_normals(v, f) if file_normals is None else file_normals
        regions = texture_regions(fv, ff, original)
        assert len(regions.new_faces) == 4 * len(cap)
        n = shading_normals(fv, ff, regions, original, within=0.002 * 2 * np.sqrt(3))
        own = vertex_normals(fv, ff)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
        kept = np.unique(ff[regions.preserved_faces])
        np.testing.assert_array_equal(n[kept], theirs[kept])      # exactly M_o's, even at the boundary
        new = np.setdiff1d(np.unique(ff[regions.new_faces]), np.r_[kept, top])
        # what M_o's surface shows at those points: its normals interpolated across its faces
        face, bary, _ = closest_surface_points(fv[new], v, f)
        expected = np.einsum("nk,nkc->nc", bary, theirs[f[face]])
        expected /= np.linalg.norm(expected, axis=1, keepdims=True)
        angle = lambda a, b: np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1, 1)))  # noqa: E731
        away = ~np.isin(new, ff[np.any(ff == top, axis=1)])      # not beside the raised vertex
        assert angle(own[new[away]], expected[away]).max() > 1.0  # the re-made faces' own normals differ
        assert angle(n[new[away]], expected[away]).max() < 1e-4
        assert angle(n[top:top + 1], own[top:top + 1])[0] < 1e-4  # off M_o: its own

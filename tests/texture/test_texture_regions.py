"""Preserved/new face split, colour transfer from textured meshes, projection of a reference image."""
from __future__ import annotations

import numpy as np
import pytest

from cm_mitsuba.mesh import objects
from cm_mitsuba.edit import shapes as procedural
from cm_mitsuba.geometry.boolean import ORIGINAL, REGION, boolean_merge
from cm_mitsuba.render.cameras import View
from cm_mitsuba.io.files import load_mesh
from cm_mitsuba.mesh.objects import TexturedMesh
from cm_mitsuba.texture.regions import (GREY, TextureDataError, corner_uv, project_reference_image,
                                        sample_texture, texture_regions, transfer_colors)


def _quantised_cube() -> TexturedMesh:
    """The textured cube with 8-bit texels, as a PNG-textured file would load."""
    cube = objects.textured_rounded_cube(resolution=16, texture_size=64)
    cube.texture = np.round(cube.texture * 255).astype(np.float32) / 255.0
    return cube


@pytest.fixture(scope="module")
def cube_union():
    cube = _quantised_cube()
    at = procedural.surface_point(cube.vertices, cube.faces, direction=(0.3, 0.4, 1.0))
    region = procedural.place_primitive("cylinder", cube.vertices, cube.faces, at, 0.5).mesh(sections=24)
    return cube, boolean_merge((cube.vertices, cube.faces), region, "union")


# ----------------------------------------------------------------------------
#  texture_regions
# ----------------------------------------------------------------------------

def test_regions_split_matches_boolean_provenance(cube_union):
    cube, r = cube_union
    before = (r.vertices.copy(), r.faces.copy())
    reg = texture_regions(r.vertices, r.faces, cube)
    assert np.array_equal(before[0], r.vertices) and np.array_equal(before[1], r.faces)
    assert len(reg.preserved_faces) > 0 and "preserved=" in repr(reg)
    assert np.array_equal(np.sort(np.r_[reg.preserved_faces, reg.new_faces]), np.arange(len(r.faces)))
    # Independent check through the Boolean's index provenance: an ORIGINAL face all of
    # whose corners are surviving M_o vertices that form an M_o face.
    src = r.original_index[r.faces]
    orig_keys = {tuple(sorted(f)) for f in cube.faces.tolist()}
    expected = [i for i, (s, k) in enumerate(zip(r.face_source, src))
                if s == ORIGINAL and (k >= 0).all() and tuple(sorted(k)) in orig_keys]
    assert np.array_equal(reg.preserved_faces, expected)
    # Every region face and every face the Boolean cut is new.
    assert set(np.flatnonzero(r.face_source == REGION)) <= set(reg.new_faces)
    assert (r.face_source[reg.new_faces] == ORIGINAL).sum() > 0
    # Corners map onto the original face's corners bit for bit.
    rows = np.arange(len(reg.preserved_faces))[:, None]
    got = r.vertices[r.faces[reg.preserved_faces]]
    want = cube.vertices[cube.faces[reg.original_faces][rows, reg.corner_map]]
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))


def test_regions_by_position_not_index(cube_union):
    cube, r = cube_union
    reg = texture_regions(r.vertices, r.faces, cube)
    rotated = texture_regions(r.vertices, np.roll(r.faces, 1, axis=1), cube)
    assert np.array_equal(rotated.original_faces, reg.original_faces)
    # np.roll by 1 puts old corner k - 1 at corner k.
    assert np.array_equal((reg.corner_map - rotated.corner_map) % 3, np.ones_like(reg.corner_map))
    # UV-seam splits of the original (per-vertex UV layout) change indices, not positions.
    v, f, uv = cube.per_vertex_uv()
    split = texture_regions(r.vertices, r.faces, TexturedMesh(v, f, uv=uv, texture=cube.texture))
    assert np.array_equal(split.preserved_faces, reg.preserved_faces)
    assert np.array_equal(split.original_faces, reg.original_faces)  # faces keep their order
    # Flipped winding is a different face; one ulp of motion makes a face new.
    assert len(texture_regions(r.vertices, r.faces[:, ::-1], cube).preserved_faces) == 0
    moved = r.vertices.copy()
    k = r.faces[reg.preserved_faces[0], 0]
    moved[k] = np.nextafter(moved[k], np.inf)
    assert len(texture_regions(moved, r.faces, cube).preserved_faces) < len(reg.preserved_faces)


# ----------------------------------------------------------------------------
#  Texture lookups and transfer
# ----------------------------------------------------------------------------

def test_sample_texture_conventions():
    img = np.arange(4 * 3, dtype=np.float32).reshape(4, 3, 1)
    centre = lambda row, col: [(col + 0.5) / 3, 1 - (row + 0.5) / 4]  # noqa: E731
    got = sample_texture(img, np.array([centre(0, 0), centre(3, 2), centre(1, 1)]))
    assert np.allclose(got[:, 0], [0, 11, 4])                       # v up: v near 1 is row 0
    mid = sample_texture(img, np.array([[1.0 / 3, 1 - 0.5 / 4]]))    # between cols 0 and 1 of row 0
    assert np.isclose(mid[0, 0], 0.5)
    edge = np.array([[0.0, 1 - 0.5 / 4]])
    assert np.isclose(sample_texture(img, edge, "repeat")[0, 0], 1.0)  # wraps to col 2: (0 + 2) / 2
    assert np.isclose(sample_texture(img, edge, "clamp")[0, 0], 0.0)
    with pytest.raises(TextureDataError, match="wrap"):
        sample_texture(img, edge, "mirror")


def test_transfer_reproduces_texels(cube_union):
    cube, _ = cube_union
    h, w = cube.texture.shape[:2]
    tri_uv = corner_uv(cube)
    centroid = tri_uv.mean(1)
    col = np.floor(centroid[:, 0] * w).astype(int)
    row = np.floor((1 - centroid[:, 1]) * h).astype(int)
    target = np.stack([(col + 0.5) / w, 1 - (row + 0.5) / h], axis=1)
    # Barycentrics of the texel centre in each face's UV triangle; keep faces that contain it.
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    m = np.stack([b - a, c - a], axis=2)
    lb, lc = np.linalg.solve(m, (target - a)[..., None])[..., 0].T
    bary = np.stack([1 - lb - lc, lb, lc], axis=1)
    inside = bary.min(1) > 1e-3
    points = (bary[inside, :, None] * cube.vertices[cube.faces[inside]]).sum(1)
    got = transfer_colors(points, cube)
    assert inside.sum() > 500 and got.shape == (inside.sum(), 3) and got.dtype == np.float32
    assert np.abs(got - cube.texture[row[inside], col[inside]]).max() < 1e-5
    # Points pushed off the surface read the colour of their closest surface point.
    normal = np.cross(cube.vertices[cube.faces[inside, 1]] - cube.vertices[cube.faces[inside, 0]],
                      cube.vertices[cube.faces[inside, 2]] - cube.vertices[cube.faces[inside, 0]])
    lifted = points + 1e-3 * normal / np.linalg.norm(normal, axis=1, keepdims=True)
    assert np.abs(transfer_colors(lifted, cube) - got).max() < 1e-4


def test_transfer_vertex_colors_constants_and_pbr():
    box = objects.rounded_box(resolution=6)
    colors = np.random.default_rng(0).uniform(size=(len(box.vertices), 3)).astype(np.float32)
    painted = TexturedMesh(box.vertices, box.faces, vertex_colors=colors, roughness=0.3, metallic=0.7)
    assert np.allclose(transfer_colors(box.vertices, painted), colors, atol=1e-6)
    pbr = transfer_colors(box.vertices[:5], painted, pbr=True)
    assert pbr.shape == (5, 5) and np.allclose(pbr[:, 3:], [0.3, 0.7])
    assert np.allclose(transfer_colors(box.vertices[:4], TexturedMesh(box.vertices, box.faces)), GREY)
    # A metallic-roughness texture: G x roughnessFactor, B x metallicFactor.
    cube = objects.textured_rounded_cube(resolution=4, texture_size=16)
    mr = np.zeros_like(cube.texture)
    mr[..., 1], mr[..., 2] = 0.5, 0.25
    cube.metallic_roughness, cube.roughness, cube.metallic = mr, 0.8, 1.0
    assert np.allclose(transfer_colors(cube.vertices[:6], cube, pbr=True)[:, 3:], [0.4, 0.25])


def test_transfer_bad_inputs():
    cube = objects.textured_rounded_cube(resolution=4, texture_size=16)
    no_uv = TexturedMesh(cube.vertices, cube.faces, texture=cube.texture)
    with pytest.raises(TextureDataError, match="no UVs"):
        transfer_colors(cube.vertices[:3], no_uv)
    with pytest.raises(TextureDataError, match=r"\(N, 3\)"):
        transfer_colors(cube.vertices[:, :2], cube)
    with pytest.raises(TextureDataError, match="NaN"):
        transfer_colors(np.full((2, 3), np.nan), cube)
    with pytest.raises(TypeError, match="TexturedMesh"):
        transfer_colors(cube.vertices[:3], (cube.vertices, cube.faces))


def test_transfer_on_spot(shared_meshes):
    spot = load_mesh(shared_meshes / "spot" / "spot_triangulated.obj")
    bary = np.array([0.2, 0.3, 0.5])
    points = (bary[None, :, None] * spot.vertices[spot.faces]).sum(1)
    want = sample_texture(spot.texture, (bary[None, :, None] * corner_uv(spot)).sum(1))
    err = np.abs(transfer_colors(points, spot) - want).max(1)
    assert np.quantile(err, 0.99) < 1e-5


# ----------------------------------------------------------------------------
#  Projection of the reference image
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("view", [View((0.3, 2.0, -3.0), (0.1, 0.0, 0.2), (0, 1, 0), 40.0, 48, 32),
                                  View((0.3, 2.0, -3.0), (0.1, 0.0, 0.2), (0.2, 1, 0), 40.0, 30, 44,
                                       crop=(5, 7, 20, 30))])
def test_projection_matches_mitsuba_camera(view):
    import mitsuba as mi

    w, h = (view.crop[2], view.crop[3]) if view.crop else (view.width, view.height)
    rows, cols = np.mgrid[0:h, 0:w]
    pos = np.stack([(cols.ravel() + 0.5) / w, (rows.ravel() + 0.5) / h], axis=1)
    ray, _ = view.sensor().sample_ray(0.0, 0.5, mi.Point2f(pos[:, 0], pos[:, 1]), mi.Point2f(0.5, 0.5))
    d = np.array(ray.d).reshape(3, -1).T
    t = np.random.default_rng(0).uniform(1.0, 5.0, len(d))
    points = np.asarray(view.origin) + t[:, None] * d
    code = np.stack([cols, rows, np.zeros_like(rows)], axis=2).astype(np.float32)  # pixel -> its indices
    colors, visible = project_reference_image(points, -d, code, view)
    assert visible.all()
    assert np.abs(colors[:, 0] - cols.ravel()).max() < 1e-2 and np.abs(colors[:, 1] - rows.ravel()).max() < 1e-2
    _, back = project_reference_image(points, d, code, view)
    assert not back.any()                                             # normals facing away


def test_projection_occlusion():
    view = View((0.0, 0.0, -4.0), (0.0, 0.0, 0.0), (0, 1, 0), 40.0, 16, 16)
    box = objects.rounded_box((1.0, 1.0, 1.0), radius=0.2, resolution=4)
    points = np.array([[0.0, 0.0, -0.5], [0.0, 0.0, 0.5]])          # front and back of the box
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])         # both facing the camera
    image = np.ones((16, 16, 3), np.float32)
    _, seen = project_reference_image(points, normals, image, view)
    assert seen.all()
    colors, seen = project_reference_image(points, normals, image, view, occluder=(box.vertices, box.faces))
    assert seen.tolist() == [True, False] and np.allclose(colors[1], 0.0)
    with pytest.raises(TextureDataError, match="image must be"):
        project_reference_image(points, normals, np.ones((8, 8, 3)), view)

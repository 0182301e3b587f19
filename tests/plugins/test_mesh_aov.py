"""cm_mesh_aov against an analytic sphere: normals, depth, coverage, mask, gradients."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from cm_mitsuba.mesh.core import to_mitsuba, vertex_normals
from cm_mitsuba.plugins.mesh_aov import split_aovs
from xml_scenes import sensor_xml

RES = 48
EYE = np.array([0.3, 0.2, 4.0])
FOV = 40.0
SUB = 8  # analytic supersampling per pixel side


def sensor_dict(spp: int = 16) -> dict:
    return {"type": "perspective", "fov": FOV,
            "to_world": mi.ScalarTransform4f().look_at(origin=EYE.tolist(), target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "stratified", "sample_count": spp}}


def icosphere(subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions)
    return np.asarray(m.vertices), np.asarray(m.faces)


def sphere_scene(mask_attribute: str = "", smooth: bool = True, **attrs) -> mi.Scene:
    v, f = icosphere()
    mesh = to_mitsuba(v, f, vertex_normals=vertex_normals(v, f) if smooth else None, **attrs)
    return mi.load_dict({"type": "scene", "sensor": sensor_dict(), "mesh": mesh,
                         "integrator": {"type": "cm_mesh_aov", "mask_attribute": mask_attribute}})


def render_aovs(scene: mi.Scene, params=None, seed: int = 0) -> dict[str, np.ndarray]:
    img = mi.render(scene, params, seed=seed)
    return {k: np.asarray(x) for k, x in split_aovs(img, scene.integrator().aov_names()).items()}


def analytic_sphere(scene: mi.Scene) -> dict[str, np.ndarray]:
    """Per-pixel means over SUB² sub-pixel rays of the unit sphere's coverage, depth and normal."""
    sensor = scene.sensors()[0]
    iy, ix, sy, sx = np.meshgrid(np.arange(RES), np.arange(RES), np.arange(SUB), np.arange(SUB), indexing="ij")
    u = ((ix + (sx + 0.5) / SUB) / RES).ravel()
    w = ((iy + (sy + 0.5) / SUB) / RES).ravel()
    ray, _ = sensor.sample_ray(0.0, 0.0, mi.Point2f(u, w), mi.Point2f(0.5))
    o, d = np.asarray(ray.o).T.astype(np.float64), np.asarray(ray.d).T.astype(np.float64)
    b = np.sum(o * d, 1)
    disc = b * b - (np.sum(o * o, 1) - 1.0)
    hit = disc > 0
    t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), 0.0)
    p = o + t[:, None] * d
    shape = (RES, RES, SUB * SUB)
    cov = hit.reshape(shape).mean(-1)
    # Fully covered pixels one pixel away from the limb, where the inscribed
    # polyhedron also covers them completely.
    inside = ndimage.binary_erosion(cov == 1)
    return {"coverage": cov, "inside": inside, "depth": t.reshape(shape).mean(-1),
            "normal": np.where(hit[:, None], p, 0).reshape(shape + (3,)).mean(2),
            "x": np.where(hit, p[:, 0], 0).reshape(shape).mean(-1)}


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))


@pytest.fixture(scope="module")
def truth() -> dict[str, np.ndarray]:
    return analytic_sphere(sphere_scene())


@pytest.mark.parametrize("smooth, max_deg", [(True, 1.5), (False, 4.0)])
def test_normals_depth_coverage_match_analytic_sphere(truth, smooth, max_deg):
    aov = render_aovs(sphere_scene(smooth=smooth))
    inside = truth["inside"]
    assert inside.sum() > 300
    err = angle_deg(aov["normal"][inside], truth["normal"][inside])
    assert err.max() < max_deg and np.median(err) < max_deg / 3
    # The inscribed polyhedron sits up to ~1e-3 inside the sphere, more along grazing rays.
    depth_err = np.abs(aov["depth"][inside, 0] - truth["depth"][inside])
    assert depth_err.max() < 1.5e-2 and np.median(depth_err) < 2e-3
    cov = aov["coverage"][..., 0]
    assert np.all(cov[truth["coverage"] == 0] == 0) and np.all(cov[inside] == 1)
    assert abs(cov.sum() - truth["coverage"].sum()) < 0.01 * truth["coverage"].sum()
    assert np.all(aov["mask"] == 0)  # no mask attribute named


@pytest.mark.parametrize("kind", ["vertex", "face"])
def test_mask_attribute_marks_half_the_sphere(truth, kind):
    v, f = icosphere()
    if kind == "vertex":
        attrs = {"vertex_attributes": {"mask": (v[:, 0] > 0).astype(float)}}
    else:
        attrs = {"face_attributes": {"mask": (v[f].mean(1)[:, 0] > 0).astype(float)}}
    aov = render_aovs(sphere_scene(f"{kind}_mask", **attrs))
    mask = aov["mask"][..., 0]
    inside = truth["inside"]
    x = truth["x"]
    # Away from the seam (one ring of triangles blends it), the mask is the x > 0 half.
    assert np.allclose(mask[inside & (x > 0.15)], 1, atol=1e-5)
    assert np.allclose(mask[inside & (x < -0.15)], 0, atol=1e-5)
    assert (inside & (x > 0.15)).sum() > 100 and (inside & (x < -0.15)).sum() > 100


def test_unknown_mask_attribute_is_a_clear_error():
    v, _ = icosphere()
    scene = sphere_scene("vertex_mak", vertex_attributes={"mask": np.ones(len(v))})
    with pytest.raises(RuntimeError) as info:  # mi.render wraps the integrator's error
        mi.render(scene)
    assert isinstance(info.value.__cause__, ValueError)
    assert "vertex_mak" in str(info.value.__cause__) and "vertex_mask" in str(info.value.__cause__)
    scene = sphere_scene("mask")
    with pytest.raises(ValueError, match="start with 'vertex_' or 'face_'"):
        scene.integrator().render(scene)


def write_ply(path, v: np.ndarray, f: np.ndarray, vertex_mask: np.ndarray) -> None:
    """ASCII PLY with a one-channel vertex property ``mask_x`` (Mitsuba loads it as ``vertex_mask``)."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
             "property float z", "property float mask_x", f"element face {len(f)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [f"{a:.7f} {b:.7f} {c:.7f} {m:.1f}" for (a, b, c), m in zip(v, vertex_mask)]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def test_xml_scene_with_ply_mask(tmp_path, truth):
    v, f = icosphere()
    write_ply(tmp_path / "sphere.ply", v, f, (v[:, 0] > 0).astype(float))
    (tmp_path / "scene.xml").write_text(f"""<scene version="3.0.0">
    <integrator type="cm_mesh_aov"><string name="mask_attribute" value="vertex_mask"/></integrator>
    {sensor_xml(EYE, FOV, RES, "stratified", 16)}
    <shape type="ply"><string name="filename" value="{tmp_path / 'sphere.ply'}"/></shape>
</scene>""")
    scene = mi.load_file(str(tmp_path / "scene.xml"))
    aov = render_aovs(scene)
    inside = truth["inside"]
    assert angle_deg(aov["normal"][inside], truth["normal"][inside]).max() < 1.5
    assert np.abs(aov["depth"][inside, 0] - truth["depth"][inside]).max() < 1.5e-2
    assert np.all(aov["coverage"][truth["coverage"] == 0] == 0)
    assert np.allclose(aov["mask"][inside & (truth["x"] > 0.15), 0], 1, atol=1e-5)
    assert np.allclose(aov["mask"][inside & (truth["x"] < -0.15), 0], 0, atol=1e-5)


@pytest.mark.parametrize("motion, aov", [("scale", "depth"), ("translate_z", "depth"), ("stretch_y", "normal")])
def test_interior_gradient_matches_central_differences(truth, motion, aov):
    """AD through vertex positions (and the vertex normals recomputed from them) equals FD."""
    scene = sphere_scene()
    params = mi.traverse(scene)
    v0 = mi.Point3f(dr.unravel(mi.Point3f, params["mesh.vertex_positions"]))
    # Interior pixels stay fully covered for every perturbation used below.
    interior = mi.TensorXf(truth["inside"][..., None].astype(np.float32))
    channel = 0 if aov == "depth" else 1

    def loss_at(theta: mi.Float) -> mi.TensorXf:
        if motion == "scale":
            v = v0 * theta
        elif motion == "translate_z":
            v = v0 + mi.Vector3f(0, 0, theta - 1)
        else:
            v = mi.Point3f(v0.x, v0.y * theta, v0.z)
        params["mesh.vertex_positions"] = dr.ravel(v)
        params.update()
        img = split_aovs(mi.render(scene, params, seed=3), scene.integrator().aov_names())[aov]
        return dr.sum(img[:, :, channel:channel + 1] * interior, axis=None)

    theta = mi.Float(1.0)
    dr.enable_grad(theta)
    dr.backward(loss_at(theta))
    grad = dr.grad(theta)[0]
    eps = 1e-2
    with dr.suspend_grad():
        # A 0-d tensor must be read through .array: indexing it aborts Dr.Jit 1.5.
        fd = (loss_at(mi.Float(1 + eps)).array[0] - loss_at(mi.Float(1 - eps)).array[0]) / (2 * eps)
    assert abs(grad) > 10
    assert abs(grad - fd) < 0.03 * abs(fd), (grad, fd)

"""SDFGrid (cm_mitsuba.fields.sdfgrid) and the cm_sdf_normal sphere-tracing integrator."""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
import drjit as dr
import mitsuba as mi
from scipy.ndimage import binary_erosion

from cm_mitsuba.fields.sdfgrid import SDFGrid, eikonal_loss
from cm_mitsuba.plugins.sdf_normal import SDFNormalIntegrator, integrator_dict, outputs
from xml_scenes import sensor_xml

KEY = "integrator.grid"


def sphere_sdf(center, radius):
    return lambda p: np.linalg.norm(p - np.asarray(center), axis=1) - radius


def torus_sdf(p, major=0.55, minor=0.25):
    q = np.stack([np.hypot(p[:, 0], p[:, 2]) - major, p[:, 1]], axis=1)
    return np.linalg.norm(q, axis=1) - minor


def sensor(origin, target, size=48, fov=45.0) -> dict:
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin, target, [0, 1, 0]),
            "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1}}


def render_sdf(grid: SDFGrid, cam: dict, **options) -> dict[str, np.ndarray]:
    scene = mi.load_dict({"type": "scene", "sensor": cam, "integrator": integrator_dict(grid, **options)})
    return {k: v.numpy() for k, v in outputs(mi.render(scene, seed=0)).items()}


def render_aov(shape: dict, cam: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mitsuba's own shading normals, coverage and depth of ``shape`` for the same rays."""
    scene = mi.load_dict({"type": "scene", "sensor": cam, "shape": shape,
                          "integrator": {"type": "aov", "aovs": "nn:sh_normal,dd:depth"}})
    img = mi.render(scene, seed=0).numpy()
    normal = img[..., :3]
    return normal, np.linalg.norm(normal, axis=-1) > 0.5, img[..., 3]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


# ---------------------------------------------------------------- SDFGrid


def test_grid_layout_eval_and_files(tmp_path):
    lo, hi = (-2.0, -1.0, 0.5), (3.0, 2.0, 2.5)
    grid = SDFGrid.from_function(lambda p: p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2], (6, 5, 4), lo, hi)
    assert grid.shape == (4, 5, 6) and grid.resolution == (6, 5, 4)
    values = grid.to_numpy()
    # Node [k, j, i] sits at bbox_min + (i, j, k) * voxel_size, on the box faces at the ends.
    assert values[0, 0, 0] == pytest.approx(-2 - 10 + 50, abs=1e-4)
    assert values[-1, -1, -1] == pytest.approx(3 + 20 + 250, abs=1e-4)
    # Trilinear reproduces a linear field anywhere; outside the box reads the nearest box point.
    p = np.array([[0.3, 0.1, 1.7], [-1.9, 1.99, 0.6], [9.0, 0.0, 1.0]])
    expected = np.clip(p, lo, hi) @ np.array([1.0, 10.0, 100.0])
    assert np.allclose(grid.eval(mi.Point3f(p.T.astype(np.float32))).numpy(), expected, atol=1e-3)
    g = np.array(grid.gradient(mi.Point3f(p.T.astype(np.float32))).numpy()).T
    assert np.allclose(g, [1, 10, 100], rtol=1e-3)  # one-sided differences at the faces stay exact

    grid.save(tmp_path / "g.vol")
    assert np.array_equal(np.array(mi.VolumeGrid(str(tmp_path / "g.vol"))), values)  # Mitsuba reads it
    back = SDFGrid.load(tmp_path / "g.vol")
    assert np.array_equal(back.to_numpy(), values) and np.allclose(back.bbox_max, hi)
    grid.save(tmp_path / "g.npy")
    assert SDFGrid.load(tmp_path / "g.npy", lo, hi).bbox_min.tolist() == list(lo)

    fine = grid.resample((11, 9, 7))  # shares every other node with the coarse grid
    assert np.allclose(fine.to_numpy()[::2, ::2, ::2], values, atol=1e-3)
    assert "resolution=(11, 9, 7)" in repr(fine)


def test_from_mesh_signed_distance():
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    grid = SDFGrid.from_mesh(mesh.vertices + 1.0, mesh.faces, 24, margin=0.25)
    assert np.allclose(grid.bbox_min, 0.25) and np.allclose(grid.bbox_max, 1.75)
    p = np.array(grid.node_positions().numpy()).T
    exact = np.linalg.norm(p - 1.0, axis=1) - 0.5
    values = grid.to_numpy().ravel()
    near = np.abs(exact) < 4 * grid.voxel_size.max()  # the exact narrow band
    assert np.abs(values[near] - exact[near]).max() < 0.01  # mesh faceting only
    # beyond it: the sign holds and the distance is never overstated (safe sphere tracing)
    assert np.all(np.sign(values[~near]) == np.sign(exact[~near]))
    assert np.all(np.abs(values) <= np.abs(exact) + 0.01)
    local = SDFGrid.from_mesh(mesh.vertices, mesh.faces, 8, bbox=((0.2, -0.3, -0.3), (0.7, 0.3, 0.3)))
    assert local.to_numpy().min() < 0 < local.to_numpy().max()  # a box cutting through the surface



def test_mesh_distance_is_the_point_mesh_distance_with_the_winding_sign():
    import igl
    import trimesh

    from cm_mitsuba.fields.sdfgrid import MeshDistance, signed_distance

    ball = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(ball.vertices, np.float64), np.asarray(ball.faces, np.int64)
    p = np.random.default_rng(0).uniform(-1.5, 1.5, (3000, 3))
    exact = np.sqrt(igl.point_mesh_squared_distance(p, v, f)[0])
    r = np.linalg.norm(p, axis=1)
    inside, outside = r < 0.9, r > 1.05      # clear of the faceted surface
    for faces in (f, f[:, ::-1]):     # an inside-out mesh keeps its inside negative, as libigl's own sign
        d = MeshDistance(v, faces)(p)
        np.testing.assert_allclose(np.abs(d), exact, rtol=0, atol=1e-12)
        assert (d[inside] < 0).all() and (d[outside] > 0).all()
    np.testing.assert_array_equal(signed_distance(v, f, p), MeshDistance(v, f)(p))
    pseudo = MeshDistance(v, f, "pseudonormal")(p)
    np.testing.assert_allclose(np.abs(pseudo), exact, atol=1e-12)
    assert (np.sign(pseudo[inside | outside]) == np.sign(MeshDistance(v, f)(p)[inside | outside])).all()
    # an open hemisphere: still the distance to the surface (libigl 2.6.3's fast-winding-number
    # signed_distance gives ~0 at its centre)
    half, centre = f[v[f].mean(axis=1)[:, 2] > 0], np.zeros((1, 3))
    assert abs(abs(MeshDistance(v, half)(centre)[0]) - np.sqrt(igl.point_mesh_squared_distance(centre, v, half)[0][0])) < 1e-12
    assert abs(MeshDistance(v, half)(centre)[0]) > 0.99
    with pytest.raises(ValueError, match="sign"):
        MeshDistance(v, f, "nearest")


def test_pseudonormal_distance_is_libigls_own_with_its_trees_built_once():
    """The pseudonormal sign from normals built once: libigl's ``signed_distance`` (which rebuilds
    its tree and normals per call) to the last bit, on points off the surface and on its faces,
    edges and corners, where the normal is the face's, the edge's or the vertex's pseudonormal."""
    import igl
    import trimesh

    from cm_mitsuba.fields.sdfgrid import MeshDistance

    rng = np.random.default_rng(3)
    for mesh in (trimesh.creation.icosphere(subdivisions=2), trimesh.creation.box(),
                 trimesh.creation.annulus(0.3, 0.6, 0.4, sections=24)):
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        tri = v[f]
        p = np.vstack([rng.normal(size=(2000, 3)) * 0.6, v, tri.mean(axis=1), tri[:, :2].mean(axis=1),
                       tri[:, :2].mean(axis=1) + 1e-3 * rng.normal(size=(len(f), 3))])
        s, _, c, n = igl.signed_distance(p, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        distance = MeshDistance(v, f, "pseudonormal")
        mine, closest, normal = distance.signed(p)
        np.testing.assert_array_equal(mine, s)
        np.testing.assert_array_equal(closest, c)
        np.testing.assert_allclose(normal, n, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(distance(p), s)


def test_eikonal_loss_and_its_gradient():
    grid = SDFGrid.from_function(sphere_sdf((0.5, 0.5, 0.5), 0.3), 32)
    assert eikonal_loss(grid).numpy()[0] < 1e-3
    assert grid.eikonal_loss(grid.sample_points(2000)).numpy()[0] < 1e-3
    scaled = SDFGrid(grid.to_numpy() * 1.5)
    assert 0.2 < eikonal_loss(scaled).numpy()[0] < 0.3  # |grad f| = 1.5 -> 0.25

    values = mi.TensorXf(scaled.values)
    dr.enable_grad(values)
    scaled.values = values
    points = np.random.default_rng(0).random((500, 3))
    loss = eikonal_loss(scaled, points)
    dr.backward(loss)
    grad = dr.grad(values).numpy()
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    direction = np.random.default_rng(1).standard_normal(scaled.shape).astype(np.float32)
    ad = float((grad * direction).sum())
    e = 1e-3
    fd = [eikonal_loss(SDFGrid(scaled.to_numpy() + s * e * direction), points).numpy()[0] for s in (1, -1)]
    assert ad == pytest.approx((fd[0] - fd[1]) / (2 * e), rel=0.02)

    # The optimisation loop of the module docstring restores |grad f| = 1.
    opt = mi.ad.Adam(lr=2e-3)
    opt["grid"] = scaled.values
    first = None
    for _ in range(30):
        scaled.values = opt["grid"]
        loss = eikonal_loss(scaled)
        first = first if first is not None else loss.numpy()[0]
        dr.backward(loss)
        opt.step()
    assert eikonal_loss(scaled).numpy()[0] < 0.5 * first


@pytest.mark.parametrize("values, bbox, error, match", [
    (np.zeros((4, 4), np.float32), None, ValueError, "shape"),
    (np.zeros((4, 4, 4, 2), np.float32), None, ValueError, "shape"),
    (np.zeros((1, 4, 4), np.float32), None, ValueError, "shape"),
    (np.zeros((4, 4, 4), np.int32), None, TypeError, "floating point"),
    (np.full((4, 4, 4), np.nan, np.float32), None, ValueError, "NaN"),
    (mi.TensorXf(np.full((4, 4, 4), np.inf, np.float32)), None, ValueError, "NaN"),
    (np.zeros((4, 4, 4), np.float32), ((0, 0, 0), (1, 0, 1)), ValueError, "bbox_min"),
    (np.zeros((4, 4, 4), np.float32), ((0, 0, 0), (1, 1)), ValueError, "bbox_max"),
])
def test_bad_grids_raise_clear_errors(values, bbox, error, match):
    with pytest.raises(error, match=match):
        SDFGrid(values, *(bbox or ()))


def test_integrator_reports_bad_input(tmp_path):
    props = mi.Properties("cm_sdf_normal")
    with pytest.raises(ValueError, match="'grid'.*'filename'"):
        SDFNormalIntegrator(props)
    props["filename"] = str(tmp_path / "missing.vol")
    with pytest.raises(ValueError, match="does not exist"):
        SDFNormalIntegrator(props)
    bad = np.zeros((4, 4, 4, 1), np.float32)
    bad[1, 2, 3] = np.nan
    props = mi.Properties("cm_sdf_normal")
    props["grid"] = mi.VolumeGrid(bad)
    with pytest.raises(ValueError, match="NaN"):
        SDFNormalIntegrator(props)
    props["grid"] = mi.VolumeGrid(bad * 0)
    props["normals"] = "analytic"
    with pytest.raises(ValueError, match="normals must be 'central'"):
        SDFNormalIntegrator(props)
    with pytest.raises(RuntimeError, match="NaN"):  # Mitsuba's parser wraps the plugin's ValueError
        mi.load_dict({"type": "cm_sdf_normal", "grid": mi.TensorXf(bad[..., 0])})


# ------------------------------------------------------------- integrator


def test_dict_and_xml_forms_render_the_same(tmp_path):
    grid = SDFGrid.from_function(torus_sdf, (24, 16, 24), (-1, -0.6, -1), (1, 0.6, 1))
    cam = sensor([0.3, 2.0, 2.6], [0, 0, 0], size=32)
    dict_img = render_sdf(grid, cam)
    assert 0.1 < dict_img["coverage"].mean() < 0.9
    volume = mi.load_dict({"type": "scene", "sensor": cam, "integrator": {
        **integrator_dict(grid), "grid": mi.VolumeGrid(grid.to_numpy()[..., None])}})
    assert np.array_equal(outputs(mi.render(volume, seed=0))["normal"].numpy(), dict_img["normal"])

    grid.save(tmp_path / "torus.vol")
    np.save(tmp_path / "torus.npy", grid.to_numpy())
    for integrator in ('<string name="filename" value="torus.vol"/>',
                       '<string name="filename" value="torus.npy"/>'
                       '<point name="bbox_min" x="-1" y="-0.6" z="-1"/><point name="bbox_max" value="1, 0.6, 1"/>'):
        (tmp_path / "scene.xml").write_text(textwrap.dedent(f"""\
            <scene version="3.0.0">
              <integrator type="cm_sdf_normal">{integrator}</integrator>
              {sensor_xml((0.3, 2, 2.6), 45, 32)}
            </scene>"""))
        xml_img = outputs(mi.render(mi.load_file(str(tmp_path / "scene.xml")), seed=0))
        for key, value in dict_img.items():
            assert np.allclose(xml_img[key].numpy(), value, atol=1e-5), key


def test_matches_mitsuba_sdfgrid(tmp_path):
    lo, hi = np.array([-1, -0.6, -1.0]), np.array([1, 0.6, 1.0])
    grid = SDFGrid.from_function(torus_sdf, (48, 32, 48), lo, hi)
    grid.save(tmp_path / "torus.vol")
    cam = sensor([0.3, 2.0, 2.6], [0, 0, 0], size=64)
    mine = render_sdf(grid, cam)
    # sdfgrid spans the unit cube mapped by to_world and reads the same (z, y, x) node layout.
    to_world = mi.ScalarTransform4f().translate(lo.tolist()).scale((hi - lo).tolist())
    normal, covered, depth = render_aov({"type": "sdfgrid", "filename": str(tmp_path / "torus.vol"),
                                         "to_world": to_world}, cam)
    ours = mine["coverage"][..., 0] > 0.5
    assert iou(ours, covered) >= 0.98
    both = ours & covered
    assert angle_deg(mine["normal"][both], normal[both]).mean() <= 3.0
    assert np.abs(mine["depth"][both, 0] - depth[both]).max() < 1e-3


def test_sphere_in_non_unit_box_is_where_it_should_be():
    center, radius = (0.5, 0.7, 0.4), 1.2
    grid = SDFGrid.from_function(sphere_sdf(center, radius), (40, 32, 24), (-2, -1.5, -1), (3, 2.5, 2))
    cam = sensor([3.0, 2.5, 6.0], [0.2, 0.4, 0.3], size=48, fov=40)
    mine = render_sdf(grid, cam)
    normal, covered, depth = render_aov({"type": "sphere", "center": list(center), "radius": radius}, cam)
    ours = mine["coverage"][..., 0] > 0.5
    assert covered.mean() > 0.2 and iou(ours, covered) >= 0.97
    both = ours & covered
    assert np.abs(mine["depth"][both, 0] - depth[both]).mean() < 0.01
    assert angle_deg(mine["normal"][both], normal[both]).mean() <= 2.0
    assert np.all(mine["normal"][~ours] == 0) and np.all(mine["depth"][~ours] == 0)


def test_gradient_matches_finite_differences():
    grid = SDFGrid.from_function(sphere_sdf((0.1, -0.1, 0.0), 0.7), 24, (-1, -1, -1), (1, 1, 1))
    cam = sensor([0.3, 0.5, 3.0], [0, 0, 0], size=32)
    # Pixel-centre rays: mi.render traces its adjoint pass with another seed, and jitter would
    # make it see other hit points than the primal pass.
    cam["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    scene = mi.load_dict({"type": "scene", "sensor": cam, "integrator": integrator_dict(grid)})
    params = mi.traverse(scene)
    base = mi.TensorXf(params[KEY])
    # A smooth direction in grid space, so every pixel's hit moves a little.
    p = np.array(grid.node_positions().numpy()).T
    direction = mi.TensorXf((np.sin(3 * p[:, 0] + 1) * np.cos(2 * p[:, 1]) + 0.5 * np.sin(4 * p[:, 2]))
                            .reshape(grid.shape).astype(np.float32))
    # Interior pixels only: silhouettes carry no gradient by design.
    coverage = outputs(mi.render(scene, params, seed=0))["coverage"].numpy()[..., 0] > 0.5
    mask = mi.TensorXf(binary_erosion(coverage, iterations=2).astype(np.float32)[..., None])
    weights = mi.TensorXf(np.array([[[0.3, -0.5, 0.8]]], np.float32))

    def losses(image):
        out = outputs(image)
        return dr.sum(out["depth"] * mask, axis=None), dr.sum(out["normal"] * weights * mask, axis=None)

    for which in range(2):  # depth, then normals
        params[KEY] = mi.TensorXf(base)
        dr.enable_grad(params[KEY])
        params.update()
        dr.backward(losses(mi.render(scene, params, seed=0))[which])
        ad = dr.sum(dr.grad(params[KEY]) * direction, axis=None).array[0]
        e = 2e-4
        values = []
        for s in (1, -1):
            params[KEY] = base + s * e * direction
            params.update()
            values.append(losses(mi.render(scene, params, seed=0))[which].array[0])
        assert ad == pytest.approx((values[0] - values[1]) / (2 * e), rel=0.02), ("depth", "normal")[which]


def test_optimiser_updates_the_integrator_grid():
    grid = SDFGrid.from_function(sphere_sdf((0, 0, 0), 0.5), 16, (-1, -1, -1), (1, 1, 1))
    scene = mi.load_dict({"type": "scene", "sensor": sensor([0, 0, 3], [0, 0, 0], size=16),
                          "integrator": integrator_dict(grid)})
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.01, params=params)
    assert list(opt.keys()) == [KEY]  # flagged differentiable, unlike sdfgrid's grid
    params.update(opt)
    depth = outputs(mi.render(scene, params, seed=0))["depth"]
    dr.backward(dr.sum(depth, axis=None))  # push the front surface back
    opt.step()
    params.update(opt)
    sdf = scene.integrator().sdf
    assert np.abs(sdf.to_numpy() - grid.to_numpy()).max() == pytest.approx(0.01, rel=1e-3)
    params[KEY] = SDFGrid(sdf.to_numpy(), sdf.bbox_min, sdf.bbox_max).resample(24).values  # coarse-to-fine
    params.update()
    assert scene.integrator().sdf.shape == (24, 24, 24)
    assert outputs(mi.render(scene, params, seed=0))["coverage"].numpy().mean() > 0.1

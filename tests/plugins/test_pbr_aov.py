"""cm_pbr: material AOVs, principled shading, and gradients to texture data."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import trimesh

from cm_mitsuba.mesh.core import to_mitsuba, vertex_normals
from cm_mitsuba.plugins.mesh_aov import split_aovs
from xml_scenes import sensor_xml

RES = 32
RED, BLUE = [0.9, 0.1, 0.05], [0.05, 0.2, 0.8]


def sensor_dict(spp: int = 4) -> dict:
    return {"type": "perspective", "fov": 40,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp}}


def lights(scale: float = 1.0) -> dict:
    return {"sun": {"type": "point", "position": [1.5, 2.0, 4.0], "intensity": {"type": "rgb", "value": [12 * scale] * 3}},
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.2 * scale] * 3}}}


def two_colour_bitmap() -> mi.Bitmap:
    """4x4 texture: left half RED, right half BLUE (linear RGB)."""
    img = np.empty((4, 4, 3), np.float32)
    img[:, :2], img[:, 2:] = RED, BLUE
    return mi.Bitmap(img)


def card_scene(base_color, roughness=0.4, metallic=0.1, light_scale=1.0, max_depth=2) -> mi.Scene:
    """A principled rectangle filling the whole view, lit by a point light and a sky."""
    return mi.load_dict({"type": "scene", "sensor": sensor_dict(),
                         "integrator": {"type": "cm_pbr", "max_depth": max_depth},
                         "card": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(2.0),
                                  "bsdf": {"type": "principled", "base_color": base_color,
                                           "roughness": roughness, "metallic": metallic}},
                         **lights(light_scale)})


def render(scene: mi.Scene, params=None, seed: int = 0, spp: int = 0):
    img = mi.render(scene, params, seed=seed, spp=spp)
    return img, split_aovs(img, scene.integrator().aov_names())


def test_constant_material_aovs():
    img, aov = render(card_scene({"type": "rgb", "value": [0.7, 0.4, 0.2]}, roughness=0.35, metallic=0.6))
    assert img.shape == (RES, RES, 3 + 5)
    assert np.allclose(np.asarray(aov["albedo"]), [0.7, 0.4, 0.2], atol=1e-5)
    assert np.allclose(np.asarray(aov["roughness"]), 0.35, atol=1e-6)
    assert np.allclose(np.asarray(aov["metallic"]), 0.6, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(img))) and np.asarray(img)[..., :3].min() > 0


def assert_two_colour_albedo(albedo: np.ndarray) -> None:
    """One image half is RED and the other BLUE (away from the seam column)."""
    left, right = albedo[:, : RES // 2 - 2], albedo[:, RES // 2 + 2:]
    if not np.allclose(left, RED, atol=1e-4):
        left, right = right, left
    assert np.allclose(left, RED, atol=1e-4) and np.allclose(right, BLUE, atol=1e-4)


def test_bitmap_base_colour_shows_in_albedo():
    tex = {"type": "bitmap", "bitmap": two_colour_bitmap(), "filter_type": "nearest", "raw": True}
    _, aov = render(card_scene(tex))
    assert_two_colour_albedo(np.asarray(aov["albedo"]))


def test_xml_scene(tmp_path):
    two_colour_bitmap().write(str(tmp_path / "tex.exr"))
    (tmp_path / "scene.xml").write_text(f"""<scene version="3.0.0">
    <integrator type="cm_pbr"><integer name="max_depth" value="2"/></integrator>
    {sensor_xml((0, 0, 4), 40, RES, spp=4)}
    <shape type="rectangle">
        <transform name="to_world"><scale value="2"/></transform>
        <bsdf type="principled">
            <texture type="bitmap" name="base_color">
                <string name="filename" value="{tmp_path / 'tex.exr'}"/>
                <string name="filter_type" value="nearest"/>
                <boolean name="raw" value="true"/>
            </texture>
            <float name="roughness" value="0.25"/>
            <float name="metallic" value="0.75"/>
        </bsdf>
    </shape>
    <emitter type="point"><point name="position" x="1.5" y="2" z="4"/><rgb name="intensity" value="12"/></emitter>
</scene>""")
    scene = mi.load_file(str(tmp_path / "scene.xml"))
    img, aov = render(scene)
    assert_two_colour_albedo(np.asarray(aov["albedo"]))
    assert np.allclose(np.asarray(aov["roughness"]), 0.25, atol=1e-6)
    assert np.allclose(np.asarray(aov["metallic"]), 0.75, atol=1e-6)
    assert np.asarray(img)[..., :3].mean() > 0.01


def test_brighter_emitters_give_a_proportionally_brighter_image():
    base = {"type": "rgb", "value": [0.6, 0.5, 0.4]}
    dim = np.asarray(render(card_scene(base, light_scale=1.0), seed=5)[0])[..., :3]
    bright = np.asarray(render(card_scene(base, light_scale=2.0), seed=5)[0])[..., :3]
    assert dim.mean() > 0.02
    assert np.allclose(bright, 2 * dim, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("max_depth", [2, 3])
def test_shading_matches_mitsuba_path_tracer(max_depth):
    """Same estimate as Mitsuba's own `path` integrator (a sphere over the card adds interreflection)."""
    def scene(integrator):
        return mi.load_dict({"type": "scene", "sensor": sensor_dict(),
                             "integrator": {"type": integrator, "max_depth": max_depth},
                             "card": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(2.0),
                                      "bsdf": {"type": "principled", "base_color": {"type": "rgb", "value": RED},
                                               "roughness": 0.5}},
                             "ball": {"type": "sphere", "center": [0, 0, 0.6], "radius": 0.5,
                                      "bsdf": {"type": "principled", "roughness": 0.3, "metallic": 0.5}},
                             **lights()})
    ours = np.asarray(mi.render(scene("cm_pbr"), spp=64))[..., :3].mean((0, 1))
    ref = np.asarray(mi.render(scene("path"), spp=64))[..., :3].mean((0, 1))
    assert np.allclose(ours, ref, rtol=0.02)


def test_gradient_reaches_bitmap_data_and_matches_finite_differences():
    tex = {"type": "bitmap", "bitmap": two_colour_bitmap(), "filter_type": "bilinear", "raw": True}
    scene = card_scene(tex)
    params = mi.traverse(scene)
    key = "card.bsdf.base_color.data"
    data0 = mi.TensorXf(params[key])
    weights = mi.TensorXf(np.random.default_rng(0).uniform(0.5, 1.5, (RES, RES, 3)).astype(np.float32))

    def loss_at(scale: mi.Float) -> mi.TensorXf:
        params[key] = data0 * scale
        params.update()
        img = mi.render(scene, params, seed=1)
        return dr.sum(img[:, :, :3] * weights, axis=None)

    # Per-texel gradient: every texel is seen, so each one gets a nonzero gradient.
    dr.enable_grad(params[key])
    params.update()
    dr.backward(dr.sum(mi.render(scene, params, seed=1)[:, :, :3] * weights, axis=None))
    texel_grad = np.asarray(dr.grad(params[key]))
    assert np.all(texel_grad > 0)

    scale = mi.Float(1.0)
    dr.enable_grad(scale)
    dr.backward(loss_at(scale))
    grad = dr.grad(scale)[0]
    eps = 0.05
    with dr.suspend_grad():
        # A 0-d tensor must be read through .array: indexing it aborts Dr.Jit 1.5.
        fd = (loss_at(mi.Float(1 + eps)).array[0] - loss_at(mi.Float(1 - eps)).array[0]) / (2 * eps)
    assert grad > 1
    assert abs(grad - fd) < 0.02 * abs(fd), (grad, fd)
    # Chain rule: d loss / d scale = sum(texel gradient * texel value).
    assert np.isclose(grad, np.sum(texel_grad * np.asarray(data0)), rtol=1e-3)


def test_gradient_reaches_vertex_colour():
    m = trimesh.creation.icosphere(3)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    mesh = to_mitsuba(v, f, vertex_normals=vertex_normals(v, f), vertex_attributes={"color": np.full((len(v), 3), 0.5)},
                      bsdf=mi.load_dict({"type": "principled", "roughness": 0.5,
                                         "base_color": {"type": "mesh_attribute", "name": "vertex_color"}}))
    scene = mi.load_dict({"type": "scene", "sensor": sensor_dict(), "integrator": {"type": "cm_pbr"},
                          "ball": mesh, **lights()})
    params = mi.traverse(scene)
    img, aov = render(scene)
    assert np.allclose(np.asarray(aov["albedo"])[RES // 2, RES // 2], 0.5, atol=1e-5)
    dr.enable_grad(params["ball.vertex_color"])
    params.update()
    img = mi.render(scene, params, seed=2)
    dr.backward(dr.sum(img[:, :, :3], axis=None))
    grad = np.asarray(dr.grad(params["ball.vertex_color"])).reshape(-1, 3)
    facing = v[:, 2] > 0.5   # seen, by several samples, and lit
    hidden = v[:, 2] < -0.3  # on the far side of the ball
    assert np.all(grad[facing] > 0)
    assert np.all(grad[hidden] == 0)


def test_field_feed_matches_the_same_constant_material():
    constants = ([0.7, 0.4, 0.2], 0.35, 0.6)
    scene = card_scene({"type": "rgb", "value": constants[0]}, roughness=constants[1], metallic=constants[2])
    reference, _ = render(scene, seed=4)
    scene.integrator().field = lambda p: (mi.Color3f(*constants[0]), mi.Float(constants[1]), mi.Float(constants[2]))
    shaded, aov = render(scene, seed=4)
    assert np.allclose(np.asarray(shaded), np.asarray(reference), rtol=1e-4, atol=1e-6)
    # A spatially varying field shows up in the AOVs and moves the image.
    scene.integrator().field = lambda p: (dr.select(p.x > 0, mi.Color3f(RED), mi.Color3f(BLUE)),
                                          0.2 + 0.1 * (p.y + 2), mi.Float(0.0))
    shaded, aov = render(scene, seed=4)
    assert_two_colour_albedo(np.asarray(aov["albedo"]))
    rough = np.asarray(aov["roughness"])[..., 0]
    assert np.all(np.diff(rough.mean(1)) != 0) and 0.2 < rough.min() < rough.max() < 0.6
    assert not np.allclose(np.asarray(shaded)[..., :3], np.asarray(reference)[..., :3], rtol=1e-2)
    scene.integrator().field = None
    assert np.allclose(np.asarray(render(scene, seed=4)[0]), np.asarray(reference))
    with pytest.raises(TypeError, match="callable"):
        scene.integrator().field = 3.0


def test_max_depth_out_of_range_is_a_clear_error():
    scene = card_scene({"type": "rgb", "value": [0.5, 0.5, 0.5]}, max_depth=12)
    with pytest.raises(ValueError, match="max_depth must lie in 1..8"):
        scene.integrator().render(scene)

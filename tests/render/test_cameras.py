"""The camera rig frames its region: real renders of a sphere of the region's size."""
from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

from cm_mitsuba.render.cameras import bounding_sphere, rig


def _coverage(view, center, radius):
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": "d:depth"},
                          "shape": {"type": "sphere", "center": list(center), "radius": radius},
                          "sensor": view.to_dict()})
    img = np.array(mi.render(scene, spp=1))[..., 0]
    return img > 0


def test_bounding_sphere_encloses_points():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(500, 3)) * [1, 2, 0.5] + 3
    s = bounding_sphere(p)
    assert np.linalg.norm(p - s.center, axis=1).max() <= s.radius * (1 + 1e-9)


def test_rig_views_look_at_region_and_fill_frame():
    rng = np.random.default_rng(1)
    center = np.array([0.5, -1.0, 2.0])
    pts = center + rng.normal(size=(200, 3)) * 0.1
    sphere = bounding_sphere(pts)
    views = rig(pts, n_views=6, elevations=(0, 40), fill=0.8, resolution=48)
    assert len(views) == 6
    dirs = np.array([v.direction for v in views])
    assert len(np.unique(np.round(dirs, 6), axis=0)) == 6
    for v in views:
        to_center = sphere.center - np.array(v.origin)
        assert np.allclose(v.direction, to_center / np.linalg.norm(to_center))
        cov = _coverage(v, sphere.center, sphere.radius)
        rows = np.flatnonzero(cov.any(axis=1))
        # the sphere's image spans ~fill of the frame and sits at its centre
        assert abs(len(rows) / 48 - 0.8) < 0.08
        assert abs(rows.mean() - 23.5) < 1.5


def test_rig_around_axis_views_from_that_side():
    pts = np.random.default_rng(2).normal(size=(50, 3)) * 0.05
    views = rig(pts, n_views=4, elevations=(60,), axis=(0, 0, 1))
    assert all(np.array(v.origin)[2] > 0 for v in views)


def test_crop_sets_film_size():
    pts = np.zeros((1, 3)) + [[0, 0, 0], [0.1, 0, 0]]
    view = rig(pts, n_views=1, resolution=64, crop=(16, 16, 32, 32))[0]
    assert tuple(view.sensor().film().crop_size()) == (32, 32)


@pytest.mark.parametrize("kwargs", [dict(n_views=0), dict(fov=0), dict(fill=1.5)])
def test_rig_rejects_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        rig(np.zeros((3, 3)), **kwargs)

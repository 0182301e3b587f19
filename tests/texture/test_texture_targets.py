"""Image-space texture targets: Γ-blended passes of real renders meet M_o at the foot, not at silhouettes."""
from __future__ import annotations

import numpy as np
import pytest

from cm_mitsuba.render.cameras import View
from cm_mitsuba.geometry.poisson import poisson_blend
from cm_mitsuba.texture.harmonize import harmonize_texture
from cm_mitsuba.texture.targets import albedo_targets, surface_links

RED, GREEN = np.array([0.8, 0.2, 0.2]), np.array([0.2, 0.8, 0.2])


def plane_and_box():
    """A ground plane (M_o) and a box standing on it (new surface), as one triangle soup."""
    gx, gy = np.meshgrid(np.linspace(-2, 2, 21), np.linspace(-1, 4, 26))
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    q = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, 1:].ravel(), q[1:, :-1].ravel()
    f = np.vstack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    lo, hi = np.array([-0.3, -0.3, 0.0]), np.array([0.3, 0.3, 0.7])
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float) * (hi - lo) + lo
    quads = [(0, 1, 5, 4), (1, 3, 7, 5), (3, 2, 6, 7), (2, 0, 4, 6), (4, 5, 7, 6)]     # sides and top
    box = np.array([t for q4 in quads for t in ((q4[0], q4[1], q4[2]), (q4[0], q4[2], q4[3]))]) + len(v)
    vertices, faces = np.vstack([v, corners]), np.vstack([f, box])
    new = np.zeros(len(faces), bool)
    new[len(f):] = True
    return vertices, faces, new


def kept(p):            # M_o's texture: red at the box's foot, green far behind it
    return np.where((p[:, 1] < 1.5)[:, None], RED, GREEN)


def generated(p):       # the new part's colours: a ramp up its height
    return np.stack([np.full(len(p), 0.2), np.full(len(p), 0.2), 0.3 + p[:, 2]], axis=1)


def freedom(p):
    return (p[:, 2] > 1e-6).astype(float)


VIEW = View(origin=(0.4, -3.0, 1.6), target=(0.0, 0.0, 0.3), up=(0.0, 0.0, 1.0), fov=30.0, width=64, height=64)


def test_targets_meet_the_original_at_the_foot_and_keep_the_parts_gradients():
    vertices, faces, new = plane_and_box()
    targets = albedo_targets(vertices, faces, new, [VIEW], freedom, kept, generated)
    assert len(targets.points) > 300 and targets.pixels == (len(targets.points),)
    assert np.all(targets.points[:, 2] > 0)            # only new surface off M_o
    # The box meets M_o only at its foot, where M_o is red: Γ shifts the whole part by the foot's
    # offset (red - generated at z=0) and keeps its ramp; the green plane seen behind the box's
    # top is across a silhouette and pulls nothing.
    want = generated(targets.points) + (RED - generated(np.zeros((1, 3))))
    assert np.abs(targets.colors - np.clip(want, 0, 1)).max() < 1e-6


def test_without_the_cut_at_the_silhouette_the_background_would_bleed_in():
    """The same blend with every neighbour linked: the rim of the box's top turns green-ward
    (what :func:`surface_links` prevents)."""
    from cm_mitsuba.render.cameras import camera_rays
    from cm_mitsuba.render.passes import ray_cast

    vertices, faces, new = plane_and_box()
    o, d = camera_rays(VIEW)
    p, hit, face = ray_cast(vertices, faces, o, d, return_faces=True)
    omega = (hit & new[np.maximum(face, 0)] & (p[:, 2] > 1e-6)).reshape(64, 64)
    t = np.where(hit[:, None], kept(p), 0).reshape(64, 64, 3)
    s = np.where(hit[:, None], generated(p), 0).reshape(64, 64, 3)
    depth = np.linalg.norm(p - o, axis=1).reshape(64, 64)
    links = surface_links(p.reshape(64, 64, 3), depth, hit.reshape(64, 64), 2 * np.tan(np.radians(15)) / 64)
    assert not links[1].all()                          # the silhouette is cut
    linked = poisson_blend(t, s, omega, links=links)
    plain = poisson_blend(t, s, omega)
    assert np.abs(linked[omega][:, 1] - 0.2).max() < 1e-6
    assert (plain[omega][:, 1] - 0.2).max() > 0.1       # green from behind the top's rim


def test_harmonisation_fits_the_rendered_targets():
    rng = np.random.default_rng(0)
    p_new = rng.random((800, 3)) * [1, 1, 0.1] + [0, 0, 0.5]
    c_new = np.tile([0.3, 0.4, 0.5], (800, 1))
    p_pr = rng.random((800, 3)) * [1, 1, 0.1]
    c_pr = np.tile([0.3, 0.4, 0.5], (800, 1))
    pix = rng.random((2000, 3)) * [1, 1, 0.1] + [0, 0, 0.5]
    init = np.tile([0.3, 0.4, 0.5], (2000, 1))
    target = init + [0.25, 0.0, 0.0]
    image = (pix, init, np.ones(2000), target)
    common = dict(w_distribution=0.0, theta_grad=0.0, theta_boundary=0.0, iterations=300)
    fitted = harmonize_texture(p_new, c_new, p_pr, c_pr, image=image, theta_image=100.0, **common)
    assert abs(np.median(fitted.colors[:, 0]) - 0.55) < 0.03
    assert fitted.history["image"][-1] < 0.1 * fitted.history["image"][0]
    assert np.abs(fitted.colors[:, 1:] - c_new[:, 1:]).max() < 0.03
    with pytest.raises(Exception, match="only loss term enabled is L_image"):
        harmonize_texture(p_new, c_new, p_pr, c_pr, theta_image=1.0, **common)
    with pytest.raises(Exception, match="image arrays differ in length"):
        harmonize_texture(p_new, c_new, p_pr, c_pr, image=(pix, init[:5], np.ones(2000), target), theta_image=1.0,
                          **common)

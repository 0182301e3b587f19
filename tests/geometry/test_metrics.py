"""Seam metrics on shapes whose answers are known."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cm_mitsuba.geometry.boolean import ORIGINAL, boolean_merge
from cm_mitsuba.mesh.core import vertex_normals
from cm_mitsuba.geometry.metrics import boundary_step, chamfer_distance, dihedral_angles, identical_vertex_mask, seam_metrics
from cm_mitsuba.mesh.checks import mesh_validity
from cm_mitsuba.geometry.region import intersection_regions, submesh


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return np.array(s.vertices), np.array(s.faces)


def _cap(v):
    return v[:, 2] > 0.3


def test_cube_dihedrals_are_90_at_edges_and_0_on_diagonals():
    b = trimesh.creation.box()
    a = dihedral_angles(b.vertices, b.faces)
    assert len(a.edges) == 18
    assert np.sum(np.isclose(a.degrees, 90.0)) == 12 and np.sum(np.isclose(a.degrees, 0.0, atol=1e-9)) == 6


def test_sphere_dihedrals_are_small(sphere):
    a = dihedral_angles(*sphere)
    assert len(a.edges) == 3 * len(sphere[1]) // 2
    assert a.degrees.max() < 4.0


def test_chamfer(sphere):
    v, f = sphere
    assert chamfer_distance(v, f, v, f)[0] < 1e-12
    mean, ab, ba = chamfer_distance(v, f, 1.01 * v, f)
    assert mean == pytest.approx(0.01, rel=0.05) and ab == pytest.approx(ba, rel=0.05)


def test_step_sees_an_offset_copy_but_not_a_smooth_blend(sphere):
    v, f = sphere
    diag = np.linalg.norm(np.ptp(v, axis=0))
    band, n, d = _cap(v), vertex_normals(v, f), 0.01 * diag
    lifted = v + (d * band)[:, None] * n                      # the reference copied verbatim: a step
    t = np.clip((v[:, 2] - 0.3) / 0.5, 0, 1)
    blended = v + (d * (3 * t ** 2 - 2 * t ** 3))[:, None] * n  # the same lift, faded out at the edge
    assert boundary_step(lifted, f, band).max() / diag == pytest.approx(0.01, rel=0.1)
    assert boundary_step(blended, f, band).max() / diag < 0.001
    assert boundary_step(v, f, band).max() / diag < 0.0005


def test_identical_vertex_mask_is_bit_exact_and_order_free(sphere):
    v = sphere[0]
    moved = v.copy()
    moved[7, 0] = np.nextafter(moved[7, 0], np.inf)           # one ulp
    perm = np.random.default_rng(0).permutation(len(v))
    mask = identical_vertex_mask(moved[perm], v)
    assert mask.sum() == len(v) - 1 and not mask[np.flatnonzero(perm == 7)[0]]
    assert identical_vertex_mask(np.array([[-0.0, 0.0, 1.0]]), np.array([[0.0, -0.0, 1.0]])).all()


def test_validity_flags(sphere):
    v, f = sphere
    ok = mesh_validity(v, f)
    assert ok["watertight"] and ok["edge_manifold"] and ok["vertex_manifold"] and ok["positive_volume"]
    assert ok["self_intersecting_pairs"] == 0 and ok["degenerate_faces"] == 0 and ok["consistently_oriented"]
    assert mesh_validity(v, f[1:])["boundary_edges"] == 3
    assert not mesh_validity(v, f[:, ::-1])["positive_volume"]
    two = mesh_validity(np.vstack([v, v + [1.0, 0, 0]]), np.vstack([f, f + len(v)]))
    assert two["self_intersecting_pairs"] > 0
    assert mesh_validity(v, np.vstack([f, [[0, 0, 1]]]))["degenerate_faces"] == 1


def test_seam_metrics_on_offset_copy(sphere):
    v, f = sphere
    diag = np.linalg.norm(np.ptp(v, axis=0))
    band = _cap(v)
    lifted = v + (0.01 * diag * band)[:, None] * vertex_normals(v, f)
    ref = submesh(lifted, f, band[f].all(axis=1))
    m = seam_metrics(lifted, f, band, ref.vertices, ref.faces, boolean_vertices=v, original_vertices=v,
                     samples=2000)
    json.dumps(m)                                              # plain numbers only
    assert m["chamfer"] < 1e-12 and m["step_max_rel"] == pytest.approx(0.01, rel=0.1)
    assert m["frozen_vertices"] == (~band).sum() == m["frozen_identical_to_boolean"]
    assert m["frozen_identical_to_original_fraction"] == 1.0
    assert m["dihedral_band_max"] > 20 > m["dihedral_outside_p95"]  # the step's steep ring is in the band
    assert m["watertight"] and m["self_intersecting_pairs"] == 0


def test_seam_metrics_on_a_boolean_result():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    cylinder = trimesh.creation.cylinder(radius=0.3, height=3.0, sections=32)
    r = boolean_merge(sphere, cylinder, "union")
    regions = intersection_regions(r.vertices, r.faces, r.vertices, r.faces, r.seam_points)
    ref = submesh(r.vertices, r.faces, regions.t_opt_faces)
    m = seam_metrics(r.vertices, r.faces, regions.t_opt, ref.vertices, ref.faces,
                     boolean_vertices=r.vertices, original_vertices=sphere.vertices, samples=2000)
    frozen = ~regions.t_opt
    assert m["frozen_identical_to_boolean"] == frozen.sum()
    assert m["frozen_identical_to_original"] == np.sum(frozen & (r.vertex_source == ORIGINAL))
    assert m["dihedral_band_max"] > 60                        # the sphere/cylinder crease
    assert m["chamfer"] < 1e-12 and m["watertight"] and m["positive_volume"]
    with pytest.raises(ValueError, match="selects no vertex"):
        seam_metrics(r.vertices, r.faces, np.zeros(len(r.vertices), bool), ref.vertices, ref.faces)


def test_band_figures_score_a_verbatim_copy_of_the_original_zero_where_it_coincides():
    """Where the reference lies on M_o the band is judged against M_o's faces: a verbatim copy
    scores 0 however coarse M_o is (not M_o's own faceting), a tilted copy does not."""
    from cm_mitsuba.geometry.metrics import band_figures

    coarse = trimesh.creation.icosphere(subdivisions=1)         # 80 faces: strongly faceted
    v, f = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    band = np.ones(len(f), bool)
    reference = (v, f, vertex_normals(v, f))
    copy = band_figures(v, f, band, reference, (v, f), samples=4000)
    assert copy["coincident_mean"] == pytest.approx(0.0, abs=1e-6)
    assert copy["normal_mean"] > 5.0            # the reference's interpolated normals still see the facets
    moved = v + 0.03 * np.sin(7 * v[:, [1, 2, 0]])
    assert band_figures(moved, f, band, reference, (v, f), samples=4000)["coincident_mean"] > 1.0


def test_a_fillet_foot_near_the_original_is_not_where_the_reference_coincides_with_it():
    """A reference that leaves M_o at 10 deg lies within COINCIDENT of it along a strip by the
    crease; there the band should follow the reference, so following it scores 0 where the
    reference coincides with M_o (the flat half) and only ``near_original_mean`` sees the strip."""
    from cm_mitsuba.geometry.metrics import band_figures

    x, y = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41), indexing="ij")
    flat = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    i = np.arange(40)[:, None] * 41 + np.arange(40)[None, :]
    f = np.concatenate([np.stack([i, i + 41, i + 1], -1).reshape(-1, 3),
                        np.stack([i + 1, i + 41, i + 42], -1).reshape(-1, 3)])
    bent = flat.copy()
    bent[:, 2] = np.tan(np.radians(10.0)) * np.maximum(bent[:, 0] - 0.5, 0.0)
    reference = (bent, f, vertex_normals(bent, f))
    follows = band_figures(bent, f, np.ones(len(f), bool), reference, (flat, f), samples=20_000)
    assert follows["coincident_mean"] == pytest.approx(0.0, abs=1e-6)
    assert follows["near_original_mean"] > 0.1


def test_loss_curve_is_drawn_on_a_log_scale_with_its_median(tmp_path):
    """The PNG shows both curves inside the axes, the median in its blue, the raw losses in grey;
    a curve of one value, one with zeros and an empty one still give a picture."""
    from PIL import Image

    from cm_mitsuba.geometry.outputs import _log_ticks, write_loss_curve

    rng = np.random.default_rng(0)
    losses = list(0.02 * np.exp(-np.linspace(0, 3, 600)) * (1 + 0.3 * rng.random(600)))
    image = np.asarray(Image.open(write_loss_curve(tmp_path / "loss.png", losses)).convert("RGB")).astype(int)
    assert image.shape == (300, 500, 3)
    blue = (np.abs(image - [31, 119, 180]).sum(axis=2) < 30)
    grey = (np.abs(image - [191, 191, 191]).sum(axis=2) < 12)
    assert blue.sum() > 600 and grey.sum() > 600
    rows = np.flatnonzero(blue[:, 60:350].any(axis=1))
    assert rows.max() - rows.min() > 120                           # 1.3 decades over half the plot
    for odd in ([], [0.5], [0.0, 1.0, 0.0, 0.1], [float("nan"), 1.0, 2.0]):
        assert Image.open(write_loss_curve(tmp_path / "odd.png", odd)).size == (500, 300)
    assert np.allclose(_log_ticks(-2.23, -1.69), [0.006, 0.007, 0.008, 0.009, 0.01, 0.02])   # under a decade
    assert np.allclose(_log_ticks(-3.1, -0.9), [0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1])
    assert len(_log_ticks(-12.5, 2.5)) <= 8
    assert np.allclose(_log_ticks(np.log10(0.00345) - 0.02, np.log10(0.00345) + 0.02), [0.00345])   # a flat curve

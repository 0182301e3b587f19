"""Poisson Texture Harmonization: losses, the full objective, its ablations, PBR, bad input.

The built-in case (sphere body + striped cylinder, see
:func:`cm_mitsuba.texture.metrics.striped_fusion_case`) runs 300 steps here; the
thresholds leave a margin over the values measured at that length.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import colour
import drjit as dr
import mitsuba as mi

from cm_mitsuba.config import SpecError, TextureConfig
from cm_mitsuba.texture.harmonize import (TextureInputError, boundary_weights, distribution_loss,
                                         harmonize_texture, srgb_to_lab)
from cm_mitsuba.texture.metrics import (detail_kept, distribution_distance, preserved_unchanged,
                                        striped_fusion_case, texture_report)

STEPS = 300


def _run(case, **overrides):
    res = harmonize_texture(case["new_points"], case["new_colors"], case["pr_points"], case["pr_colors"],
                            new_normals=case["new_normals"], iterations=STEPS, **overrides)
    rep = texture_report(case["new_points"], case["new_colors"], res.colors, case["pr_points"], case["pr_colors"])
    return res, rep


@pytest.fixture(scope="module")
def case():
    return striped_fusion_case(seed=0)


@pytest.fixture(scope="module")
def full(case):
    before = {k: v.copy() for k, v in case.items()}
    res, rep = _run(case)
    return before, res, rep


def test_lab_matches_colour_science():
    rgb = np.random.default_rng(3).random((500, 3))
    rgb[:4] = [[0, 0, 0], [1, 1, 1], [0.02, 0.03, 0.01], [1, 0, 0]]  # both sRGB and Lab branches
    ours = np.stack([np.asarray(c) for c in srgb_to_lab(*(mi.Float(rgb[:, k]) for k in range(3)))], axis=1)
    ref = colour.XYZ_to_Lab(colour.sRGB_to_XYZ(rgb))
    assert np.max(np.abs(ours - ref)) < 2e-3


def test_lab_gradients_finite_at_black():
    c = [mi.Float(0.0, 0.5), mi.Float(0.0, 0.2), mi.Float(0.0, 0.9)]
    for v in c:
        dr.enable_grad(v)
    dr.backward(dr.sum(sum(srgb_to_lab(*c))))
    assert all(np.all(np.isfinite(np.asarray(dr.grad(v)))) for v in c)


@pytest.mark.parametrize("queries", ["both", "new"])
def test_distribution_loss_gradient_is_the_automatic_one(queries):
    """The closed-form gradient L_distribution attaches equals Dr.Jit's automatic differentiation
    of the loss written out pair by pair (5 channels, 300 new and 200 preserved colours)."""
    rng = np.random.default_rng(4)
    new_np, pr_np = rng.random((5, 300)) * 0.6, rng.random((5, 200)) * 0.6 + 0.2
    sigma = 0.1

    def by_pairs(new, preserved):
        def rho(q, refs):
            nq, nr = dr.width(q[0]), dr.width(refs[0])
            i = dr.arange(mi.UInt32, nq * nr)
            d2 = sum(dr.square(dr.gather(mi.Float, a, i // nr) - dr.gather(mi.Float, b, i % nr)) for a, b in zip(q, refs))
            return dr.block_sum(dr.exp(d2 * (-0.5 / sigma ** 2)), nr) / nr
        q = new if queries == "new" else [dr.concat([a, b]) for a, b in zip(new, preserved)]
        return dr.mean(dr.abs(rho(q, new) - rho(q, preserved)))

    results = []
    for loss in (distribution_loss, by_pairs):
        new = [mi.Float(row.astype(np.float32)) for row in new_np]
        preserved = [mi.Float(row.astype(np.float32)) for row in pr_np]
        for v in new:
            dr.enable_grad(v)
        value = loss(new, preserved, sigma, queries) if loss is distribution_loss else loss(new, preserved)
        dr.backward(value)
        results.append((float(value[0]), np.array([dr.grad(v).numpy() for v in new])))
    (value, grad), (value_ad, grad_ad) = results
    assert value == pytest.approx(value_ad, rel=1e-5) and value > 0
    assert np.abs(grad).max() > 0 and np.abs(grad - grad_ad).max() < 1e-5 * np.abs(grad_ad).max()


def test_boundary_weight_falls_from_one_to_zero():
    w = boundary_weights(np.array([0.0, 0.25, 0.5, 1.0, 2.0]), delta=1.0)
    np.testing.assert_allclose(w, [1.0, 0.5625, 0.25, 0.0, 0.0])


def test_full_objective_meets_goals(full):
    before, res, rep = full
    assert rep["seam_de2000_median_before"] > 20.0          # the case starts visibly mismatched
    assert rep["seam_de2000_median_after"] <= 2.0
    assert rep["distribution_reduction"] >= 0.8
    assert 0.8 <= rep["detail_retention"] <= 1.3            # stripes survive, no noise added
    assert rep["detail_kept"] >= 0.8
    assert res.colors.shape == before["new_colors"].shape and np.all((res.colors >= 0) & (res.colors <= 1))
    assert res.history["total"][-1] < res.history["total"][0]


def test_preserved_colours_and_inputs_untouched(case, full):
    before, res, _ = full
    assert preserved_unchanged(before["pr_colors"], res.preserved_colors)
    for key in before:
        assert preserved_unchanged(before[key], case[key]), key
    assert not preserved_unchanged(before["pr_colors"], before["pr_colors"][::-1])


def test_without_distribution_loss_distribution_stays_off(case, full):
    _, rep = _run(case, w_distribution=0.0)
    assert rep["distribution_reduction"] < 0.8
    assert rep["distribution_distance_after"] > 2.5 * full[2]["distribution_distance_after"]


def test_without_boundary_loss_seam_stays_visible(case, full):
    _, rep = _run(case, theta_boundary=0.0)
    assert rep["seam_de2000_median_after"] > 4.0
    assert rep["seam_de2000_median_after"] > 2.0 * full[2]["seam_de2000_median_after"]


def test_without_gradient_loss_detail_is_lost(case, full):
    _, rep = _run(case, theta_grad=0.0)
    assert rep["detail_kept"] < 0.65
    assert rep["detail_kept"] < full[2]["detail_kept"] - 0.2


def test_pbr_channels_are_harmonised_too():
    case = striped_fusion_case(seed=1, pbr=True)
    res, rep = _run(case)
    assert res.colors.shape[1] == 5
    assert rep["seam_de2000_median_after"] <= 2.0
    assert rep["distribution_reduction"] >= 0.8
    gap_before, gap_after = np.array(rep["extra_channel_gap_before"]), np.array(rep["extra_channel_gap_after"])
    assert np.all(gap_before > 0.25) and np.all(gap_after < 0.2 * gap_before)


def test_same_seed_same_result(case):
    args = (case["new_points"], case["new_colors"], case["pr_points"], case["pr_colors"])
    a = harmonize_texture(*args, iterations=40, seed=5).colors
    b = harmonize_texture(*args, iterations=40, seed=5).colors
    c = harmonize_texture(*args, iterations=40, seed=6).colors
    # Multi-threaded gradient accumulation sums in varying order: equal up to float rounding.
    assert np.max(np.abs(a - b)) < 2e-3
    assert np.max(np.abs(a - c)) > np.max(np.abs(a - b))


@pytest.mark.slow
def test_hashgrid_field_harmonises(case):
    res, rep = _run(case, field="hashgrid")
    assert rep["seam_de2000_median_after"] <= 2.5
    assert rep["distribution_reduction"] >= 0.8
    assert rep["detail_kept"] >= 0.5
    np.testing.assert_allclose(res.evaluate(case["new_points"][:50]), res.colors[:50], atol=0.05)


def test_metrics_behave():
    rng = np.random.default_rng(0)
    a = rng.random((400, 3)) * 0.5
    assert distribution_distance(a, a) < 1e-9
    assert distribution_distance(a, np.clip(a + 0.2, 0, 1)) > 10.0
    pts = rng.random((400, 3))
    assert detail_kept(pts, a, a) == pytest.approx(1.0)
    assert detail_kept(pts, a, np.full_like(a, 0.3)) == pytest.approx(0.0)
    # colours whose lightness varies by less than one just-noticeable difference have no detail to
    # keep: the ratio would divide by gradients nobody sees (any result scores anything)
    faint = 0.6 + 0.002 * rng.standard_normal((400, 1)).repeat(3, axis=1)
    with pytest.raises(ValueError, match="no visible detail"):
        detail_kept(pts, faint, faint + 0.01 * rng.standard_normal(faint.shape))
    report = texture_report(pts, faint, faint, pts, a)
    assert report["detail_kept"] is None and json.dumps(report)


@pytest.mark.parametrize("bad, match", [
    (dict(new_colors=np.full((10, 3), np.nan)), "NaN"),
    (dict(new_colors=np.full((9, 3), 0.5)), "differ in length"),
    (dict(pr_colors=np.full((10, 4), 0.5)), "shape"),
    (dict(new_points=np.zeros((0, 3)), new_colors=np.zeros((0, 3))), "empty"),
    (dict(pr_points=np.zeros((0, 3)), pr_colors=np.zeros((0, 3))), "empty"),
    (dict(new_points=np.zeros((10, 2))), "shape"),
    (dict(new_colors=np.full((10, 3), 255.0)), r"\[0, 1\]"),
    (dict(new_colors=np.full((10, 2), 0.5), pr_colors=np.full((10, 2), 0.5)), ">= 3 channels"),
    (dict(new_normals=np.zeros((10, 3))), "non-zero normal"),
    (dict(new_colors="red"), "numeric"),
])
def test_bad_input_is_rejected(bad, match):
    rng = np.random.default_rng(0)
    args = dict(new_points=rng.random((10, 3)), new_colors=np.full((10, 3), 0.5),
                pr_points=rng.random((10, 3)) + 2, pr_colors=np.full((10, 3), 0.4))
    args.update(bad)
    with pytest.raises(TextureInputError, match=match):
        harmonize_texture(**args, iterations=1)


@pytest.mark.parametrize("setting, match", [
    (dict(w_distribution=0, theta_grad=0, theta_boundary=0, theta_image=0), "all loss weights"),
    (dict(image_batch=0), "image_batch"),
    (dict(theta_grad=-1.0), "theta_grad"),
    (dict(space="hsv"), "space"),
    (dict(field="mlp"), "field"),
    (dict(sigma=0.0), "sigma"),
    (dict(iterations=0), "iterations"),
])
def test_bad_config_is_rejected(setting, match):
    with pytest.raises(SpecError, match=match):
        TextureConfig(**setting)


def test_unknown_override_is_rejected(case):
    with pytest.raises(TextureInputError, match="unknown setting"):
        harmonize_texture(case["new_points"], case["new_colors"], case["pr_points"], case["pr_colors"], iters=5)


def test_new_surface_that_keeps_its_colours_is_the_boundary_the_free_part_meets():
    """A strip of new surface: its first 40% keeps the original's grey (freedom 0, as new surface on
    M_o does), the rest is a dark part that may change; the preserved surface lies beyond the
    grey strip, farther than the seam band reaches. The free part's foot must meet the grey it
    borders, not only the far preserved surface."""
    rng = np.random.default_rng(3)
    p_new = np.column_stack([rng.random(3000), 0.3 * rng.random(3000), np.zeros(3000)])
    fixed = p_new[:, 0] < 0.4
    c_new = np.where(fixed[:, None], 0.5, 0.2) + np.zeros((3000, 3))
    p_pr = np.column_stack([-0.6 - 0.3 * rng.random(2000), 0.3 * rng.random(2000), np.zeros(2000)])
    c_pr = np.full((2000, 3), 0.5)
    # (no distribution term: matching the palette would lighten the whole part whatever the boundary)
    res = harmonize_texture(p_new, c_new, p_pr, c_pr, iterations=STEPS, freedom=(~fixed).astype(float),
                            w_distribution=0.0)
    assert np.array_equal(res.colors[fixed], c_new[fixed])                        # fixed stays fixed
    foot = (p_new[:, 0] > 0.4) & (p_new[:, 0] < 0.45)
    assert abs(res.colors[foot].mean() - 0.5) < 0.1                                # meets the grey

"""Poisson image editing Γ: exactness, boundary handling, options, errors, OpenCV agreement."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.ndimage as ndi
import scipy.sparse.linalg as spl

from cm_mitsuba.geometry.poisson import PoissonError, poisson_blend


def grid(h, w):
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    return yy, xx


def disk(h, w, cy, cx, r):
    yy, xx = grid(h, w)
    return (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r


def reference_blend(t, s, m, mixed=False, links=None):
    """Independent pixel-by-pixel assembly of Pérez's equations, solved directly (``links``:
    unlinked neighbours are dropped, like those outside the image)."""
    h, w = m.shape
    index = -np.ones((h, w), int)
    index[m] = np.arange(m.sum())
    rows, cols, vals = [], [], []
    b = np.zeros((m.sum(), t.shape[2]))
    for y, x in zip(*np.nonzero(m)):
        i = index[y, x]
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            qy, qx = y + dy, x + dx
            if not (0 <= qy < h and 0 <= qx < w):
                continue                      # Neumann: the missing neighbour is dropped
            if links is not None:
                right, down = links
                linked = right[y, min(x, qx)] if dy == 0 else down[min(y, qy), x]
                if not linked:
                    continue
            rows.append(i), cols.append(i), vals.append(1.0)
            g = s[y, x] - s[qy, qx]
            if mixed:
                gt = t[y, x] - t[qy, qx]
                g = np.where(np.abs(gt) > np.abs(g), gt, g)
            b[i] += g
            if m[qy, qx]:
                rows.append(i), cols.append(index[qy, qx]), vals.append(-1.0)
            else:
                b[i] += t[qy, qx]
    a = sp.csc_matrix((vals, (rows, cols)), shape=(len(b), len(b)))
    out = t.copy()
    out[m] = spl.spsolve(a, b).reshape(len(b), -1)
    return out


def test_manufactured_solution_is_recovered():
    h, w = 64, 72
    yy, xx = grid(h, w)
    u = np.stack([np.sin(yy / 9) * np.cos(xx / 13), 0.5 + (xx / w) ** 2 - yy / h,
                  np.exp(-((yy - 30) ** 2 + (xx - 40) ** 2) / 400)], axis=-1)
    m = disk(h, w, 31, 37, 22) | disk(h, w, 20, 55, 9)
    # Source = u + discrete-harmonic function (5-point Laplacian exactly 0): same guidance.
    harmonic = 3.0 + 0.02 * xx - 0.05 * yy + 1e-3 * (xx ** 2 - yy ** 2)
    source = u + harmonic[..., None]
    target = u.copy()
    target[m] = np.random.default_rng(0).random((m.sum(), 3))  # values under the mask unused
    got = poisson_blend(target, source, m)
    assert np.max(np.abs(got - u)) / np.max(np.abs(u)) <= 1e-6


def test_border_touching_mask_matches_direct_solve():
    rng = np.random.default_rng(1)
    h, w = 37, 45
    t, s = rng.random((h, w, 2)), rng.random((h, w, 2))
    m = disk(h, w, 0, 0, 20) | disk(h, w, h - 1, w - 1, 12)
    m[:, 20] = True                             # a strip touching top and bottom borders
    m[10, 3] = False                           # an interior hole
    got = poisson_blend(t, s, m)
    ref = reference_blend(t, s, m)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-8)


def irregular_mask(h, w):
    m = disk(h, w, 0, 0, 0.55 * h) | disk(h, w, h - 1, w - 1, 0.4 * h)   # touch the borders
    m |= disk(h, w, h / 2, w / 2, 40)
    m[:, 77] = True                             # a one-pixel strip across the image
    m[100:103, :] = True                        # a three-pixel band across it
    m[40, 40] = m[60:62, 90:93] = False         # holes
    return m


@pytest.mark.parametrize("mixed", [False, True])
def test_multigrid_path_meets_rtol_on_irregular_mask(mixed):
    """Boxes over 48 cells use the multigrid solver: the error stays within rtol · range."""
    rng = np.random.default_rng(7)
    h, w = 130, 170
    t, s = rng.random((h, w, 3)), rng.random((h, w, 3))
    m = irregular_mask(h, w)
    ref = reference_blend(t, s, m, mixed=mixed)
    for rtol in (1e-6, 1e-3):
        got = poisson_blend(t, s, m, mixed=mixed, rtol=rtol)
        assert np.max(np.abs(got - ref)) <= rtol, rtol   # the data range is about 1
    # A loose tolerance is honoured loosely, not silently tightened: it must be cheaper.
    assert not np.array_equal(poisson_blend(t, s, m, rtol=1e-2), ref)


def random_case(rng, kind, h, w):
    """Masks that coarsen badly (blobs, noise, strips) and rough or smooth data."""
    yy, xx = grid(h, w)
    if kind == "blobs":
        m = ndi.gaussian_filter(rng.random((h, w)), 4) > 0.5
    elif kind == "noise":
        m = rng.random((h, w)) > 0.3
    elif kind == "ellipse_strips":
        m = (yy - h / 2) ** 2 / (0.4 * h) ** 2 + (xx - w / 2) ** 2 / (0.45 * w) ** 2 < 1
        m[:, rng.integers(w)] = True
        m[rng.integers(h), :] = True
    else:                                       # a frame-filling square with pin holes
        m = np.zeros((h, w), bool)
        m[3:-3, 3:-3] = True
        m[rng.integers(h, size=20), rng.integers(w, size=20)] = False
    t, s = rng.random((h, w, 3)), rng.random((h, w, 3))
    if kind in ("blobs", "square"):
        t, s = ndi.gaussian_filter(t, (5, 5, 0)), ndi.gaussian_filter(s, (5, 5, 0))
    return t, s, m


@pytest.mark.parametrize("kind", ["blobs", "noise", "ellipse_strips", "square"])
def test_error_stays_within_rtol_on_hard_masks(kind):
    """The stopping rule trusts a V-cycle's error estimate only to _TRUST · rtol; measured
    over 48 such cases (4 seeds): the worst error was 0.39 · rtol. Consecutive calls also
    change the grid sizes, so stale kernels or buffers would show here."""
    rng = np.random.default_rng(11)
    for h, w, mixed in ((71, 90, False), (104, 83, True)):
        t, s, m = random_case(rng, kind, h, w)
        ref = reference_blend(t, s, m, mixed=mixed)
        for rtol in (1e-2, 1e-4, 1e-6):
            got = poisson_blend(t, s, m, mixed=mixed, rtol=rtol)
            error = np.max(np.abs(got - ref)) / max(np.ptp(t), np.ptp(s))
            assert error <= rtol, (h, w, mixed, rtol, error / rtol)


def test_manufactured_solution_on_multigrid_path():
    h, w = 150, 160
    yy, xx = grid(h, w)
    u = np.stack([np.sin(yy / 17) * np.cos(xx / 23), 0.5 + (xx / w) ** 2 - yy / h], axis=-1)
    m = disk(h, w, 75, 80, 60) | disk(h, w, 30, 125, 25)       # clear of the image border
    source = u + (3.0 - 0.01 * xx + 0.02 * yy)[..., None]     # discrete-harmonic offset
    target = u.copy()
    target[m] = 7.0
    got = poisson_blend(target, source, m)
    assert np.max(np.abs(got - u)) / np.max(np.abs(u)) <= 1e-6


@pytest.mark.parametrize("channels", [1, 2, 4])
def test_multigrid_path_any_channel_count(channels):
    """Channels share each kernel as blocks of rows: 1 (also as a 2-D image), 2 and 4."""
    rng = np.random.default_rng(3)
    h, w = 120, 140
    m = disk(h, w, 60, 70, 50) | disk(h, w, 0, 0, 25)          # the second one touches a corner
    t, s = rng.random((h, w, channels)), rng.random((h, w, channels))
    ref = reference_blend(t, s, m)
    assert np.max(np.abs(poisson_blend(t, s, m) - ref)) <= 1e-6
    if channels == 1:
        np.testing.assert_array_equal(poisson_blend(t[..., 0], s[..., 0], m),
                                      poisson_blend(t, s, m)[..., 0])


def test_grey_and_float32_images():
    rng = np.random.default_rng(2)
    t, s = rng.random((30, 40)).astype(np.float32), rng.random((30, 40)).astype(np.float32)
    m = disk(30, 40, 15, 20, 9)
    got = poisson_blend(t, s, m)
    assert got.dtype == np.float32 and got.shape == (30, 40)
    ref = reference_blend(t[..., None].astype(np.float64), s[..., None].astype(np.float64), m)
    np.testing.assert_allclose(got, ref[..., 0], atol=1e-5)


def test_mixed_gradients_keep_the_stronger_target_edge():
    h, w = 48, 48
    yy, xx = grid(h, w)
    target = np.where(xx < 24, 0.0, 1.0)[..., None].repeat(3, axis=2)   # a sharp edge
    source = (0.01 * np.sin(yy / 5))[..., None].repeat(3, axis=2)        # weak texture
    m = np.zeros((h, w), bool)
    m[10:38, 10:38] = True
    row = 24
    step_mixed = np.diff(poisson_blend(target, source, m, mixed=True)[row, :, 0])
    step_plain = np.diff(poisson_blend(target, source, m)[row, :, 0])
    # Mixed keeps the unit jump at x = 23|24; plain cloning smears it over the whole mask.
    assert step_mixed[23] > 0.9
    assert np.max(step_plain[10:37]) < 0.2


def test_normalize_gives_unit_normals_inside_only():
    rng = np.random.default_rng(3)
    h, w = 40, 40
    nt = rng.normal(size=(h, w, 3))
    nt /= np.linalg.norm(nt, axis=2, keepdims=True)
    ns = np.roll(nt, 7, axis=1) * 0.5 + np.array([0, 0, 0.5])
    m = disk(h, w, 20, 20, 12)
    got = poisson_blend(nt, ns, m, normalize=True)
    np.testing.assert_allclose(np.linalg.norm(got[m], axis=1), 1.0, atol=1e-12)
    assert np.array_equal(got[~m], nt[~m])
    zeros = np.zeros((h, w, 3))
    assert np.array_equal(poisson_blend(zeros, zeros, m, normalize=True), zeros)


def test_constant_offset_of_source_does_not_change_result():
    rng = np.random.default_rng(4)
    t, s = rng.random((32, 32, 3)), rng.random((32, 32, 3))
    m = disk(32, 32, 16, 16, 10)
    np.testing.assert_allclose(poisson_blend(t, s + 5.0, m), poisson_blend(t, s, m), atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_outside_mask_is_bit_identical_and_inputs_untouched(dtype):
    rng = np.random.default_rng(5)
    t, s = rng.random((33, 29, 3)).astype(dtype), rng.random((33, 29, 3)).astype(dtype)
    m = disk(33, 29, 15, 14, 8)
    t.setflags(write=False)                     # read-only inputs must be accepted
    copies = [t.copy(), s.copy(), m.copy()]
    flags = [(a.flags.writeable, a.flags.c_contiguous) for a in (t, s, m)]
    got = poisson_blend(t, s, m)
    assert got.dtype == dtype and got.flags.writeable
    assert np.array_equal(got[~m], t[~m])
    assert not np.array_equal(got[m], t[m])
    for a, c in zip((t, s, m), copies):
        assert np.array_equal(a, c)
    assert flags == [(a.flags.writeable, a.flags.c_contiguous) for a in (t, s, m)]
    assert not np.shares_memory(got, t)


@pytest.mark.parametrize("case, pattern", [
    ("shape", "does not match target"),
    ("int", "dtype int"),
    ("float16", "dtype float16"),
    ("nan", "NaN"),
    ("ndim", "expected \\(H, W\\) or \\(H, W, C\\)"),
    ("mask3d", "2-D"),
    ("mask_shape", "mask shape"),
    ("mask255", "mask > 0"),
    ("empty", "empty"),
    ("full", "ill-posed"),
    ("normalize_grey", "normalize=True"),
    ("rtol", "rtol=0"),
])
def test_bad_input_raises_clear_error(case, pattern):
    t = np.zeros((16, 16, 3))
    s = np.ones((16, 16, 3))
    m = disk(16, 16, 8, 8, 4)
    kwargs = {}
    if case == "shape":
        s = np.ones((16, 15, 3))
    elif case == "int":
        t = np.zeros((16, 16, 3), np.int64)
    elif case == "float16":
        s = s.astype(np.float16)
    elif case == "nan":
        s[3, 3, 1] = np.nan
    elif case == "ndim":
        t, s = t[None], s[None]
    elif case == "mask3d":
        m = m[..., None]
    elif case == "mask_shape":
        m = m[:, :8]
    elif case == "mask255":
        m = m.astype(np.uint8) * 255
    elif case == "empty":
        m = np.zeros((16, 16), bool)
    elif case == "full":
        m = np.ones((16, 16), bool)
    elif case == "normalize_grey":
        t, s, kwargs = t[..., 0], s[..., 0], {"normalize": True}
    elif case == "rtol":
        kwargs = {"rtol": 0}
    with pytest.raises(PoissonError, match=pattern):
        poisson_blend(t, s, m, **kwargs)
    assert issubclass(PoissonError, ValueError)


def test_nan_far_from_the_mask_is_copied_through():
    t, s = np.zeros((40, 40, 3)), np.ones((40, 40, 3))
    t[0, 0] = np.nan                            # outside the box the blend reads
    m = disk(40, 40, 25, 25, 6)
    got = poisson_blend(t, s, m)
    assert np.isnan(got[0, 0]).all() and np.isfinite(got[1:, 1:]).all()
    t[18, 25, 0] = np.inf                       # on the ring around the mask: refused
    with pytest.raises(PoissonError, match="NaN or infinity"):
        poisson_blend(t, s, m)


def test_integer_zero_one_mask_is_accepted():
    rng = np.random.default_rng(6)
    t, s = rng.random((20, 20, 3)), rng.random((20, 20, 3))
    m = disk(20, 20, 10, 10, 5)
    assert np.array_equal(poisson_blend(t, s, m.astype(np.uint8)), poisson_blend(t, s, m))


def smooth_8bit_pair(n):
    yy, xx = grid(n, n)
    yy, xx = yy / n, xx / n
    t = np.stack([120 + 80 * np.sin(4 * xx), 90 + 60 * np.cos(3 * yy), 60 + 100 * xx * yy], -1)
    s = np.stack([200 - 90 * yy + 20 * np.sin(9 * xx), 40 + 120 * xx,
                  150 + 50 * np.cos(7 * (xx + yy))], -1)
    return np.round(t).astype(np.uint8), np.round(s).astype(np.uint8)


def test_agrees_with_opencv_seamless_clone():
    """Same problem as cv2.seamlessClone(NORMAL_CLONE) up to OpenCV's conventions.

    Mapping: source and target have the same size and ``center`` is the mask bounding box's
    centre (OpenCV centres the box there), so the source is not moved. OpenCV erodes the mask
    (3x3, 3 iterations) before taking source gradients, solves on the bounding box with
    target gradients outside the eroded mask (so it also alters unmasked pixels in the box,
    which we never do), and picks the source/target gradient of a
    boundary edge by the mask at its left/top pixel; so we blend under the eroded mask and
    compare over OpenCV's mask. Measured mean |difference| over the mask: 3.2 (8-bit units)
    at 128² (4.8 without the erosion); pasting the source instead gives 37.
    """
    cv2 = pytest.importorskip("cv2")
    n = 128
    t, s = smooth_8bit_pair(n)
    mask = disk(n, n, n / 2, n / 2, 0.28 * n)
    ys, xs = np.nonzero(mask)
    center = (int(xs.min() + (np.ptp(xs) + 1) // 2), int(ys.min() + (np.ptp(ys) + 1) // 2))
    theirs = cv2.seamlessClone(s, t, mask.astype(np.uint8) * 255, center, cv2.NORMAL_CLONE)
    eroded = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=3) > 0
    ours = poisson_blend(t.astype(np.float64), s.astype(np.float64), eroded)
    ours = np.clip(np.round(ours), 0, 255)
    diff = np.abs(ours - theirs)[mask].mean()
    pasted = np.abs(s.astype(float) - theirs)[mask].mean()
    assert diff < 4.0, diff
    assert pasted > 8 * diff
    # OpenCV also alters unmasked pixels inside the bounding box; outside it, both keep t.
    box = np.zeros_like(mask)
    box[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
    assert np.array_equal(theirs[~box], t[~box])
    assert np.array_equal(ours[~eroded], t[~eroded])


@pytest.mark.parametrize("mixed", [False, True])
def test_links_cut_neighbours_like_the_image_border(mixed):
    rng = np.random.default_rng(3)
    h, w = 30, 34
    t, s = rng.random((h, w, 2)), rng.random((h, w, 2))
    m = disk(h, w, 15, 17, 11)
    links = (rng.random((h, w - 1)) > 0.2, rng.random((h - 1, w)) > 0.2)
    # every cut anchored somewhere: the reference assembly has no pinning of free parts
    links[0][15] = True
    got = poisson_blend(t, s, m, mixed=mixed, links=links)
    want = reference_blend(t, s, m, mixed=mixed, links=links)
    assert np.abs(got - want).max() < 1e-9
    assert np.array_equal(got[~m], t[~m])
    # all links: the same problem as without them (the multigrid path on a larger mask)
    big = disk(120, 130, 60, 65, 55)
    tb, sb = rng.random((120, 130, 3)), rng.random((120, 130, 3))
    full = (np.ones((120, 129), bool), np.ones((119, 130), bool))
    assert np.abs(poisson_blend(tb, sb, big, links=full) - poisson_blend(tb, sb, big, rtol=1e-9)).max() < 1e-7


def test_a_cut_off_part_keeps_the_source_and_a_one_sided_boundary_shifts_it():
    rng = np.random.default_rng(4)
    t, s = rng.random((3, 30)), rng.random((3, 30))
    m = np.zeros((3, 30), bool)
    m[1, 10:20] = True
    right, down = np.ones((3, 29), bool), np.zeros((2, 30), bool)
    right[1, 19] = False                           # cut on the right: Neumann there
    f = poisson_blend(t, s, m, links=(right, down))
    assert np.allclose(f[1, 10:20], s[1, 10:20] + t[1, 9] - s[1, 9], atol=1e-12)
    right[1, 9] = False                            # no boundary left: the source itself
    f = poisson_blend(t, s, m, links=(right, down))
    assert np.array_equal(f[1, 10:20], s[1, 10:20])


def test_bad_links_are_rejected():
    t = np.zeros((8, 9))
    m = np.zeros((8, 9), bool)
    m[3:5, 3:5] = True
    with pytest.raises(PoissonError, match="links must be boolean arrays of shape"):
        poisson_blend(t, t, m, links=(np.ones((8, 9), bool), np.ones((7, 9), bool)))
    with pytest.raises(PoissonError, match="pair"):
        poisson_blend(t, t, m, links=5)

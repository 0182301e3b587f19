"""Poisson image editing Γ (Pérez et al. 2003): seamless cloning of a source into a target.

The discrete problem, for every pixel ``p`` in the mask Ω and its in-image 4-neighbours ``N_p``::

    |N_p| f_p - Σ_{q ∈ N_p ∩ Ω} f_q = Σ_{q ∈ N_p} v_pq + Σ_{q ∈ N_p \\ Ω} t_q

with the guidance ``v_pq = s_p - s_q`` (or, for mixed gradients, whichever of the source and
target differences is larger in magnitude, per edge and channel) and ``f = t`` outside Ω.
Dropping missing neighbours at the image border is the Neumann condition there.

Solver: only the mask's bounding box is touched, and the unknown is the *correction*
``c = f - s``. For plain cloning ``c`` is discrete-harmonic in Ω with the data ``t - s`` on the
pixels around it, so it is smooth and cheap to resolve. All channels are solved at once by
iterative refinement: the residual is formed in float64, and each correction of it is solved
in float32 by conjugate gradients preconditioned with a geometric multigrid V(1,1)-cycle
(vertex-centred coarsening, red-black Gauss–Seidel, bilinear interpolation). Grids are stored
as their four 2x2 sub-lattices so that every red-black sweep is contiguous numpy slicing.
After each float64 residual, one V-cycle estimates the remaining error (the preconditioned
spectrum lies in about [0.75, 1.35]); refinement stops when that estimate is at most ``rtol``
times the data range, and the estimate is added as a last correction. Boxes at most
``_COARSEST`` cells across are solved directly in float64. Pure numpy/scipy: importing this
module does not start Dr.Jit.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

__all__ = ["PoissonError", "poisson_blend"]

_COARSEST = 48          # direct solve once a level is at most this many cells across
_INNER_RTOL = 1e-4      # float32 CG: residual reduction per refinement step
_MAX_INNER = 50
_MAX_REFINE = 10
_SUBLATTICES = ((0, 0), (0, 1), (1, 0), (1, 1))   # red: 0 and 3, black: 1 and 2
_RED, _BLACK = (0, 3), (1, 2)


class PoissonError(ValueError):
    """Bad input to :func:`poisson_blend`; the message names the problem and the fix."""


# ----------------------------------------------------------------------------------------------
# Grid levels
# ----------------------------------------------------------------------------------------------

def _degree(active: np.ndarray, framed: np.ndarray) -> np.ndarray:
    """|N_p| for active cells: their neighbours inside the image (``framed`` has a frame)."""
    count = (framed[:-2, 1:-1].astype(np.int8) + framed[2:, 1:-1] + framed[1:-1, :-2]
             + framed[1:-1, 2:])
    return np.where(active, count, 0)


class _Level:
    """The masked 5-point operator ``D_p x_p - Σ_q x_q`` on one grid, as four 2x2 sub-lattices.

    Arrays on a level have shape (C, 4, h + 2, w + 2): sub-lattice ``k = 2a + b`` holds the
    cells (2i + a, 2j + b), framed by zeros. Inactive cells hold 0, so the frame and the mask
    need no special cases in the stencil.
    """

    def __init__(self, active: np.ndarray, framed: np.ndarray, channels: int):
        self.active = active
        h, w = active.shape[0] // 2, active.shape[1] // 2
        self.h, self.w = h, w
        degree = _degree(active, framed)
        split = np.stack([degree[a::2, b::2] for a, b in _SUBLATTICES])[:, None]
        self.degree = split.astype(np.float32)
        self.inverse = np.where(split > 0, 1.0 / np.maximum(split, 1), 0.0).astype(np.float32)
        self.mask = (split > 0).astype(np.float32)
        self.interp = self.mask * np.array([1, 0.5, 0.5, 0.25], np.float32)[:, None, None, None]
        self.interior = (slice(None), slice(1, h + 1), slice(1, w + 1))
        self.neighbours = []
        for a, b in _SUBLATTICES:
            views = []
            for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
                (di, a2), (dj, b2) = divmod(a + dy, 2), divmod(b + dx, 2)
                views.append((2 * a2 + b2, (slice(None), slice(1 + di, 1 + di + h),
                                            slice(1 + dj, 1 + dj + w))))
            self.neighbours.append(views)
        shape = (channels, 4, h + 2, w + 2)
        self.x = np.zeros(shape, np.float32)
        self.b = np.zeros(shape, np.float32)
        self.r = np.zeros(shape, np.float32)
        self.tmp = np.empty((channels, h, w), np.float32)
        self.coarse_rhs = np.empty((channels, h, w), np.float32)
        self.coarse_x = np.zeros((channels, h + 2, w + 2), np.float32)

    def __repr__(self) -> str:
        return f"_Level(shape={self.active.shape}, unknowns={int(self.active.sum())})"

    def split(self, natural: np.ndarray, out: np.ndarray) -> np.ndarray:
        for k, (a, b) in enumerate(_SUBLATTICES):
            out[:, k][self.interior] = natural[:, a::2, b::2]
        return out

    def merge(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        for k, (a, b) in enumerate(_SUBLATTICES):
            out[:, a::2, b::2] = x[:, k][self.interior]
        return out

    def neighbour_sum(self, x: np.ndarray, k: int, out: np.ndarray) -> np.ndarray:
        (k0, s0), (k1, s1), (k2, s2), (k3, s3) = self.neighbours[k]
        np.add(x[:, k0][s0], x[:, k1][s1], out=out)
        np.add(out, x[:, k2][s2], out=out)
        return np.add(out, x[:, k3][s3], out=out)

    def apply(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = A x`` in float32, as ``D (x - Σ/D)`` so inactive cells need no mask."""
        for k in range(4):
            q = out[:, k][self.interior]
            self.neighbour_sum(x, k, q)
            q *= self.inverse[k]
            np.subtract(x[:, k][self.interior], q, out=q)
            q *= self.degree[k]
        return out

    def residual64(self, x: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = b - A x`` in float64 with exact integer coefficients (no rounded 1/D)."""
        tmp = np.empty(self.tmp.shape)
        for k in range(4):
            r = out[:, k][self.interior]
            self.neighbour_sum(x, k, r)
            r *= self.mask[k]
            r += b[:, k][self.interior]
            r -= np.multiply(self.degree[k], x[:, k][self.interior], out=tmp)
        return out

    def smooth(self, x: np.ndarray, b: np.ndarray, colour: tuple[int, int]) -> None:
        for k in colour:
            s = self.neighbour_sum(x, k, self.tmp)
            s += b[:, k][self.interior]
            np.multiply(s, self.inverse[k], out=x[:, k][self.interior])

    def red_residual(self, x: np.ndarray, b: np.ndarray) -> None:
        """Residual on the red cells; after a black sweep the black residual is exactly 0."""
        for k in _RED:
            r = self.r[:, k][self.interior]
            self.neighbour_sum(x, k, r)
            r += b[:, k][self.interior]
            r *= self.inverse[k]
            r -= x[:, k][self.interior]
            r *= self.degree[k]

    def restrict(self) -> np.ndarray:
        """Pᵀ r for bilinear P (black residual is 0): coarse cell (i, j) is fine (2i, 2j)."""
        h, w = self.h, self.w
        r0, r3 = self.r[:, 0], self.r[:, 3]
        out = self.coarse_rhs
        np.add(r3[:, 1:h + 1, 1:w + 1], r3[:, :h, 1:w + 1], out=out)
        out += r3[:, 1:h + 1, :w]
        out += r3[:, :h, :w]
        out *= 0.25
        out += r0[self.interior]
        return out

    def prolong(self, e: np.ndarray, x: np.ndarray) -> None:
        """``x += mask · P e`` for the zero-framed coarse correction ``e`` (C, h + 2, w + 2)."""
        h, w = self.h, self.w
        e00, e01 = e[:, 1:h + 1, 1:w + 1], e[:, 1:h + 1, 2:w + 2]
        e10, e11 = e[:, 2:h + 2, 1:w + 1], e[:, 2:h + 2, 2:w + 2]
        t = self.tmp
        x[:, 0][self.interior] += e00
        for k, extra in ((1, (e01,)), (2, (e10,)), (3, (e01, e10, e11))):
            np.add(e00, extra[0], out=t)
            for more in extra[1:]:
                t += more
            t *= self.interp[k]
            x[:, k][self.interior] += t


class _Direct:
    """Sparse LU of the masked operator on the coarsest grid (natural layout)."""

    def __init__(self, active: np.ndarray, framed: np.ndarray):
        h, w = active.shape
        cells = np.flatnonzero(active)
        index = -np.ones(h * w, np.int64)
        index[cells] = np.arange(cells.size)
        rows, cols = [cells], [cells]
        vals = [_degree(active, framed).ravel()[cells].astype(np.float64)]
        for step, pairs in ((1, active[:, :-1] & active[:, 1:]), (w, active[:-1] & active[1:])):
            edges = np.zeros((h, w), bool)
            edges[:pairs.shape[0], :pairs.shape[1]] = pairs     # cell p links to p + step
            p = np.flatnonzero(edges)
            for a, b in ((p, p + step), (p + step, p)):
                rows.append(a), cols.append(b), vals.append(-np.ones(p.size))
        rows, cols = index[np.concatenate(rows)], index[np.concatenate(cols)]
        matrix = sp.csc_matrix((np.concatenate(vals), (rows, cols)), shape=(cells.size,) * 2)
        self.cells, self.lu = cells, spl.splu(matrix)

    def __repr__(self) -> str:
        return f"_Direct(unknowns={self.cells.size})"

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A⁻¹ b`` for (C, h, w) ``b``, zero on inactive cells, in float64."""
        channels = b.shape[0]
        x = np.zeros(b.shape)
        flat = b.reshape(channels, -1)[:, self.cells].T.astype(np.float64)
        x.reshape(channels, -1)[:, self.cells] = self.lu.solve(flat).T
        return x


def _hierarchy(active: np.ndarray, framed: np.ndarray, channels: int) -> list:
    """Levels with sub-lattices, then a direct solver; coarse cell (i, j) is fine (2i, 2j).

    ``framed`` says which cells, and which cells of a one-cell frame around the grid, lie in
    the image: cells outside it are Neumann, inactive cells inside it Dirichlet.
    """
    levels = []
    while max(active.shape) > _COARSEST:
        # The coarse frame is the fine frame: a coarse grid ends where the fine grid does.
        keep = [np.r_[0, 1:n + 2:2] for n in active.shape]
        coarse_active, coarse_framed = active[::2, ::2], framed[np.ix_(*keep)]
        # A coarse grid without Dirichlet cells would be singular (all-Neumann): stop before.
        if not (coarse_active.any() and (coarse_framed[1:-1, 1:-1] & ~coarse_active).any()):
            break
        levels.append(_Level(active, framed, channels))
        active, framed = coarse_active, coarse_framed
    levels.append(_Direct(active, framed))
    return levels


def _vcycle(levels: list, k: int) -> np.ndarray:
    """Symmetric V(1,1) cycle on ``levels[k].b`` from zero: an SPD preconditioner for CG."""
    level = levels[k]
    x, b = level.x, level.b
    for j in _RED:                                   # red sweep from x = 0: no neighbours yet
        np.multiply(b[:, j][level.interior], level.inverse[j], out=x[:, j][level.interior])
    level.smooth(x, b, _BLACK)
    level.red_residual(x, b)
    rhs = level.restrict()
    e = level.coarse_x
    inner = e[level.interior]
    coarse = levels[k + 1]
    if isinstance(coarse, _Direct):
        inner[...] = coarse.solve(rhs)
    else:
        coarse.split(rhs, coarse.b)
        coarse.merge(_vcycle(levels, k + 1), inner)
    level.prolong(e, x)
    level.smooth(x, b, _BLACK)
    level.smooth(x, b, _RED)
    return x


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per-channel inner products (BLAS: channels are contiguous)."""
    return np.array([np.dot(a.ravel(), b.ravel()) for a, b in zip(u, v)], np.float64)


def _cg32(levels: list, b: np.ndarray, tolerance: float) -> tuple[np.ndarray, bool]:
    """Float32 multigrid-preconditioned CG for ``A e = b`` from ``e = 0``.

    Returns ``(e, final)``. The first V-cycle estimates ``A⁻¹ b`` to within the preconditioned
    spectrum (about [0.75, 1.35] here); if that is at most ``tolerance`` everywhere the
    estimate itself is returned as final. Otherwise CG runs to a residual of
    ``_INNER_RTOL`` · |b|.
    """
    fine = levels[0]
    np.copyto(fine.b, b)
    z = _vcycle(levels, 0)
    if np.abs(z).max() <= tolerance:
        return z.copy(), True
    goal = _INNER_RTOL ** 2 * _dot(b, b)
    e = np.zeros_like(b)
    r = b.copy()
    q = np.zeros_like(b)
    tmp = np.empty_like(b)
    p = z.copy()
    rz = _dot(r, z)
    for _ in range(_MAX_INNER):
        fine.apply(p, q)
        alpha = (rz / np.maximum(_dot(p, q), np.finfo(float).tiny)).astype(np.float32)
        alpha = alpha[:, None, None, None]
        e += np.multiply(p, alpha, out=tmp)
        r -= np.multiply(q, alpha, out=tmp)
        if np.all(_dot(r, r) <= goal):
            break
        # Polak-Ribière β tolerates the float32 rounding inside the preconditioner.
        r_z_old = _dot(r, z)
        np.copyto(fine.b, r)
        z = _vcycle(levels, 0)
        rz_new = _dot(r, z)
        beta = ((rz_new - r_z_old) / np.maximum(rz, np.finfo(float).tiny)).astype(np.float32)
        rz = rz_new
        p *= beta[:, None, None, None]
        p += z
    return e, False


def _solve(levels: list, b: np.ndarray, tolerance: float) -> np.ndarray:
    """Iterative refinement: float64 residuals, float32 multigrid-CG corrections.

    ``b`` is float64, in the fine level's sub-lattice layout (natural for a direct solve).
    """
    fine = levels[0]
    if isinstance(fine, _Direct):
        return fine.solve(b)
    x = np.zeros_like(b)
    r = b.copy()
    for _ in range(_MAX_REFINE):
        e, final = _cg32(levels, r.astype(np.float32), tolerance)
        x += e
        if final:
            return x
        fine.residual64(x, b, r)
    raise RuntimeError("poisson_blend: the solver did not converge; please report this mask")


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------

def _check_image(name: str, image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype not in (np.float32, np.float64):
        raise PoissonError(f"{name} has dtype {a.dtype}; pass float32 or float64 "
                           f"(e.g. {name}.astype(np.float32) / 255 for 8-bit images)")
    if a.ndim not in (2, 3):
        raise PoissonError(f"{name} has shape {a.shape}; expected (H, W) or (H, W, C)")
    if not np.isfinite(a).all():
        raise PoissonError(f"{name} contains NaN or infinity; replace them before blending")
    return a


def _check_mask(mask, shape: tuple[int, int]) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise PoissonError(f"mask has shape {m.shape}; expected a 2-D (H, W) array")
    if m.shape != shape:
        raise PoissonError(f"mask shape {m.shape} does not match the image's {shape}")
    if m.dtype != np.bool_:
        if m.dtype.kind not in "iuf" or not np.isin(m, (0, 1)).all():
            raise PoissonError(f"mask (dtype {m.dtype}) must be boolean or hold only 0 and 1; "
                               "convert it with mask > 0")
        m = m != 0
    if not m.any():
        raise PoissonError("mask is empty; mark at least one pixel to blend")
    if m.all():
        raise PoissonError("mask covers the whole image, so no target pixel gives a boundary "
                           "value and the Poisson problem is ill-posed; leave at least one "
                           "pixel unmasked")
    return m


# ----------------------------------------------------------------------------------------------
# Public entry point
# ----------------------------------------------------------------------------------------------

def poisson_blend(target: np.ndarray, source: np.ndarray, mask: np.ndarray,
                  mixed: bool = False, normalize: bool = False,
                  rtol: float = 1e-6) -> np.ndarray:
    """Seamlessly clone ``source`` into ``target`` inside ``mask`` (Γ in CraftMesh, Eq. 1).

    .. list-table::
       :header-rows: 1

       * - Parameter
         - Description
       * - ``target``
         - (H, W) or (H, W, C) float32/float64 image; gives the result outside the mask and
           the boundary values.
       * - ``source``
         - Same shape as ``target``; its gradients guide the result inside the mask.
       * - ``mask``
         - (H, W) boolean (or 0/1) array: the pixels to solve for. May touch the image
           border (Neumann there); must be neither empty nor the whole image.
       * - ``mixed``
         - Per edge and channel, guide by whichever of the source and target differences
           is larger in magnitude (Pérez et al.'s mixed gradients).
       * - ``normalize``
         - For normal maps (C >= 2): rescale each masked pixel to unit length afterwards
           (zero vectors stay zero).
       * - ``rtol``
         - Stop once the estimated remaining error is at most ``rtol`` times the data range
           (peak-to-peak of target and source over the mask's bounding box). Measured: the
           2048² bench ends at 3e-8 of the range with the default; small boxes (at most 48
           cells across) are solved directly, to float64 round-off.

    Returns a new array of dtype ``result_type(target, source)``; outside the mask it equals
    ``target`` exactly. Inputs are never modified. Raises :class:`PoissonError` on bad input.
    """
    t = _check_image("target", target)
    s = _check_image("source", source)
    if s.shape != t.shape:
        raise PoissonError(f"source shape {s.shape} does not match target shape {t.shape}")
    m = _check_mask(mask, t.shape[:2])
    if normalize and (t.ndim != 3 or t.shape[2] < 2):
        raise PoissonError(f"normalize=True needs vector pixels (H, W, C>=2), got {t.shape}")
    if not (isinstance(rtol, (int, float, np.floating)) and 0 < rtol < 1):
        raise PoissonError(f"rtol={rtol!r} must be a number in (0, 1), e.g. 1e-6")
    out = t.astype(np.result_type(t, s), copy=True)

    # ---------------------------------------------- bounding box, one pixel of boundary around
    ys, xs = np.nonzero(m)
    y0, x0 = max(ys.min() - 1, 0), max(xs.min() - 1, 0)
    y1, x1 = min(ys.max() + 2, m.shape[0]), min(xs.max() + 2, m.shape[1])
    crop = (slice(y0, y1), slice(x0, x1))
    tb = np.moveaxis(t[crop].reshape(y1 - y0, x1 - x0, -1), -1, 0).astype(np.float64)
    sb = np.moveaxis(s[crop].reshape(y1 - y0, x1 - x0, -1), -1, 0).astype(np.float64)
    mb = m[crop]
    h, w = mb.shape
    channels = tb.shape[0]

    # ------------------------- pad to a multiple of the coarsening factor with inactive cells
    factor = 1
    while -(-max(h, w) // factor) > _COARSEST:
        factor *= 2
    shape = tuple(-(-n // factor) * factor for n in (h, w))
    active = np.zeros(shape, bool)
    active[:h, :w] = mb
    yy, xx = np.ogrid[y0 - 1:y0 + shape[0] + 1, x0 - 1:x0 + shape[1] + 1]
    framed = (yy >= 0) & (yy < m.shape[0]) & (xx >= 0) & (xx < m.shape[1])

    # ----------------------------- right-hand side for the correction c = f - s, edge by edge
    # Every neighbour of a masked pixel lies in the crop or outside the image (Neumann: dropped).
    # Plain cloning: b_p = Σ (t_q - s_q) over the unmasked neighbours q of p.
    ring = (tb - sb) * ~mb
    b = np.zeros((channels,) + shape)
    bb = b[:, :h, :w]
    bb[:, :, :-1] += ring[:, :, 1:]
    bb[:, :, 1:] += ring[:, :, :-1]
    bb[:, :-1] += ring[:, 1:]
    bb[:, 1:] += ring[:, :-1]
    if mixed:
        for axis in (2, 1):
            lo = (slice(None),) * axis + (slice(None, -1),)
            hi = (slice(None),) * axis + (slice(1, None),)
            # Guidance minus the source difference it replaces, where the target's is larger.
            gs, gt = sb[lo] - sb[hi], tb[lo] - tb[hi]
            extra = np.where(np.abs(gt) > np.abs(gs), gt - gs, 0.0)
            bb[lo] += extra
            bb[hi] -= extra
    bb *= mb

    # ------------------------------------------------------------------------------- solve
    levels = _hierarchy(active, framed, channels)
    fine = levels[0]
    tolerance = rtol * max(np.ptp(tb), np.ptp(sb), np.finfo(float).tiny)
    if isinstance(fine, _Direct):
        c = _solve(levels, b, tolerance)
    else:
        sub = _solve(levels, fine.split(b, np.zeros((channels,) + fine.b.shape[1:])), tolerance)
        c = fine.merge(sub, b)
    values = np.moveaxis(c[:, :h, :w] + sb, 0, -1)                          # (h, w, C)
    if normalize:
        length = np.linalg.norm(values, axis=-1, keepdims=True)
        values /= np.where(length > 0, length, 1.0)
    region = out[crop].reshape(values.shape)          # a view: (H, W) images get C = 1
    np.copyto(region, values, where=mb[..., None])
    return out

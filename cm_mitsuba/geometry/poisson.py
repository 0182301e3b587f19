"""Poisson image editing Γ (Pérez et al. 2003): seamless cloning of a source into a target.

The discrete problem, for every pixel ``p`` in the mask Ω and its in-image 4-neighbours ``N_p``::

    |N_p| f_p - Σ_{q ∈ N_p ∩ Ω} f_q = Σ_{q ∈ N_p} v_pq + Σ_{q ∈ N_p \\ Ω} t_q

with the guidance ``v_pq = s_p - s_q`` (or, for mixed gradients, whichever of the source and
target differences is larger in magnitude, per edge and channel) and ``f = t`` outside Ω.
Dropping missing neighbours at the image border is the Neumann condition there.

Solver: only the mask's bounding box is touched, and the unknown is the *correction*
``c = f - s``. For plain cloning ``c`` is discrete-harmonic in Ω with the data ``t - s`` on the
pixels around it, so it is smooth and cheap to resolve. The work runs as Dr.Jit kernels on the
LLVM backend (vectorised, on all cores; every size is an opaque kernel parameter, so a new
image size compiles nothing). Iterative refinement: the residual is formed in float64, and
each correction of it is solved in float32 by conjugate gradients preconditioned with a
geometric multigrid V(1,1)-cycle (vertex-centred coarsening, red-black Gauss–Seidel, bilinear
interpolation). Grids are stored as their four 2x2 sub-lattices, each channel one block of
rows, so a red-black sweep reads two neighbours in place and two at a fixed offset. A V-cycle
after each float64 residual estimates the remaining error; refinement stops when that estimate
is at most ``_TRUST · rtol`` times the data range (the estimate can be low by the inverse of
the preconditioned operator's smallest eigenvalue), and the estimate is added as a last
correction. Boxes at most ``_DIRECT`` cells across are solved directly in float64 (scipy's
sparse LU); the coarsest multigrid grid (at most ``_COARSEST`` across) by its dense inverse
on the device, so that a V-cycle never waits for the host.
"""
from __future__ import annotations

import importlib

import drjit as dr
import mitsuba as mi
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from scipy.sparse.csgraph import connected_components

from ..errors import BadInput

# The active variant's backend (cm_mitsuba selects one on import), without AD: the solver needs no
# gradients and the plain arrays trace shorter kernels.
_BACKEND = importlib.import_module("drjit.cuda" if (mi.variant() or "").startswith("cuda") else "drjit.llvm")
Bool, Float, Float64, Int32, UInt8, UInt32 = (_BACKEND.Bool, _BACKEND.Float, _BACKEND.Float64, _BACKEND.Int32,
                                              _BACKEND.UInt8, _BACKEND.UInt32)

__all__ = ["PoissonError", "poisson_blend"]

_DIRECT = 48            # boxes at most this many cells across: sparse LU, no multigrid
_COARSEST = 16          # multigrid stops once a level is at most this many cells across
_DENSE = 256            # a coarsest grid with at most this many unknowns: dense inverse
_STORED = 1 << 17       # levels with at most this many cells store their index arrays
_INNER_RTOL = 1e-4      # float32 CG: residual reduction of the first refinement step
_MAX_INNER = 50
_MARGIN = 0.3           # CG reduces the residual 1/_MARGIN further than the estimate asks
_MAX_REFINE = 10
_TRUST = 0.2            # accept a V-cycle error estimate of at most this part of rtol
_SUBLATTICES = ((0, 0), (0, 1), (1, 0), (1, 1))   # red: 0 and 3, black: 1 and 2
_RED, _BLACK = (0, 3), (1, 2)
_STEPS = ((0, -1), (0, 1), (-1, 0), (1, 0))
# Neighbour of sub-lattice k in direction d: (sub-lattice, row offset, column offset).
_NEIGHBOURS = tuple(tuple((2 * ((a + dy) % 2) + (b + dx) % 2, (a + dy) // 2, (b + dx) // 2)
                          for dy, dx in _STEPS) for a, b in _SUBLATTICES)
_TINY = np.finfo(float).tiny
_TINY32 = 1e-30


class PoissonError(BadInput):
    """Bad input to :func:`poisson_blend`; the message names the problem and the fix."""


class _Divisor:
    """``divmod(q, n)`` of non-negative Int32 lanes in a kernel, without recompiling per ``n``.

    Float64 is exact here (q < 2^31) and vectorises; integer division does not.
    """

    def __init__(self, n: int):
        self.n, self.inverse = dr.opaque(Int32, n), dr.opaque(Float64, 1.0 / n)

    def __repr__(self) -> str:
        return f"_Divisor({self.n[0]})"

    def __call__(self, q: Int32) -> tuple[Int32, Int32]:
        d = Int32(dr.floor((Float64(q) + 0.5) * self.inverse))
        return d, q - d * self.n


# ----------------------------------------------------------------------------------------------
# Grid levels
# ----------------------------------------------------------------------------------------------

def _degree(active: np.ndarray, framed: np.ndarray) -> np.ndarray:
    """|N_p| for active cells: their neighbours inside the image (``framed`` has a frame)."""
    count = (framed[:-2, 1:-1].astype(np.uint8) + framed[2:, 1:-1] + framed[1:-1, :-2]
             + framed[1:-1, 2:])
    return np.where(active, count, 0).astype(np.uint8)


def _sum4(t: list) -> object:
    return (t[0] + t[1]) + (t[2] + t[3])


def _lane_channel(size: int, ends: list) -> UInt32:
    """The channel of each lane of a channel-blocked array (``ends``: opaque block ends)."""
    q, c = dr.arange(Int32, size), UInt32(0)
    for k, end in enumerate(ends):
        c = dr.select(q >= end, UInt32(k + 1), c)
    return c


class _Level:
    """The masked 5-point operator ``D_p x_p - Σ_q x_q`` on one grid, as four 2x2 sub-lattices.

    A vector on a level is a list of four Dr.Jit arrays; sub-lattice ``k = 2a + b`` holds the
    cells (2i + a, 2j + b) of every channel, channel ``c`` in rows ``c (h + 2)`` onwards, each
    channel framed by zeros. Inactive cells hold 0 and have degree 0, so the frame and the mask
    need no special cases in the stencil. A grid of odd size gets one inactive row or column.
    The level's *natural* layout (one array, channel blocks of the (H + 2) x (W + 2) framed
    grid) is its parent's sub-lattice layout, or the crop's for the finest level.
    """

    def __init__(self, active: np.ndarray, framed: np.ndarray, channels: int,
                 natural: tuple[int, int]):
        h, w = active.shape[0] // 2, active.shape[1] // 2
        self.h, self.w, self.channels = h, w, channels
        self.block = (h + 2) * (w + 2)
        self.size = channels * self.block
        degree = _degree(active, framed)
        self.degree = []
        for a, b in _SUBLATTICES:
            d = np.zeros((channels, h + 2, w + 2), np.uint8)
            d[:, 1:-1, 1:-1] = degree[None, a::2, b::2]
            self.degree.append(UInt8(d.ravel()))
        self.row, self.last = dr.opaque(Int32, w + 2), dr.opaque(Int32, self.size - 1)
        self.channel_ends = [dr.opaque(Int32, (c + 1) * self.block) for c in range(channels - 1)]
        self.by_block, self.by_row = _Divisor(self.block), _Divisor(w + 2)
        big_h, big_w = natural
        # Sub-lattice (a, b) has ceil((H - a) / 2) rows of natural cells; the rest is padding.
        self.extent = [(dr.opaque(Int32, (big_h - a + 1) // 2), dr.opaque(Int32, (big_w - b + 1) // 2))
                       for a, b in _SUBLATTICES]
        self.natural_row = dr.opaque(Int32, big_w + 2)
        self.natural_block = dr.opaque(Int32, (big_h + 2) * (big_w + 2))
        self.natural_size = channels * (big_h + 2) * (big_w + 2)
        self.natural_h, self.natural_w = dr.opaque(Int32, big_h), dr.opaque(Int32, big_w)
        self.natural_by_block = _Divisor((big_h + 2) * (big_w + 2))
        self.natural_by_row = _Divisor(big_w + 2)
        self._inverse, self._shift, self._cells, self._natural = {}, {}, {}, {}
        self._channel = None

    def __repr__(self) -> str:
        return f"_Level(sub-lattices={self.h}x{self.w}, channels={self.channels})"

    # ------------------------------------------------------------------------- stencil parts
    # Index and coefficient expressions are built once per level and stay lazy: every kernel
    # that uses one recomputes it inline, and Python traces it only once.
    def _keep(self, value):
        """Small levels are bound by tracing and launches, not memory: store their index
        arrays instead of recomputing them in every kernel."""
        if self.size <= _STORED:
            dr.eval(value)
        return value

    def inverse(self, k: int) -> Float:
        if k not in self._inverse:
            d = Float(self.degree[k])
            self._inverse[k] = dr.select(d > 0, dr.rcp(d), 0.0)
        return self._inverse[k]

    def shifted(self, x, di: int, dj: int):
        """``x`` read at a fixed offset of (di rows, dj columns) within its sub-lattice."""
        if di == 0 and dj == 0:
            return x
        if (di, dj) not in self._shift:
            lane = dr.arange(Int32, self.size) + (di * self.row + dj)
            self._shift[di, dj] = self._keep(UInt32(dr.clip(lane, 0, self.last)))
        return dr.gather(type(x), x, self._shift[di, dj])

    def neighbours(self, x: list, k: int):
        return _sum4([self.shifted(x[k2], di, dj) for k2, di, dj in _NEIGHBOURS[k]])

    def relax(self, x: list, b: list, k: int) -> Float:
        return (b[k] + self.neighbours(x, k)) * self.inverse(k)

    def residual(self, x: list, b: list, k: int):
        d = type(x[k])(self.degree[k])
        return dr.select(d > 0, b[k] + self.neighbours(x, k) - d * x[k], 0)

    def smooth(self, x: list, b: list, colour: tuple[int, int]) -> None:
        for k in colour:
            x[k] = self.relax(x, b, k)
        dr.eval(x[colour[0]], x[colour[1]])

    # ----------------------------------------------------------------- grid transfer (coarse)
    def cells(self, k: int) -> tuple[Int32, Int32, Int32, Bool]:
        """Channel and natural (row, column) of sub-lattice ``k``'s lanes, and which are real."""
        if k not in self._cells:
            a, b = _SUBLATTICES[k]
            c, rest = self.by_block(dr.arange(Int32, self.size))
            i, j = self.by_row(rest)
            rows, cols = self.extent[k]
            real = (i >= 1) & (i <= rows) & (j >= 1) & (j <= cols)
            self._cells[k] = self._keep((c, 2 * i + (a - 2), 2 * j + (b - 2), real))
        return self._cells[k]

    def natural_index(self, k: int) -> tuple[UInt32, Bool]:
        """Where sub-lattice ``k``'s cells sit in the natural framed layout."""
        if k not in self._natural:
            c, y, x, real = self.cells(k)
            index = UInt32(c * self.natural_block + (y + 1) * self.natural_row + x + 1)
            self._natural[k] = self._keep((index, real))
        return self._natural[k]

    def merge(self, x: list):
        """The four sub-lattices interleaved into the natural framed layout (one gather each,
        masked: a scatter into zeros would cost a memset and a kernel per sub-lattice)."""
        c, rest = self.natural_by_block(dr.arange(Int32, self.natural_size))
        y, x_ = self.natural_by_row(rest)
        y, x_ = y - 1, x_ - 1
        real = (y >= 0) & (y < self.natural_h) & (x_ >= 0) & (x_ < self.natural_w)
        index = UInt32(c * self.block + ((y >> 1) + 1) * self.row + (x_ >> 1) + 1)
        k = (y & 1) * 2 + (x_ & 1)
        out = dr.zeros(type(x[0]), 1)
        for j in range(4):
            out = dr.select(k == j, dr.gather(type(x[j]), x[j], index, real & (k == j)), out)
        dr.eval(out)
        return out

    def restrict_from(self, fine: "_Level", r0: Float, r3: Float) -> list:
        """Pᵀ r of the fine red residual (its black residual is 0), in this level's layout.

        Coarse cell (i, j) is fine cell (2i, 2j): fine sub-lattice 0 and its four diagonal
        neighbours in sub-lattice 3, at weights 1 and 1/4.
        """
        out = []
        for k in range(4):
            index, real = self.natural_index(k)
            at = Int32(index)
            r3_at = [dr.gather(Float, r3, UInt32(at + o), real)
                     for o in (0, -fine.row, -1, -fine.row - 1)]
            out.append(dr.gather(Float, r0, index, real) + 0.25 * _sum4(r3_at))
        dr.eval(out)
        return out

    def restrict(self, r0: Float, r3: Float) -> Float:
        """Pᵀ r in natural layout (for a directly solved coarse grid)."""
        s = self.shifted
        out = r0 + 0.25 * _sum4([r3, s(r3, -1, 0), s(r3, 0, -1), s(r3, -1, -1)])
        dr.eval(out)
        return out

    def prolong(self, e: Float, x: list) -> None:
        """``x += mask · P e`` for the coarse correction ``e`` in natural layout."""
        s = self.shifted
        e01, e10, e11 = s(e, 0, 1), s(e, 1, 0), s(e, 1, 1)
        inside = [Float(d) > 0 for d in self.degree]
        x[0] = x[0] + e                    # coarse cells are the fine sub-lattice 0
        x[1] = x[1] + dr.select(inside[1], 0.5 * (e + e01), 0)
        x[2] = x[2] + dr.select(inside[2], 0.5 * (e + e10), 0)
        x[3] = x[3] + dr.select(inside[3], 0.25 * _sum4([e, e01, e10, e11]), 0)
        dr.eval(x)

    # -------------------------------------------------------------------- per-channel algebra
    def per_channel(self, values: Float) -> Float:
        """Per-channel scalars (a C-lane array, left on the device) broadcast to the cells."""
        if self._channel is None:        # lazy and traced once: every CG step uses it
            self._channel = _lane_channel(self.size, self.channel_ends)
        return dr.gather(Float, values, self._channel)

    def channel_sum(self, products: Float) -> Float:
        """Per-channel sums of an evaluated cell array (C lanes)."""
        return dr.block_sum(products, self.block)

    def search_direction(self, z: list, p: list | None, beta: Float | None,
                         e: list | None, alpha: Float | None):
        """``p' = z + β p``, ``q = A p'``, the products ``p'·q`` and ``e + α p``, in one kernel.

        (The update of ``e`` by the previous step rides along: it reads ``p`` anyway.)
        """
        if p is None:
            new, get = z, (lambda k2, di, dj: self.shifted(z[k2], di, dj))
        else:
            new = [zk + beta * pk for zk, pk in zip(z, p)]
            get = (lambda k2, di, dj: self.shifted(z[k2], di, dj)
                   + beta * self.shifted(p[k2], di, dj))
            e = [ek + alpha * pk for ek, pk in zip(e, p)]
        q = []
        for k in range(4):
            d = Float(self.degree[k])
            around = _sum4([get(k2, di, dj) for k2, di, dj in _NEIGHBOURS[k]])
            q.append(d * new[k] - dr.select(d > 0, around, 0))
        products = _sum4([nk * qk for nk, qk in zip(new, q)])
        dr.eval(new, q, products, e)
        return new, q, products, e


def _operator(active: np.ndarray, framed: np.ndarray) -> tuple[np.ndarray, sp.csc_matrix]:
    """The active cells (flat indices) and the masked 5-point matrix over them."""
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
    return cells, sp.csc_matrix((np.concatenate(vals), (rows, cols)), shape=(cells.size,) * 2)


class _Direct:
    """Sparse LU of the masked operator (float64, on the host; natural framed layout)."""

    def __init__(self, active: np.ndarray, framed: np.ndarray, channels: int):
        self.cells, matrix = _operator(active, framed)
        self.lu = spl.splu(matrix)
        self.shape = (channels, active.shape[0] + 2, active.shape[1] + 2)

    def __repr__(self) -> str:
        return f"_Direct(unknowns={self.cells.size})"

    def solve(self, rhs):
        """``A⁻¹ rhs`` for a framed natural-layout Dr.Jit array, as the same type."""
        channels, rows, cols = self.shape
        b = rhs.numpy().reshape(self.shape)[:, 1:-1, 1:-1].reshape(channels, -1)
        inner = np.zeros((channels, (rows - 2) * (cols - 2)))
        inner[:, self.cells] = self.lu.solve(b[:, self.cells].T.astype(np.float64)).T
        x = np.zeros(self.shape)
        x[:, 1:-1, 1:-1] = inner.reshape(channels, rows - 2, cols - 2)
        return type(rhs)(x.ravel().astype(np.float32 if type(rhs) is Float else np.float64))


class _Dense:
    """The coarsest grid's inverse as a dense float32 matrix on the device.

    Solving on the device keeps a V-cycle free of host round trips, so kernels queue up
    while Python traces the next ones.
    """

    def __init__(self, active: np.ndarray, framed: np.ndarray, channels: int):
        cells, matrix = _operator(active, framed)
        inverse = np.linalg.inv(matrix.toarray())
        n = cells.size
        self.n, self.channels = n, channels
        self.inverse = Float(((inverse + inverse.T) / 2).astype(np.float32).ravel())
        h, w = active.shape
        framed_index = (cells // w + 1) * (w + 2) + cells % w + 1
        block = (h + 2) * (w + 2)
        self.cells = UInt32((framed_index[None] + block * np.arange(channels)[:, None])
                            .astype(np.uint32).ravel())
        # Natural framed cell -> its unknown (c n + i), or -1: the result is a gather.
        unknown = -np.ones((channels, block), np.int32)
        unknown[:, framed_index] = np.arange(channels * n, dtype=np.int32).reshape(channels, n)
        self.unknown = Int32(unknown.ravel())
        self.by_matrix, self.by_row = _Divisor(n * n), _Divisor(n)

    def __repr__(self) -> str:
        return f"_Dense(unknowns={self.n})"

    def solve(self, rhs: Float) -> Float:
        lane = dr.arange(Int32, self.channels * self.n * self.n)
        c, entry = self.by_matrix(lane)
        i, j = self.by_row(entry)
        b = dr.gather(Float, rhs, dr.gather(UInt32, self.cells, UInt32(c * self.n + j)))
        x = dr.block_sum(dr.gather(Float, self.inverse, UInt32(entry)) * b, self.n)
        out = dr.gather(Float, x, UInt32(self.unknown), self.unknown >= 0)
        dr.eval(out)
        return out


def _hierarchy(active: np.ndarray, framed: np.ndarray, channels: int) -> list:
    """Levels with sub-lattices, then a direct solver; coarse cell (i, j) is fine (2i, 2j).

    ``framed`` says which cells, and which cells of a one-cell frame around the grid, lie in
    the image: cells outside it are Neumann, inactive cells inside it Dirichlet.
    """
    levels = []
    while max(active.shape) > (_COARSEST if levels else _DIRECT):
        # Odd sizes get an inactive row/column; the frame moves out with its value, so the
        # cells beside the new row see the same neighbour as before.
        pad = ((0, active.shape[0] % 2), (0, active.shape[1] % 2))
        even, even_framed = np.pad(active, pad), np.pad(framed, pad, mode="edge")
        # The coarse frame is the fine frame: a coarse grid ends where the fine grid does.
        keep = [np.r_[0, 1:n + 2:2] for n in even.shape]
        coarse_active, coarse_framed = even[::2, ::2], even_framed[np.ix_(*keep)]
        # A coarse grid without Dirichlet cells would be singular (all-Neumann): stop before.
        if not (coarse_active.any() and (coarse_framed[1:-1, 1:-1] & ~coarse_active).any()):
            break
        levels.append(_Level(even, even_framed, channels, active.shape))
        active, framed = coarse_active, coarse_framed
    dense = levels and active.sum() <= _DENSE
    levels.append((_Dense if dense else _Direct)(active, framed, channels))
    return levels


# ----------------------------------------------------------------------------------------------
# Solver
# ----------------------------------------------------------------------------------------------

def _vcycle(levels: list, k: int, b: list) -> list:
    """Symmetric V(1,1) cycle from zero (an SPD preconditioner for CG).

    The last red sweep is left lazy, so that whoever reads the result fuses it.
    """
    level = levels[k]
    x = [None] * 4
    for j in _RED:                                   # red sweep from x = 0: no neighbours yet
        x[j] = b[j] * level.inverse(j)
    dr.eval(x[0], x[3])
    level.smooth(x, b, _BLACK)
    r0, r3 = level.residual(x, b, 0), level.residual(x, b, 3)
    dr.eval(r0, r3)
    coarse = levels[k + 1]
    if isinstance(coarse, _Level):
        xc = _vcycle(levels, k + 1, coarse.restrict_from(level, r0, r3))
        dr.eval(xc[0], xc[3])                        # one kernel: merge gathers from them
        e = coarse.merge(xc)
    else:
        e = coarse.solve(level.restrict(r0, r3))
    level.prolong(e, x)
    level.smooth(x, b, _BLACK)
    for j in _RED:
        x[j] = level.relax(x, b, j)
    return x


def _precondition(levels: list, r: list, estimate: bool = False):
    """``z = M⁻¹ r`` (evaluated), the per-channel ``r·z`` and, if asked, ``max |z|``."""
    fine = levels[0]
    z = _vcycle(levels, 0, r)
    products = _sum4([rk * zk for rk, zk in zip(r, z)])
    if not estimate:
        dr.eval(z, products)
        return z, fine.channel_sum(products), None
    largest = dr.maximum(dr.maximum(dr.abs(z[0]), dr.abs(z[1])),
                         dr.maximum(dr.abs(z[2]), dr.abs(z[3])))
    dr.eval(z, products, largest)
    return z, fine.channel_sum(products), float(dr.max(largest)[0])


def _cg32(levels: list, b: list, tolerance: float) -> tuple[list, bool]:
    """Float32 multigrid-preconditioned CG for ``A e = b`` from ``e = 0``.

    Returns ``(e, final)``. The first V-cycle estimates ``A⁻¹ b``; if that is at most
    ``_TRUST · tolerance`` everywhere the estimate itself is returned as final. Otherwise CG
    reduces the residual as far as the estimate says the error must shrink (times
    ``_MARGIN``; falling short only costs another refinement step), but by at least 10 and
    at most ``_INNER_RTOL``, which float32 CG reaches reliably. Later V-cycles are no such
    estimate: CG leaves its residual in the extreme eigenvectors, and accepting them
    under-solved irregular masks by 3x. The CG scalars stay on the device: the only host
    read per iteration is the convergence test.
    """
    fine = levels[0]
    z, rz, largest = _precondition(levels, b, estimate=True)
    if largest <= _TRUST * tolerance:
        return z, True
    reduction = min(max(_INNER_RTOL, _MARGIN * tolerance / largest), 0.1)
    goal = reduction ** 2 * fine.channel_sum(_sum4([bk * bk for bk in b])).numpy()
    e = [dr.zeros(Float, fine.size) for _ in range(4)]
    r, p, beta, alpha = list(b), None, None, None
    for _ in range(_MAX_INNER):
        p, q, pq, e = fine.search_direction(z, p, beta, e, alpha)
        alpha = fine.per_channel(rz) / dr.maximum(fine.per_channel(fine.channel_sum(pq)), _TINY32)
        r = [rk - alpha * qk for rk, qk in zip(r, q)]
        rr = _sum4([rk * rk for rk in r])
        dr.eval(r, rr)
        if np.all(fine.channel_sum(rr).numpy() <= goal):
            break
        z, rz_new, _ = _precondition(levels, r)
        beta = fine.per_channel(rz_new) / dr.maximum(fine.per_channel(rz), _TINY32)
        rz = rz_new
    return [ek + alpha * pk for ek, pk in zip(e, p)], False


def _solve(levels: list, b: list, tolerance: float) -> list:
    """Iterative refinement: float64 residuals, float32 multigrid-CG corrections."""
    fine = levels[0]
    x = [dr.zeros(Float64, fine.size) for _ in range(4)]
    r = b
    for _ in range(_MAX_REFINE):
        e, final = _cg32(levels, [Float(rk) for rk in r], tolerance)
        x = [xk + Float64(ek) for xk, ek in zip(x, e)]
        dr.eval(x)
        if final:
            return x
        r = [fine.residual(x, b, k) for k in range(4)]
        dr.eval(r)
    raise RuntimeError("poisson_blend: the solver did not converge; please report this mask")


# ----------------------------------------------------------------------------------------------
# Right-hand side and result (kernels over the crop)
# ----------------------------------------------------------------------------------------------

class _Crop:
    """The mask's bounding box (plus one pixel) as Dr.Jit arrays, channel-last like numpy."""

    def __init__(self, t: np.ndarray, s: np.ndarray, m: np.ndarray):
        self.h, self.w = m.shape
        self.channels = t.shape[2]
        self.t, self.s = (_upload(a) for a in (t, s))
        self.m = Bool(np.ascontiguousarray(m).ravel())
        self.height, self.width = dr.opaque(Int32, self.h), dr.opaque(Int32, self.w)

    def __repr__(self) -> str:
        return f"_Crop({self.h}x{self.w}x{self.channels})"

    def inside(self, y: Int32, x: Int32) -> Bool:
        return (y >= 0) & (y < self.height) & (x >= 0) & (x < self.width)

    def read(self, image, y: Int32, x: Int32, c, active: Bool) -> Float64:
        index = UInt32((y * self.width + x) * self.channels + c)
        return Float64(dr.gather(type(image), image, index, active))

    def masked(self, y: Int32, x: Int32, active: Bool) -> Bool:
        return active & dr.gather(Bool, self.m, UInt32(y * self.width + x), active)

    def rhs(self, y: Int32, x: Int32, c: Int32, mixed: bool) -> Float64:
        """Right-hand side for the correction at crop pixel (y, x), channel c (0 off-mask).

        Plain cloning: Σ (t_q - s_q) over the unmasked in-image neighbours q of p. Mixed
        gradients add, per edge, the guidance minus the source difference it replaces.
        """
        here = self.masked(y, x, self.inside(y, x))
        tp = sp_ = None
        if mixed:
            tp, sp_ = self.read(self.t, y, x, c, here), self.read(self.s, y, x, c, here)
        b = Float64(0)
        for dy, dx in _STEPS:
            yq, xq = y + dy, x + dx
            ok = here & self.inside(yq, xq)
            tq, sq = self.read(self.t, yq, xq, c, ok), self.read(self.s, yq, xq, c, ok)
            b += dr.select(ok & ~self.masked(yq, xq, ok), tq - sq, 0.0)
            if mixed:
                gt, gs = tp - tq, sp_ - sq
                b += dr.select(ok & (dr.abs(gt) > dr.abs(gs)), gt - gs, 0.0)
        return dr.select(here, b, 0.0)

    def compose(self, correction: Float64, normalize: bool, dtype: np.dtype) -> np.ndarray:
        """``s + c`` on the mask (unit length if ``normalize``), ``t`` elsewhere: (h, w, C).

        ``correction`` is in the crop's natural framed layout (C, h + 2, w + 2).
        """
        rows, cols = self.h + 2, self.w + 2
        p = dr.arange(Int32, self.h * self.w)
        y, x = _Divisor(self.w)(p)
        mask = dr.gather(Bool, self.m, UInt32(p))
        f = []
        for c in range(self.channels):
            at = UInt32((c * rows + y + 1) * cols + x + 1)
            f.append(self.read(self.s, y, x, c, True) + dr.gather(Float64, correction, at))
        if normalize:
            length = dr.sqrt(sum(v * v for v in f))
            scale = dr.select(length > 0, dr.rcp(length), 1.0)
            f = [v * scale for v in f]
        kind = Float if dtype == np.float32 else Float64
        out = dr.zeros(kind, self.h * self.w * self.channels)
        for c in range(self.channels):
            index = UInt32(p * self.channels + c)
            dr.scatter(out, dr.select(mask, kind(f[c]), kind(dr.gather(type(self.t), self.t,
                                                                          index))), index)
        dr.eval(out)
        return out.numpy().reshape(self.h, self.w, self.channels)


def _upload(a: np.ndarray):
    flat = np.ascontiguousarray(a).ravel()
    return (Float if flat.dtype == np.float32 else Float64)(flat)


def _natural_rhs(crop: _Crop, mixed: bool) -> Float64:
    """The right-hand side in the crop's natural framed layout, for a direct solve."""
    rows, cols = crop.h + 2, crop.w + 2
    c, rest = _Divisor(rows * cols)(dr.arange(Int32, crop.channels * rows * cols))
    y, x = _Divisor(cols)(rest)
    b = crop.rhs(y - 1, x - 1, c, mixed)
    dr.eval(b)
    return b


def _sublattice_rhs(crop: _Crop, fine: _Level, mixed: bool) -> list:
    """The right-hand side straight into the fine level's four sub-lattices."""
    out = []
    for k in range(4):
        c, y, x, real = fine.cells(k)
        out.append(dr.select(real, crop.rhs(y, x, c, mixed), 0.0))
    dr.eval(out)
    return out


def _linked_solve(t: np.ndarray, s: np.ndarray, m: np.ndarray, right: np.ndarray, down: np.ndarray,
                  mixed: bool) -> np.ndarray:
    """``s + c`` on the mask, where the correction ``c`` solves the linked-neighbour problem
    (:func:`poisson_blend`'s ``links``) in float64 with a sparse LU: (h, w, C)."""
    h, w, channels = t.shape
    inside = m.ravel()
    cells = np.flatnonzero(inside)
    index = -np.ones(h * w, np.int64)
    index[cells] = np.arange(cells.size)
    tt, ss = t.reshape(-1, channels).astype(np.float64), s.reshape(-1, channels).astype(np.float64)
    degree = np.zeros(cells.size)
    rhs = np.zeros((cells.size, channels))
    anchored = np.zeros(cells.size, bool)
    rows, cols = [], []
    for step, link in ((1, right), (w, down)):
        full = np.zeros((h, w), bool)
        full[:link.shape[0], :link.shape[1]] = link
        p = np.flatnonzero(full)
        for a, b in ((p, p + step), (p + step, p)):      # the equation of a, its neighbour b
            a, b = a[inside[a]], b[inside[a]]
            ia = index[a]
            np.add.at(degree, ia, 1.0)
            if mixed:           # the guidance minus the source difference it replaces
                gs, gt = ss[a] - ss[b], tt[a] - tt[b]
                np.add.at(rhs, ia, np.where(np.abs(gt) > np.abs(gs), gt - gs, 0.0))
            inner = inside[b]
            rows.append(ia[inner]), cols.append(index[b[inner]])
            outer = ~inner
            np.add.at(rhs, ia[outer], tt[b[outer]] - ss[b[outer]])
            anchored[ia[outer]] = True
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(cells.size,) * 2)
    # a part with no boundary value: pin one of its cells to zero correction (Pérez's problem
    # fixes it only up to a constant there; zero keeps the source)
    count, label = connected_components(graph, directed=False)
    free = np.ones(count, bool)
    free[label[anchored]] = False
    pins = np.zeros(cells.size)
    _, first = np.unique(label, return_index=True)
    pins[first[free]] = 1.0
    matrix = (sp.diags(degree + pins) - graph).tocsc()
    correction = spl.splu(matrix).solve(rhs)
    f = ss[cells] + correction
    values = np.zeros((h * w, channels))
    values[cells] = f
    return values.reshape(h, w, channels)


def _compose(out: np.ndarray, crop: tuple, values: np.ndarray, m: np.ndarray, normalize: bool) -> np.ndarray:
    """``out`` with the solved mask pixels of ``values`` (h, w, C) written into its ``crop``."""
    if normalize:
        length = np.linalg.norm(values, axis=-1, keepdims=True)
        values = np.where(length > 0, values / np.maximum(length, _TINY), values)
    region = out[crop].reshape(values.shape)
    region[m] = values[m].astype(out.dtype)
    out[crop] = region.reshape(out[crop].shape)
    return out


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------

def _check_links(links, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    try:
        right, down = (np.asarray(a) for a in links)
    except (TypeError, ValueError):
        raise PoissonError("links must be a pair (right, down) of boolean arrays") from None
    h, w = shape
    if right.shape != (h, w - 1) or down.shape != (h - 1, w) or right.dtype != np.bool_ or down.dtype != np.bool_:
        raise PoissonError(f"links must be boolean arrays of shape {(h, w - 1)} (right) and {(h - 1, w)} "
                           f"(down) for a {h}x{w} image; got {right.dtype} {right.shape} and {down.dtype} {down.shape}")
    return right, down


def _check_image(name: str, image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype not in (np.float32, np.float64):
        raise PoissonError(f"{name} has dtype {a.dtype}; pass float32 or float64 "
                           f"(e.g. {name}.astype(np.float32) / 255 for 8-bit images)")
    if a.ndim not in (2, 3):
        raise PoissonError(f"{name} has shape {a.shape}; expected (H, W) or (H, W, C)")
    return a


def _check_finite(name: str, pixels: np.ndarray) -> None:
    if not np.isfinite(pixels).all():
        raise PoissonError(f"{name} contains NaN or infinity where the blend reads it (the "
                           "mask and the pixels around it); replace them before blending")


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
                  rtol: float = 1e-6, links: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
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
           bench ends at 5e-8 (512²) and 2e-7 (2048²) of the range with the default; small
           boxes (at most 48 cells across) are solved directly, to float64 round-off.
       * - ``links``
         - Optional ``(right, down)`` boolean arrays of shape (H, W-1) and (H-1, W): whether
           pixel (y, x) neighbours (y, x+1), and (y+1, x). Unlinked pixels are not neighbours
           (Neumann across the cut, as at the image border): in a render, pixels on either
           side of an occluding contour show different surfaces, and the target behind a
           silhouette must not pull the surface in front towards its colour. A part of the
           mask linked to no unmasked pixel has no boundary value and keeps the source
           (zero correction). Solved directly (float64 sparse LU) whatever the size.

    Returns a new array of dtype ``result_type(target, source)``; outside the mask it equals
    ``target`` exactly. Inputs are never modified. Raises :class:`PoissonError` on bad input,
    including NaN or infinity where the blend reads (the mask's bounding box and one pixel
    around it; values elsewhere are copied through untouched).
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
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    y0, x0 = max(rows[0] - 1, 0), max(cols[0] - 1, 0)
    y1, x1 = min(rows[-1] + 2, m.shape[0]), min(cols[-1] + 2, m.shape[1])
    crop = (slice(y0, y1), slice(x0, x1))
    tc, sc, mb = t[crop], s[crop], m[crop]
    _check_finite("target", tc)
    _check_finite("source", sc)
    h, w = mb.shape
    channels = 1 if t.ndim == 2 else t.shape[2]

    if links is not None:
        right, down = _check_links(links, m.shape)
        values = _linked_solve(tc.reshape(h, w, channels), sc.reshape(h, w, channels), mb,
                               right[y0:y1, x0:x1 - 1], down[y0:y1 - 1, x0:x1], mixed)
        return _compose(out, crop, values, mb, normalize)

    yy, xx = np.ogrid[y0 - 1:y1 + 1, x0 - 1:x1 + 1]
    framed = (yy >= 0) & (yy < m.shape[0]) & (xx >= 0) & (xx < m.shape[1])

    # ------------------------------------------------------------------------------- solve
    data = _Crop(tc.reshape(h, w, channels), sc.reshape(h, w, channels), mb)
    levels = _hierarchy(mb, framed, channels)
    fine = levels[0]
    tolerance = rtol * max(np.ptp(tc), np.ptp(sc), _TINY)
    if isinstance(fine, _Direct):
        c = fine.solve(_natural_rhs(data, mixed))
    else:
        c = fine.merge(_solve(levels, _sublattice_rhs(data, fine, mixed), tolerance))
    values = data.compose(c, normalize, out.dtype)
    out[crop] = values.reshape(out[crop].shape)      # (H, W) images: C = 1
    return out

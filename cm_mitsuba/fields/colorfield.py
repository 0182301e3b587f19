"""Trainable residual colour fields over a 3D box, in Dr.Jit.

Texture harmonisation (:mod:`cm_mitsuba.texture.harmonize`) writes the harmonised colour
of the new region as ``C_new(p) = C_init(p) + R(p)``: the frozen initial colour
plus a residual ``R`` that starts at exactly zero. Two residual models:

- :class:`GridField`: a sum of dense trilinear grids, coarse to fine. The coarse
  levels carry region-wide colour shifts in a few steps, the fine ones local
  corrections near the seam. Cheap to trace and evaluate on the CPU (default).
- :class:`HashGridField`: ``drjit.nn`` multiresolution hash encoding + small ReLU
  MLP, fp32 (fp16 gave NaN gradients on LLVM), last layer zero-initialised.

Both expose ``eval(x, y, z) -> list[Float]`` (one array per channel) and
``register(opt)`` / ``pull(opt)`` to hand their parameters to, and take them
back from, a :class:`drjit.opt.Adam` (call ``pull`` after every ``opt.step()``).
"""
from __future__ import annotations

import numpy as np
import drjit as dr
import mitsuba as mi
from drjit import nn


class _BoxField:
    """Shared part: the axis-aligned box that maps points to [0, 1]^3."""

    def __init__(self, bbox_min, bbox_max, channels: int):
        lo = np.asarray(bbox_min, np.float64)
        hi = np.asarray(bbox_max, np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ValueError(f"box must satisfy min < max in 3D, got {lo} / {hi}")
        self.bbox_min, self.bbox_max, self.channels = lo, hi, int(channels)

    def _unit(self, x: mi.Float, y: mi.Float, z: mi.Float) -> list[mi.Float]:
        # Clamped: points slightly outside the box (finite-difference offsets) read the border.
        # Opaque box constants: as literals they would be compiled into every kernel, and each
        # new region (a new box) would recompile them all (~20-30 s per edit).
        ext = self.bbox_max - self.bbox_min
        return [dr.clip((v - dr.opaque(mi.Float, float(o))) * dr.opaque(mi.Float, 1.0 / float(e)), 0.0, 1.0)
                for v, o, e in zip((x, y, z), self.bbox_min, ext)]

    def eval_numpy(self, points: np.ndarray) -> np.ndarray:
        """The residual at ``points`` (K,3) as a (K, channels) float32 array (no gradients)."""
        p = np.asarray(points, np.float32)
        with dr.suspend_grad():
            out = self.eval(*(mi.Float(p[:, k]) for k in range(3)))
        return np.stack([np.asarray(c, np.float32) for c in out], axis=1)


class GridField(_BoxField):
    """Residual colour as a sum of dense trilinear grids over a box.

    ============== ===========================================================
    bbox_min/max   Corners of the box (3,), e.g. the padded region bounds.
    channels       Colour channels (3 for RGB, 5 for RGB + roughness + metallic).
    resolutions    Vertices per axis of each level (default 4, 8, 16, 32).
    ============== ===========================================================
    """

    def __init__(self, bbox_min, bbox_max, channels: int, resolutions=(4, 8, 16, 32)):
        super().__init__(bbox_min, bbox_max, channels)
        self.resolutions = tuple(int(r) for r in resolutions)
        if not self.resolutions or min(self.resolutions) < 2:
            raise ValueError(f"grid resolutions must be >= 2, got {resolutions}")
        self.levels = [dr.zeros(mi.Float, r ** 3 * self.channels) for r in self.resolutions]

    def __repr__(self) -> str:
        return f"GridField(channels={self.channels}, resolutions={self.resolutions})"

    def register(self, opt: dr.opt.Optimizer) -> None:
        for r, data in zip(self.resolutions, self.levels):
            opt[f"grid{r}"] = data
        self.pull(opt)  # the optimiser holds grad-enabled copies; evaluate those

    def pull(self, opt: dr.opt.Optimizer) -> None:
        self.levels = [opt[f"grid{r}"] for r in self.resolutions]

    def eval(self, x: mi.Float, y: mi.Float, z: mi.Float) -> list[mi.Float]:
        u = self._unit(x, y, z)
        out = [mi.Float(0.0) for _ in range(self.channels)]
        for r, data in zip(self.resolutions, self.levels):
            s = [v * (r - 1) for v in u]
            i0 = [dr.minimum(mi.UInt32(dr.floor(v)), r - 2) for v in s]
            f = [v - mi.Float(i) for v, i in zip(s, i0)]
            for corner in range(8):
                bits = [(corner >> k) & 1 for k in range(3)]
                w = mi.Float(1.0)
                for k in range(3):
                    w *= f[k] if bits[k] else 1.0 - f[k]
                cell = ((i0[0] + bits[0]) * r + (i0[1] + bits[1])) * r + (i0[2] + bits[2])
                base = cell * self.channels
                for c in range(self.channels):
                    out[c] += w * dr.gather(mi.Float, data, base + c)
        return out


class HashGridField(_BoxField):
    """Residual colour as a ``drjit.nn`` hash-grid encoding + ReLU MLP (fp32).

    ================ =========================================================
    bbox_min/max     Corners of the box (3,).
    channels         Colour channels.
    n_levels         Hash-grid levels (default 8), 2 features each.
    base_resolution  Coarsest level resolution (default 4), growth 1.5 per level.
    hashmap_size     Entries per level (default 2^14).
    width            Hidden width of the 2-hidden-layer MLP (default 32).
    seed             Seeds the encoding and weight initialisation.
    ================ =========================================================

    The output layer starts at zero, so the residual is exactly 0 before training.
    """

    def __init__(self, bbox_min, bbox_max, channels: int, n_levels: int = 8, base_resolution: int = 4,
                 hashmap_size: int = 2 ** 14, width: int = 32, seed: int = 0):
        super().__init__(bbox_min, bbox_max, channels)
        self.encoding = nn.HashGridEncoding(
            mi.Float, 3, n_levels=n_levels, n_features_per_level=2, hashmap_size=hashmap_size,
            base_resolution=base_resolution, per_level_scale=1.5, rng=dr.rng(seed=seed))
        net = nn.Sequential(nn.Linear(-1, width), nn.ReLU(), nn.Linear(-1, width), nn.ReLU(),
                            nn.Linear(-1, self.channels))
        net = net.alloc(mi.TensorXf, 2 * n_levels, rng=dr.rng(seed=seed + 1))
        last = net.layers[-1]
        last.weights = dr.zeros(mi.TensorXf, last.weights.shape)
        self.net = nn.pack(net, layout="training")
        self.width = width

    def __repr__(self) -> str:
        return (f"HashGridField(channels={self.channels}, levels={self.encoding.n_levels}, "
                f"hashmap_size={self.encoding.hashmap_size}, width={self.width})")

    def register(self, opt: dr.opt.Optimizer) -> None:
        opt["encoding"] = self.encoding.data
        opt["weights"] = self.net["weights"]
        # The usual hash-grid recipe: the MLP learns 10x slower than the table.
        opt.set_learning_rate(weights=float(opt.lr) * 0.1)
        self.pull(opt)

    def pull(self, opt: dr.opt.Optimizer) -> None:
        self.encoding.data = opt["encoding"]
        self.net["weights"] = opt["weights"]  # an in-place write: the layer views alias this buffer
        dr.eval(self.net["weights"])          # flush it, or the next kernel sees a dirty variable

    def eval(self, x: mi.Float, y: mi.Float, z: mi.Float) -> list[mi.Float]:
        features = self.encoding(self._unit(x, y, z))
        return list(self.net(nn.CoopVec(features)))

"""Colour encodings shared by every stage: sRGB display values <-> linear RGB, and CIELAB.

Textures and vertex colours are stored as display (sRGB) values in [0, 1]; renders and
glTF factors are linear. numpy only (and colour-science for CIELAB), so readers and
metrics need no Mitsuba variant.
"""
from __future__ import annotations

import numpy as np


def to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB display values to linear (IEC 61966-2-1)."""
    c = np.clip(np.asarray(srgb, np.float32), 0, None)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear values to sRGB display values, clipped to [0, 1]."""
    c = np.clip(np.asarray(linear, np.float32), 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def lab_from_srgb(colors: np.ndarray) -> np.ndarray:
    """CIELAB (D65) of sRGB display values: (..., >=3) -> (..., 3), via colour-science."""
    import colour

    rgb = np.clip(np.asarray(colors, np.float64)[..., :3], 0.0, 1.0)
    return colour.XYZ_to_Lab(colour.sRGB_to_XYZ(rgb))


def delta_e2000(lab_a: np.ndarray, lab_b: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference of two arrays of CIELAB colours (..., 3)."""
    import colour

    return colour.delta_E(np.asarray(lab_a, np.float64), np.asarray(lab_b, np.float64), method="CIE 2000")

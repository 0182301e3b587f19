"""Small test meshes as ``(vertices (V,3) float64, faces (F,3))``, shared by the test folders,
and where the real ones are (``SHARED_MESHES``)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

#: the folder of real evaluation meshes beside the project (tests that need it skip without it)
SHARED_MESHES = Path(os.environ.get("CM_MITSUBA_SHARED_MESHES", Path(__file__).resolve().parents[2] / "shared" / "meshes"))


def ball(radius, centre, subdivisions=2) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of ``radius`` around ``centre``."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.array(s.vertices) + centre, np.array(s.faces)


def box(extents, centre) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of ``extents`` around ``centre``."""
    b = trimesh.creation.box(extents=extents)
    return np.array(b.vertices) + centre, np.array(b.faces)


def cylinder(radius, height, centre, sections=32) -> tuple[np.ndarray, np.ndarray]:
    """A z-aligned cylinder of ``radius`` and ``height`` around ``centre``."""
    c = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    c.apply_translation(centre)
    return np.array(c.vertices), np.array(c.faces)

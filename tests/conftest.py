"""Shared pytest set-up: cm_mitsuba first (it picks libLLVM before Dr.Jit starts)."""
from __future__ import annotations

import sys
from pathlib import Path

import cm_mitsuba  # noqa: F401  (must precede drjit / mitsuba)
import pytest

# the folders mirror the package's subpackages; shared helpers (meshes.py) live here
sys.path.insert(0, str(Path(__file__).resolve().parent))
from meshes import SHARED_MESHES  # noqa: E402


@pytest.fixture
def shared_meshes() -> Path:
    """The folder of real evaluation meshes; the test is skipped when it is absent."""
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"shared meshes not found at {SHARED_MESHES}")
    return SHARED_MESHES

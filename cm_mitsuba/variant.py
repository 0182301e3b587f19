"""Choose the Mitsuba variant and (re-)register this package's plugins for it."""
from __future__ import annotations

import os

import drjit as dr
import mitsuba as mi

from .errors import Failure

DEFAULT = "llvm_ad_rgb"
SUPPORTED = ("llvm_ad_rgb", "cuda_ad_rgb")


class VariantError(Failure):
    """The requested Mitsuba variant cannot run here."""


def available(name: str) -> bool:
    """Whether Mitsuba ships ``name`` and its Dr.Jit backend can start."""
    if name not in mi.variants():
        return False
    backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM
    try:
        return bool(dr.has_backend(backend))
    except Exception:
        return False


def set_variant(name: str | None = None) -> str:
    """Activate ``name`` (default: $CM_MITSUBA_VARIANT or ``llvm_ad_rgb``) and register plugins.

    Plugins are registered per variant, so this is the way to switch variants
    after importing cm_mitsuba.
    """
    name = name or os.environ.get("CM_MITSUBA_VARIANT") or DEFAULT
    if name not in SUPPORTED:
        raise VariantError(f"variant {name!r} is not supported; use one of {', '.join(SUPPORTED)}")
    if not available(name):
        hint = "no CUDA device/driver was found" if name.startswith("cuda") else "the LLVM backend did not start"
        raise VariantError(f"Mitsuba variant {name!r} is unavailable here ({hint}); use {DEFAULT!r}.")
    if mi.variant() != name:
        mi.set_variant(name)
    from . import plugins

    plugins.register()
    return name

"""Mitsuba plugins of cm_mitsuba, installed as ``cm_mitsuba.plugins``.

One integrator per module; each module exposes ``register()``, which registers
its class with the active variant. :func:`register` finds and calls them all
(``cm_mitsuba.set_variant`` does so, since registration is per variant).
"""
from __future__ import annotations

import importlib
import pkgutil


def modules() -> list[str]:
    """Names of the plugin modules in this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def register() -> None:
    """Register every plugin of the package with the active Mitsuba variant."""
    for name in modules():
        module = importlib.import_module(f"{__name__}.{name}")
        module.register()

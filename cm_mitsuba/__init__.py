"""cm_mitsuba: CraftMesh-style generative mesh editing by Poisson seamless fusion, on Mitsuba 3.

Importing the package selects a usable libLLVM for Dr.Jit (see :mod:`cm_mitsuba.llvm`),
activates the ``llvm_ad_rgb`` variant (or ``$CM_MITSUBA_VARIANT``) and registers the
package's Mitsuba integrators, so scene dicts and XML files can name them.
Import it before ``drjit`` or ``mitsuba``.
"""
from .llvm import LLVMNotFoundError, configure as _configure_llvm

_configure_llvm()

from .variant import VariantError, set_variant  # noqa: E402

set_variant()


def _thread_count() -> None:
    """``CM_MITSUBA_THREADS=N`` limits Dr.Jit's worker threads (set by the batch runner per case)."""
    import os

    value = os.environ.get("CM_MITSUBA_THREADS")
    if value:
        import drjit

        drjit.set_thread_count(max(1, int(value)))


_thread_count()

__version__ = "0.1.0"
__all__ = ["LLVMNotFoundError", "VariantError", "set_variant", "__version__"]

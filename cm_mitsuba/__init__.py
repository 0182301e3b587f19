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

__version__ = "0.1.0"
__all__ = ["LLVMNotFoundError", "VariantError", "set_variant", "__version__"]

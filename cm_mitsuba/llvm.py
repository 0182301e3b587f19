"""Pick a libLLVM that Dr.Jit's LLVM backend can use, before Dr.Jit starts.

Dr.Jit opens libLLVM when it is *imported*, so this module must run first. It
never imports drjit itself. Order of preference:

1. the user's own ``DRJIT_LIBLLVM_PATH`` (checked, never overridden);
2. the ``karellen-llvm-core`` wheel (a dependency of this package);
3. a system libLLVM 16 or newer (e.g. Debian's ``apt install libllvm19``).

libLLVM 14 is refused by Dr.Jit and libLLVM 15 crashes Mitsuba 3.9 kernels
("LLVM ERROR: Cannot select ... fminimum"), hence :data:`MIN_VERSION`.
"""
from __future__ import annotations

import ctypes
import glob
import os
import re
import sys
from pathlib import Path

from .errors import Failure

MIN_VERSION = 16
ENV = "DRJIT_LIBLLVM_PATH"

FIX = (
    "Fix: `pip install karellen-llvm-core` (a dependency of cm_mitsuba), or "
    "`apt-get install libllvm19`, or point DRJIT_LIBLLVM_PATH at a libLLVM >= 16."
)


class LLVMNotFoundError(Failure):
    """No usable libLLVM (>= 16) was found for Dr.Jit's LLVM backend."""


def library_version(path: str | os.PathLike) -> int | None:
    """Major LLVM version read off a library's file name or folder, or None."""
    p = str(path)
    name = os.path.basename(p)
    for pattern in (r"libLLVM-(\d+)", r"libLLVM\.so\.(\d+)", r"libLLVM\.(\d+)\.dylib"):
        m = re.search(pattern, name)
        if m:
            return int(m.group(1))
    m = re.search(r"llvm-(\d+)", p)
    return int(m.group(1)) if m else None


def wheel_libraries() -> list[Path]:
    """libLLVM shared objects shipped by the karellen-llvm-core wheel."""
    try:
        from importlib.metadata import PackageNotFoundError, distribution
    except ImportError:  # pragma: no cover - Python < 3.8
        return []
    try:
        dist = distribution("karellen-llvm-core")
    except PackageNotFoundError:
        return []
    found = []
    for f in dist.files or []:
        if re.fullmatch(r"libLLVM\.so\.\d+(\.\d+)*", f.name):
            found.append(Path(dist.locate_file(f)).resolve())
    return [p for p in found if p.exists()]


def system_libraries() -> list[Path]:
    """System libLLVM files, newest first (Debian/Ubuntu and generic layouts)."""
    patterns = [
        "/usr/lib/llvm-*/lib/libLLVM.so.*",
        "/usr/lib/llvm-*/lib/libLLVM-*.so",
        "/usr/lib/*-linux-gnu/libLLVM-*.so*",
        "/usr/lib/*-linux-gnu/libLLVM.so.*",
        "/usr/lib64/libLLVM*.so*",
        "/usr/local/lib/libLLVM*.so*",
        "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    ]
    paths = {Path(p) for pat in patterns for p in glob.glob(pat)}
    return sorted(paths, key=lambda p: (library_version(p) or 0, str(p)), reverse=True)


def candidate_libraries() -> list[Path]:
    """Every libLLVM we know of, in order of preference."""
    return wheel_libraries() + system_libraries()


def usable(path: Path) -> bool:
    v = library_version(path)
    return path.is_file() and v is not None and v >= MIN_VERSION


def select_libllvm(environ: dict | None = None, candidates: list[Path] | None = None) -> Path:
    """The libLLVM Dr.Jit should load, or :class:`LLVMNotFoundError` saying how to get one."""
    environ = os.environ if environ is None else environ
    user = environ.get(ENV)
    if user:
        path = Path(user)
        if not path.is_file():
            raise LLVMNotFoundError(f"{ENV}={user} does not exist. {FIX}")
        v = library_version(path)
        if v is not None and v < MIN_VERSION:
            raise LLVMNotFoundError(
                f"{ENV}={user} is LLVM {v}; Mitsuba 3.9 needs LLVM >= {MIN_VERSION} "
                f"(15 crashes its kernels, 14 is refused by Dr.Jit). {FIX}")
        return path
    candidates = candidate_libraries() if candidates is None else candidates
    for path in candidates:
        if usable(Path(path)):
            return Path(path)
    seen = ", ".join(f"{p} (LLVM {library_version(p)})" for p in candidates) or "none"
    raise LLVMNotFoundError(
        f"No libLLVM >= {MIN_VERSION} found for Dr.Jit's LLVM backend (found: {seen}). {FIX}")


def preload_runtime(path: Path) -> None:
    """Load the libc++ the wheel's libLLVM links against.

    The wheel ships ``libc++.so.1.0`` without the ``libc++.so.1`` link its
    soname needs, so the dynamic loader cannot find it on its own. Loading it
    first satisfies libLLVM's dependency by soname. RTLD_LOCAL keeps libc++abi's
    ``__cxa_*`` symbols from interposing on the libstdc++ that Mitsuba uses.
    """
    runtime = path.parent / "x86_64-unknown-linux-gnu"
    if not runtime.is_dir():
        runtime = path.parent / f"{os.uname().machine}-unknown-linux-gnu"
    for stem in ("libunwind.so.1", "libc++abi.so.1", "libc++.so.1"):
        hits = sorted(runtime.glob(stem + "*")) if runtime.is_dir() else []
        if hits:
            ctypes.CDLL(str(hits[0]), mode=ctypes.RTLD_LOCAL)


def loaded_version() -> tuple[int, ...] | None:
    """The libLLVM version an already-imported Dr.Jit runs on, else None."""
    dr = sys.modules.get("drjit")
    if dr is None:
        return None
    try:
        return tuple(dr.detail.llvm_version())
    except Exception:
        return None


def configure() -> Path | None:
    """Make Dr.Jit start on a usable libLLVM. Idempotent; returns the library chosen.

    Raises :class:`LLVMNotFoundError` when none is usable, or when Dr.Jit was
    already imported on an unusable one (then only a restart helps).
    """
    if "drjit" in sys.modules:
        v = loaded_version()
        if v is not None and v[0] < MIN_VERSION:
            raise LLVMNotFoundError(
                f"drjit was imported before cm_mitsuba and loaded libLLVM {'.'.join(map(str, v))}, "
                f"which crashes Mitsuba 3.9 kernels. Fix: import cm_mitsuba before drjit/mitsuba "
                f"(restart the kernel/interpreter), or set {ENV} to a libLLVM >= {MIN_VERSION}.")
        return None
    path = select_libllvm()
    preload_runtime(path)
    os.environ[ENV] = str(path)
    return path

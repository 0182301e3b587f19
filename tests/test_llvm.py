"""libLLVM selection: the user's choice is honoured, old versions are refused with a clear fix."""
from __future__ import annotations

import os
import subprocess
import sys

import drjit as dr
import pytest

from cm_mitsuba import llvm


def _python(code: str, **env) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if k != llvm.ENV}
    full.update(env)
    return subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, timeout=300)


def test_running_llvm_is_new_enough():
    assert dr.detail.llvm_version()[0] >= llvm.MIN_VERSION


@pytest.mark.parametrize("name, version", [
    ("libLLVM-15.so.1", 15), ("libLLVM.so.23.1", 23), ("libLLVM-14.0.6.so", 14),
    ("/usr/lib/llvm-19/lib/libLLVM.so", 19), ("libfoo.so", None)])
def test_library_version_from_name(name, version):
    assert llvm.library_version(name) == version


def test_select_skips_old_and_picks_first_new(tmp_path):
    old, new = tmp_path / "libLLVM-15.so.1", tmp_path / "libLLVM-19.so.1"
    old.touch(), new.touch()
    assert llvm.select_libllvm(environ={}, candidates=[old, new]) == new


def test_no_usable_library_names_the_fix(tmp_path):
    old = tmp_path / "libLLVM-15.so.1"
    old.touch()
    with pytest.raises(llvm.LLVMNotFoundError, match="karellen-llvm-core.*libllvm19"):
        llvm.select_libllvm(environ={}, candidates=[old])


def test_user_path_missing_or_old_is_refused(tmp_path):
    with pytest.raises(llvm.LLVMNotFoundError, match="does not exist"):
        llvm.select_libllvm(environ={llvm.ENV: str(tmp_path / "nope.so")})
    old = tmp_path / "libLLVM-15.so.1"
    old.touch()
    with pytest.raises(llvm.LLVMNotFoundError, match="LLVM 15"):
        llvm.select_libllvm(environ={llvm.ENV: str(old)})


def test_user_path_is_honoured(tmp_path):
    chosen = llvm.select_libllvm(environ={})
    out = _python("import os, cm_mitsuba, drjit as dr; print(os.environ['DRJIT_LIBLLVM_PATH']); "
                  "print(dr.detail.llvm_version()[0])", **{llvm.ENV: str(chosen)})
    assert out.returncode == 0, out.stderr
    path, major = out.stdout.split()
    assert path == str(chosen) and int(major) >= llvm.MIN_VERSION


def test_import_fails_with_one_clear_message(tmp_path):
    out = _python("import cm_mitsuba", **{llvm.ENV: str(tmp_path / "missing.so")})
    assert out.returncode != 0
    assert "LLVMNotFoundError" in out.stderr and "karellen-llvm-core" in out.stderr


def test_drjit_imported_first_on_old_llvm_is_explained():
    probe = _python("import drjit as dr; print(dr.detail.llvm_version()[0])")
    if probe.returncode != 0 or int(probe.stdout.split()[-1]) >= llvm.MIN_VERSION:
        pytest.skip("Dr.Jit does not pick an old system libLLVM on this machine")
    out = _python("import drjit, cm_mitsuba")
    assert out.returncode != 0 and "import cm_mitsuba before drjit" in out.stderr

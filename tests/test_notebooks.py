"""The example notebooks execute top to bottom and show their pictures inline.

Each notebook runs in a fresh ``python3`` kernel with the notebooks folder as its working
directory (their paths are relative to it) and writes into a temporary folder
(``CM_NOTEBOOK_OUT``). Each takes up to about 90 s on two CPU cores.
"""
from __future__ import annotations

import ast
import time
from pathlib import Path

import pytest
from meshes import SHARED_MESHES
from outputs import check_edit_outputs

nbformat = pytest.importorskip("nbformat", reason="notebook tests need nbformat (pip install -e .[test])")
nbclient = pytest.importorskip("nbclient", reason="notebook tests need nbclient (pip install -e .[test])")
pytest.importorskip("ipykernel", reason="notebook tests need ipykernel (pip install -e .[test])")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["01_insert", "02_delete", "03_texture_harmonization", "04_drag", "05_scene_editing"]
#: notebooks whose scene uses the real meshes beside the project (skipped without them)
SHARED = {"05_scene_editing": SHARED_MESHES}
#: notebooks that run an edit of scenes/ with run_edit (into CM_NOTEBOOK_OUT/<name>): their outputs are
#: checked as tests/render/test_scene.py checks the other scenes' (those two edits run only here)
RUNS_EDIT = ("01_insert", "04_drag", "05_scene_editing")


def _repo_files() -> dict[str, int]:
    """Files under scenes/ and notebooks/ with their modification times (the notebooks must not write there)."""
    root = NOTEBOOKS.parent
    return {str(p): p.stat().st_mtime_ns for d in ("scenes", "notebooks") for p in (root / d).rglob("*") if p.is_file()}


def _python3_kernel() -> None:
    from jupyter_client.kernelspec import NoSuchKernel, KernelSpecManager

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        pytest.skip("no 'python3' Jupyter kernel: python -m ipykernel install --sys-prefix")


def shows_figure(source: str) -> bool:
    """Whether a cell calls show(...) (the notebooks' helper), plt.show() or display(...) outside a def."""
    code = "\n".join(line for line in source.splitlines() if not line.lstrip().startswith("%"))
    for statement in ast.parse(code).body:
        if isinstance(statement, (ast.FunctionDef, ast.ClassDef)):
            continue
        for node in ast.walk(statement):
            if isinstance(node, ast.Call):
                f = node.func
                if (isinstance(f, ast.Name) and f.id in ("show", "display")) or \
                        (isinstance(f, ast.Attribute) and f.attr == "show"):
                    return True
    return False


def images_per_cell(nb) -> list[tuple[int, int]]:
    """(cell index, number of ``image/png`` outputs) for every code cell that shows a figure."""
    return [(i, sum("image/png" in out.get("data", {}) for out in cell.get("outputs", [])))
            for i, cell in enumerate(nb.cells) if cell.cell_type == "code" and shows_figure(cell.source)]


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_and_shows_images(name, tmp_path, monkeypatch):
    _python3_kernel()
    if name in SHARED and not SHARED[name].is_dir():
        pytest.skip(f"{name} edits a scene made of the meshes in {SHARED[name]}, which is not there")
    path = NOTEBOOKS / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    first = nb.cells[0]
    assert first.cell_type == "code" and first.source.startswith("import cm_mitsuba"), \
        "the first cell must import cm_mitsuba (before drjit/mitsuba)"
    assert not any(cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), \
        "commit notebooks with outputs cleared"

    monkeypatch.setenv("CM_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=600,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    before = _repo_files()
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError, naming the cell, on the first error
    seconds = time.perf_counter() - t0

    errors = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
              if out.get("output_type") == "error"]
    assert not errors, errors
    shown = images_per_cell(nb)
    assert sum(n for _, n in shown) >= 3, f"{name}: expected at least three inline images, got {shown}"
    blank = [i for i, n in shown if n == 0]
    assert not blank, f"{name}: cells {blank} show a figure but have no image/png output (matplotlib backend?)"
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert written, f"{name} wrote nothing into CM_NOTEBOOK_OUT"
    assert _repo_files() == before, f"{name} wrote into scenes/ or notebooks/"
    if name in RUNS_EDIT:
        check_edit_outputs(tmp_path / name)
    print(f"{name}: {seconds:.1f} s, {sum(n for _, n in shown)} images, {len(written)} files")

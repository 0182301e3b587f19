"""The fidelity suite: real meshes, whole-pipeline edits, metrics read from the files a run wrote.

* :mod:`.cases` makes edit specs from every closed mesh in ``../shared/meshes`` and the
  built-in objects: seeded surface points of several kinds (convex, concave, near thin
  parts, near texture seams, protrusion tips), part shapes at two sizes, insertions,
  deletions, a mismatched reference, with and without a reference camera.
* :mod:`.metrics` measures one finished run from its files only: ``geometry/fused.ply``
  against the original and the aligned reference, ``fused.glb`` read back by glTF's rules
  and rendered with Mitsuba next to the original, no-reference image quality (NIQE).
* :mod:`.report` draws each case's contact-sheet row and writes the suite's
  ``summary.json`` and ``index.html``.

``bench/fidelity.py`` runs it (``--quick`` for three cases) through ``cm-mitsuba batch``.
"""

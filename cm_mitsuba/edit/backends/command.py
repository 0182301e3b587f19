"""Backends that run an external program: any editor or generator with a command line.

The ``command`` option is an argument template, split like a POSIX shell would
(:func:`shlex.split`) and run *without* a shell, in a fresh temporary folder.  Each argument
may use these placeholders (after splitting, so a prompt with spaces stays one argument):

==============  ==========================================================================
``{input}``     the input file the program reads: the reference image (editor) or the
                edited image (lifter), a PNG in the temporary folder.
``{output}``    the file the program must write: ``output.png`` (editor) or
                ``output.glb`` (lifter; ``output_suffix`` picks another mesh format).
``{mask}``      the edited object's mask in the reference image (editor only): a PNG,
                white where the object is seen, black elsewhere (other objects of a
                scene, background).
``{prompt}``    the spec's text prompt.
``{seed}``      the spec's seed.
``{width}``     the reference camera's width in pixels.
``{height}``    the reference camera's height in pixels.
==============  ==========================================================================

Literal braces are written ``{{`` and ``}}``.  Example::

    {"name": "command", "options": {"command": "python edit.py --in {input} --out {output} --prompt {prompt}",
                                    "timeout": 600}}
"""
from __future__ import annotations

import os
import shlex
import signal
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ...io.files import MESH_SUFFIXES, InputError, load_mesh, read_image, write_image
from ...mesh.objects import TexturedMesh
from ...spec import EditSpec, SpecError
from .base import BackendError, check_options, check_reference_image, fit_to_camera

PLACEHOLDERS = ("input", "output", "mask", "prompt", "seed", "width", "height")
STDERR_LINES = 5  # how much of a failing program's stderr goes into the error


def command_arguments(template: str, values: dict[str, str]) -> list[str]:
    """The argument list of ``template`` with placeholders filled (see the module docstring)."""
    try:
        parts = shlex.split(template)
    except ValueError as exc:
        raise SpecError(f"cannot split the command {template!r}: {exc} (check the quotes)") from None
    if not parts:
        raise SpecError('the "command" option is empty; give a program and its arguments')
    try:
        return [p.format_map(values) for p in parts]
    except KeyError as exc:
        raise SpecError(f"unknown placeholder {{{exc.args[0]}}} in the command; use "
                        f"{', '.join('{' + p + '}' for p in PLACEHOLDERS)} (write literal braces as {{{{ }}}})") \
            from None
    except (ValueError, IndexError) as exc:
        raise SpecError(f"malformed placeholder in the command {template!r}: {exc}") from None


def run_command(args: list[str], cwd: Path, timeout: float, output: Path) -> None:
    """Run ``args`` in ``cwd``; :class:`BackendError` unless it exits 0 within ``timeout``
    seconds and leaves a non-empty ``output``.

    The command runs in a process group of its own: on a timeout or Ctrl-C the whole group is
    killed (a shell's children too), so nothing it started is left running.
    """
    shown = shlex.join(args)
    try:
        proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    except FileNotFoundError:
        raise BackendError(f"command not found: {args[0]!r} (install it or give its full path)") from None
    except PermissionError:
        raise BackendError(f"command {args[0]!r} is not executable (chmod +x it or run it through its "
                           "interpreter)") from None
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        raise BackendError(f"command timed out after {timeout:g} s: {shown} (raise the \"timeout\" option)") from None
    except BaseException:          # Ctrl-C (or anything else): take the whole group down with us
        _kill_group(proc)
        raise
    if proc.returncode != 0:
        tail = " | ".join(line for line in stderr.strip().splitlines()[-STDERR_LINES:]) or "(no stderr)"
        raise BackendError(f"command exited with status {proc.returncode}: {shown}: {tail}")
    if not output.is_file() or output.stat().st_size == 0:
        raise BackendError(f"command exited 0 but wrote no {output.name} (pass {{output}} to it): {shown}")


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.communicate()


class _Command:
    """Option handling shared by the editor and the lifter."""

    name = "command"
    OPTIONS = {"command": "argument template with {input} {output} {mask} {prompt} {seed} {width} {height}",
               "timeout": "seconds before the program is stopped (default 600)"}

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, self.OPTIONS)
        if not isinstance(self.options.get("command"), str) or not self.options["command"].strip():
            raise SpecError('the "command" backend needs the option "command", e.g. '
                            '"python edit.py --in {input} --out {output} --prompt {prompt}"')
        try:
            self.timeout = float(self.options.get("timeout", 600))
        except (TypeError, ValueError):
            raise SpecError(f"timeout must be a number of seconds, got {self.options['timeout']!r}") from None
        if self.timeout <= 0:
            raise SpecError(f"timeout must be positive, got {self.timeout:g}")

    def _run(self, image: np.ndarray, spec: EditSpec, folder: Path, output: Path,
             mask: np.ndarray | None = None) -> None:
        source = write_image(folder / "input.png", image)
        values = {"input": str(source), "output": str(output), "prompt": spec.prompt, "seed": str(spec.seed),
                  "width": str(spec.camera.width), "height": str(spec.camera.height)}
        template = self.options["command"]
        if "{mask}" in template:
            if mask is None:
                raise SpecError("{mask} is the editor's: the lifter's command has no mask to pass")
            values["mask"] = str(write_image(folder / "mask.png", np.repeat(np.asarray(mask)[..., None], 3, 2)))
        run_command(command_arguments(template, values), folder, self.timeout, output)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(command={self.options['command']!r}, timeout={self.timeout:g})"


class CommandEditor(_Command):
    """Edit the reference image with an external program that writes ``{output}`` (PNG)."""

    def edit(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh,
             mask: np.ndarray | None = None) -> np.ndarray:
        img = check_reference_image(image, spec)
        with tempfile.TemporaryDirectory(prefix="cm_edit_") as tmp:
            output = Path(tmp) / "output.png"
            mask = np.ones(img.shape[:2], np.float32) if mask is None else mask
            self._run(img, spec, Path(tmp), output, mask)
            try:
                edited = read_image(output)
            except InputError as exc:
                raise BackendError(f"the command's output is not a readable image: {exc}") from None
        return fit_to_camera(edited, spec, "the command")


class CommandLifter(_Command):
    """Lift the edited image with an external program that writes the mesh ``{output}``."""

    OPTIONS = {**_Command.OPTIONS, "output_suffix": f"mesh format of {{output}}: one of {', '.join(MESH_SUFFIXES)}"
                                                    " (default .glb)"}

    def __init__(self, options: dict | None = None):
        super().__init__(options)
        suffix = str(self.options.get("output_suffix", ".glb")).lower()
        suffix = suffix if suffix.startswith(".") else "." + suffix
        if suffix not in MESH_SUFFIXES:
            raise SpecError(f"output_suffix {suffix!r} is not a mesh format; use one of {', '.join(MESH_SUFFIXES)}")
        self.suffix = suffix

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        img = check_reference_image(image, spec)
        with tempfile.TemporaryDirectory(prefix="cm_lift_") as tmp:
            output = Path(tmp) / f"output{self.suffix}"
            self._run(img, spec, Path(tmp), output)
            try:
                return load_mesh(output)
            except InputError as exc:
                raise BackendError(f"the command's output is not a usable mesh: {exc}") from None

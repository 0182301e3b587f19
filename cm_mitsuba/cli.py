"""The ``cm-mitsuba`` command line.

Every subcommand prints one line per error (``cm-mitsuba: error: ...``) and exits
with status 2 for bad input, 1 for a failure while running, 130 when
interrupted; ``--debug`` shows the full traceback instead.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cm-mitsuba", description=(
        "CraftMesh on Mitsuba 3: generative mesh editing by Poisson seamless fusion."))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # the shared flags come after each subcommand's own, so that they close every --help
    for add in (_demo_parser, _edit_parser, _fuse_parser, _render_parser, _batch_parser, _metrics_parser):
        _common(add(sub))
    return parser


def _demo_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run a full default edit on a built-in textured object, write out/",
                       description="Run the default edit on a built-in textured object with the embedded "
                                   "procedural backend and write renders, normal maps, a seam heat map, "
                                   "the fused GLB and a JSON report.")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out/)")
    p.add_argument("--fast", action="store_true", help="reduced iterations and resolution (a quick look)")
    return p


def _edit_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("edit", help="run an edit described by an edit-spec JSON file",
                       description="Run every stage of an edit (render, 2D edit, lift, align, extract, "
                                   "geometry and texture fusion) from an edit spec, e.g. scenes/insert/edit.json.")
    p.add_argument("spec", type=Path, help="edit spec (JSON)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/<spec folder name>)")
    p.add_argument("--fast", action="store_true", help="reduced iterations and resolution")
    return p


def _fuse_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("fuse", help="fuse an aligned region mesh into a mesh (Boolean + Poisson blending)",
                       description="Boolean-merge an edited-region mesh M_r with M_o and blend the seam toward "
                                   "the aligned reference mesh M_e (all three already in one frame).")
    p.add_argument("original", help="M_o mesh file")
    p.add_argument("region", help="M_r mesh file (closed)")
    p.add_argument("reference", help="M_e mesh file, aligned with M_o")
    p.add_argument("--operation", choices=("insert", "delete", "union", "difference"), default="insert",
                   help="insert (union) or delete (difference)")
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--out", type=Path, default=Path("out/fuse"), help="output folder")
    return p


def _render_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("render", help="render a mesh file (PBR shaded, albedo, normals) or a scene XML to PNGs",
                       description="Render a mesh (OBJ/PLY/GLB/glTF/STL/OFF) or a built-in object with "
                                   "Mitsuba through the package's PBR and mesh passes; or a Mitsuba scene XML "
                                   "(one the package wrote, e.g. scene_edited.xml, or any other) through its own "
                                   "sensor, integrator and lights.")
    p.add_argument("mesh", help="mesh file, builtin:cube / builtin:sphere, or a scene .xml")
    p.add_argument("--out", type=Path, default=Path("out/render"), help="output folder")
    p.add_argument("--size", type=int, default=None, help="image size in pixels (meshes; default 512)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default 64; a scene's own sampler's)")
    p.add_argument("--views", type=int, default=1, help="number of views (meshes; default 1)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a scene's <default> value, e.g. --param res=128 (repeatable)")
    return p


def _batch_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("batch", help="run many edit specs (on Ray when installed), measure them, write a summary",
                       description="Run every edit spec into OUT/<spec name>/, each in a process of its own (a "
                                   "Ray task when Ray is installed): a case that fails, crashes or times out is "
                                   "recorded and the batch goes on; finished cases are skipped when re-run. "
                                   "Each finished case is measured from its files (fidelity metrics); the batch "
                                   "ends with OUT/summary.json and OUT/index.html.")
    p.add_argument("specs", nargs="+", type=Path, help="edit spec JSON files (or folders of them)")
    p.add_argument("--out", type=Path, default=Path("out/batch"), help="output folder (default: out/batch)")
    p.add_argument("--address", default=None, help="Ray cluster to join (default: start a local instance)")
    ray = p.add_mutually_exclusive_group()
    ray.add_argument("--ray", dest="ray", action="store_true", default=None, help="require Ray")
    ray.add_argument("--no-ray", dest="ray", action="store_false", help="worker subprocesses, one after another")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per case (default 3600)")
    p.add_argument("--cpus-per-task", type=int, default=None, help="cores per case (default: up to 4)")
    p.add_argument("--fast", action="store_true", help="reduced iterations and resolution")
    p.add_argument("--no-metrics", action="store_true", help="do not measure the cases")
    p.add_argument("--scorer", action="append", default=[], metavar="NAME=WEIGHTS",
                   help="optional image-quality scorer: clip=WEIGHTS, nima=WEIGHTS or NAME=module:function")
    return p


def _metrics_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("metrics", help="seam metrics of a fused mesh against a reference",
                       description="Geometry seam metrics (dihedral angles in and outside the band, "
                                   "Chamfer to the reference, boundary step, bit-identity, validity).")
    p.add_argument("result", help="fused mesh file")
    p.add_argument("--reference", required=True, help="reference mesh file (M_e, aligned)")
    p.add_argument("--band", help=".npy boolean vertex mask of the band (default: every vertex)")
    p.add_argument("--boolean", help="Boolean result mesh, for the bit-identity counts")
    p.add_argument("--original", help="original mesh M_o, for the bit-identity counts")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from . import commands  # imports cm_mitsuba (LLVM set-up) only once arguments are fine

        result = getattr(commands, args.command)(args)
    except KeyboardInterrupt:
        print("cm-mitsuba: interrupted; outputs written so far are kept", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # one line, unless --debug
        from .errors import ctrl_c_count

        if ctrl_c_count() >= 2:   # a second Ctrl-C, wrapped by the library it interrupted
            print("cm-mitsuba: interrupted; outputs written so far are kept", file=sys.stderr)
            return EXIT_INTERRUPTED
        if getattr(args, "debug", False):
            raise
        from .errors import BadInput, Failure

        # the package's own errors say which they are; a library's bad-argument errors are bad input
        bad_input = isinstance(exc, BadInput) or (
            not isinstance(exc, Failure) and isinstance(exc, (ValueError, TypeError, FileNotFoundError)))
        print(f"cm-mitsuba: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT if bad_input else EXIT_FAILED
    if args.json:
        print(json.dumps(result, default=str))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())

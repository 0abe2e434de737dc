"""`img2cadseq cad ...`: compile, check, round-trip, generate, script, import and snap
CAD programs (DeepCAD JSON, STEP, CadQuery scripts)."""
from __future__ import annotations

import json
from pathlib import Path

from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import read_deepcad_json, write_deepcad_json
from img2cadseq.cad.normalize import normalize as normalize_program
from img2cadseq.cad.script_import import read_cadquery_script
from img2cadseq.cad.snap import part_size, snap_program
from img2cadseq.cad.validity import COMPILE_TIMEOUT_S, checked_problem
from img2cadseq.commands.common import GROUP_HELP, UsageError


def register(top) -> None:
    cad = top.add_parser("cad", help=GROUP_HELP["cad"]).add_subparsers(dest="command", required=True)

    p = cad.add_parser("compile", help="compile a DeepCAD JSON program to STEP (mm) or STL")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--normalize", action="store_true", help="centre and scale into the unit cube first")
    p.set_defaults(func=cmd_compile)

    p = cad.add_parser("info", help="checks of a STEP file or a DeepCAD JSON program")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_info)

    p = cad.add_parser("roundtrip", help="program -> hierarchical features -> program -> solid")
    p.add_argument("input")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_roundtrip)

    p = cad.add_parser("synth", help="generate procedural parts (JSON + STEP each)")
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--generator", choices=("families", "random", "mix"), default="families",
                   help="families (default): the hand-written part families; random: CAD-Recode-style random "
                        "sketch-and-extrude parts; mix: even indices families, odd indices random")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = cad.add_parser("script", help="write an editable CadQuery script that rebuilds the part")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_script)

    p = cad.add_parser("import-script", help="read an (edited) script from 'cad script' back as DeepCAD JSON")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--json", action="store_true", help="print a one-line JSON summary")
    p.set_defaults(func=cmd_import_script)

    p = cad.add_parser("snap", help="make near-relations exact: parallel, equal radii, concentric, coplanar, ...")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--tolerance", type=float, default=0.005,
                   help="length tolerance as a fraction of the bounding-box diagonal (default 0.005)")
    p.add_argument("--round-box", action="store_true",
                   help="without --size-mm, round snapped values to 1/100 of the part's largest extent")
    p.add_argument("--angle-tolerance", type=float, default=15.0,
                   help="the most a line turns, in degrees (default 15); a line of length L turns at most "
                        "4 x tolerance x diagonal / L, so only short lines get near this")
    p.add_argument("--size-mm", type=float, default=None,
                   help="the part's largest extent in mm (default: the file's own, DeepCAD JSON being in metres); "
                        "radii, extents and offsets go to the design grid: metric 1, 0.5, 0.1 mm or inch "
                        "1/8..1/64 in, detected from the values, within a tenth of the step and the tolerance")
    p.add_argument("--no-round", action="store_true", help="make relations exact but round nothing")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=cmd_snap)


def _load_program(path: str, normalize: bool = False):
    program = read_deepcad_json(path)
    if normalize:
        program = normalize_program(program)[0]
    return program


def _info_for(path: str):
    """SolidInfo in millimetres for a STEP or DeepCAD JSON file."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    suffix = Path(path).suffix.lower()
    if suffix in (".step", ".stp"):
        return kernel.solid_info(kernel.read_step(path))
    if suffix == ".json":
        return kernel.solid_info(kernel.compile_program(_load_program(path))).scaled(kernel.METRES_TO_MM)
    raise UsageError(f"{path}: expected a .step, .stp or .json file")


def cmd_compile(args) -> int:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    out = Path(args.output)
    if out.suffix.lower() not in (".step", ".stp", ".stl"):
        raise UsageError(f"{out}: output must end in .step, .stp or .stl")
    shape = kernel.compile_program(_load_program(args.input, args.normalize))
    _ensure_parent(out)
    if out.suffix.lower() == ".stl":
        kernel.export_stl(shape, out)
    else:
        kernel.export_step(shape, out)
    print(f"wrote {out}")
    return 0


def cmd_info(args) -> int:
    info = _info_for(args.file)
    if args.json:
        print(json.dumps(info.to_dict()))
        return 0
    (x0, y0, z0), (x1, y1, z1) = info.bbox
    types = ", ".join(f"{k} {v}" for k, v in info.face_types.items() if v)
    print(f"valid: {info.valid}\nsolids: {info.solids}\nfaces: {info.faces} ({types})\n"
          f"hanging faces: {info.hanging_faces}\nvolume: {info.volume:.6g} mm^3\n"
          f"size: {x1 - x0:.6g} x {y1 - y0:.6g} x {z1 - z0:.6g} mm")
    return 0


def roundtrip_report(program) -> dict:
    """Program -> hierarchy -> program -> solid, measured against the original."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    from img2cadseq.encoding.hierarchy import decode_program, encode_program  # torch: only the round trip needs it
    feats = encode_program(program)
    decoded = decode_program(feats)
    a = kernel.solid_info(kernel.compile_program(program))
    b = kernel.solid_info(kernel.compile_program(decoded))
    return {
        "max_feature_error": feats.max_abs_difference(encode_program(decoded)),
        "volume_rel_error": abs(a.volume - b.volume) / abs(a.volume),
        "bbox_rel_error": kernel.bbox_rel_error(a.bbox, b.bbox),
        "valid": b.valid,
        "extrudes": int(len(feats.eb)), "loops": int(len(feats.sp)), "curves": int((feats.cc[:, 7] == 0).sum()),
    }


def cmd_roundtrip(args) -> int:
    report = roundtrip_report(_load_program(args.input))
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")
    return 0


def cmd_synth(args) -> int:
    if args.n < 1:
        raise UsageError("--n must be at least 1")
    if args.seed < 0:
        raise UsageError("--seed must not be negative")
    from img2cadseq.synth.batch import write_synth_batch  # OCC: loaded only where it is needed
    summary = write_synth_batch(args.n, args.seed, Path(args.output), progress=not args.quiet,
                                generator=args.generator)
    dropped = len(summary.get("duplicates", []))
    print(f"wrote {summary['written']} parts to {args.output} ({summary['failed']} failed"
          + (f", {dropped} near-duplicates dropped" if dropped else "") + "; summary.json has the reasons)")
    return 0


def cmd_script(args) -> int:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    program = _load_program(args.input)
    kernel.validate_program(program)
    out = Path(args.output)
    _ensure_parent(out)
    out.write_text(program_to_cadquery_script(program))
    print(f"wrote {out}")
    return 0


def _json_output(path: str) -> Path:
    """A DeepCAD JSON output path (`cad import-script`, `cad snap`); else a usage error."""
    out = Path(path)
    if out.suffix.lower() != ".json":
        raise UsageError(f"{out}: output must end in .json")
    return out


def cmd_import_script(args) -> int:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    out = _json_output(args.output)
    program = read_cadquery_script(args.input)
    kernel.validate_program(program)
    _ensure_parent(out)
    write_deepcad_json(program, out)
    if args.json:
        print(json.dumps({"output": str(out), "extrudes": len(program.extrudes),
                          "loops": sum(len(e.loops) for e in program.extrudes), "curves": program.num_curves}))
    else:
        print(f"wrote {out}")
    return 0


def cmd_snap(args) -> int:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    out = _json_output(args.output)
    if not (args.tolerance > 0 and args.angle_tolerance > 0) or (args.size_mm is not None and not args.size_mm > 0):
        raise UsageError("--tolerance, --angle-tolerance and --size-mm must be positive")
    _ensure_parent(out)
    program = _load_program(args.input)
    kernel.validate_program(program)
    # DeepCAD JSON is in metres: its size is known, so it rounds to the design grid by default
    size_mm = args.size_mm or (None if args.no_round or args.round_box else part_size(program)[1] * 1000.0)
    snapped, report = snap_program(program, args.tolerance, args.angle_tolerance, size_mm,
                                   box_grid=args.round_box, round_values=not args.no_round)
    problem = report.get("problem") if report["valid"] is False else (
        checked_problem(program, COMPILE_TIMEOUT_S) if not report["snaps"] else None)
    if problem:
        raise UsageError(f"{args.input}: the program does not compile to a valid solid ({problem})")
    write_deepcad_json(snapped, out)
    if args.json:
        print(json.dumps({"output": str(out), **report}))
    else:
        for s in report["snaps"]:
            print(f"{s['relation']}: {'; '.join(s['entities'])}")
        for g, why in report["dropped"].items():
            print(f"dropped {g} (the solid would not be valid: {why})")
        print(f"wrote {out} ({len(report['snaps'])} snaps)")
    return 0


def _ensure_parent(path: Path) -> None:
    if not path.parent.exists():
        raise UsageError(f"{path.parent}: no such directory")


def _ensure_parent(path: Path) -> None:
    if not path.parent.exists():
        raise UsageError(f"{path.parent}: no such directory")

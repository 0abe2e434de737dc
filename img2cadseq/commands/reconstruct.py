"""`img2cadseq reconstruct` (also `python jobs/reconstruct.py`): an image, views, a scan or
a point cloud -> STEP, DeepCAD JSON and CadQuery script."""
from __future__ import annotations

import sys
from pathlib import Path

from img2cadseq.commands.common import GROUP_HELP
from img2cadseq.config import ConfigError, InputError, read_config_file
from img2cadseq.geometry.scan import DEFAULT_MAX_TRIANGLES, MESH_SUFFIXES, UNITS_MM, load_scan
from img2cadseq.pipeline.inputs import load_image, load_points
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.outputs import write_result
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.reasons import kind_of
from img2cadseq.runs.layout import resolve_run


def register(top) -> None:
    p = top.add_parser("reconstruct", help=GROUP_HELP["reconstruct"])
    p.add_argument("image", nargs="*", help="a photo or render of one part (several: views of the same part, "
                                            "fused into one cloud), or one scan: a triangle mesh "
                                            ".stl/.obj/.ply/.off")
    p.add_argument("--points", help="a point cloud instead (.ply, .xyz, .txt, .csv, .npy, ...)")
    p.add_argument("-o", "--output", required=True, help="OUT.step (OUT.json, OUT.py, OUT.stl, OUT.glb, OUT.points.ply, "
                                                          "OUT.preview.png, OUT.variables.json, OUT.report.json "
                                                          "beside it: the server's files)")
    p.add_argument("--checkpoint", help="run folder with every stage trained (default: the model shipped in "
                                        "img2cadseq/pretrained/cpu)")
    p.add_argument("--candidates", type=int, help="token sequences sampled and ranked (default 4)")
    p.add_argument("--retrieved", type=int,
                   help="training parts nearest the input by z_P, ranked and fitted beside the generated "
                        "candidates (from the run's align/retrieval.npz; default 4; 0: generated only, "
                        "the paper's method)")
    p.add_argument("--all-candidates", action="store_true", help="also write every valid candidate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int,
                   help="diffusion sampling steps (default 10, as the server: benchmarks/bench_serve.py)")
    p.add_argument("--truncation", type=float, help="kept probability mass (default 0.8; 1 = none)")
    p.add_argument("--guidance", type=float, help="classifier-free guidance scale (default 1 = none)")
    p.add_argument("--no-snap", dest="snap", action="store_false", default=None,
                   help="keep the decoded programs as they are (default: snap near-relations exact, keeping a "
                        "snapped candidate only if its solid is valid and its Chamfer at most 2%% worse)")
    p.add_argument("--no-fit", dest="fit", action="store_false", default=None,
                   help="keep the candidates as decoded (default: fit the best ones' dimensions to the cloud, "
                        "topology and relations fixed, keeping a fitted one only if it is valid and closer)")
    p.add_argument("--fit-candidates", type=int, help="how many of the best valid candidates are fitted (default 2)")
    p.add_argument("--no-picture", dest="picture", action="store_false", default=None,
                   help="do not measure an image's candidates against the picture (default: each one's camera "
                        "is found and its silhouette compared with the picture's, which the ranking weighs "
                        "and the report gives; docs/picture.md)")
    p.add_argument("--config", help="JSON/YAML of the chain's options (candidates, retrieved, steps, truncation, "
                                    "guidance, snap, "
                                    "snap_tolerance, fit, fit_candidates, fit_budget_s, rank_points, "
                                    "picture, picture_iou_weight, picture_outline_weight, picture_cloud_camera, "
                                    "picture_fit_weight, compile_timeout_s; a sampler "
                                    "sweep's best.json); options given here win")
    p.add_argument("--units", choices=tuple(UNITS_MM), default="mm",
                   help="what one unit of a scan's coordinates is (default mm); sets the part's size in mm")
    p.add_argument("--max-triangles", type=int, default=DEFAULT_MAX_TRIANGLES,
                   help=f"a larger scan is refused before it is read (default {DEFAULT_MAX_TRIANGLES:,})")
    p.add_argument("--size-mm", type=float,
                   help="the part's longest side in mm (fixes an image's scale; default 1 unit = 100 mm)")
    p.add_argument("--compile-timeout", type=float, default=None,
                   help="seconds one candidate may take to compile before it counts as invalid with reason "
                        "\"time limit\" (default 20)")
    p.set_defaults(func=run_reconstruct)


def run_reconstruct(args) -> int:
    if bool(args.image) == bool(args.points):
        raise InputError("give either IMAGE (one or several views of one part) or --points CLOUD, or one SCAN (a mesh)")
    scans = [p for p in args.image if Path(p).suffix.lower() in MESH_SUFFIXES]
    if scans and len(args.image) > 1:
        raise InputError(f"{scans[0]}: a scan is one part on its own; give it alone (not with images or other scans)")
    if not args.max_triangles > 0:
        raise InputError("--max-triangles must be a positive number")
    if args.compile_timeout is not None and not args.compile_timeout > 0:
        raise InputError("--compile-timeout must be a positive number of seconds")
    opts = reconstruct_options(args)
    if args.size_mm is not None and not args.size_mm > 0:
        raise InputError("--size-mm must be a positive length in mm")
    if not args.output.lower().endswith((".step", ".stp")):
        raise InputError(f"{args.output}: the output must be a .step file")
    # read the input before loading models, so a bad file fails fast
    points = load_points(args.points) if args.points else None
    scan = None
    if scans:
        scan = load_scan(scans[0], units=args.units, max_triangles=args.max_triangles, seed=args.seed)
        points = scan.points * scan.mm_per_unit         # in mm: the STEP is written in mm
    images = [load_image(path) for path in args.image if not scans]
    rec = Reconstructor(resolve_run(args.checkpoint), opts)
    if points is not None:
        result = rec.reconstruct_points(points, seed=args.seed, size_mm=args.size_mm)
    else:
        result = rec.reconstruct_views(images, seed=args.seed, size_mm=args.size_mm)
    if scan is not None:
        result.notes["scan"] = scan.summary()
    base = Path(args.output).with_suffix("")
    report = write_result(result, base, args.size_mm, args.all_candidates)
    valid = sum(c.valid for c in result.candidates)
    for f in result.framing:
        if f.get("warning"):
            print(f"img2cadseq: warning: {f['warning']}", file=sys.stderr)
    if report["best"] is None:
        reasons = sorted({kind_of(c.reason) for c in result.candidates})
        print(f"img2cadseq: no valid candidate among {opts.candidates} ({', '.join(reasons)}); "
              f"see {report_path(args.output)}", file=sys.stderr)
        return 1
    files = {k: base.parent / name for k, name in report["best"]["files"].items()}
    print(f"{args.output}: best of {opts.candidates} candidates ({valid} valid{snapped_note(result)}), Chamfer "
          f"{report['best']['chamfer']:.4f} to the {cloud_name(args)} cloud; "
          f"program in {files['json']} and {files['py']}, the cloud in {files['points.ply']}")
    if report.get("picture"):
        iou = report["picture"]["iou"]
        low = "; low: the part may not be where framing found it, or not this part (see the outline in the report)" \
            if iou < LOW_PICTURE_IOU else ""
        print(f"{args.output}: its silhouette covers the picture's at IoU {iou:.2f} from the camera found "
              f"(in {report_path(args.output)}){low}")
    return 0


# below this the best part's silhouette hardly covers the picture's part: worth a word
# (the parts the picture benchmark scored have a median of 0.84, the ground truth 0.95)
LOW_PICTURE_IOU = 0.5


def snapped_note(result) -> str:
    """", 3 snapped, 2 fitted" (candidates whose snapped or fitted program was kept), "" without either."""
    snapped = [c for c in result.candidates if c.snap is not None]
    fitted = [c for c in result.candidates if c.fit is not None]
    return (f", {sum(c.snap['applied'] for c in snapped)} snapped" if snapped else "") + \
        (f", {sum(c.fit['applied'] for c in fitted)} of {len(fitted)} fitted" if fitted else "")


def cloud_name(args) -> str:
    if args.points:
        return "given"
    if Path(args.image[0]).suffix.lower() in MESH_SUFFIXES:
        return "scan's"
    return "predicted" if len(args.image) == 1 else f"fused {len(args.image)}-view"


def reconstruct_options(args) -> ReconstructOptions:
    """The defaults, then --config, then the options given on the command line."""
    values = {}
    if args.config:
        data = read_config_file(args.config)
        if not isinstance(data, dict):
            raise InputError(f"{args.config}: expected a mapping at the top level")
        ReconstructOptions.build(data, args.config)  # the file's own mistakes name the file
        values.update(data)
    values.update({k: getattr(args, k) for k in ("candidates", "retrieved", "steps", "truncation", "guidance", "snap",
                                                 "fit", "fit_candidates")
                   if getattr(args, k, None) is not None})
    if getattr(args, "compile_timeout", None) is not None:
        values["compile_timeout_s"] = args.compile_timeout
    if getattr(args, "picture", None) is False:
        values["picture"] = False  # nothing is measured, so neither the ranking nor the fit weighs it
    try:
        return ReconstructOptions.build(values, "options")
    except ConfigError as e:
        raise InputError(str(e).replace("options: ", "--", 1).replace("--compile_timeout_s", "--compile-timeout")
                         .replace("--fit_candidates", "--fit-candidates")) from None


def report_path(output: str) -> str:
    return str(Path(output).with_suffix("")) + ".report.json"



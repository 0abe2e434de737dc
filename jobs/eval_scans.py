"""Real meshes as scans: the held-out half of cadprompt through `reconstruct SCAN.stl`,
with and without the fit, part by part (`img2cadseq.eval.scans`).

    python jobs/eval_scans.py [--run RUN] [--input ../shared/data/cadprompt] [--out OUT]
        [--candidates 8] [--steps 10] [--fit 2] [--max-parts 0]

The parts are the test ids of `img2cadseq/data/cadprompt_split.json` (kept out of every
training set). Writes OUT/scans.json (summary and rows) and OUT/scans.md (the summary
and the per-part table). RUN defaults to the shipped model, OUT to runs/scans.
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from img2cadseq.config import ConfigError
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.layout import resolve_run

REPO = Path(__file__).resolve().parents[1]


def summary_lines(s: dict, args) -> list[str]:
    from img2cadseq.eval.metrics import PAPER_SCALE  # OCC: loaded only where it is needed
    k = PAPER_SCALE["cd"]

    def ci(v):
        return "-" if v is None else f"[{v[0] * k:.2f}, {v[1] * k:.2f}]"
    lines = [f"{s['parts']} held-out real meshes, {args.candidates} candidates, {args.steps} steps, the {args.fit} "
             f"best fitted; CD x10^2 (unsquared, 10,000 points, each shape in its own box).", "",
             "| method | valid STEP | interval | mean CD x10^2 | interval | median CD x10^2 |", "|---|---|---|---|---|---|"]
    for m, label in (("full", "full model"), ("full_fit", "full model + fit")):
        v = s[m]
        rate = "-" if v["valid_rate"] is None else f"{100 * v['valid_rate']:.0f}% ({v['valid']})"
        vci = "-" if v["valid_ci"] is None else f"[{100 * v['valid_ci'][0]:.0f}, {100 * v['valid_ci'][1]:.0f}]%"
        mean = "-" if v["cd"] is None else f"{v['cd'] * k:.2f}"
        med = "-" if v["cd_median"] is None else f"{v['cd_median'] * k:.2f}"
        lines.append(f"| {label} | {rate} | {vci} | {mean} | {ci(v['cd_ci'])} | {med} |")
    d = s["fit_minus_full"]
    if d["mean"] is not None:
        lines += ["", f"Fit - no fit, paired over {d['n']} parts: {d['mean'] * k:+.2f} x10^-2, interval "
                      f"{ci(d['ci'])}; ratio of means {s['fit_ratio']:.2f}. Fit time per part: mean "
                      f"{s['fit_seconds_mean']:.2f} s, max {s['fit_seconds_max']:.2f} s."]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="a trained run folder (default: the shipped model)")
    ap.add_argument("--input", default=str(REPO.parent / "shared" / "data" / "cadprompt"),
                    help="a folder of <id>.stl meshes (default ../shared/data/cadprompt)")
    ap.add_argument("--out", help="output folder (default runs/scans)")
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--steps", type=int, default=10, help="diffusion steps (default 10, as reconstruct)")
    ap.add_argument("--fit", type=int, default=2, help="best candidates fitted (default 2, as reconstruct)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-parts", type=int, default=0, help="only the first N held-out parts (0: all)")
    args = ap.parse_args(argv)
    from img2cadseq.eval.scans import (  # OCC: loaded only where it is needed
        heldout_meshes,
        per_part_table,
        reconstruct_scan,
        summarise,
    )
    try:
        if args.candidates < 1 or args.fit < 1 or args.steps < 1:
            raise ConfigError("--candidates, --steps and --fit must be at least 1")
        if not Path(args.input).is_dir():
            raise ConfigError(f"{args.input}: no such folder of meshes")
        meshes = heldout_meshes(Path(args.input))
        if not meshes:
            raise ConfigError(f"{args.input}: none of the held-out cadprompt ids has a mesh here")
        run = resolve_run(args.run)
        rec = Reconstructor(run, steps=args.steps, image2points=False, fit=False, retrieved=0)
    except ConfigError as e:
        print(f"eval_scans: error: {e}", file=sys.stderr)
        return 2
    meshes = meshes[:args.max_parts] if args.max_parts else meshes
    out = Path(args.out) if args.out else REPO / "runs" / "scans"
    out.mkdir(parents=True, exist_ok=True)
    rows, t0 = [], time.time()
    with tempfile.TemporaryDirectory() as tmp:
        for i, path in enumerate(meshes):
            rows.append(reconstruct_scan(rec, path, args.candidates, args.fit, args.seed + i, Path(tmp)))
            if (i + 1) % 10 == 0 or i + 1 == len(meshes):
                print(f"{i + 1}/{len(meshes)} scans ({time.time() - t0:.0f} s)", flush=True)
    summary = summarise(rows)
    summary.update(run=run.name if run.is_relative_to(REPO) else str(run), candidates=args.candidates,
                   steps=args.steps, fit=args.fit, seed=args.seed, seconds=round(time.time() - t0, 1))
    (out / "scans.json").write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    text = "\n".join(["# Real meshes (held-out cadprompt) as scans", "", *summary_lines(summary, args), "",
                      per_part_table(rows), ""])
    (out / "scans.md").write_text(text)
    print("\n".join(summary_lines(summary, args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

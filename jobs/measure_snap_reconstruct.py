"""What snapping does to reconstructions: held-out parts of a trained run,
each given as a point cloud in mm (as `img2cadseq reconstruct --points`), K candidates
each, snapped as `reconstruct` snaps them (`candidates.snap_candidate`).

    python jobs/measure_snap_reconstruct.py [--run RUN] [--n 30] [--candidates 4] [--out snap.json]

The held-out parts are those of the run's own procedural data (run.json: n, seed), in
the val and test splits (`data.splits.hashed_split`), spread over them; each cloud is
--points points drawn on the part's surface, in mm. Reported: the share of candidates
valid before and after snapping (a candidate whose snapped version is kept counts with
its after-state), the mean and median Chamfer (normalised frame) before and after over
the candidates valid both ways, the snaps per part (all proposed, and those kept; per
relation), and the snaps the 2 % Chamfer guard (or validity) reverted. RUN defaults to
the shipped model.
"""
import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.data.splits import hashed_split
from img2cadseq.pipeline.candidates import ranking_points
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.layout import resolve_run
from img2cadseq.synth.families import generate_part, part_name

MM_PER_METRE = 1000.0  # generated parts are in metres (the DeepCAD convention)


def heldout_parts(run: Path, n: int) -> list[tuple[str, object]]:
    """[(id, CADProgram in metres)] of n held-out parts of the run's procedural data,
    spread over the held-out split (ids are grouped by part family)."""
    meta_path = run / "run.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    if not meta.get("n"):
        raise ConfigError(f"{meta_path}: no procedural data size (n) recorded; this script needs a run of "
                          f"jobs/run_all.py")
    seed = int(meta.get("seed", 0))
    held = [i for i in range(int(meta["n"])) if hashed_split(part_name(i, seed)) in ("val", "test")]
    if not held:
        raise ConfigError(f"{run}: no held-out parts among its {meta['n']}")
    held = held[::max(1, len(held) // n)][:n]
    return [(part_name(i, seed), generate_part(i, seed)) for i in held]


def part_cloud(program, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 3) on the part's surface, in mm."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    shape, _ = kernel.compile_valid(program)
    return ranking_points(shape, n_points, np.random.default_rng(seed)) * MM_PER_METRE


def candidate_row(c) -> dict:
    """One candidate before and after snapping (from its snap summary)."""
    s = c.snap or {}
    before = s.get("chamfer_before") if c.snap is not None else None
    return {"valid_before": before is not None, "valid_after": bool(c.valid),
            "chamfer_before": before, "chamfer_after": c.chamfer if c.valid else None,
            "snaps": s.get("snaps", 0), "applied": bool(s.get("applied")), "reverted": s.get("reverted"),
            "relations": [r["relation"] for r in s.get("relations", [])], "reason": c.reason}


def summarise(parts: list[dict]) -> dict:
    rows = [r for p in parts for r in p["candidates"]]
    both = [r for r in rows if r["valid_before"] and r["valid_after"]]
    before = np.array([r["chamfer_before"] for r in both])
    after = np.array([r["chamfer_after"] for r in both])
    n = max(1, len(parts))
    proposed, kept = Counter(), Counter()
    for r in rows:
        proposed.update(r["relations"])
        if r["applied"]:
            kept.update(r["relations"])
    reverted = Counter((r["reverted"] or "").split(" +")[0].split(":")[0] for r in rows if r["reverted"])

    def stat(f, a):
        return float(f(a)) if len(a) else None
    return {"parts": len(parts), "candidates": len(rows),
            "valid_before": sum(r["valid_before"] for r in rows) / max(1, len(rows)),
            "valid_after": sum(r["valid_after"] for r in rows) / max(1, len(rows)),
            "made_valid": sum(r["valid_after"] and not r["valid_before"] for r in rows),
            "valid_both": len(both),
            "chamfer_mean_before": stat(np.mean, before), "chamfer_mean_after": stat(np.mean, after),
            "chamfer_median_before": stat(np.median, before), "chamfer_median_after": stat(np.median, after),
            "snapped_candidates": sum(r["applied"] for r in rows),
            "snaps_per_part": sum(r["snaps"] for r in rows) / n,
            "kept_snaps_per_part": sum(r["snaps"] for r in rows if r["applied"]) / n,
            "snaps_per_part_by_relation": {k: v / n for k, v in sorted(proposed.items())},
            "kept_snaps_per_part_by_relation": {k: v / n for k, v in sorted(kept.items())},
            "reverted": sum(bool(r["reverted"]) for r in rows), "reverted_by_reason": dict(reverted)}


def table(s: dict) -> str:
    def f(v, scale=100.0):
        return "-" if v is None else f"{v * scale:.3f}"
    lines = [f"{s['parts']} parts x {s['candidates'] // max(1, s['parts'])} candidates", "",
             "                      before    after",
             f"valid share           {s['valid_before']:.3f}     {s['valid_after']:.3f}   "
             f"({s['made_valid']} made valid)",
             f"Chamfer x10^2 mean    {f(s['chamfer_mean_before'])}     {f(s['chamfer_mean_after'])}   "
             f"(over {s['valid_both']} valid both ways)",
             f"Chamfer x10^2 median  {f(s['chamfer_median_before'])}     {f(s['chamfer_median_after'])}", "",
             f"snaps per part: {s['snaps_per_part']:.2f} proposed, {s['kept_snaps_per_part']:.2f} kept; "
             f"{s['snapped_candidates']} candidates snapped, {s['reverted']} reverted {s['reverted_by_reason']}"]
    for rel, v in s["snaps_per_part_by_relation"].items():
        lines.append(f"  {rel:34s} {v:.2f} proposed, {s['kept_snaps_per_part_by_relation'].get(rel, 0.0):.2f} kept")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="a trained run folder of jobs/run_all.py (default: the shipped model)")
    ap.add_argument("--n", type=int, default=30, help="held-out parts")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10, help="diffusion sampling steps (default 10, as reconstruct)")
    ap.add_argument("--points", type=int, default=2048, help="points of each part's cloud")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="snap_reconstruct.json", help="the JSON written")
    args = ap.parse_args(argv)
    try:
        if args.n < 1 or args.candidates < 1 or args.steps < 1 or args.points < 16:
            raise ConfigError("--n, --candidates and --steps must be at least 1, --points at least 16")
        run = resolve_run(args.run)
        parts = heldout_parts(run, args.n)
        rec = Reconstructor(run, device="cpu", steps=args.steps, snap=True, fit=False, retrieved=0)
    except ConfigError as e:
        print(f"measure_snap_reconstruct: error: {e}", file=sys.stderr)
        return 2
    t0, out = time.time(), []
    for i, (model_id, program) in enumerate(parts):
        result = rec.reconstruct_points(part_cloud(program, args.points, args.seed + i), args.candidates,
                                        args.seed + i)
        out.append({"id": model_id, "candidates": [candidate_row(c) for c in result.candidates_in_order]})
        print(f"{i + 1}/{len(parts)} {model_id}: " + ", ".join(
            ("snapped" if r["applied"] else f"reverted ({r['reverted']})" if r["reverted"] else
             "valid" if r["valid_after"] else "invalid") for r in out[-1]["candidates"]), flush=True)
    summary = {**summarise(out), "run": str(run), "steps": args.steps, "points": args.points, "seed": args.seed,
               "seconds": round(time.time() - t0, 1)}
    Path(args.out).write_text(json.dumps({"summary": summary, "parts": out}, indent=1))
    print(table(summary))
    print(f"written {args.out} ({summary['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

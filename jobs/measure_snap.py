"""Measure `cad snap` on generated parts against their exact design intent, per relation type.

    python jobs/measure_snap.py --n 200 --noise 0.005            # consistent perturbation
    python jobs/measure_snap.py --n 200 --source vqvae --run RUN --seed 1000 [--generator random]

--source noise (default): every distinct length of the part (a sketch coordinate, a radius,
an extent, a plane-origin coordinate) moves by `--noise` times the bounding-box diagonal,
with a random sign, equal values by the same amount (so equal values stay equal; derived
relations, such as directions, tangency, symmetry and axes across planes, break).
--source vqvae: the part (normalised) goes through the run's three VQ-VAEs and back; the
reference is the same program decoded from its exact features (same loop order), and only
the parts that come back with the same structure (curve kinds per loop) are scored.
Snapping runs without compiling (`validate=False`).

"all": precision / recall over every relation the snapped program holds (to 1e-9).
"new / broken": only the relations the snap created (precision) or those the perturbation
broke (recall). "P(res.)": precision counting as right a relation whose two values differ
in the reference by less than the perturbation itself (a difference no tolerance can tell
from noise, such as two bosses sunk 0.3 mm and 0.32 mm into a plate); reported beside, not
instead of, the exact figure.
"""
import argparse
import json
import math
import sys

import numpy as np

from img2cadseq.cad.normalize import normalize
from img2cadseq.cad.program import Circle
from img2cadseq.cad.snap import part_size, relations, snap_program
from img2cadseq.cad.snap_measure import near_relations, perturb_consistently
from img2cadseq.encoding.hierarchy import HierarchyConfig, decode_program, encode_program
from img2cadseq.runs.layout import resolve_run
from img2cadseq.runs.stages import load_tokenizer
from img2cadseq.synth.families import generate_part


def noisy_pairs(n: int, noise: float, seed: int):
    """(reference, perturbed, amplitude) for generated parts 0..n-1."""
    for i in range(n):
        truth = generate_part(i, seed)
        amp = noise * part_size(truth)[0]
        yield truth, perturb_consistently(truth, lambda v, rng: v + amp * rng.choice((-1.0, 1.0)), seed=i), amp


def _structure(program) -> list:
    return [[[type(c).__name__ for c in lp.curves] for p in e.profiles for lp in p.loops] for e in program.extrudes]


def sketch_vertices(program) -> list:
    """World coordinates of every curve's start point (a circle's centre), in program order."""
    out = []
    for e in program.extrudes:
        for p in e.profiles:
            for lp in p.loops:
                for c in lp.curves:
                    out.append(e.plane.to_world(c.center if isinstance(c, Circle) else c.start))
    return out


def vqvae_pairs(n: int, seed: int, run: str, skipped: dict, generator: str = "families", moves: list | None = None):
    """(exact decode, VQ-VAE round trip, None) for generated parts with the same structure
    both ways; the rest counted in `skipped` by reason. `moves` collects each vertex's
    move over the part's bounding-box diagonal."""
    from img2cadseq.synth.generators import generate_part as generated  # OCC: loaded only where it is needed
    tokenizer = load_tokenizer(run)
    for i in range(n):
        try:
            part = generated(i, seed, generator)
        except Exception as e:  # a part the generator gave up on
            skipped[type(e).__name__] = skipped.get(type(e).__name__, 0) + 1
            continue
        norm, _, _ = normalize(part)
        feats = encode_program(norm)
        ref = decode_program(feats, HierarchyConfig())
        row = {"eb": feats.eb, "sp": feats.sp, "sp_block": feats.sp_block, "cc": feats.cc, "cc_loop": feats.cc_loop}
        try:
            got = tokenizer.decode(tokenizer.encode([row], pad=False))[0]
        except Exception as e:  # a part the codebooks cannot encode is skipped, with its reason
            got = e
        if isinstance(got, Exception):
            skipped[type(got).__name__] = skipped.get(type(got).__name__, 0) + 1
            continue
        if _structure(got) != _structure(ref):
            skipped["other structure"] = skipped.get("other structure", 0) + 1
            continue
        if moves is not None:
            diag = part_size(ref)[0]
            moves += [math.dist(a, b) / diag for a, b in zip(sketch_vertices(ref), sketch_vertices(got))]
        yield ref, got, None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--noise", type=float, default=0.005, help="of the bounding-box diagonal (--source noise)")
    ap.add_argument("--source", choices=("noise", "vqvae"), default="noise")
    ap.add_argument("--run", help="run folder with vqvae/ (--source vqvae; default: the shipped model)")
    ap.add_argument("--tolerance", type=float, default=None, help="snap tolerance (default: snap's own)")
    ap.add_argument("--seed", type=int, default=0, help="generator seed (for --source vqvae pick one the run did "
                                                          "not train on, e.g. 1000)")
    ap.add_argument("--generator", default="families", choices=("families", "random", "mix"),
                    help="which generator's parts (--source vqvae)")
    ap.add_argument("--json", help="also write the table here")
    args = ap.parse_args(argv)
    skipped: dict = {}
    moves: list = []
    pairs = (noisy_pairs(args.n, args.noise, args.seed) if args.source == "noise"
             else vqvae_pairs(args.n, args.seed, resolve_run(args.run), skipped, args.generator, moves))
    kw = {} if args.tolerance is None else {"tolerance": args.tolerance}
    tally, scored, snaps = {}, 0, 0
    for truth, noisy, amp in pairs:
        scored += 1
        snapped, report = snap_program(noisy, validate=False, **kw)
        snaps += len(report["snaps"])
        T, N, S = relations(truth), relations(noisy), relations(snapped)
        close = near_relations(truth, amp if amp is not None else report["abs_tolerance"])
        for k in T:
            t = tally.setdefault(k, [0] * 7)
            t[0] += len(S[k] & T[k]); t[1] += len(S[k]); t[2] += len(T[k])
            t[3] += len((S[k] - N[k]) & T[k]); t[4] += len(S[k] - N[k]); t[5] += len(T[k] - N[k])
            t[6] += len((S[k] - T[k]) & close.get(k, set()))
    f = lambda a, b: f"{a / b:.3f}" if b else "  -  "
    what = f"noise {args.noise} of the diagonal" if args.source == "noise" else f"VQ-VAE round trip ({resolve_run(args.run)})"
    print(f"{scored} of {args.n} parts scored, {what}, {snaps / max(1, scored):.1f} snaps per part"
          + (f"; skipped: {skipped}" if skipped else ""))
    vertex = None
    if moves:
        vertex = {"vertices": len(moves), "median": float(np.median(moves)), "p90": float(np.percentile(moves, 90))}
        print(f"vertex move over the diagonal: median {100 * vertex['median']:.2f}%, "
              f"90th percentile {100 * vertex['p90']:.2f}% ({vertex['vertices']} vertices)")
    print(f"{'relation':11s} {'P(all)':>7s} {'P(res.)':>7s} {'R(all)':>7s} {'truth':>6s} | "
          f"{'P(new)':>7s} {'R(broken)':>9s} {'broken':>6s}")
    rows = {}
    for k, (tp, p, t, ntp, np_, nt, amb) in tally.items():
        print(f"{k:11s} {f(tp, p):>7s} {f(tp + amb, p):>7s} {f(tp, t):>7s} {t:6d} | "
              f"{f(ntp, np_):>7s} {f(ntp, nt):>9s} {nt:6d}")
        rows[k] = {"precision": tp / p if p else None, "precision_resolvable": (tp + amb) / p if p else None,
                   "recall": tp / t if t else None, "truth": t, "precision_new": ntp / np_ if np_ else None,
                   "recall_broken": ntp / nt if nt else None, "broken": nt}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "scored": scored, "skipped": skipped, "vertex_move": vertex,
                       "relations": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Measure `cad snap` on generated parts: perturb every distinct length consistently (equal
values stay equal) by `--noise` of the part's bounding-box diagonal (random sign), snap
(no compile), and score per relation type against the ground truth.

    python jobs/measure_snap.py --n 200 --noise 0.005

"all": precision / recall over every relation the snapped program holds (to 1e-9).
"broken": only the relations the perturbation broke (recall) or the snap created (precision).
"""
import argparse
import sys

from img2cadseq.cad.snap import part_size, perturb_consistently, relations, snap_program
from img2cadseq.cad.synth import generate_part


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--noise", type=float, default=0.005)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    tally = {}
    for i in range(args.n):
        truth = generate_part(i, args.seed)
        amp = args.noise * part_size(truth)[0]
        noisy = perturb_consistently(truth, lambda v, rng: v + amp * rng.choice((-1.0, 1.0)), seed=i)
        snapped, _ = snap_program(noisy, validate=False)
        T, N, S = relations(truth), relations(noisy), relations(snapped)
        for k in T:
            t = tally.setdefault(k, [0] * 6)
            t[0] += len(S[k] & T[k]); t[1] += len(S[k]); t[2] += len(T[k])
            t[3] += len((S[k] - N[k]) & T[k]); t[4] += len(S[k] - N[k]); t[5] += len(T[k] - N[k])
    f = lambda a, b: f"{a / b:.3f}" if b else "  -  "
    print(f"{args.n} parts, noise {args.noise} of the diagonal")
    print(f"{'relation':12s} {'P(all)':>7s} {'R(all)':>7s} {'truth':>6s} | {'P(new)':>7s} {'R(broken)':>9s} {'broken':>6s}")
    for k, (tp, p, t, ntp, np_, nt) in tally.items():
        print(f"{k:12s} {f(tp, p):>7s} {f(tp, t):>7s} {t:6d} | {f(ntp, np_):>7s} {f(ntp, nt):>9s} {nt:6d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

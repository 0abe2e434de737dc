"""Fuzz what the project reads from outside, and count what happens:

    python jobs/fuzz_inputs.py [--cases 1000] [--targets deepcad,tokens,features,inputs]
                               [--seed 0] [--time-limit 30] [--deepcad-data DIR] [--out summary.json]

Each target (img2cadseq/testing/fuzzing.py says what it feeds to what) gets --cases cases drawn
by hypothesis, each run in an isolated worker process under --time-limit seconds: a case
past it is a hang (the worker is killed and replaced). Prints per target the cases run,
how many passed, the typed errors and the untyped failures by type, and the hangs (for
"inputs" also a row per kind of file: image, points, scan); with --out also a JSON
summary. Exit status 0 when no case failed untyped or hung, 1 otherwise, 2 for bad
options.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

from img2cadseq.isolated import IsolatedWorker
from img2cadseq.testing import fuzzing

EXAMPLES_KEPT = 3  # cases kept in the summary per failure type


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def positive(kind):
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{text!r} is not positive")
        return value
    parse.__name__ = kind.__name__
    return parse


def target_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in names if t not in fuzzing.TARGETS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown target {(unknown or [text])[0]!r}; "
                                         f"known: {', '.join(fuzzing.TARGETS)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="fuzz_inputs", description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=positive(int), default=1000, help="cases per target (default 1000)")
    ap.add_argument("--targets", type=target_list, default=list(fuzzing.TARGETS),
                    help=f"comma-separated, of {', '.join(fuzzing.TARGETS)} (default all)")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed: the same seed and targets draw the same cases")
    ap.add_argument("--time-limit", type=positive(float), default=30.0,
                    help="seconds one case may take before it counts as a hang (default 30)")
    ap.add_argument("--deepcad-data", type=Path,
                    help=f"folder of real DeepCAD samples to mutate (default {fuzzing.shared_deepcad_dir()})")
    ap.add_argument("--out", type=Path, help="write the JSON summary here")
    return ap


class Tally:
    """What the cases of one target did."""

    def __init__(self, by_kind: bool = False):
        self.by_kind = by_kind  # also count the cases by their "kind" (the input files)
        self.cases = 0
        self.ok = 0
        self.typed: Counter = Counter()
        self.untyped: Counter = Counter()
        self.hangs = 0
        self.max_case_s = 0.0
        self.examples: dict[str, list] = {}
        self.kinds: dict[str, Counter] = {}  # kind -> outcome status -> count

    def add(self, case, result: dict, seconds: float) -> None:
        self.cases += 1
        self.max_case_s = max(self.max_case_s, seconds)
        status = result["status"]
        if self.by_kind:
            self.kinds.setdefault(case["kind"], Counter())[status] += 1
        if status == "ok":
            self.ok += 1
        elif status == "typed":
            self.typed[result["type"]] += 1
        else:
            if status == "hang":
                self.hangs += 1
            else:
                self.untyped[result["type"]] += 1
            kept = self.examples.setdefault(result["type"], [])
            if len(kept) < EXAMPLES_KEPT:
                kept.append({"outcome": result, "case": repr(case)[:2000]})

    def to_dict(self) -> dict:
        return {"cases": self.cases, "ok": self.ok, "typed": dict(self.typed.most_common()),
                "untyped": dict(self.untyped.most_common()), "hangs": self.hangs,
                "max_case_s": round(self.max_case_s, 3), "examples": self.examples,
                **({"kinds": {k: dict(c) for k, c in sorted(self.kinds.items())}} if self.kinds else {})}


def fuzz_target(target: str, strategy, n: int, seed: int, worker, time_limit: float) -> Tally:
    """Run n cases of a strategy through the worker; every case runs (no shrinking, no
    stop at the first failure: the point is the count)."""
    # hypothesis is a dev dependency, not in the production image: imported here so that
    # --help and the options' checks run without it (main says when it is missing)
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as fixed_seed
    tally = Tally(by_kind=target == "inputs")

    @fixed_seed(seed)
    @settings(max_examples=n, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def each(case):
        t0 = time.monotonic()
        result = fuzzing.check(target, case, worker, time_limit)
        tally.add(case, result, time.monotonic() - t0)
        if result["status"] == "hang":
            worker.warm_up()  # the replacement's imports must not count against the next case
    each()
    return tally


def table(tallies: dict[str, Tally]) -> str:
    rows = [f"{'target':<9} {'cases':>6} {'ok':>6} {'typed':>6} {'untyped':>8} {'hangs':>6} {'max s':>7}"]
    for target, t in tallies.items():
        rows.append(f"{target:<9} {t.cases:>6} {t.ok:>6} {sum(t.typed.values()):>6} {sum(t.untyped.values()):>8} "
                    f"{t.hangs:>6} {t.max_case_s:>7.2f}")
        rows += [f"  {kind:<7} {sum(c.values()):>6} {c['ok']:>6} {c['typed']:>6} {c['untyped']:>8} {c['hang']:>6}"
                 for kind, c in sorted(t.kinds.items())]
        rows += [f"    typed    {n:>6}  {name}" for name, n in t.typed.most_common()]
        rows += [f"    UNTYPED  {n:>6}  {name}" for name, n in t.untyped.most_common()]
    return "\n".join(rows)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        import hypothesis  # noqa: F401
    except ImportError:
        print("fuzz_inputs: error: hypothesis is not installed (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    real = fuzzing.real_deepcad_files(args.deepcad_data)
    if args.deepcad_data and not real:
        print(f"fuzz_inputs: error: {args.deepcad_data}: no DeepCAD .json samples there", file=sys.stderr)
        return 2
    if "deepcad" in args.targets:
        print(f"deepcad: mutating {len(real)} real samples" if real else
              f"deepcad: no real samples at {fuzzing.shared_deepcad_dir()}; random and generated documents only")
    worker = IsolatedWorker(preload=("img2cadseq.testing.fuzzing", "img2cadseq.cad.kernel",
                                     "img2cadseq.encoding.tokens", "img2cadseq.pipeline", "img2cadseq.geometry.scan",
                                     "pymeshlab", "trimesh"))
    real_docs = fuzzing.read_documents(real) if "deepcad" in args.targets else ()
    t0 = time.monotonic()
    tallies = {}
    try:
        worker.warm_up()
        for target in args.targets:
            started = time.monotonic()
            strategy = fuzzing.cases(target, real_docs)
            tallies[target] = fuzz_target(target, strategy, args.cases, args.seed, worker, args.time_limit)
            print(f"{target}: {tallies[target].cases} cases in {time.monotonic() - started:.1f} s", flush=True)
    finally:
        worker.close()
    wall = time.monotonic() - t0
    failed = any(t.untyped or t.hangs for t in tallies.values())
    print(table(tallies))
    print(f"{'FAILED' if failed else 'passed'}: wall time {wall:.1f} s, worker restarts {worker.restarts}")
    if args.out:
        summary = {"passed": not failed, "wall_s": round(wall, 1), "cases_per_target": args.cases,
                   "seed": args.seed, "time_limit_s": args.time_limit, "real_deepcad_samples": len(real),
                   "targets": {k: t.to_dict() for k, t in tallies.items()}}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1, default=str))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

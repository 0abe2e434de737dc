"""The test suite's time, from the output of `pytest --durations=0` (make test's pytest).

    .venv/bin/python -m pytest -q --durations=0 > suite.log
    python benchmarks/suite_durations.py suite.log -o docs/reports/suite/durations.json \
        --command "..." --machine "..."

Writes the wall time and counts of the run (pytest's last line), its 25 slowest test phases
(setup, call or teardown) and the seconds each test module took (its phases summed),
slowest first. With --before OLD.json, the old file's figures are kept under "before".
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

PHASE = re.compile(r"^([0-9.]+)s (setup|call|teardown)\s+(\S+)")
SUMMARY = re.compile(r"=*\s*(.*?) in ([0-9.]+)s")
COUNT = re.compile(r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed)")


def read_log(text: str) -> dict:
    """-> {wall_seconds, counts, phases: [(seconds, phase, test)]} of one pytest log."""
    phases = [(float(m[1]), m[2], m[3]) for m in map(PHASE.match, text.splitlines()) if m]
    summary = next((m for m in map(SUMMARY.search, reversed(text.splitlines())) if m and COUNT.search(m[1])), None)
    if summary is None:
        raise ValueError("no pytest summary line ('N passed in S s') in the log")
    counts = {kind.rstrip("s") if kind.startswith("error") else kind: int(n) for n, kind in COUNT.findall(summary[1])}
    return {"wall_seconds": float(summary[2]), "counts": counts, "phases": phases}


def by_module(phases: list[tuple[float, str, str]]) -> list[dict]:
    seconds: dict[str, float] = {}
    tests: dict[str, set] = {}
    for s, _, test in phases:
        module = Path(test.split("::")[0]).stem
        seconds[module] = seconds.get(module, 0.0) + s
        tests.setdefault(module, set()).add(test)
    return [{"module": m, "timed_tests": len(tests[m]), "seconds": round(s, 1)}
            for m, s in sorted(seconds.items(), key=lambda kv: -kv[1])]


def summarise(log: dict, slowest: int = 25) -> dict:
    phases = sorted(log["phases"], key=lambda p: -p[0])
    return {"wall_seconds": log["wall_seconds"], **log["counts"],
            "sum_of_test_seconds": round(sum(p[0] for p in phases), 1),
            f"slowest_{slowest}": [{"seconds": s, "phase": ph, "test": t} for s, ph, t in phases[:slowest]],
            "by_module": by_module(phases)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", help="the output of pytest --durations=0")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--command", required=True, help="the command that made the log, as the report should say")
    ap.add_argument("--machine", required=True, help="the machine it ran on, in words")
    ap.add_argument("--before", help="an earlier report to keep under 'before'")
    args = ap.parse_args(argv)
    try:
        log = read_log(Path(args.log).read_text())
        before = json.loads(Path(args.before).read_text()) if args.before else None
    except (OSError, ValueError) as e:
        print(f"suite_durations: error: {e}", file=sys.stderr)
        return 2
    report = {"command": args.command, "machine": args.machine, **summarise(log)}
    if before is not None:
        report["before"] = before
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(report, indent=1) + "\n")
    print(f"{report['wall_seconds']:.0f} s, {log['counts']}; slowest: "
          + ", ".join(f"{p['test'].split('::')[-1]} {p['seconds']:.0f} s" for p in report["slowest_25"][:5]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A long job's stage lines with an estimate of what is left.

`StageClock(expected)` knows each stage's expected seconds (measured once, at the job's
defaults, on the 2-CPU machine); `start(name)` prints

    == [  71 s] 4/9 image -> points (base, then LoRA on q/v) · about 8 min left

The estimate is the stages still to come (this one included) at their expected times,
scaled by this run's pace so far (elapsed / expected of the stages done, once they are
expected to have taken a minute): a busier or faster machine, or other sizes, shift
every later stage alike.
"""
from __future__ import annotations

import time

MIN_PACED_SECONDS = 60  # expected seconds of finished stages before their pace scales the estimate


def _print(line: str) -> None:
    print(line, flush=True)  # a job's output is often piped: a stage line shows when it starts


def _minutes(seconds: float) -> str:
    if seconds < 5:
        return "nearly done"
    if seconds < 90:
        return f"about {max(10, int(round(seconds / 10.0)) * 10)} s left"
    return f"about {int(round(seconds / 60.0))} min left"


class StageClock:
    """expected: {stage name: seconds}, in the order the stages run (a name not in it is
    estimated at 0 s). `clock` is the time source (time.time), `log` the printer."""

    def __init__(self, expected: dict[str, float], log=_print, clock=time.time):
        self.expected = dict(expected)
        self.names = list(self.expected)
        self.log, self.clock = log, clock
        self.t0 = clock()
        self.started: dict[str, float] = {}  # stage -> seconds into the run it started; the last one runs

    def elapsed(self) -> float:
        return self.clock() - self.t0

    def left(self) -> float:
        """Seconds the stages from the current one on are expected to take at this run's pace."""
        *done, current = self.started
        budget_done = sum(self.expected.get(n, 0.0) for n in done)
        # a pace measured over the first few seconds says little (a stage's start-up dominates)
        pace = self.elapsed() / budget_done if budget_done >= MIN_PACED_SECONDS else 1.0
        start = self.names.index(current) if current in self.names else len(self.names)
        return pace * sum(self.expected[n] for n in self.names[start:])

    def durations(self) -> dict[str, float]:
        """{stage: seconds} of the stages started so far (the current one up to now)."""
        marks = [*self.started.values(), self.elapsed()]
        return {name: marks[i + 1] - marks[i] for i, name in enumerate(self.started)}

    def start(self, name: str, title: str = "") -> None:
        """Stage `name` begins (the previous one, if any, is done); prints its line."""
        self.started[name] = self.elapsed()
        where = f"{self.names.index(name) + 1}/{len(self.names)} " if name in self.names else ""
        self.log(f"\n== [{self.elapsed():5.0f} s] {where}{title or name} · {_minutes(self.left())}")

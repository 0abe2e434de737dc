"""The main job's stage lines: the estimate of what is left, on a clock the test moves."""
from img2cadseq.runs.progress import StageClock


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_the_estimate_is_the_stages_left_at_the_runs_pace():
    clock, lines = FakeClock(), []
    stages = StageClock({"a": 60, "b": 120, "c": 300}, log=lines.append, clock=clock)
    stages.start("a", "first")
    assert lines[-1].strip() == "== [    0 s] 1/3 first · about 8 min left"  # 480 s at the expected pace
    clock.now += 120  # "a" took twice as long as expected: the rest is expected to as well
    stages.start("b", "second")
    assert stages.left() == 2 * (120 + 300)
    assert lines[-1].strip() == "== [  120 s] 2/3 second · about 14 min left"
    clock.now += 60  # now 180 s for 180 s expected: the pace is back to 1
    stages.start("c")
    assert stages.left() == 300 and lines[-1].strip().endswith("3/3 c · about 5 min left")
    clock.now += 30
    assert stages.durations() == {"a": 120, "b": 60, "c": 30}


def test_short_estimates_are_in_seconds_and_unknown_stages_are_unnumbered():
    clock, lines = FakeClock(), []
    stages = StageClock({"a": 40}, log=lines.append, clock=clock)
    stages.start("a")
    assert lines[-1].strip().endswith("1/1 a · about 40 s left")
    clock.now += 40
    stages.start("extra", "an extra stage")
    assert lines[-1].strip() == "== [   40 s] an extra stage · nearly done"

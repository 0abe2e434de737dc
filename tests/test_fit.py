"""Known answers for fitting a program to a cloud (cad/fit.py, candidates.fit_candidate):
a part drawn wrong by known amounts comes back to its true size, its relations hold,
and a candidate is never lost to its fit."""
import math

import numpy as np
import pytest

from img2cadseq.cad import kernel
from img2cadseq.cad.fit import FitSettings, SharedLengths, angle_pairs, fit_program, turn_frames
from img2cadseq.cad.normalize import normalize
from img2cadseq.cad.program import CADProgram, Circle
from img2cadseq.cad.snap import relations
from img2cadseq.cad.snap_measure import perturb_consistently
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.pipeline.candidates import Candidate, SnapSettings, fit_candidate

from shapes import box, circle_loop, one_extrude, plate_with_hole, rect_loop, rounded_slot

SETTINGS = FitSettings(time_budget_s=30.0)


def _cloud(program, n=3000, seed=1):
    return kernel.surface_samples(kernel.compile_valid(program)[0], n, np.random.default_rng(seed))


def _cd(program, target, n=2048):
    return chamfer_distance(_cloud(program, n, 5), target, squared=False)


def _floor(truth, target):
    """The Chamfer of the truth itself, sampled as the fit samples: what a perfect fit scores."""
    return _cd(truth, target, SETTINGS.points)


def _scaled(program, factor):
    """Every length times `factor` about the origin, equal values alike."""
    return perturb_consistently(program, lambda v, rng: v * factor)


def _two_holes():
    return CADProgram((one_extrude([rect_loop(-0.6, -0.3, 0.6, 0.3), circle_loop(-0.3, 0.0, 0.1),
                                    circle_loop(0.3, 0.0, 0.1)], 0.2),), "two_holes")


def test_shared_lengths_rebuild_the_program_exactly():
    for program in (normalize(plate_with_hole())[0], _two_holes(), normalize(rounded_slot())[0]):
        lengths = SharedLengths(program)
        again = lengths.program_at(lengths.theta0)
        np.testing.assert_allclose(SharedLengths(again).theta0, lengths.theta0, rtol=0, atol=1e-15)
        assert relations(again) == relations(program)
    # equal radii, +-x pairs and the shared depth are one variable each
    holes = SharedLengths(_two_holes())
    assert sorted(np.round(holes.theta0, 9).tolist()) == [0.1, 0.2, 0.3, 0.6]


def test_a_box_drawn_ten_percent_large_comes_back_to_its_size():
    truth = normalize(box())[0]
    target = _cloud(truth)
    result = fit_program(_scaled(truth, 1.1), target, SETTINGS)
    lo, hi = (np.array(v) for v in kernel.bounding_box(kernel.compile_valid(result.program)[0]))
    t_lo, t_hi = (np.array(v) for v in kernel.bounding_box(kernel.compile_valid(truth)[0]))
    np.testing.assert_allclose(hi - lo, t_hi - t_lo, atol=0.02 * float((t_hi - t_lo).max()))
    assert result.chamfer_after < 1.15 * _floor(truth, target) < 0.7 * result.chamfer_before
    assert result.variables >= 3 and result.rounds >= 1
    assert relations(truth)["axis"] == relations(result.program)["axis"]  # its lines stay on the sketch axes


def test_equal_holes_stay_equal_and_move_to_the_evidence():
    truth = _two_holes()
    drawn = perturb_consistently(truth, lambda v, rng: math.copysign({0.1: 0.07, 0.3: 0.36}.get(round(abs(v), 9), abs(v)), v))
    result = fit_program(drawn, _cloud(truth), SETTINGS)
    circles = [c for lp in result.program.extrudes[0].loops for c in lp.curves if isinstance(c, Circle)]
    assert circles[0].radius == circles[1].radius                         # equal by construction
    assert abs(circles[0].radius - 0.1) < 0.015                            # from 0.07
    assert abs(circles[0].center[0] + circles[1].center[0]) < 1e-12       # still symmetric about x = 0
    assert abs(abs(circles[0].center[0]) - 0.3) < 0.03                    # from 0.36
    assert relations(drawn)["radius"] <= relations(result.program)["radius"]


def test_a_turned_rectangle_keeps_its_right_angles():
    a = math.radians(30)
    c, s = math.cos(a), math.sin(a)
    corners = [(c * x - s * y, s * x + c * y) for x, y in ((-0.5, -0.25), (0.5, -0.25), (0.5, 0.25), (-0.5, 0.25))]
    from img2cadseq.cad.program import Line, Loop
    loop = Loop(tuple(Line(p, q) for p, q in zip(corners, corners[1:] + corners[:1])))
    truth = CADProgram((one_extrude([loop], 0.2),), "turned")
    held = relations(truth)
    assert len(held["parallel"]) == 6 and not held["axis"]
    # turning the sketch frame is the same solid, and turns back exactly
    turned = turn_frames(truth, [a])
    assert relations(turned)["axis"] and not angle_pairs(turned)
    back = turn_frames(turned, [-a])
    np.testing.assert_allclose(np.array(back.extrudes[0].loops[0].curves[1].start), corners[1], atol=1e-12)
    assert _cd(turned, _cloud(truth)) < 0.03
    target = _cloud(truth)
    result = fit_program(_scaled(truth, 0.9), target, SETTINGS)
    assert held["parallel"] <= relations(result.program, rel_eps=1e-9)["parallel"]
    assert result.chamfer_after < 1.15 * _floor(truth, target) < 0.8 * result.chamfer_before


def test_fit_candidate_keeps_a_better_fit_and_never_loses_a_valid_candidate():
    truth = normalize(plate_with_hole())[0]
    target = _cloud(truth).astype(np.float32)
    drawn = _scaled(truth, 1.15)
    before = _cd(drawn, target)
    cand = Candidate(0, 3, [], True, chamfer=before, program=drawn)
    fit_candidate(cand, target, 0, 2048, SETTINGS, SnapSettings())
    assert cand.valid and cand.fit["applied"], cand.fit
    assert cand.chamfer < 0.7 * before and cand.fit["chamfer_after"] == cand.chamfer
    assert set(cand.fit) >= {"chamfer_before", "chamfer_after", "seconds", "fit", "reverted"}
    assert len(cand.fit["fit"]["parameters_before"]) == len(cand.fit["fit"]["parameters_after"])
    # a part already on its evidence: the fit cannot do better by more than noise, and the
    # candidate stays valid whichever way it goes
    exact = Candidate(0, 4, [], True, chamfer=1e-9, program=truth)
    fit_candidate(exact, target, 0, 2048, SETTINGS, None)
    assert exact.valid and exact.program is truth and exact.fit["reverted"] == "no better"


@pytest.mark.parametrize("budget", [0.05])
def test_the_time_budget_ends_the_fit_at_its_best_round(budget):
    truth = normalize(plate_with_hole())[0]
    result = fit_program(_scaled(truth, 1.1), _cloud(truth), FitSettings(time_budget_s=budget))
    assert result.stopped == "time budget" and result.rounds >= 1
    kernel.compile_valid(result.program)

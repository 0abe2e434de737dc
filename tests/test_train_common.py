"""Known answers for the learning-rate schedule every stage shares (img2cadseq/train/common.py)."""
import math

import pytest

from img2cadseq.train.common import lr_factor


def test_warm_up_then_cosine_to_zero():
    assert lr_factor(0, 10, 200) == pytest.approx(0.1)
    assert lr_factor(9, 10, 200) == pytest.approx(1.0)
    assert lr_factor(10, 10, 200) == pytest.approx(1.0)
    assert lr_factor(105, 10, 200) == pytest.approx(0.5 * (1 + math.cos(math.pi * 95 / 190)))
    assert lr_factor(200, 10, 200) == pytest.approx(0.0)


def test_a_run_shorter_than_its_profile_warms_up_over_a_tenth_of_its_steps():
    # a 200-step warm-up on a 300-step run would keep two thirds of it below the set rate
    assert lr_factor(29, 200, 300) == pytest.approx(1.0)
    assert lr_factor(14, 200, 300) == pytest.approx(0.5)
    assert lr_factor(0, 200, 5) == pytest.approx(1.0)   # at least one warm-up step

"""The learning-rate schedule of a training phase: constant, then a half cosine down to the final rate."""

import itertools
import math

import pytest
from pydantic import ValidationError

from compdiffuser.config import InverseDynamicsTraining, OptimConfig


def test_a_phase_without_a_decay_keeps_its_rate():
    phase = OptimConfig(steps=100, learning_rate=2e-4)
    assert {phase.learning_rate_at(step) for step in range(100)} == {2e-4}


def test_the_decay_falls_along_a_half_cosine_from_its_start_to_the_last_step():
    phase = InverseDynamicsTraining(steps=300, learning_rate=1e-3, decay_from=100, final_learning_rate=1e-5)
    assert phase.learning_rate_at(0) == phase.learning_rate_at(99) == phase.learning_rate_at(100) == 1e-3
    assert phase.learning_rate_at(200) == pytest.approx((1e-3 + 1e-5) / 2)
    assert phase.learning_rate_at(150) == pytest.approx(1e-5 + (1e-3 - 1e-5) * (1 + math.cos(math.pi / 4)) / 2)
    assert phase.learning_rate_at(300) == pytest.approx(1e-5)
    rates = [phase.learning_rate_at(step) for step in range(100, 300)]
    assert all(a > b for a, b in itertools.pairwise(rates))


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"decay_from": 300}, "decay_from: expected a step below steps \\(300\\), got 300"),
        ({"decay_from": 10, "final_learning_rate": 1e-2}, "final_learning_rate: expected at most learning_rate"),
        ({"decay_from": -1}, "decay_from"),
    ],
)
def test_a_decay_outside_the_phase_is_refused_by_name(fields, named):
    with pytest.raises(ValidationError, match=named):
        InverseDynamicsTraining(steps=300, learning_rate=1e-3, **fields)

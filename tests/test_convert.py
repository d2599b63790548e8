"""The wire codec (compdiffuser_api/convert.py): both directions, round-trip."""

import numpy as np
import pytest

from compdiffuser.errors import PlanArgumentError
from compdiffuser.types import TIMING_KEYS, Mode, PlanOptions, PlanResult, Route
from compdiffuser_api import convert
from compdiffuser_api.v1 import planner_pb2 as pb


@pytest.mark.parametrize(
    "options",
    [
        PlanOptions(),
        PlanOptions(num_chunks=3, mode="gsc", num_candidates=7, denoise_steps=11),
        PlanOptions(obstacle_guidance=0.0, guidance_weight=0.0, route="direct"),  # explicit zeros stay set
        PlanOptions(mode=Mode.BACKWARD_AUTOREGRESSIVE, obstacle_guidance=0.5, guidance_weight=1.5, route="segments"),
    ],
)
@pytest.mark.parametrize("seed", [None, 0, 2**63 - 1])
def test_options_and_seed_round_trip(options, seed):
    request = convert.plan_request([1.0, 2.0], [3.0, 4.0], options, seed=seed, model="m", version="v2")
    wire = pb.PlanRequest.FromString(request.SerializeToString())
    assert convert.plan_options(wire) == (options, seed)
    assert (list(wire.start), list(wire.goal), wire.model, wire.version) == ([1.0, 2.0], [3.0, 4.0], "m", "v2")


def test_unknown_enum_values_name_the_field():
    with pytest.raises(PlanArgumentError, match=r"mode: expected one of .*, got enum value 99"):
        convert.plan_options(pb.PlanRequest(mode=99))
    with pytest.raises(PlanArgumentError, match=r"route: expected one of .*, got enum value 7"):
        convert.plan_options(pb.PlanRequest(route=7))


def result(**changes) -> PlanResult:
    rng = np.random.default_rng(0)
    fields = {
        "trajectory": rng.normal(size=(36, 2)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(35, 2)).astype(np.float32),
        "chunks": rng.normal(size=(3, 16, 2)).astype(np.float32),
        "score": 0.25,
        "candidate_scores": np.float32([0.25, 0.5]),
        "num_chunks": 3,
        "mode": Mode.GSC,
        "num_candidates": 2,
        "denoise_steps": 4,
        "seed": 17,
        "stride": 4,
        "model": "tiny",
        "version": "v1",
        "timings": {key: 0.01 * (i + 1) for i, key in enumerate(TIMING_KEYS)},
        "obstacle_guidance": 0.5,
        "route": Route.SEGMENTS,
        "waypoints": rng.normal(size=(4, 2)).astype(np.float32),
        "guidance_weight": 2.0,
        "batch_size": 3,
    }
    return PlanResult(**{**fields, **changes})


@pytest.mark.parametrize("changes", [{}, {"chunks": None, "waypoints": None, "route": Route.OFF}])
def test_results_round_trip(changes):
    original = result(**changes)
    response = convert.plan_response(original, "abc123", queue_s=0.5, compute_s=0.25, batch_size=3)
    back = convert.plan_result(pb.PlanResponse.FromString(response.SerializeToString()), total_s=1.0)
    for name in ("trajectory", "actions", "candidate_scores"):
        np.testing.assert_array_equal(getattr(back, name), getattr(original, name))
    for name in ("chunks", "waypoints"):
        if getattr(original, name) is None:
            assert getattr(back, name) is None
        else:
            np.testing.assert_array_equal(getattr(back, name), getattr(original, name))
    same = ["score", "num_chunks", "mode", "num_candidates", "denoise_steps", "seed", "stride", "model", "version"]
    same += ["obstacle_guidance", "route", "guidance_weight", "batch_size"]
    for name in same:
        assert getattr(back, name) == getattr(original, name), name
    assert isinstance(back.mode, Mode) and isinstance(back.route, Route)
    assert back.request_id == "abc123" and set(back.timings) == set(TIMING_KEYS)
    assert (back.timings["queue_s"], back.timings["compute_s"], back.timings["total_s"]) == (0.5, 0.25, 1.0)
    assert back.timings["sample_s"] == original.timings["sample_s"]  # the server's breakdown travels


def test_a_response_without_timings_still_gets_every_key():
    response = convert.plan_response(result(), "r", queue_s=0.5, compute_s=0.25, batch_size=1)
    response.ClearField("timings")  # what an older server sends
    back = convert.plan_result(response)
    assert set(back.timings) == set(TIMING_KEYS) and back.timings["total_s"] == 0.75

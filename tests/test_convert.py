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


def test_one_field_table_covers_every_result_and_model_field():
    """The table names every PlanResult and ModelInfo field, and every wire field but the service's own
    (queue and compute seconds): a field added to one side and not the table fails here."""
    from dataclasses import fields

    from compdiffuser.types import ModelInfo

    assert list(convert.PLAN_RESULT_FIELDS) == [f.name for f in fields(PlanResult)]
    assert set(pb.PlanResponse.DESCRIPTOR.fields_by_name) - set(convert.PLAN_RESULT_FIELDS) == {
        "queue_seconds",
        "compute_seconds",
    }
    assert list(convert.MODEL_INFO_FIELDS) == [f.name for f in fields(ModelInfo)]
    assert set(pb.ModelInfo.DESCRIPTOR.fields_by_name) == set(convert.MODEL_INFO_FIELDS)


def model(**changes):
    from compdiffuser.types import ModelInfo

    fields = {
        "name": "tiny",
        "version": "v2",
        "architecture": "chunk",
        "env": "cube-single",
        "state_dim": 2,
        "action_dim": 2,
        "observation_dim": 28,
        "state_indices": (3, 4),
        "state_fields": ("cube_pos",),
        "maze": None,
        "chunk_frames": 16,
        "overlap_frames": 6,
        "stride": 4,
        "default_num_chunks": 3,
        "max_num_chunks": 8,
        "default_num_candidates": 4,
        "max_num_candidates": 64,
        "default_denoise_steps": 5,
        "max_denoise_steps": 512,
        "modes": (Mode.PARALLEL, Mode.GSC),
        "default_mode": Mode.GSC,
        "routes": tuple(Route),
        "default_route": Route.DIRECT,
        "state_low": (-1.5, -2.0),
        "state_high": (20.0, 21.5),
        "sha256": {"planner.safetensors": "ab" * 32},
        "has_route_graph": True,
        "route_graph_nodes": 1234,
        "compiled_build": "",
        "compiled_reason": "the setting is off",
    }
    return ModelInfo(**{**fields, **changes})


MAZE_MODEL = {"maze": "giant", "env": "pointmaze", "state_indices": (), "state_fields": ()}
ANT_MODEL = {"maze": "giant", "env": "antmaze", "act_input": "observation", "act_max_ahead": 11, "act_aim": 1.5}


@pytest.mark.parametrize("changes", [{}, MAZE_MODEL, ANT_MODEL])
def test_model_info_round_trips(changes):
    original = model(**changes)
    message = pb.ModelInfo.FromString(convert.model_info_message(original).SerializeToString())
    assert message.maze == (original.maze or "") and message.default_route == pb.ROUTE_DIRECT
    assert convert.model_info(message) == original


def test_a_direct_result_says_it_sampled_no_mode():
    response = convert.plan_response(result(mode=None, route=Route.DIRECT), "r", 0.0, 0.1, 1)
    assert response.mode == pb.MODE_UNSPECIFIED
    assert convert.plan_result(pb.PlanResponse.FromString(response.SerializeToString())).mode is None


def test_every_status_code_has_one_exception_both_ways():
    import grpc

    from compdiffuser_api import status
    from server.errors import CallerShareExceeded, RequestTooCostly, status_for

    for code, cls in status.ERRORS.items():
        error = status.error_for(code, "why")
        assert type(error) is cls and error.code == code and error.details == "why"
        assert status.status_of(error) == (code, "why") and str(error) == f"{code.name}: why"
    other = status.error_for(grpc.StatusCode.DATA_LOSS, "lost")
    assert type(other) is status.PlannerError and other.code == grpc.StatusCode.DATA_LOSS
    # the server's refinements answer with their family's code; the library's argument error is INVALID_ARGUMENT
    assert status_for(RequestTooCostly("request cost: too high"), "id")[0] == grpc.StatusCode.INVALID_ARGUMENT
    assert status_for(CallerShareExceeded("share"), "id")[0] == grpc.StatusCode.RESOURCE_EXHAUSTED
    library = PlanArgumentError("num_chunks", "an integer in [1, 8]", 9)
    assert status_for(library, "id") == (grpc.StatusCode.INVALID_ARGUMENT, str(library))
    assert status_for(RuntimeError("secret"), "id7")[1] == "internal error; see the server log for request id id7"


def test_a_refused_argument_is_the_library_s_error_on_the_client_too():
    from compdiffuser_api.status import InvalidArgument

    refused = InvalidArgument(str(PlanArgumentError("mode", "one of ['gsc']", "'parallel'")))
    assert isinstance(refused, PlanArgumentError)
    assert (refused.field, refused.expected, refused.given) == ("mode", "one of ['gsc']", "'parallel'")
    other = InvalidArgument("request cost: 9 rows is above this server's limit")
    assert isinstance(other, PlanArgumentError) and other.field == ""

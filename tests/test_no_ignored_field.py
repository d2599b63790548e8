"""A field the caller sets is used or refused, never dropped: every combination of route (unset, off, segments,
direct) × mode (unset, set) × num_chunks (unset, set), in process and over a real gRPC server, on a model whose
default route is ``direct`` and on one whose default is ``off``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import build_model_dir

from compdiffuser import data
from compdiffuser.build_routes import build_for_model
from compdiffuser.errors import PlanArgumentError
from compdiffuser.mazes import get_maze
from compdiffuser.model_info import describe
from compdiffuser.planner import Planner
from compdiffuser.routes import GraphSpec
from compdiffuser_api import convert

START, GOAL = get_maze("medium").task_xy(1)
MODE, CHUNKS = "gsc", 2  # neither is a default of the test models (autoregressive; 3 chunks plain, 1 per segment)
CHEAP = {"num_candidates": 1, "denoise_steps": 2}  # not part of the rule: kept small


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A repository of two tiny models: "tiny" (no graph, default route off) and "tiny-direct" (a route graph
    over a real medium-stitch dataset, default route direct, as every shipped model with a graph)."""
    arrays = data.generate("medium", "stitch", seed=5, episodes=150, progress=False)
    dataset = tmp_path_factory.mktemp("data") / "medium.npz"
    data.save(dataset, arrays)
    root = tmp_path_factory.mktemp("models")
    build_model_dir(root, name="tiny")
    source = build_model_dir(tmp_path_factory.mktemp("source"), name="tiny-direct")
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["data"]["episodes"] = 150
    (source / "manifest.json").write_text(json.dumps(manifest))
    build_for_model(source, "v2", GraphSpec(every=10), dataset, root / "tiny-direct", default_route="direct")
    return root


@pytest.fixture(scope="module")
def planners(models):
    return {name: Planner.load(models / name / version) for name, version in (("tiny", "v1"), ("tiny-direct", "v2"))}


@pytest.fixture(scope="module")
def server(models):
    from test_service import start_server  # the service tests' launcher: a real server on loopback

    running = start_server(models)
    yield running
    running.stop(grace=0)


@pytest.fixture(scope="module")
def remote(server):
    from client.client import PlannerClient

    with PlannerClient(f"127.0.0.1:{server.port}", timeout=60, retries=0) as client:
        yield client


def planned_route(default_route: str, route: str | None, mode: str | None, chunks: int | None) -> str:
    """The rule, written out: the route asked for, else the default, but a direct default composes segments when
    a mode or chunk count asks for a composition."""
    composes = mode is not None or chunks is not None
    return route or ("segments" if default_route == "direct" and composes else default_route)


def expected(default_route: str, route: str | None, mode: str | None, chunks: int | None) -> tuple:
    """(route planned, mode reported, num_chunks reported), or ("refused", the field named)."""
    planned = planned_route(default_route, route, mode, chunks)
    if planned == "direct":
        if route == "direct" and (mode is not None or chunks is not None):
            return ("refused", "mode" if mode is not None else "num_chunks")
        return ("direct", None, 1)  # the waypoints' spacing: the model's chunks per segment
    default_chunks = 3 if planned == "off" else 1
    return (planned, mode or "autoregressive", chunks or default_chunks)


ROUTES, MODES, CHUNK_COUNTS = (None, "off", "segments", "direct"), (None, MODE), (None, CHUNKS)
COMBINATIONS = [(route, mode, chunks) for route in ROUTES for mode in MODES for chunks in CHUNK_COUNTS]


@pytest.mark.parametrize("default", ["off", "segments", "direct"])
def test_the_rule_is_one_function_of_the_options_and_the_default(default):
    """``PlanOptions.route_for``: what the planner resolves, and what a client reports a server planned."""
    from compdiffuser.types import PlanOptions, Route

    for route, mode, chunks in COMBINATIONS:
        planned = PlanOptions(route=route, mode=mode, num_chunks=chunks).route_for(Route(default))
        assert planned == planned_route(default, route, mode, chunks)


def ask(planner, route, mode, chunks, samples: bool = True):
    """One plan, or the refusal's field: the options as a caller sets them (unset ones left out), with ``CHEAP``
    where the plan ``samples`` (a direct route refuses every sampling option)."""
    given = {"route": route, "mode": mode, "num_chunks": chunks}
    cheap = CHEAP if samples else {}
    try:
        result = planner.plan(START, GOAL, seed=3, **cheap, **{k: v for k, v in given.items() if v is not None})
    except PlanArgumentError as error:
        return ("refused", error.field), None
    return (str(result.route), None if result.mode is None else str(result.mode), result.num_chunks), result


@pytest.mark.parametrize(("route", "mode", "chunks"), COMBINATIONS)
def test_a_direct_default_composes_what_is_asked_in_process_and_served(planners, remote, route, mode, chunks):
    planner = planners["tiny-direct"]
    samples = planned_route("direct", route, mode, chunks) != "direct"
    outcome, local = ask(planner, route, mode, chunks, samples)
    assert outcome == expected("direct", route, mode, chunks)
    served_outcome, served = ask(RemoteModel(remote, "tiny-direct"), route, mode, chunks, samples)
    assert served_outcome == outcome
    if local is not None:
        np.testing.assert_allclose(served.trajectory, local.trajectory, atol=1e-5)
        assert (local.chunks.shape[0] == 0) == (outcome[0] == "direct")  # nothing sampled, nothing reported


@pytest.mark.parametrize(("route", "mode", "chunks"), [c for c in COMBINATIONS if c[0] in (None, "off")])
def test_an_off_default_plans_plain_composition_in_process_and_served(planners, remote, route, mode, chunks):
    outcome, local = ask(planners["tiny"], route, mode, chunks)
    assert outcome == expected("off", route, mode, chunks)
    served_outcome, served = ask(RemoteModel(remote, "tiny"), route, mode, chunks)
    assert served_outcome == outcome
    np.testing.assert_allclose(served.trajectory, local.trajectory, atol=1e-5)


def test_composing_on_a_direct_default_is_the_segments_plan(planners):
    """Bit for bit the plan of the route said out loud: the rule picks the settings, nothing else."""
    planner = planners["tiny-direct"]
    implied = planner.plan(START, GOAL, mode=MODE, seed=3, **CHEAP)
    said = planner.plan(START, GOAL, route="segments", mode=MODE, seed=3, **CHEAP)
    np.testing.assert_array_equal(implied.trajectory, said.trajectory)
    np.testing.assert_array_equal(implied.actions, said.actions)
    assert planner.settings(num_chunks=CHUNKS) == planner.settings(route="segments", num_chunks=CHUNKS)


def test_a_direct_refusal_names_the_field_and_says_what_to_ask_for(planners, remote):
    with pytest.raises(PlanArgumentError) as local:
        planners["tiny-direct"].plan(START, GOAL, route="direct", mode=MODE)
    message = str(local.value)
    assert message.startswith("mode: expected unset (route 'direct'") and "route='segments'" in message
    assert message.endswith(f"got '{MODE}'")
    from client.client import InvalidArgument

    with pytest.raises(InvalidArgument) as served:  # also a PlanArgumentError, with the same field
        remote.plan(START, GOAL, model="tiny-direct", route="direct", num_chunks=CHUNKS)
    assert served.value.field == "num_chunks" and served.value.given == str(CHUNKS)


SAMPLING = {"num_candidates": 2, "denoise_steps": 2, "guidance_weight": 1.0, "obstacle_guidance": 0.5}


@pytest.mark.parametrize("route", ["direct", None])  # asked for, or the model's default
@pytest.mark.parametrize("name", list(SAMPLING))
def test_a_direct_route_refuses_every_sampling_option_in_process_and_served(planners, remote, name, route):
    """Route 'direct' samples nothing: a candidate count, step count, guidance weight or map-aware weight set with
    it would be dropped, so it is refused naming the field, what was expected and what was given."""
    value, planner = SAMPLING[name], planners["tiny-direct"]
    given = {name: value} if route is None else {name: value, "route": route}
    with pytest.raises(PlanArgumentError) as local:
        planner.plan(START, GOAL, seed=3, **given)
    assert (local.value.field, local.value.given) == (name, value)
    assert local.value.expected.startswith("unset (route 'direct'") and "route='segments'" in local.value.expected
    from client.client import InvalidArgument

    with pytest.raises(InvalidArgument) as served:
        remote.plan(START, GOAL, model="tiny-direct", seed=3, **given)
    assert (served.value.field, served.value.given) == (name, str(value))
    # the same option is used along the route by route='segments'
    used = planner.plan(START, GOAL, seed=3, route="segments", **{**CHEAP, name: value})
    assert getattr(used, name) == value and used.route == "segments"


def test_a_served_direct_plan_reaches_the_client_as_no_mode(remote, server):
    """A direct plan samples nothing: the wire says MODE_UNSPECIFIED and the thin client reports ``mode=None``
    (clients before the field table looked MODE_UNSPECIFIED up among the modes, a KeyError)."""
    from compdiffuser_api.v1 import planner_pb2 as pb
    from compdiffuser_api.v1 import planner_pb2_grpc

    result = remote.plan(START, GOAL, model="tiny-direct", seed=3)
    assert (result.route, result.mode, result.chunks.shape[0]) == ("direct", None, 0)
    import grpc

    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        response = planner_pb2_grpc.PlannerStub(channel).Plan(
            pb.PlanRequest(model="tiny-direct", start=list(START), goal=list(GOAL), seed=3), timeout=30
        )
    assert response.mode == pb.MODE_UNSPECIFIED and response.route == pb.ROUTE_DIRECT
    assert convert.plan_result(response).mode is None


def test_model_info_is_the_planner_s_description_over_the_wire(planners, remote, server):
    from server.servicer import caps

    for name, planner in planners.items():
        assert convert.model_info(remote.get_model(name)) == describe(planner, caps(server.settings))


class RemoteModel:
    """A ``PlannerClient`` bound to one model, with ``Planner.plan``'s signature."""

    def __init__(self, client, model: str):
        self.client, self.model = client, model

    def plan(self, start, goal, **options):
        return self.client.plan(start, goal, model=self.model, **options)

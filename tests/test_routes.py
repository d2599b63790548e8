"""The route graph (compdiffuser.routes): built from a real regenerated dataset, never from the wall map; the
wall map only measures here that its links do not cut walls. Planning over it (every route option), its
artefact in the model directory (hashed, refused when tampered) and the behaviour for unroutable input."""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from conftest import forward_route
from scipy.sparse import coo_matrix

from compdiffuser import data, routes
from compdiffuser.build_routes import build_for_model
from compdiffuser.checkpoint import ModelLoadError, sha256_file
from compdiffuser.compose import MODES
from compdiffuser.mazes import get_maze
from compdiffuser.planner import PlanArgumentError, Planner
from compdiffuser.routes import (
    ROUTES_FILE,
    GraphSpec,
    RouteError,
    RouteGraph,
    build_graph,
    retime,
    waypoints_along,
)

MAZE = get_maze("medium")
START, GOAL = MAZE.task_xy(1)  # opposite corners of medium: the route has to wind through the maze


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A real medium-stitch dataset (OGBench's procedure), small enough to build in seconds."""
    arrays = data.generate("medium", "stitch", seed=5, episodes=150, progress=False)
    path = tmp_path_factory.mktemp("data") / "medium.npz"
    data.save(path, arrays)
    return path, data.split_episodes(arrays, "observations")


@pytest.fixture(scope="module")
def dense(dataset):
    return build_graph(dataset[1], GraphSpec(kind="dense", every=10))


@pytest.fixture(scope="module")
def sparse(dataset):
    return build_graph(dataset[1], GraphSpec(kind="sparse", centres=60))


def edge_points(graph: RouteGraph, samples: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Every directed edge as ``samples`` points along its straight line, and whether its two ends are
    consecutive nodes of one episode (cost exactly a whole number of env steps)."""
    m = graph.matrix.tocoo()
    a, b = graph.nodes[m.row].astype(np.float64), graph.nodes[m.col].astype(np.float64)
    t = np.linspace(0.0, 1.0, samples)[None, :, None]
    return a[:, None] + t * (b - a)[:, None], m.data


def test_dense_links_between_episodes_never_enter_a_wall(dense):
    points, costs = edge_points(dense)
    links = costs != np.round(costs)  # distance / speed + 1 is fractional; episode edges cost whole steps
    assert links.sum() > 100
    assert not MAZE.xy_in_wall(points[links]).any()
    # Chords between nodes of one episode 10 steps apart may shave a corner, never cross a wall block
    # deeper than the agent's radius.
    assert not MAZE.xy_in_wall(points[~links], margin=-0.7).any()


def test_dense_graph_routes_a_long_task_through_free_space(dense):
    route = dense.route(START, GOAL)
    np.testing.assert_array_equal(route.points[0], START)
    np.testing.assert_array_equal(route.points[-1], GOAL)
    assert np.all(np.diff(route.cost) > 0) and len(route.nodes) > 10
    dense_path = retime(route.points, 0.2)
    assert not MAZE.xy_in_wall(dense_path, margin=-0.7).any()
    # the route is no straight line: the straight line crosses walls, the route is much longer
    assert MAZE.xy_in_wall(np.linspace(START, GOAL, 50)).any()
    assert np.linalg.norm(np.diff(route.points, axis=0), axis=1).sum() > 1.1 * np.linalg.norm(GOAL - START)


def test_sparse_graph_has_its_centres_and_routes(sparse):
    assert sparse.num_nodes == 60
    route = sparse.route(START, GOAL)
    assert len(route.nodes) >= 3
    path = retime(route.points, 0.2)
    assert MAZE.xy_in_wall(path).mean() < 0.1  # straight lines between centres may clip corners, rarely


def test_far_and_disconnected_points_name_the_field(dense):
    with pytest.raises(RouteError) as error:
        dense.route(np.array([100.0, 100.0]), GOAL)
    assert error.value.field == "start" and "within 2" in str(error.value)
    with pytest.raises(RouteError) as error:
        dense.route(START, np.array([-50.0, 3.0]))
    assert error.value.field == "goal"
    two_islands = [
        np.stack([np.linspace(0, 2, 30), np.zeros(30)], 1),
        np.stack([np.linspace(10, 12, 30), 10 + np.zeros(30)], 1),
    ]
    graph = build_graph(two_islands, GraphSpec(every=5))
    with pytest.raises(RouteError) as error:
        graph.route(np.array([0.0, 0.0]), np.array([12.0, 10.0]))
    assert error.value.field == "goal" and "connected" in error.value.expected


def test_waypoints_are_evenly_spaced_in_route_cost(dense):
    route = dense.route(START, GOAL)
    waypoints = waypoints_along(route, 40.0)
    assert len(waypoints) - 1 == int(np.ceil(route.total_cost / 40.0))
    np.testing.assert_array_equal(waypoints[0], START)
    np.testing.assert_array_equal(waypoints[-1], GOAL)


def fresh_copy(graph: RouteGraph) -> RouteGraph:
    """The same graph with no goal searched yet."""
    m = graph.matrix
    return RouteGraph(graph.nodes, m.indptr, m.indices, m.data, graph.spec)


def problems_toward(graph: RouteGraph, goals: int, starts: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``starts`` starts near random nodes for each of ``goals`` goals near random nodes, more than a link apart."""
    rng = np.random.default_rng(seed)
    near = lambda: graph.nodes[rng.integers(graph.num_nodes)].astype(np.float64) + rng.normal(0, 0.2, 2)  # noqa: E731
    pairs = []
    for _ in range(goals):
        goal, count = near(), 0
        while count < starts:
            start = near()
            if np.linalg.norm(start - goal) > graph.spec.link_radius:
                pairs.append((start, goal))
                count += 1
    return pairs


def test_routes_are_shortest_and_their_costs_add_up_along_the_edges(dense):
    graph = fresh_copy(dense)
    for start, goal in problems_toward(graph, goals=4, starts=10, seed=3):  # the later starts reuse a goal's tree
        route = graph.route(start, goal)
        assert route.total_cost == pytest.approx(forward_route(graph, start, goal)[0], rel=1e-12)
        nodes, speed = route.nodes, graph.spec.link_speed
        steps = np.diff(route.cost)
        assert steps[0] == pytest.approx(np.linalg.norm(graph.nodes[nodes[0]] - start) / speed + 1.0)
        assert steps[-1] == pytest.approx(np.linalg.norm(graph.nodes[nodes[-1]] - goal) / speed + 1.0, rel=1e-6)
        np.testing.assert_allclose(steps[1:-1], np.asarray(graph.matrix[nodes[:-1], nodes[1:]]).ravel(), rtol=1e-9)
        np.testing.assert_array_equal(route.points[1:-1], graph.nodes[nodes])


def test_replans_toward_one_goal_reuse_its_search(dense, monkeypatch):
    graph = fresh_copy(dense)
    searches = []
    real = routes.dijkstra
    monkeypatch.setattr(routes, "dijkstra", lambda *a, **k: searches.append(1) or real(*a, **k))
    pairs = problems_toward(graph, goals=3, starts=5, seed=7)
    (first_goal, second_goal, third_goal) = (pairs[0][1], pairs[5][1], pairs[10][1])
    routed = [graph.route(start, goal) for start, goal in pairs[:5]]
    assert len(searches) == 1  # five starts, one goal: one search
    graph.route(START, np.array(second_goal.tolist()))  # the same goal given as another array object
    graph.route(pairs[6][0], second_goal)
    assert len(searches) == 2
    graph.trees.capacity = 2  # keep two: a third goal pushes out the one used longest ago
    graph.route(pairs[1][0], first_goal)  # kept: no search, and now the first goal is the one used last
    assert len(searches) == 2
    graph.route(pairs[10][0], third_goal)  # in goes the third, out the second (FIFO would drop the first)
    graph.route(pairs[2][0], first_goal)
    assert len(searches) == 3
    graph.route(pairs[7][0], second_goal)  # dropped, so searched again
    assert len(searches) == 4 and len(graph.trees) == 2
    monkeypatch.setattr(routes, "dijkstra", real)
    fresh = fresh_copy(dense)
    for (start, goal), route in zip(pairs[:5], routed, strict=True):
        again = fresh.route(start, goal)
        np.testing.assert_array_equal(again.nodes, route.nodes)
        np.testing.assert_array_equal(again.cost, route.cost)


def test_goal_trees_follow_edges_in_their_direction():
    # 0 -> 1 -> 2 -> 3 one way, and a dearer way back 3 -> 0; the goal is reached from node 3 (cost 0.5)
    rows, cols, costs = np.array([0, 1, 2, 3]), np.array([1, 2, 3, 0]), np.array([1.0, 2.0, 3.0, 10.0])
    trees = routes.GoalTrees(coo_matrix((costs, (rows, cols)), shape=(4, 4)).tocsr())
    to_goal, successor = trees.toward("goal", np.array([3]), np.array([0.5]))
    np.testing.assert_allclose(to_goal[:4], [6.5, 5.5, 3.5, 0.5])  # with the arrows, never 3 -> 0 backwards
    np.testing.assert_array_equal(routes.follow(successor, 0), [0, 1, 2, 3])
    np.testing.assert_array_equal(routes.follow(successor, 2), [2, 3])
    lone = routes.GoalTrees(coo_matrix(([1.0], ([0], [1])), shape=(3, 3)).tocsr())  # node 2 has no edge at all
    to_goal, successor = lone.toward("goal", np.array([1]), np.array([0.0]))
    assert to_goal[0] == 1.0 and to_goal[1] == 0.0 and np.isinf(to_goal[2]) and successor[2] < 0
    assert not to_goal.flags.writeable and not successor.flags.writeable  # shared by every caller


def held_searches(monkeypatch, fail_first: bool = False):
    """Every Dijkstra call waits for ``release`` (the first raises MemoryError if ``fail_first``); ``calls``
    counts searches and ``waiting`` the callers blocked on another's search."""
    real, calls, waiting, release = routes.dijkstra, [], [], threading.Event()
    wait = routes._Flight.wait

    def held(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            assert release.wait(10.0)
            if fail_first:
                raise MemoryError("the first search ran out of memory")
        return real(*args, **kwargs)

    def counted(flight):
        waiting.append(1)
        return wait(flight)

    monkeypatch.setattr(routes, "dijkstra", held)
    monkeypatch.setattr(routes._Flight, "wait", counted)
    return calls, waiting, release


def until(condition, seconds: float = 10.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_callers_of_one_new_goal_at_once_share_one_search(monkeypatch):
    # 0 -> 1 -> 2 one way; eight threads ask for one goal while the first search is held open
    trees = routes.GoalTrees(coo_matrix(([1.0, 2.0], ([0, 1], [1, 2])), shape=(3, 3)).tocsr())
    calls, waiting, release = held_searches(monkeypatch)
    with ThreadPoolExecutor(8) as pool:
        try:
            asked = [pool.submit(trees.toward, "goal", np.array([2]), np.array([0.5])) for _ in range(8)]
            until(lambda: len(waiting) == 7)  # seven blocked on the first caller's search, none searching
            assert len(calls) == 1
        finally:
            release.set()
        found = [future.result(timeout=10.0) for future in asked]
    assert len(calls) == 1 and all(tree is found[0] for tree in found)  # one search, one shared tree
    np.testing.assert_allclose(found[0][0][:3], [3.5, 2.5, 0.5])
    assert not trees._searching  # nothing left marked as searching
    trees.capacity = 0  # a tree evicted before its waiters look is still handed to them
    calls.clear()
    release.clear()
    with ThreadPoolExecutor(4) as pool:
        try:
            asked = [pool.submit(trees.toward, "other", np.array([1]), np.array([0.0])) for _ in range(4)]
            until(lambda: len(waiting) == 7 + 3)
        finally:
            release.set()
        found = [future.result(timeout=10.0) for future in asked]
    assert len(calls) == 1 and len(trees) == 0 and all(tree is found[0] for tree in found)


def test_a_failed_search_lets_the_waiting_callers_search_again(monkeypatch):
    trees = routes.GoalTrees(coo_matrix(([1.0], ([0], [1])), shape=(2, 2)).tocsr())
    calls, waiting, release = held_searches(monkeypatch, fail_first=True)
    with ThreadPoolExecutor(4) as pool:
        try:
            asked = [pool.submit(trees.toward, "goal", np.array([1]), np.array([0.0])) for _ in range(4)]
            until(lambda: len(waiting) == 3)
        finally:
            release.set()
        outcomes = [future.exception(timeout=10.0) for future in asked]
        found = [future.result() for future, error in zip(asked, outcomes, strict=True) if error is None]
    failed = [error for error in outcomes if error is not None]
    assert len(failed) == 1 and isinstance(failed[0], MemoryError)  # only the caller whose search failed
    assert len(calls) == 2  # one waiter searched again; the other two took its tree
    assert len(found) == 3 and all(tree is found[0] for tree in found)
    assert len(trees) == 1 and not trees._searching


def test_routes_from_several_threads_match_routes_found_one_by_one(dense):
    pairs = problems_toward(dense, goals=3, starts=12, seed=11)
    serial = [fresh_copy(dense).route(start, goal).nodes for start, goal in pairs]
    graph = fresh_copy(dense)
    with ThreadPoolExecutor(4) as pool:  # four threads searching one graph's goals at once; errors re-raised
        found = list(pool.map(lambda pair: graph.route(*pair).nodes, pairs))
    for a, b in zip(found, serial, strict=True):
        np.testing.assert_array_equal(a, b)


def test_retime_keeps_ends_and_spacing():
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # a repeated point is tolerated
    out = retime(path, 0.5)
    np.testing.assert_array_equal(out[0], path[0])
    np.testing.assert_array_equal(out[-1], path[-1])
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert len(out) == 15 and np.all(steps <= 0.5 + 1e-9) and np.allclose(steps[:-1], 0.5, atol=1e-9)


def test_save_load_round_trip_and_corrupt_files(tmp_path, dense):
    path = tmp_path / ROUTES_FILE
    dense.save(path)
    loaded = RouteGraph.load(path, state_dim=2)
    np.testing.assert_array_equal(loaded.nodes, dense.nodes)
    assert loaded.spec == dense.spec and loaded.num_edges == dense.num_edges
    np.testing.assert_array_equal(loaded.route(START, GOAL).points, dense.route(START, GOAL).points)
    with pytest.raises(ValueError, match="nodes"):
        RouteGraph.load(path, state_dim=3)
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="readable"):
        RouteGraph.load(path, state_dim=2)


# ---------------------------------------------------------------------- the model directory and the planner
@pytest.fixture(scope="module")
def routed_dir(tmp_path_factory, dataset):
    """The tiny test model (medium normalizer) with a route graph built by the CLI's own function."""
    from tests.conftest import build_model_dir

    root = tmp_path_factory.mktemp("models")
    source = build_model_dir(root)
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["data"]["episodes"] = 150
    (source / "manifest.json").write_text(json.dumps(manifest))
    target, graph, seconds = build_for_model(source, "v2", GraphSpec(every=10), dataset[0], None)
    assert target == source.parent / "v2" and seconds < 30 and graph.num_nodes > 1000
    return target


@pytest.fixture(scope="module")
def routed(routed_dir):
    return Planner.load(routed_dir)


def test_the_graph_is_listed_hashed_and_reported(routed_dir, routed):
    manifest = json.loads((routed_dir / "manifest.json").read_text())
    assert manifest["files"][ROUTES_FILE] == sha256_file(routed_dir / ROUTES_FILE)
    assert manifest["version"] == "v2"
    assert routed.routes is not None and routed.route_modes == ("off", "segments", "direct")


def test_a_tampered_graph_is_refused(tmp_path, routed_dir):
    copy = tmp_path / "tiny" / "v2"
    shutil.copytree(routed_dir, copy)
    blob = bytearray((copy / ROUTES_FILE).read_bytes())
    blob[-3] ^= 0xFF
    (copy / ROUTES_FILE).write_bytes(bytes(blob))
    with pytest.raises(ModelLoadError, match="sha256 mismatch"):
        Planner.load(copy)


def test_a_default_route_without_a_graph_is_refused_at_load(model_dir):
    manifest = json.loads((model_dir / "manifest.json").read_text())
    manifest["planning"]["route"] = "segments"
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match=r"planning\.route"):
        Planner.load(model_dir)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("chunks", [1, 2])
def test_segments_are_pinned_at_the_waypoints_and_retimed(routed, mode, chunks):
    result = routed.plan(
        START, GOAL, route="segments", mode=mode, num_chunks=chunks, num_candidates=3, denoise_steps=3, seed=4
    )
    waypoints = result.waypoints
    segments = len(waypoints) - 1
    assert segments >= 2 and result.route == "segments" and result.num_chunks == chunks
    assert result.chunks.shape == (segments * chunks, 16, 2)
    assert result.candidate_scores.shape == (segments * 3,)
    # each segment's first chunk starts at its waypoint and its last chunk ends at the next, exactly
    np.testing.assert_array_equal(result.chunks[::chunks, 0], waypoints[:-1])
    np.testing.assert_array_equal(result.chunks[chunks - 1 :: chunks, -1], waypoints[1:])
    np.testing.assert_array_equal(result.trajectory[0], np.float32(START))
    np.testing.assert_array_equal(result.trajectory[-1], np.float32(GOAL))
    steps = np.linalg.norm(np.diff(result.trajectory.astype(np.float64), axis=0), axis=1)
    frame = routed.limits.route_speed * result.stride
    assert np.all(steps <= frame + 1e-4) and np.median(steps) == pytest.approx(frame, abs=1e-3)  # chords <= arc
    assert result.actions.shape == (len(result.trajectory) - 1, 2) and np.abs(result.actions).max() <= 1
    assert {"route_s", "sample_s", "rank_blend_s", "invdyn_s", "total_s"} <= set(result.timings)


def test_direct_follows_the_route_without_diffusion(routed):
    result = routed.plan(START, GOAL, route="direct", seed=0)
    route = routed.route(np.asarray(START), np.asarray(GOAL))
    np.testing.assert_allclose(result.trajectory, retime(route.points, routed.limits.route_speed * 4), atol=1e-5)
    assert result.chunks.shape == (0, 16, 2) and result.waypoints.shape[1] == 2


def test_segment_plans_are_reproducible_and_batch(routed):
    settings = routed.settings(route="segments", num_candidates=2, denoise_steps=2)
    a = routed.plan_batch([routed.problem(START, GOAL, 3), routed.problem(GOAL, START, 4)], settings)
    b = routed.plan_batch([routed.problem(START, GOAL, 3)], settings)
    np.testing.assert_allclose(a[0].trajectory, b[0].trajectory, atol=1e-3)
    assert len(a[0].waypoints) == len(b[0].waypoints)
    assert a[1].trajectory[0].tolist() == pytest.approx(list(GOAL))


def test_route_arguments_are_validated(routed, model_dir):
    with pytest.raises(PlanArgumentError, match="route: expected one of"):
        routed.plan(START, GOAL, route="shortest")
    with pytest.raises(PlanArgumentError, match="no route graph"):
        Planner.load(model_dir).plan(START, GOAL, route="segments")


def test_an_unroutable_start_is_a_plan_argument_error(routed_dir):
    planner = Planner.load(routed_dir)
    planner.routes.spec = dataclasses.replace(planner.routes.spec, attach_radius=1e-3)  # nothing is that close
    with pytest.raises(PlanArgumentError) as error:
        planner.plan(START, GOAL, route="segments")
    assert error.value.field == "start" and "route graph" in str(error.value)
    assert planner.plan(START, GOAL, route="off", num_candidates=1, denoise_steps=1).route == "off"


def test_off_is_plain_composition(routed):
    plain = routed.plan(START, GOAL, route="off", seed=2, num_candidates=2, denoise_steps=2)
    assert plain.waypoints is None and plain.route == "off"
    assert plain.trajectory.shape == (36, 2)  # (H - L) n + L with the manifest's 3 chunks
    torch.testing.assert_close(torch.as_tensor(plain.trajectory[0]), torch.as_tensor(np.float32(START)))


# ---------------------------------------------------------------------- over gRPC
@pytest.fixture(scope="module")
def routed_server(routed_dir):
    from test_service import start_server  # the service tests' launcher: a real server on loopback

    running = start_server(routed_dir.parent.parent)
    yield running
    running.stop(grace=0)


@pytest.fixture
def remote(routed_server):
    from client.client import PlannerClient

    with PlannerClient(f"127.0.0.1:{routed_server.port}", model="tiny", timeout=60, retries=0) as client:
        yield client


def test_model_info_says_whether_there_is_a_graph(remote, routed):
    from compdiffuser_api.v1 import planner_pb2 as pb

    info = remote.get_model()
    assert info.version == "v2" and info.has_route_graph
    assert info.route_graph_nodes == routed.routes.num_nodes
    assert list(info.routes) == [pb.ROUTE_OFF, pb.ROUTE_SEGMENTS, pb.ROUTE_DIRECT]
    assert info.default_route == pb.ROUTE_OFF


@pytest.mark.parametrize("route", ["segments", "direct"])
def test_a_served_route_plan_equals_the_in_process_one(remote, routed, route):
    cheap = {"num_candidates": 2, "denoise_steps": 2} if route == "segments" else {}  # direct refuses them
    served = remote.plan(START, GOAL, route=route, seed=9, **cheap)
    local = routed.plan(START, GOAL, route=route, seed=9, **cheap)
    assert served.route == route
    np.testing.assert_array_equal(served.waypoints, local.waypoints)
    np.testing.assert_allclose(served.trajectory, local.trajectory, atol=1e-5)
    np.testing.assert_allclose(served.actions, local.actions, atol=1e-5)
    assert served.chunks.shape == local.chunks.shape
    # the route search ran at admission on the server, and is counted in the served route and compute times
    assert served.timings["route_s"] >= local.timings["route_s"] * 0.2 > 0
    assert served.timings["compute_s"] >= served.timings["route_s"]


@pytest.mark.parametrize("route", ["segments", "direct"])
def test_a_request_s_route_and_waypoints_are_found_once(remote, routed, route, monkeypatch):
    """Admission finds the route and its waypoints, which both the cost and the plan use: once per request,
    served and in process."""
    from compdiffuser import strategies

    calls = []
    real_route, real_waypoints = Planner.route, strategies.waypoints_along
    monkeypatch.setattr(Planner, "route", lambda *a: calls.append("route") or real_route(*a))
    monkeypatch.setattr(strategies, "waypoints_along", lambda *a: calls.append("waypoints") or real_waypoints(*a))
    cheap = {"num_candidates": 2, "denoise_steps": 2} if route == "segments" else {}
    for planner in (remote, routed):
        calls.clear()
        assert planner.plan(START, GOAL, route=route, seed=9, **cheap).route == route
        assert calls == ["route", "waypoints"]


def test_bad_routes_are_invalid_argument_naming_the_field(remote, routed_server):
    import grpc

    from client.client import InvalidArgument
    from compdiffuser_api.v1 import planner_pb2 as pb
    from compdiffuser_api.v1 import planner_pb2_grpc

    with pytest.raises(InvalidArgument, match="route: expected one of"):
        remote.plan(START, GOAL, route="fastest")
    with grpc.insecure_channel(f"127.0.0.1:{routed_server.port}") as channel:
        stub = planner_pb2_grpc.PlannerStub(channel)
        with pytest.raises(grpc.RpcError) as error:
            stub.Plan(pb.PlanRequest(model="tiny", start=START, goal=list(GOAL), route=7), timeout=30)
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "route" in error.value.details()
    planner = routed_server.repository.get("tiny", "").planner
    spec = planner.routes.spec
    planner.routes.spec = dataclasses.replace(spec, attach_radius=1e-3)
    try:
        with pytest.raises(InvalidArgument, match="start: expected a state within"):
            remote.plan(START, GOAL, route="segments")
    finally:
        planner.routes.spec = spec
    assert remote.plan(START, GOAL, route="direct").route == "direct"  # the server is still up


def test_an_episode_replans_along_the_route_over_grpc(remote):
    from compdiffuser.episodes import ReplanPolicy, run_episode

    result = run_episode(
        remote,
        "medium",
        1,
        seed=3,
        route="segments",
        num_candidates=2,
        denoise_steps=2,
        max_steps=150,
        replan=ReplanPolicy(max_replans=3, distance_threshold=0.0),  # replan at steps 1, 2, 3
    )
    assert result.settings["route"] == "segments" and result.replans >= 1
    assert all(w is not None and len(w) >= 2 for w in result.plan_waypoints)
    # every replan starts its route where the agent was
    for (step, trajectory), waypoints in zip(result.plans, result.plan_waypoints, strict=True):
        np.testing.assert_allclose(waypoints[0], result.path[step], atol=1e-5)
        np.testing.assert_allclose(trajectory[0], result.path[step], atol=1e-5)


def test_single_chunk_segments_are_the_same_in_every_mode(routed):
    """A segment of one chunk has no neighbour whose overlap could condition it: every mode runs the same
    computation (the README's giant rows say so instead of repeating one result four times)."""
    plans = [
        routed.plan(START, GOAL, route="segments", mode=mode, num_chunks=1, num_candidates=2, denoise_steps=3, seed=1)
        for mode in MODES
    ]
    for plan in plans[1:]:
        np.testing.assert_array_equal(plan.trajectory, plans[0].trajectory)
    two = [
        routed.plan(START, GOAL, route="segments", mode=mode, num_chunks=2, num_candidates=2, denoise_steps=3, seed=1)
        for mode in ("gsc", "parallel")
    ]
    assert not np.array_equal(two[0].trajectory, two[1].trajectory)


def test_a_goal_next_to_the_start_is_reached_directly(dense, routed):
    near = np.asarray(START) + np.array([0.3, 0.1])
    route = dense.route(np.asarray(START), near)
    assert len(route.points) == 2 and len(route.nodes) == 0
    result = routed.plan(START, near, route="segments", num_candidates=2, denoise_steps=2, seed=0)
    assert len(result.waypoints) == 2 and len(result.trajectory) >= 2
    np.testing.assert_array_equal(result.trajectory[-1], np.float32(near))


def test_plan_latency_times_every_route_side_by_side(routed_dir, tmp_path):
    from bench import plan_latency

    out = tmp_path / "latency.json"
    args = ["--models", str(routed_dir.parent.parent), "--sections", "routes", "--repeats", "1", "--json", str(out)]
    assert plan_latency.main(args) == 0
    timings = json.loads(out.read_text())["models"]["tiny"]["routes"]
    assert set(timings) == {"default", "default, new goal", "off", "segments", "direct"}
    assert all(v > 0 for v in timings.values())


def test_a_replan_reuses_the_goal_search_and_the_bench_can_make_every_plan_a_first(routed, monkeypatch):
    from bench.plan_latency import NewGoal

    searches = []
    real = routes.dijkstra
    monkeypatch.setattr(routes, "dijkstra", lambda *a, **k: searches.append(1) or real(*a, **k))
    routed.routes.trees.clear()
    plans = [routed.plan(start, GOAL, route="direct", seed=0) for start in (START, np.asarray(START) + 0.2)]
    assert len(searches) == 1
    again = [NewGoal(routed).plan(start, GOAL, route="direct", seed=0) for start in (START, np.asarray(START) + 0.2)]
    assert len(searches) == 3
    for a, b in zip(plans, again, strict=True):
        np.testing.assert_array_equal(a.trajectory, b.trajectory)

"""The manipulation route graph (compdiffuser.manip_routes) on a small regenerated play dataset, the
closed-loop Act (in process and over a real gRPC server), and the shipped cube model solving a real
MuJoCo episode with its route and Act."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from client.client import InvalidArgument, PlannerClient
from compdiffuser import cube, data
from compdiffuser.cube_episodes import CubeReplan, run_cube_episode
from compdiffuser.errors import PlanArgumentError
from compdiffuser.manip_routes import REST_HEIGHT, ManipulationGraph, ManipulationSpec, build_manipulation_graph
from compdiffuser.planner import Planner
from compdiffuser.routes import RouteError
from server.app import PlanningServer
from server.settings import ServerSettings

FIELDS = cube.DEFAULT_STATE
COLUMNS = cube.state_columns(FIELDS)
SPEC = ManipulationSpec(every=2)


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    """Planned-state episodes of 12 play episodes x 301 steps (seed 0) and the graph built from them."""
    path = tmp_path_factory.mktemp("play") / "play.npz"
    cube.generate(0, path, cube.PlayRecipe(episodes=12, episode_steps=301), with_validation=False)
    indices = cube.state_indices(FIELDS)
    episodes = [e[:, indices] for e in data.split_episodes(data.load(path), "observations")]
    return episodes, build_manipulation_graph(episodes, FIELDS, SPEC)


def _world(states, field):
    return cube.world_xyz(np.asarray(states)[..., COLUMNS[field]])


def _pick_and_place(episodes):
    """(episode, start step, goal step): the arm open above a resting cube, and a later step of the same episode
    with the cube put down at least 5 cm away."""
    for e, states in enumerate(episodes):
        block, arm = _world(states, "cube_pos"), _world(states, "effector_pos")
        opening = states[:, COLUMNS["gripper_opening"].start]
        for t in range(0, len(states) - 100, 5):
            ready = block[t, 2] < REST_HEIGHT and opening[t] < SPEC.open_gripper and arm[t, 2] > SPEC.pregrasp_height
            if not ready:
                continue
            later = np.flatnonzero(
                (np.linalg.norm(block[t:, :2] - block[t, :2], axis=1) > 0.05) & (block[t:, 2] < REST_HEIGHT)
            )
            if len(later):
                return e, t, t + int(later[0])
    raise AssertionError("the play data has no pick and place")


def test_routes_follow_the_play_data_forward_in_time_to_the_goal_cube(play):
    episodes, graph = play
    e, t, later = _pick_and_place(episodes)
    start, goal = episodes[e][t], episodes[e][later]
    route = graph.route(start, goal)
    points = route.points
    np.testing.assert_array_equal(points[0], start)
    np.testing.assert_array_equal(route.cost, np.arange(len(points)))  # one frame per env step
    assert np.linalg.norm(_world(points[-1], "cube_pos") - _world(goal, "cube_pos")) <= SPEC.goal_radius + 1e-6
    assert len(points) <= later - t + 2  # at most the recorded steps (the same episode is one route)
    steps = np.linalg.norm(np.diff(_world(points, "effector_pos"), axis=0), axis=1)
    assert steps.max() < 0.05, steps.max()  # no frame asks the arm to jump (5 cm is one full action)
    assert np.all(np.diff(route.nodes) != -1)  # edges go forward in time: never a node to its predecessor


def test_a_route_grasps_our_cube_where_it_is_not_the_datasets(play):
    episodes, graph = play
    e, t, later = _pick_and_place(episodes)
    start = episodes[e][t].copy()
    start[COLUMNS["cube_pos"]] += np.array([0.004, -0.003, 0.0]) * cube.XYZ_SCALE  # our cube is 5 mm off
    points = graph.route(start, episodes[e][later]).points
    block = _world(points, "cube_pos")
    before_lift = np.flatnonzero(block[:, 2] >= REST_HEIGHT)[0]
    np.testing.assert_allclose(block[:before_lift], np.repeat(block[:1], before_lift, axis=0), atol=1e-3)
    arm = _world(points, "effector_pos")
    assert np.linalg.norm(arm[before_lift - 1, :2] - block[0, :2]) < 0.01  # the gripper is at our cube as it lifts


def test_unroutable_starts_and_goals_name_the_field(play):
    episodes, graph = play
    e, t, later = _pick_and_place(episodes)
    far = episodes[e][t].copy()
    far[COLUMNS["cube_pos"]] += np.array([1.0, 1.0, 0.0]) * cube.XYZ_SCALE
    with pytest.raises(RouteError, match=r"^start: expected a state the play data has near this one"):
        graph.route(far, episodes[e][later])
    with pytest.raises(RouteError, match=r"^goal: expected a cube position the play data reaches"):
        graph.route(episodes[e][t], far)
    assert issubclass(RouteError, PlanArgumentError)  # the service answers INVALID_ARGUMENT


def test_routes_are_the_cheapest_and_a_node_attached_twice_costs_its_cheaper_approach(play):
    episodes, built = play
    m = built.matrix
    graph = ManipulationGraph(built.nodes, m.indptr, m.indices, m.data, built.spec, built.fields)  # no trees kept
    e, _, later = _pick_and_place(episodes)
    goal = episodes[e][later]
    # a dataset node with its cube at rest and the arm open above it: ready to grasp, and close in every part
    opening = graph.nodes[:, COLUMNS["gripper_opening"].start]
    ready = (
        (graph._cube[:, 2] < REST_HEIGHT) & (opening < SPEC.open_gripper) & (graph._arm[:, 2] > SPEC.pregrasp_height)
    )
    n, coo = graph.num_nodes, m.tocoo()
    targets = np.asarray(graph.tree.query_ball_point(_world(goal, "cube_pos"), SPEC.goal_radius))
    checked = 0  # routes of more than one node checked
    for k in np.flatnonzero(ready):
        start = graph.nodes[k].astype(np.float64)
        nodes, costs = graph._attach_start(start)
        assert k in nodes and len(np.unique(nodes)) == len(nodes)
        assert costs[nodes == k] == pytest.approx(1.0)  # 0 away both ways: 1 step, not the two approaches' sum
        # the reference: one forward search from the start's nodes (at their costs) to the goal's states
        full = coo_matrix(
            (
                np.concatenate([coo.data, costs, np.zeros(len(targets))]),
                (
                    np.concatenate([coo.row, np.full(len(nodes), n), targets]),
                    np.concatenate([coo.col, nodes, np.full(len(targets), n + 1)]),
                ),
            ),
            shape=(n + 2, n + 2),
        ).tocsr()
        best = dijkstra(full, indices=n)[n + 1]
        if not np.isfinite(best):
            with pytest.raises(RouteError) as error:
                graph.route(start, goal)
            assert error.value.field == "goal"  # the reference cannot route it either
            continue
        path = graph.route(start, goal).nodes  # the route's cost in env steps before rounding, against it
        edges = np.asarray(m[path[:-1], path[1:]]).ravel() if len(path) > 1 else np.zeros(0)
        assert costs[nodes == path[0]][0] + edges.sum() == pytest.approx(best, rel=1e-12)
        checked += len(path) > 1
        if checked == 6:
            break
    assert checked == 6 and len(graph.trees) == 1  # one goal: one search kept, whatever the start


def test_a_saved_graph_loads_to_the_same_routes_and_refuses_another_state(play, tmp_path):
    episodes, graph = play
    e, t, later = _pick_and_place(episodes)
    path = tmp_path / "routes.safetensors"
    graph.save(path)
    loaded = ManipulationGraph.load(path, 11, FIELDS)
    np.testing.assert_array_equal(
        loaded.route(episodes[e][t], episodes[e][later]).points, graph.route(episodes[e][t], episodes[e][later]).points
    )
    with pytest.raises(ValueError, match="built for state fields"):
        ManipulationGraph.load(
            path, 11, ("cube_pos", "effector_pos", "gripper_opening", "effector_yaw_cos_sin", "cube_yaw_cos_sin")
        )
    with pytest.raises(ValueError, match=r"nodes: expected finite \(N >= 1, 12\)"):
        ManipulationGraph.load(path, 12, FIELDS)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        ManipulationGraph.load(tmp_path / "missing.safetensors", 11, FIELDS)


def test_act_is_the_inverse_dynamics_and_names_bad_input(model_dir):
    planner = Planner.load(model_dir)
    rng = np.random.default_rng(0)
    states, targets = rng.uniform(0.5, 2.5, (7, 2)), rng.uniform(0.5, 2.5, (7, 2))
    np.testing.assert_allclose(planner.act(states, targets), planner.inverse_dynamics(states, targets), atol=1e-5)
    assert planner.act(states[0], targets[0]).shape == (1, planner.action_dim)
    with pytest.raises(PlanArgumentError, match=r"^states: expected shape \(rows, 2\)"):
        planner.act(np.zeros((3, 5)), np.zeros((3, 5)))
    with pytest.raises(PlanArgumentError, match=r"^targets: expected 3 rows \(one per state\), got 2 rows"):
        planner.act(states[:3], targets[:2])
    with pytest.raises(PlanArgumentError, match=r"^targets: expected finite values"):
        planner.act(states[:1], [[np.nan, 1.0]])


def test_act_over_grpc_matches_in_process_and_refuses_bad_tensors(model_dir):
    settings = ServerSettings(models=model_dir.parent.parent, port=0, metrics_port=0, grace_seconds=5)
    server = PlanningServer(settings).start()
    try:
        with PlannerClient(f"127.0.0.1:{server.port}", timeout=30, retries=0) as client:
            states, targets = np.array([[1.0, 1.0], [2.0, 1.5]]), np.array([[1.1, 1.0], [2.0, 1.7]])
            served = client.act(states, targets)
            np.testing.assert_allclose(served, Planner.load(model_dir).act(states, targets), atol=1e-5)
            with pytest.raises(InvalidArgument, match=r"states: expected shape \(rows, 2\)"):
                client.act(np.zeros((2, 3)), np.zeros((2, 3)))
            with pytest.raises(InvalidArgument, match="targets: expected 2 rows"):
                client.act(states, targets[:1])
            # the server is still serving after the refusals
            assert client.act(states[:1], targets[:1]).shape == (1, 2)
    finally:
        server.stop(grace=0)


def test_the_shipped_cube_model_solves_a_task_with_its_route_and_act():
    planner = Planner.load("models/cube-single-play/v2")
    assert planner.limits.route == "direct" and isinstance(planner.routes, ManipulationGraph)
    data = planner.manifest.data
    replan = CubeReplan(every=200)  # a route is redone when it runs out (client.evaluate's default with a route)
    result = run_cube_episode(
        planner, data.state_indices, 1, seed=0, control="track", replan=replan, fields=data.state_fields
    )
    assert result.success and result.success_step < 200, result.steps
    assert result.settings["control"] == "track" and result.settings["route"] == "direct"


def test_build_routes_refuses_maze_graph_flags_for_a_cube_model(tmp_path):
    from compdiffuser import build_routes

    with pytest.raises(SystemExit, match="configure a point-maze graph"):
        build_routes.main(
            ["--model", "models/cube-single-play/v2", "--version", "v9", "--models-dir", str(tmp_path), "--every", "8"]
        )
    assert not (tmp_path / "v9").exists()  # refused before anything was written (or the dataset was read)

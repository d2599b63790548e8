"""The episode runner on real MuJoCo point mazes."""

from itertools import pairwise
from types import SimpleNamespace

import numpy as np
import pytest

from compdiffuser.episodes import ReplanPolicy, densify, episode_seed, run_episode
from compdiffuser.mazes import cell_to_xy, get_maze, xy_to_cell
from compdiffuser.planner import Planner


class OraclePlanner:
    """Plans along the BFS shortest path through cell centres at 0.15 units per env step (stride 4)."""

    def __init__(self, maze: str, through_walls: bool = False):
        self.maze = get_maze(maze)
        self.through_walls = through_walls
        self.calls = []

    def plan(self, start, goal, options=None, *, seed=None):
        self.calls.append((np.array(start), None if options is None else options.num_chunks, seed))
        if self.through_walls:
            corners = [np.asarray(start), np.asarray(goal)]
        else:
            distance = self.maze.bfs_distances(xy_to_cell(goal))
            cell, corners = xy_to_cell(start), [np.asarray(start)]
            while distance[cell] > 0:
                cell = min(
                    (
                        n
                        for n in (
                            (cell[0] + 1, cell[1]),
                            (cell[0] - 1, cell[1]),
                            (cell[0], cell[1] + 1),
                            (cell[0], cell[1] - 1),
                        )
                        if self.maze.is_free(n)
                    ),
                    key=lambda n: distance[n],
                )
                corners.append(cell_to_xy(cell))
            corners.append(np.asarray(goal))
        points = [corners[0]]
        for a, b in pairwise(corners):
            count = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.6)))
            points += [a + (b - a) * (k / count) for k in range(1, count + 1)]
        trajectory = np.array(points, dtype=np.float32)
        return SimpleNamespace(
            trajectory=trajectory,
            actions=np.zeros((len(points) - 1, 2), np.float32),
            num_chunks=(options.num_chunks if options else None) or 3,
            stride=4,
            mode=(options.mode if options else None) or "oracle",
            num_candidates=1,
            denoise_steps=0,
        )


def test_densify_interpolates_between_frames():
    dense = densify(np.array([[0.0, 0.0], [4.0, 8.0]]), 4)
    np.testing.assert_allclose(dense, [[0, 0], [1, 2], [2, 4], [3, 6], [4, 8]])
    same = np.ones((3, 2))
    assert densify(same, 1) is same


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_a_correct_plan_reaches_every_medium_goal(task):
    result = run_episode(OraclePlanner("medium"), "medium", task, seed=episode_seed(0, task, 0))
    assert result.success and result.success_step < 1000
    assert result.steps == result.success_step + 30  # runs 30 more steps, then stops
    assert np.linalg.norm(result.path[result.success_step] - result.goal) <= 1.0
    assert result.replans == 0


def test_resets_are_seeded():
    a = run_episode(OraclePlanner("medium"), "medium", 1, seed=7, max_steps=5)
    b = run_episode(OraclePlanner("medium"), "medium", 1, seed=7, max_steps=5)
    c = run_episode(OraclePlanner("medium"), "medium", 1, seed=8, max_steps=5)
    np.testing.assert_array_equal(a.start, b.start)
    np.testing.assert_array_equal(a.path, b.path)
    assert not np.array_equal(a.start, c.start)
    assert np.all(np.abs(a.start - cell_to_xy((1, 1))) <= 1.0) and np.all(np.abs(a.goal - cell_to_xy((6, 6))) <= 1.0)


def test_a_plan_through_walls_fails_and_triggers_replanning():
    planner = OraclePlanner("medium", through_walls=True)
    result = run_episode(planner, "medium", 1, seed=0, replan=ReplanPolicy(max_replans=3))
    assert not result.success and result.steps == 1000
    assert result.replans == 3 and len(planner.calls) == 4
    first_start, _, first_seed = planner.calls[0]
    np.testing.assert_array_equal(first_start, result.start)
    assert [seed for _, _, seed in planner.calls] == [first_seed + k for k in range(4)]
    assert all(1 <= chunks <= 3 for _, chunks, _ in planner.calls[1:])  # fewer chunks as the episode advances


def test_giant_replans_by_default_and_medium_does_not():
    giant = run_episode(OraclePlanner("giant", through_walls=True), "giant", 1, seed=0, max_steps=300)
    assert giant.replans > 0
    medium = run_episode(OraclePlanner("medium", through_walls=True), "medium", 1, seed=0, max_steps=300)
    assert medium.replans == 0


def test_inverse_dynamics_control_with_a_real_planner(model_dir):
    planner = Planner.load(model_dir)
    result = run_episode(
        planner,
        "medium",
        3,
        seed=1,
        control="actions",
        num_candidates=1,
        denoise_steps=2,
        max_steps=50,
        replan=ReplanPolicy(max_replans=0),  # one open-loop plan
    )
    assert result.steps == 50 and result.path.shape == (51, 2)
    assert len(result.plans) == 1 and result.plans[0][1].shape == (36, 2)
    with pytest.raises(ValueError, match="control: expected"):
        run_episode(planner, "medium", 3, seed=1, control="teleport")


def test_the_actions_control_replans_on_drift_on_every_maze():
    """Actions are open loop between plans; the oracle's are zero, so the point stays put while its plan moves
    on, and the runner replans (medium's own rule, for the waypoint controller, is a single plan)."""
    actions = run_episode(OraclePlanner("medium"), "medium", 1, seed=0, control="actions", max_steps=200)
    assert actions.replans > 0 and actions.settings["max_replans"] == 10
    waypoints = run_episode(OraclePlanner("medium"), "medium", 1, seed=0, max_steps=200)
    assert waypoints.replans == 0 and waypoints.settings["max_replans"] == 0

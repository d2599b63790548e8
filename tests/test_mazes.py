import numpy as np
import pytest

from compdiffuser.mazes import MAZES, cell_to_xy, get_maze, make_env, xy_to_cell

FREE_CELLS = {"medium": 26, "large": 46, "giant": 86}
TASK_PATH_LENGTHS = {  # method.md §7, BFS cells between each task's start and goal
    "medium": [10, 10, 6, 10, 8],
    "large": [15, 19, 12, 14, 15],
    "giant": [30, 26, 30, 26, 17],
}


@pytest.fixture(scope="module", params=sorted(MAZES))
def maze_and_env(request):
    env = make_env(request.param)
    yield MAZES[request.param], env.unwrapped
    env.close()


def test_map_matches_ogbench(maze_and_env):
    maze, env = maze_and_env
    np.testing.assert_array_equal(maze.grid, env.maze_map)
    assert len(maze.free_cells) == FREE_CELLS[maze.name]


def test_tasks_match_ogbench(maze_and_env):
    maze, env = maze_and_env
    ours = [(start, goal) for start, goal in maze.tasks]
    theirs = [(tuple(t["init_ij"]), tuple(t["goal_ij"])) for t in env.task_infos]
    assert ours == theirs
    for task_id, info in enumerate(env.task_infos, start=1):
        start, goal = maze.task_xy(task_id)
        np.testing.assert_allclose(start, info["init_xy"])
        np.testing.assert_allclose(goal, info["goal_xy"])


def test_geometry_matches_ogbench(maze_and_env):
    maze, env = maze_and_env
    rng = np.random.default_rng(0)
    for cell in maze.free_cells:
        np.testing.assert_allclose(cell_to_xy(cell), env.ij_to_xy(cell))
        for _ in range(5):
            xy = cell_to_xy(cell) + rng.uniform(-1.99, 1.99, size=2)
            assert xy_to_cell(xy) == env.xy_to_ij(xy) == cell


def test_task_path_lengths(maze_and_env):
    maze, _ = maze_and_env
    lengths = [int(maze.bfs_distances(start)[goal]) for start, goal in maze.tasks]
    assert lengths == TASK_PATH_LENGTHS[maze.name]


def test_cells_at_distance_and_walls():
    maze = get_maze("medium")
    distance = maze.bfs_distances((1, 1))
    for cell in maze.cells_at_distance((1, 1), 4):
        assert distance[cell] == 4
    assert maze.xy_in_wall(np.array([[8.0, 0.0], [0.0, 0.0]])).tolist() == [
        True,
        False,
    ]  # cell (1, 3) is a wall


def test_unknown_maze_is_named():
    with pytest.raises(ValueError, match=r"maze: expected one of .*got 'tiny'"):
        get_maze("tiny")


def test_wall_depth_agrees_with_the_wall_test():
    maze = get_maze("giant")
    points = np.random.default_rng(0).uniform([-6, -6], [62, 46], size=(20_000, 2))
    depth = maze.wall_depth(points)
    np.testing.assert_array_equal(depth > 0, maze.xy_in_wall(points) | (depth >= 4.0))
    assert np.all(maze.wall_depth(np.stack([cell_to_xy(c) for c in maze.free_cells])) == 0)
    assert maze.wall_depth(cell_to_xy(maze.wall_cells()[0])) == pytest.approx(2.0)

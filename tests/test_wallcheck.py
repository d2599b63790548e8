"""The wall-crossing diagnostic: its measurement on known plans, and the CLI on a tiny model."""

import json

import numpy as np
import pytest

from client import wallcheck
from compdiffuser.mazes import cell_to_xy, get_maze


class StraightLinePlanner:
    """Plans the straight segment from start to goal: through a wall exactly when the segment is."""

    def plan(self, start, goal, **_):
        frames = np.linspace(start, goal, 50)
        return type("Plan", (), {"trajectory": frames})()


def test_crossing_share_of_known_plans():
    maze = get_maze("medium")
    free_pair = ((1, 1), (1, 2))  # neighbours in one corridor of row "10011001"
    wall_pair = ((1, 2), (1, 5))  # the straight line crosses the wall blocks (1,3) and (1,4)
    assert not maze.xy_in_wall(np.linspace(cell_to_xy((1, 1)), cell_to_xy((1, 2)), 50)).any()
    row = wallcheck.check_row(StraightLinePlanner(), maze, [free_pair, wall_pair, wall_pair, free_pair], 1, "gsc")
    assert row["problems"] == 4 and row["crossing_pct"] == 50.0
    assert 0.0 < row["wall_frames_pct"] < 50.0


def test_cell_pairs_are_at_the_asked_distance():
    maze = get_maze("giant")
    pairs = wallcheck.cell_pairs(maze, 6, 20, np.random.default_rng(0))
    assert len(pairs) == 20
    assert all(maze.bfs_distances(a)[b] == 6 for a, b in pairs)
    with pytest.raises(SystemExit, match="no two free cells"):
        wallcheck.cell_pairs(maze, 500, 1, np.random.default_rng(0))


def test_cli_rows_and_report(model_dir, tmp_path, capsys):
    out = tmp_path / "wall.json"
    args = ["--model", str(model_dir), "--modes", "gsc", "parallel", "--cell-distances", "2:1", "4:2"]
    args += ["--tasks", "--problems", "2", "--num-candidates", "1", "--denoise-steps", "1", "--json", str(out)]
    assert wallcheck.main(args) == 0
    report = json.loads(out.read_text())
    assert set(report["rows"]) == {"gsc", "parallel"}
    assert list(report["rows"]["gsc"]) == ["d2:n1", "d4:n2", "task1", "task2", "task3", "task4", "task5"]
    assert all(0.0 <= r["crossing_pct"] <= 100.0 for r in report["rows"]["parallel"].values())
    assert "| gsc | " in capsys.readouterr().out


def test_cli_rejects_bad_settings_before_sampling(model_dir):
    with pytest.raises(SystemExit):
        wallcheck.main(["--model", str(model_dir), "--cell-distances", "2:99"])  # beyond max_num_chunks
    with pytest.raises(SystemExit):
        wallcheck.main(["--model", str(model_dir), "--cell-distances", "two"])
    with pytest.raises(SystemExit):
        wallcheck.main(["--model", str(model_dir)])  # no rows

"""Map-aware planning: the clearance field, the projection, violation counts, ranking, and the planner."""

import numpy as np
import pytest
import torch

from compdiffuser.compose import rank_candidates
from compdiffuser.mazes import cell_to_xy, get_maze
from compdiffuser.obstacles import AGENT_RADIUS, ClearanceField
from compdiffuser.planner import PlanArgumentError, Planner

MEDIUM = get_maze("medium")  # row 1 is "10011001": cells (1,1), (1,2) free, (1,3), (1,4) walls, (1,5) free


@pytest.fixture(scope="module")
def field():
    return ClearanceField(MEDIUM)


def at(cell, dx, dy):
    """World point (dx, dy) away from the centre of ``cell``."""
    return cell_to_xy(cell) + np.array([dx, dy])


def xy(*points):
    return torch.tensor(np.array(points), dtype=torch.float32)


def test_signed_distance_and_gradient_by_hand(field):
    near_wall = at((1, 2), 1.5, 0.0)  # 0.5 short of the wall block (1,3), which starts at x = 6
    inside = at((1, 3), -1.0, 0.0)  # 1.0 deep into (1,3), the free cell (1,2) on its left
    signed, grad = field.sample(xy(near_wall, inside))
    torch.testing.assert_close(signed, torch.tensor([0.5, -1.0]), atol=1e-3, rtol=0)
    assert grad[0, 0] < 0 and grad[1, 0] < 0  # both point away from the wall, towards -x
    assert torch.all(grad[:, 1].abs() < 1e-3)


def test_projection_clears_the_margin_and_leaves_clear_points(field):
    clear = cell_to_xy((1, 1))
    points = xy(clear, at((1, 2), 1.5, 0.3), at((1, 3), -1.0, 0.0))
    out = field.project(points, margin=AGENT_RADIUS)
    signed, _ = field.sample(out)
    assert torch.all(signed >= AGENT_RADIUS - 1e-3)
    torch.testing.assert_close(out[0], points[0])  # already 2 units from every wall
    torch.testing.assert_close(out[1], xy(at((1, 2), 2.0 - AGENT_RADIUS, 0.3))[0], atol=1e-3, rtol=0)
    half = field.project(points[1:2], margin=AGENT_RADIUS, weight=0.5, iterations=1)
    torch.testing.assert_close(half[0, 0], points[1, 0] - 0.5 * (AGENT_RADIUS - 0.5), atol=1e-3, rtol=0)


def test_violations_count_a_jump_across_a_wall(field):
    left, right = cell_to_xy((1, 2)), cell_to_xy((1, 5))  # both 2 units clear; the straight line is not
    jump = xy(left, right)[None]
    corridor = xy(cell_to_xy((1, 1)), cell_to_xy((1, 2)))[None]
    counts = field.violations(torch.cat([jump, corridor]), margin=AGENT_RADIUS, substeps=8)
    assert counts[0] > 0 and counts[1] == 0


def test_ranking_puts_fewer_violations_first_then_the_score():
    scores = torch.tensor([0.1, 0.2, 0.3, 0.05])
    violations = torch.tensor([3, 0, 0, 5])
    assert rank_candidates(scores).tolist() == [3, 0, 1, 2]
    assert rank_candidates(scores, violations).tolist() == [1, 2, 0, 3]


def test_guided_plans_stay_clear_of_the_walls(model_dir):
    planner = Planner.load(model_dir)  # untrained: its raw plans wander through walls
    start, goal = cell_to_xy((1, 1)), cell_to_xy((6, 6))
    common = dict(num_chunks=3, num_candidates=4, denoise_steps=5, seed=0, mode="parallel")
    raw = planner.plan(start, goal, **common)
    guided = planner.plan(start, goal, obstacle_guidance=1.0, **common)
    assert MEDIUM.xy_in_wall(raw.chunks).any()
    assert not MEDIUM.xy_in_wall(guided.chunks).any()  # every chunk's final estimate was pushed clear
    # Blending mixes two chunks' copies of each junction, which can still cut a corner when they disagree.
    assert MEDIUM.xy_in_wall(guided.trajectory).mean() < MEDIUM.xy_in_wall(raw.trajectory).mean()
    assert planner.settings(obstacle_guidance=0.5).obstacle_guidance == 0.5
    assert planner.settings().obstacle_guidance == planner.limits.obstacle_guidance == 0.0  # off by default
    for bad in (1.5, -0.1, float("nan"), "x", True):
        with pytest.raises(PlanArgumentError, match="obstacle_guidance: expected a number in"):
            planner.settings(obstacle_guidance=bad)

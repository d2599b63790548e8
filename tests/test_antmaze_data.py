"""antmaze-*-stitch regenerated with OGBench's procedure: the layout and dims of a small slice, per-episode
determinism, recorded actions replayed through MuJoCo reproduce the recorded states, the memoised oracle
agrees with OGBench's, and the episode starts cover every free cell of each maze."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from compdiffuser import antmaze
from compdiffuser.data import split_episodes
from compdiffuser.expert import ant
from compdiffuser.mazes import get_maze, xy_to_cell

RUN_DIR = Path(__file__).resolve().parent.parent / "training-state" / "ant-expert"
SLICE = antmaze.StitchRecipe(episodes=3, validation_episodes=1)


@pytest.fixture(scope="module")
def expert_dir(tmp_path_factory) -> Path:
    """The shipped expert where it exists, else the committed run's current actor exported."""
    if (Path(__file__).resolve().parent.parent / antmaze.DEFAULT_EXPERT / ant.MANIFEST_FILE).exists():
        return Path(__file__).resolve().parent.parent / antmaze.DEFAULT_EXPERT
    out = tmp_path_factory.mktemp("expert")
    ant.export_expert(RUN_DIR, out, card="the committed run's checkpoint, for tests\n")
    return out


@pytest.fixture(scope="module")
def medium_slice(expert_dir, tmp_path_factory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("data") / "antmaze-medium-stitch-seed0.npz"
    return antmaze.generate("medium", 0, out, expert_dir, SLICE, workers=1)


def test_slice_has_ogbenchs_keys_and_dims(medium_slice):
    rows = SLICE.episodes * SLICE.episode_steps
    expected = {"observations": 29, "actions": 8, "qpos": 15, "qvel": 14}
    for key, width in expected.items():
        assert medium_slice[key].shape == (rows, width) and medium_slice[key].dtype == np.float32, key
        assert medium_slice[f"val_{key}"].shape == (SLICE.episode_steps, width), key
    terminals = medium_slice["terminals"]
    assert terminals.dtype == bool and np.flatnonzero(terminals).tolist() == [200, 401, 602]
    assert np.abs(medium_slice["actions"]).max() <= 1.0
    # the observation is qpos + qvel of the same instant
    np.testing.assert_array_equal(
        medium_slice["observations"], np.concatenate([medium_slice["qpos"], medium_slice["qvel"]], 1)
    )


def test_an_episode_played_alone_is_the_same_episode(medium_slice, expert_dir):
    alone = antmaze.play_episodes("medium", 0, str(expert_dir), SLICE, range(1, 2))
    for key, value in alone.items():
        np.testing.assert_array_equal(value, medium_slice[key][201:402], err_msg=key)


def test_replaying_recorded_actions_reproduces_the_recorded_states(medium_slice):
    """Each step, from the recorded state, the recorded action gives the next recorded state (float32 storage
    is the only difference). Played open loop over a whole episode, the float32 rounding of the stored actions
    and states grows through the contacts until the paths part by a unit or more, so the check is per step."""
    env = antmaze.make_env("medium", terminate_at_goal=False, max_episode_steps=None)
    env.reset(seed=0)
    u = env.unwrapped
    episode = slice(0, SLICE.episode_steps)
    qpos, qvel, actions = (medium_slice[k][episode].astype(np.float64) for k in ("qpos", "qvel", "actions"))
    for t in range(SLICE.episode_steps - 1):
        u.set_state(qpos[t], qvel[t])
        env.step(actions[t])
        np.testing.assert_allclose(u.data.qpos, qpos[t + 1], atol=1e-5, err_msg=f"step {t}")
        np.testing.assert_allclose(u.data.qvel, qvel[t + 1], atol=1e-3, err_msg=f"step {t}")


def test_starts_and_goals_follow_the_stitch_rule(medium_slice):
    maze = get_maze("medium")
    for index, episode in enumerate(split_episodes(medium_slice)):
        init, goal = antmaze.episode_cells("medium", 0, index)
        assert xy_to_cell(episode[0, :2]) == init
        assert maze.bfs_distances(init)[goal] == 4


def test_the_memoised_oracle_agrees_with_ogbenchs():
    env = antmaze.make_env("large")
    env.reset(seed=0)
    u, cache = env.unwrapped, antmaze.SubgoalCache(env.unwrapped)
    rng = np.random.default_rng(0)
    maze = get_maze("large")
    goals = [np.asarray(u.ij_to_xy(maze.free_cells[i])) for i in rng.integers(len(maze.free_cells), size=4)]
    for goal in goals:
        for _ in range(40):
            start = np.asarray(u.ij_to_xy(maze.free_cells[rng.integers(len(maze.free_cells))])) + rng.uniform(
                -1.9, 1.9, 2
            )
            np.testing.assert_array_equal(cache(start, goal), u.get_oracle_subgoal(start, goal)[0])


@pytest.mark.parametrize("maze", antmaze.MAZES)
def test_the_episode_starts_visit_every_free_cell(maze):
    recipe = antmaze.StitchRecipe()
    starts = {antmaze.episode_cells(maze, 0, e)[0] for e in range(recipe.episodes)}
    assert starts == set(get_maze(maze).free_cells)

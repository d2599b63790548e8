"""The cube-single play data: OGBench's layout, reproducible per episode, resumable, true to the env."""

import json

import numpy as np
import pytest

from compdiffuser import cube
from compdiffuser.data import load, split_episodes
from compdiffuser.mazes import seeded_global_numpy

SHORT = cube.PlayRecipe(episodes=2, episode_steps=301)


@pytest.fixture(scope="module")
def two_episodes():
    return cube.generate_episodes(seed=0, episodes=range(2), recipe=SHORT)


def test_layout_matches_ogbench(two_episodes):
    rows = 2 * SHORT.episode_steps
    assert two_episodes["observations"].shape == (rows, cube.OBSERVATION_DIM)
    assert two_episodes["actions"].shape == (rows, 5)
    assert two_episodes["qpos"].shape == (rows, 21) and two_episodes["qvel"].shape == (rows, 20)
    assert np.flatnonzero(two_episodes["terminals"]).tolist() == [SHORT.episode_steps - 1, rows - 1]
    assert np.abs(two_episodes["actions"]).max() <= 1.0
    # the observation's cube position is the cube joint's qpos, centred and scaled as OGBench does
    np.testing.assert_allclose(cube.cube_xyz(two_episodes["observations"]), two_episodes["qpos"][:, 14:17], atol=1e-5)


def test_each_episode_is_a_function_of_seed_and_index(two_episodes):
    again = cube.generate_episodes(seed=0, episodes=range(1, 2), recipe=SHORT)
    second = {k: v[SHORT.episode_steps :] for k, v in two_episodes.items()}
    for key in again:
        np.testing.assert_array_equal(again[key], second[key])
    other = cube.generate_episodes(seed=1, episodes=range(1, 2), recipe=SHORT)
    assert not np.allclose(other["observations"], second["observations"])


def test_the_oracle_picks_the_cube_up_and_moves_it(two_episodes):
    for episode in split_episodes(two_episodes):
        xyz = cube.cube_xyz(episode)
        assert xyz[:, 2].max() > 0.05  # lifted off the table (it rests at z = 0.02)
        assert np.linalg.norm(xyz[-1, :2] - xyz[0, :2]) > 0.02  # and put down elsewhere


def test_replaying_the_actions_in_the_env_reproduces_the_states(two_episodes):
    """The recorded actions drive the real env from the recorded reset to the recorded observations."""
    env = cube.make_env(mode="data_collection", max_episode_steps=SHORT.episode_steps)
    seed = cube.episode_seed(0, 0)
    env.action_space.seed(seed)
    with seeded_global_numpy(seed):
        ob, _ = env.reset(seed=seed)
    observations, actions = two_episodes["observations"], two_episodes["actions"]
    np.testing.assert_allclose(ob, observations[0], atol=1e-5)
    for t in range(100):
        ob, *_ = env.step(actions[t].astype(np.float64))
        np.testing.assert_allclose(ob, observations[t + 1], atol=1e-4)
    env.close()


def test_generation_resumes_from_its_shards(tmp_path, monkeypatch):
    monkeypatch.setattr(cube, "SHARD_EPISODES", 1)
    out = tmp_path / "play.npz"
    recipe = cube.PlayRecipe(episodes=2, episode_steps=51)
    first = cube.generate(0, out, recipe, with_validation=False)
    shards = sorted((tmp_path / "play.npz.parts").glob("episodes-*.npz"))
    assert len(shards) == 2
    shards[1].unlink()  # as if stopped after the first shard
    kept = shards[0].stat().st_mtime_ns
    second = cube.generate(0, out, recipe, with_validation=False)
    assert shards[0].stat().st_mtime_ns == kept  # not rolled out again
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
    assert load(out)["observations"].shape == (102, cube.OBSERVATION_DIM)
    with pytest.raises(ValueError, match="other settings"):
        cube.generate(0, out, cube.PlayRecipe(episodes=2, episode_steps=61), with_validation=False)
    assert json.loads((tmp_path / "play.npz.parts" / "settings.json").read_text())["episode_steps"] == 51


def test_cli_writes_train_and_validation(tmp_path, capsys):
    out = tmp_path / "cube.npz"
    assert cube.main(["generate", "--episodes", "10", "--episode-steps", "21", "--out", str(out)]) == 0
    assert load(out)["observations"].shape == (210, cube.OBSERVATION_DIM)
    assert load(tmp_path / "cube-val.npz")["observations"].shape == (21, cube.OBSERVATION_DIM)
    assert "10 episodes, 210 rows" in capsys.readouterr().err

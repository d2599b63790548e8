import numpy as np
import pytest

from compdiffuser import data
from compdiffuser.mazes import cell_to_xy, get_maze, xy_to_cell


@pytest.fixture(scope="module")
def small_stitch():
    return data.generate("medium", "stitch", seed=3, episodes=12, progress=False)


def test_same_seed_same_arrays(small_stitch):
    again = data.generate("medium", "stitch", seed=3, episodes=12, progress=False)
    for key in data.DATASET_KEYS:
        np.testing.assert_array_equal(small_stitch[key], again[key])
    other = data.generate("medium", "stitch", seed=4, episodes=12, progress=False)
    assert not np.array_equal(small_stitch["observations"], other["observations"])


def test_layout_matches_ogbench(small_stitch):
    rows = 12 * 201
    assert small_stitch["observations"].shape == (rows, 2)
    assert small_stitch["actions"].shape == (rows, 2)
    assert small_stitch["qpos"].shape == (rows, 2) and small_stitch["qvel"].shape == (rows, 2)
    assert small_stitch["observations"].dtype == np.float32 and small_stitch["terminals"].dtype == bool
    assert np.flatnonzero(small_stitch["terminals"]).tolist() == [201 * k + 200 for k in range(12)]
    assert np.abs(small_stitch["actions"]).max() <= 1.0
    np.testing.assert_array_equal(small_stitch["observations"], small_stitch["qpos"])


def test_episodes_reach_a_cell_four_moves_away(small_stitch):
    maze = get_maze("medium")
    for episode in data.split_episodes(small_stitch):
        assert episode.shape == (200, 2)
        start = xy_to_cell(episode[0])
        assert np.all(np.abs(episode[0] - cell_to_xy(start)) <= 1.0 + 1e-5)  # reset noise U(-1, 1)
        end = xy_to_cell(episode[-1])
        assert maze.bfs_distances(start)[end] == 4  # 200 noisy steps are plenty for 4 cells


def test_global_numpy_rng_is_restored():
    np.random.seed(123)
    expected = np.random.rand()
    np.random.seed(123)
    data.generate("medium", "stitch", seed=0, episodes=1, progress=False)
    assert np.random.rand() == expected


def test_navigate_kind_and_validation_split():
    arrays = data.generate(
        "medium", "navigate", seed=0, episodes=10, episode_steps=50, include_validation=True, progress=False
    )
    assert arrays["observations"].shape == (500, 2)
    assert arrays["val_observations"].shape == (50, 2)


def test_save_load_round_trip(tmp_path, small_stitch):
    path = tmp_path / "d.npz"
    data.save(path, small_stitch)
    loaded = data.load(path)
    for key in data.DATASET_KEYS:
        np.testing.assert_array_equal(loaded[key], small_stitch[key])


def test_cli_writes_the_file(tmp_path):
    out = tmp_path / "cli.npz"
    assert data.main(["generate", "--maze", "medium", "--episodes", "2", "--seed", "1", "--out", str(out)]) == 0
    assert data.load(out)["observations"].shape == (402, 2)


def test_load_refuses_foreign_files(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, observations=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="missing"):
        data.load(path)
    with pytest.raises(FileNotFoundError):
        data.load(tmp_path / "absent.npz")


def test_unknown_kind_is_named():
    with pytest.raises(ValueError, match="kind: expected"):
        data.generate("medium", "teleport")

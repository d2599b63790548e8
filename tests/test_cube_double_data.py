"""The cube-double play data: OGBench's layout, reproducible per episode, resumable, true to the env."""

import itertools
import json

import numpy as np
import pytest

from compdiffuser import cube_double
from compdiffuser.data import load, split_episodes
from compdiffuser.mazes import seeded_global_numpy

SHORT = cube_double.PlayRecipe(episodes=3, episode_steps=301)
LAYOUT = cube_double.OBSERVATION_LAYOUT


@pytest.fixture(scope="module")
def three_episodes():
    return cube_double.generate_episodes(seed=0, episodes=range(3), recipe=SHORT)


def test_layout_matches_ogbench(three_episodes):
    rows = 3 * SHORT.episode_steps
    data = three_episodes
    assert data["observations"].shape == (rows, 37) and data["observations"].dtype == np.float32
    assert data["actions"].shape == (rows, 5) and np.abs(data["actions"]).max() <= 1.0
    assert data["qpos"].shape == (rows, 28) and data["qvel"].shape == (rows, 26)
    assert data["terminals"].dtype == bool
    assert np.flatnonzero(data["terminals"]).tolist() == [300, 601, 902]
    # the named slices tile the observation, in OGBench's order
    bounds = sorted((s.start, s.stop) for s in LAYOUT.values())
    assert bounds[0][0] == 0 and bounds[-1][1] == cube_double.OBSERVATION_DIM
    assert all(a[1] == b[0] for a, b in itertools.pairwise(bounds))
    # each cube's position and quaternion are its free joint's qpos, centred and scaled as OGBench does
    xyz = cube_double.cubes_xyz(data["observations"])
    for i in range(cube_double.CUBES):
        joint = cube_double.QPOS_CUBE_START + 7 * i
        np.testing.assert_allclose(xyz[:, i], data["qpos"][:, joint : joint + 3], atol=1e-5)
        np.testing.assert_allclose(
            data["observations"][:, LAYOUT[f"cube{i}_quat"]], data["qpos"][:, joint + 3 : joint + 7]
        )


def test_each_episode_is_a_function_of_seed_and_index(three_episodes):
    alone = cube_double.generate_episodes(seed=0, episodes=range(2, 3), recipe=SHORT)
    third = {k: v[2 * SHORT.episode_steps :] for k, v in three_episodes.items()}
    for key in alone:
        np.testing.assert_array_equal(alone[key], third[key])
    other = cube_double.generate_episodes(seed=1, episodes=range(2, 3), recipe=SHORT)
    assert not np.allclose(other["observations"], third["observations"])


def test_the_play_data_moves_both_cubes(three_episodes):
    """Each cube is picked up and put down elsewhere in the slice, an episode handles both, and one cube
    comes to rest on the other (OGBench's stacking targets)."""
    episodes = [cube_double.cubes_xyz(e) for e in split_episodes(three_episodes)]
    lifted = np.array([[(e[:, i, 2] > cube_double.LIFT_Z).any() for i in range(2)] for e in episodes])
    assert lifted.any(0).all()  # each cube lifted somewhere in the slice
    assert lifted.all(1).any()  # and some episode lifts both
    end = np.array([np.linalg.norm(e[-1, :, :2] - e[0, :, :2], axis=-1) for e in episodes])
    assert (end > cube_double.MOVED_RADIUS).any(0).all()  # each cube ends an episode elsewhere
    # a stack that lasts (half a second of rows at rest), not a carried cube passing over the other
    edges = [np.flatnonzero(np.diff(np.r_[0, cube_double.stacked(e).astype(int), 0])) for e in episodes]
    longest = max((e[1::2] - e[::2]).max(initial=0) for e in edges)  # starts at even edges, ends at odd
    assert longest >= 10
    assert "both lifted in 100%" in cube_double.describe(three_episodes)


def test_replaying_each_action_from_its_recorded_state_gives_the_next_state(three_episodes):
    """Per step: the real env set to the recorded (qpos, qvel) and driven by the recorded action lands on
    the recorded next observation, to a fraction of a millimetre, and a zero action in its place misses by
    far more. Not bit for bit: after ``mj_step`` OGBench's env reads the effector's pose (for the
    observation and for the next action's IK target) from kinematics one physics substep old (about 0.5 mm
    behind ``qpos``), while a restored state has fresh kinematics; the file keeps float32 states too."""
    env = cube_double.make_env(mode="data_collection", max_episode_steps=SHORT.episode_steps)
    seed = cube_double.episode_seed(0, 0)
    with seeded_global_numpy(seed):
        ob, _ = env.reset(seed=seed)
    data = {k: v[: SHORT.episode_steps] for k, v in three_episodes.items()}
    np.testing.assert_allclose(ob, data["observations"][0], atol=1e-6)  # the reset is the seed's
    positions = [
        i for k, s in LAYOUT.items() if k.endswith("_pos") or k == "gripper_opening" for i in range(s.start, s.stop)
    ]
    arm = [i for k in ("effector_pos", "gripper_opening") for i in range(LAYOUT[k].start, LAYOUT[k].stop)]
    errors, zero_errors = [], []
    for t in range(SHORT.episode_steps - 1):
        for action, out in ((data["actions"][t], errors), (np.zeros(5), zero_errors)):
            env.unwrapped.set_state(data["qpos"][t].astype(np.float64), data["qvel"][t].astype(np.float64))
            ob, *_ = env.step(action.astype(np.float64))
            out.append(np.abs(ob - data["observations"][t + 1]))
    env.close()
    errors, zero_errors = np.array(errors), np.array(zero_errors)
    assert errors[:, positions].max() < 1e-2  # observation positions are scaled by 10: 1 mm
    assert np.median(errors[:, positions].max(1)) < 5e-3
    assert errors.max() < 0.1  # velocities and the contact signal too
    assert np.median(errors[:, arm].max(1)) < 0.1 * np.median(zero_errors[:, arm].max(1))
    # where a cube is carried, the replay carries it too: its error a small fraction of the step's motion
    carried_steps = 0
    for i in range(cube_double.CUBES):
        cols = LAYOUT[f"cube{i}_pos"]
        motion = np.linalg.norm(np.diff(data["observations"][:, cols], axis=0), axis=1)
        carried = motion > 0.05  # scaled: 5 mm in one step
        carried_steps += int(carried.sum())
        assert (np.linalg.norm(errors[carried][:, cols], axis=1) < 0.1 * motion[carried]).all()
    assert carried_steps > 10


def test_generation_resumes_from_its_shards(tmp_path, monkeypatch):
    monkeypatch.setattr(cube_double, "SHARD_EPISODES", 1)
    out = tmp_path / "play.npz"
    recipe = cube_double.PlayRecipe(episodes=2, episode_steps=31)
    first = cube_double.generate(0, out, recipe, with_validation=False)
    shards = sorted((tmp_path / "play.npz.parts").glob("episodes-*.npz"))
    assert len(shards) == 2
    shards[1].unlink()  # as if stopped after the first shard
    kept = shards[0].stat().st_mtime_ns
    second = cube_double.generate(0, out, recipe, with_validation=False)
    assert shards[0].stat().st_mtime_ns == kept  # not rolled out again
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
    assert load(out)["observations"].shape == (62, 37)
    settings = json.loads((tmp_path / "play.npz.parts" / "settings.json").read_text())
    assert settings["env"] == "cube-double-v0" and settings["p_stack_high"] == 0.25
    with pytest.raises(ValueError, match="other settings"):
        cube_double.generate(
            0, out, cube_double.PlayRecipe(episodes=2, episode_steps=31, p_stack_high=0.5), with_validation=False
        )


def test_cli_writes_train_and_validation_and_describes(tmp_path, capsys):
    out = tmp_path / "double.npz"
    assert cube_double.main(["generate", "--episodes", "10", "--episode-steps", "21", "--out", str(out)]) == 0
    assert load(out)["observations"].shape == (210, 37)
    assert load(tmp_path / "double-val.npz")["observations"].shape == (21, 37)
    err = capsys.readouterr().err
    assert "10 episodes, 210 rows" in err
    assert cube_double.main(["describe", str(out)]) == 0
    assert "10 episodes, 210 rows; cube 0 lifted in" in capsys.readouterr().out

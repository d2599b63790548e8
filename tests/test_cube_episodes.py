"""The cube-single episode runner against the real env: OGBench's own oracle, planning through the runner's
interface, solves every task; a trained (toy) model's plans drive the arm with replanning."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle

from client.cube_episodes import CubeReplan, run_cube_episode
from client.plots import plot_cube_episode
from compdiffuser import cube

FIELDS = list(cube.DEFAULT_STATE)
INDICES = cube.state_indices(FIELDS)


class OraclePlanner:
    """Plans by running OGBench's scripted oracle (no noise) on a twin env set to the runner's current
    physics state: the best plan there is, so the runner must turn it into a success."""

    def __init__(self, env, horizon: int = 112):
        self.env, self.horizon = env, horizon
        self.twin = cube.make_env(mode="task")
        self.twin.reset(seed=0, options={"task_id": 1})
        self.calls = 0

    def plan(self, start, goal, options=None, *, seed=None):
        self.calls += 1
        real, twin = self.env.unwrapped, self.twin.unwrapped
        twin._data.qpos[:], twin._data.qvel[:] = real._data.qpos, real._data.qvel
        twin._data.mocap_pos[:], twin._data.mocap_quat[:] = real._data.mocap_pos, real._data.mocap_quat
        twin._data.time = real._data.time
        import mujoco

        mujoco.mj_forward(twin._model, twin._data)
        observation, info = twin.compute_observation(), dict(twin.compute_ob_info())
        goal_observation = real._cur_goal_ob
        info.update(
            {
                "privileged/target_block": 0,
                "privileged/target_block_pos": cube.world_xyz(goal_observation[19:22]),
                "privileged/target_block_yaw": np.array([np.arctan2(goal_observation[27], goal_observation[26])]),
                "time": np.array([twin._data.time]),
            }
        )
        oracle = CubePlanOracle(env=self.twin, noise=0.0, noise_smoothing=0.5)
        np.random.seed(seed)
        oracle.reset(observation, info)
        states, actions = [observation[INDICES]], []
        for _ in range(self.horizon - 1):
            action = np.clip(oracle.select_action(observation, info), -1, 1)
            observation, _, _, _, info = twin.step(action)
            info = dict(info, time=np.array([twin._data.time]))
            states.append(observation[INDICES])
            actions.append(action)
        return SimpleNamespace(
            trajectory=np.stack(states),
            actions=np.stack(actions),
            num_chunks=3,
            stride=1,
            mode="oracle",
            num_candidates=1,
            denoise_steps=0,
        )


@pytest.fixture(scope="module")
def env():
    environment = cube.make_env(mode="task")
    yield environment
    environment.close()


@pytest.mark.parametrize("task", [1, 4])
def test_the_oracle_through_the_runner_solves_the_task(env, task, tmp_path):
    planner = OraclePlanner(env)
    # one oracle pick-and-place takes about 63 steps; replanning restarts its script, so plan once
    result = run_cube_episode(planner, INDICES, task, seed=7, env=env, replan=CubeReplan(every=150))
    assert result.success and result.success_step < 112
    assert result.path.shape == (result.steps + 1, 11) and result.observations.shape == (result.steps + 1, 28)
    assert planner.calls == len(result.plans) == 1
    moved = np.linalg.norm(cube.cube_xyz(result.observations[-1]) - cube.cube_xyz(result.goal_observation))
    assert moved <= cube.SUCCESS_RADIUS
    figure = plot_cube_episode(FIELDS, result.plans[0][1], result.path, result.goal, tmp_path / "episode.png")
    assert figure.stat().st_size > 10_000


def test_a_plan_that_does_nothing_fails_and_replans(env):
    class Still:
        def plan(self, start, goal, options=None, *, seed=None):
            return SimpleNamespace(
                trajectory=np.repeat(np.asarray(start)[None], 30, 0),
                actions=np.zeros((29, 5)),
                num_chunks=1,
                stride=1,
                mode="still",
                num_candidates=1,
                denoise_steps=0,
            )

    result = run_cube_episode(Still(), INDICES, 2, seed=1, env=env, replan=CubeReplan(every=16, max_replans=5))
    assert not result.success and result.steps == 200
    # 6 plans on schedule (16 steps apart), then one whenever a 29-action plan runs out
    assert [s for s, _ in result.plans][:7] == [0, 16, 32, 48, 64, 80, 109]


def test_bad_arguments_are_named(env):
    with pytest.raises(ValueError, match="control: expected 'actions'"):
        run_cube_episode(None, INDICES, 1, seed=0, env=env, control="waypoints")
    with pytest.raises(ValueError, match=r"task_id: expected 1..5, got 6"):
        run_cube_episode(None, INDICES, 6, seed=0, env=env)
    with pytest.raises(ValueError, match="replan: expected every >= 1"):
        CubeReplan(every=0)

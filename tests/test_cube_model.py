"""A cube-single chunk model end to end at toy size: train on a few play episodes, export, load, plan, serve.

The planned state is 11 of the 28 observation dimensions; everything that used to assume a 2-D point
(training windows, the manifest, Planner.plan's checks, ModelInfo) is exercised with it here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from client.client import PlannerClient
from compdiffuser import cube, train
from compdiffuser.config import load_config
from compdiffuser.errors import PlanArgumentError
from compdiffuser.planner import Planner
from compdiffuser.types import PlanOptions
from server.app import PlanningServer
from server.settings import ServerSettings

CONFIG = """
name = "tiny-cube"
version = "v0"
threads = 2
[data]
env = "cube-single"
kind = "play"
path = "{path}"
state = ["effector_pos", "effector_yaw_cos_sin", "gripper_opening", "cube_pos", "cube_yaw_cos_sin"]
[geometry]
horizon = 16
overlap = 4
stride = 1
pad = 4
[denoiser]
base_dim = 8
dim_mults = [1, 2]
time_dim = 8
overlap_feature_dim = 8
token_dim = 4
encoder_base_dim = 8
encoder_dim_mults = [1, 2]
encoder_time_dim = 8
encoder_mlp_dims = [16]
[planner]
steps = 30
batch_size = 16
checkpoint_every = 30
log_every = 10
ema_start = 10
[invdyn]
steps = 30
batch_size = 64
[invdyn.network]
hidden_dim = 16
hidden_layers = 1
[planning]
default_num_chunks = 3
num_candidates = 2
denoise_steps = 3
"""


@pytest.fixture(scope="module")
def cube_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("cube")
    dataset = root / "play.npz"
    cube.generate(0, dataset, cube.PlayRecipe(episodes=20, episode_steps=151), with_validation=True)
    config = root / "config.toml"
    config.write_text(CONFIG.format(path=dataset))
    argv = ["--config", str(config), "--run-dir", str(root / "run"), "--models-dir", str(root / "models")]
    assert train.main([*argv, "--no-progress"]) == 0
    return root / "models" / "tiny-cube" / "v0", dataset


def test_manifest_says_how_to_read_the_state_from_an_observation(cube_model):
    directory, _ = cube_model
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["state_dim"] == 11 and manifest["action_dim"] == 5
    data = manifest["data"]
    assert data["env"] == "cube-single" and data["maze"] is None and data["observation_dim"] == 28
    assert data["state_indices"] == [12, 13, 14, 15, 16, 17, 19, 20, 21, 26, 27]
    assert "11 of the 28 observation dimensions" in (directory / "card.md").read_text()


def test_plans_eleven_dimensional_states_from_observations(cube_model):
    directory, dataset = cube_model
    planner = Planner.load(directory)
    observations = np.load(dataset)["observations"]
    start, goal = (planner.manifest.data.state_of(observations[i]) for i in (0, 90))
    result = planner.plan(start, goal, PlanOptions(num_chunks=3), seed=0)
    assert result.trajectory.shape == (3 * 16 - 2 * 4, 11)
    assert result.actions.shape == (len(result.trajectory) - 1, 5)
    np.testing.assert_allclose(result.trajectory[0], start, atol=1e-4)
    np.testing.assert_allclose(result.trajectory[-1], goal, atol=1e-4)


def test_bad_cube_requests_are_named(cube_model):
    directory, dataset = cube_model
    planner = Planner.load(directory)
    observation = np.load(dataset)["observations"][0]
    state = planner.manifest.data.state_of(observation)
    with pytest.raises(PlanArgumentError, match=r"start: .*11.*got shape \(28,\)"):
        planner.plan(observation, state)  # a raw observation is not a state
    with pytest.raises(PlanArgumentError, match=r"obstacle_guidance: expected 0 .*point-maze"):
        planner.plan(state, state, PlanOptions(obstacle_guidance=0.5))
    with pytest.raises(ValueError, match=r"observation: expected 28 values \(cube-single\)"):
        planner.manifest.data.state_of(state)


def test_served_next_to_a_maze_model_with_its_env_in_model_info(cube_model, tmp_path):
    from conftest import build_model_dir

    directory, dataset = cube_model
    models = tmp_path / "models"
    build_model_dir(models, name="tiny", version="v1")
    (models / "tiny-cube").symlink_to(directory.parent)
    settings = ServerSettings(models=models, port=0, metrics_port=0, grace_seconds=5, max_request_cost=10**7)
    server = PlanningServer(settings).start()
    try:
        with PlannerClient(f"127.0.0.1:{server.port}", model="tiny-cube", timeout=30, retries=0) as client:
            info = client.get_model()
            assert (info.env, info.maze, info.state_dim, info.observation_dim) == ("cube-single", "", 11, 28)
            assert list(info.state_indices) == [12, 13, 14, 15, 16, 17, 19, 20, 21, 26, 27]
            assert list(info.state_fields) == list(cube.DEFAULT_STATE)
            maze = client.get_model("tiny")
            assert (maze.env, maze.maze, maze.observation_dim, list(maze.state_indices)) == (
                "pointmaze",
                "medium",
                2,
                [],
            )
            observations = np.load(dataset)["observations"]
            start, goal = (observations[i][info.state_indices] for i in (0, 90))
            served = client.plan(start, goal, PlanOptions(num_chunks=2), seed=3)
            local = Planner.load(directory).plan(start, goal, PlanOptions(num_chunks=2), seed=3)
            np.testing.assert_allclose(served.trajectory, local.trajectory, atol=1e-5)
            assert served.actions.shape[1] == 5
    finally:
        server.stop(grace=0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ('state = ["effector_pos", "elbow"]', r"unknown \['elbow'\]"),
        ('maze = "medium"\nstate = ["cube_pos"]', "data.maze: expected none for env 'cube-single'"),
        ('state = ["cube_pos", "cube_pos"]', "each field once"),
    ],
)
def test_config_errors_name_the_field(tmp_path, edit, message):
    text = CONFIG.format(path=tmp_path / "x.npz").replace(
        'state = ["effector_pos", "effector_yaw_cos_sin", "gripper_opening", "cube_pos", "cube_yaw_cos_sin"]', edit
    )
    path = tmp_path / "config.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_config(path)


def test_shipped_recipe_plans_the_documented_state():
    config = load_config("configs/cube-single-play.toml")
    assert config.data.state_indices() == [12, 13, 14, 15, 16, 17, 19, 20, 21, 26, 27]
    assert (config.geometry.horizon, config.geometry.overlap, config.geometry.stride) == (48, 16, 1)
    assert 3 * config.geometry.horizon - 2 * config.geometry.overlap == 112  # the authors' three-chunk plan


def test_client_evaluate_drives_cube_episodes_with_the_model(cube_model, tmp_path, capsys):
    from client import evaluate

    directory, _ = cube_model
    out = tmp_path / "report.json"
    argv = ["--model", str(directory), "--episodes-per-task", "1", "--seeds", "0", "--tasks", "1", "2"]
    argv += ["--replan-every", "50", "--json", str(out), "--figures", str(tmp_path / "figures"), "--no-progress"]
    assert evaluate.main(argv) == 0
    report = json.loads(out.read_text())
    assert (report["env"], report["dataset"], report["control"]) == ("cube-single", "cube-single-play", "track")
    assert len(report["episodes"]) == 2 and all(e["steps"] <= 200 for e in report["episodes"])
    assert all(e["replans"] >= 3 for e in report["episodes"] if not e["success"])  # every 50 steps over 200
    assert sorted(p.name for p in (tmp_path / "figures").iterdir())[0] == "tiny-cube-task1.png"
    # the defaults it ran under are written into the command (--replan-every was given: not repeated)
    assert report["command"].endswith("--control track --route off --max-replans 20 --replan-drift 0")
    assert report["command"].count("--replan-every") == 1
    assert "on cube-single-play: mode" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        evaluate.main(["--model", str(directory), "--control", "waypoints", "--episodes-per-task", "1"])


def test_make_demo_drives_the_cube_model_over_grpc(cube_model, tmp_path, capsys):
    from client import demo

    directory, _ = cube_model
    models = tmp_path / "models"
    models.mkdir()
    (models / "tiny-cube").symlink_to(directory.parent)
    assert demo.main(["--models", str(models), "--out", str(tmp_path / "demo")]) == 0
    assert sorted(p.name for p in (tmp_path / "demo").glob("*.png")) == [f"tiny-cube-task{t}.png" for t in range(1, 6)]
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("tiny-cube")]
    # its default is plain composition (no route graph), so it runs once: version, plan, route, mode, episodes
    assert [row[1:6] for row in rows] == [["v0", "default", "off", "autoregressive", "5"]]


def test_cube_diagnose_measures_actions_and_plans(cube_model, tmp_path, capsys):
    from client import cube_diagnose

    directory, dataset = cube_model
    out = tmp_path / "diagnose.json"
    validation = dataset.with_name("play-val.npz")
    argv = ["--model", str(directory), "--validation", str(validation), "--episodes", "1", "--modes", "gsc"]
    assert cube_diagnose.main([*argv, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert len(report["actions"]["invdyn_rmse"]) == 5 and report["actions"]["follow"][0]["steps"] == 150
    # in the play data the gripper holds the cube when it rises: offsets of millimetres, not centimetres
    assert report["plans"]["data"]["xy_offset_m"] < 0.01 and report["plans"]["data"]["z_offset_m"] < 0.01
    assert report["plans"]["gsc"]["plans"] == 5
    assert "first plans lift the cube" in capsys.readouterr().out

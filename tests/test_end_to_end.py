"""Generate a small medium-maze dataset, train a tiny model, plan with it (a couple of minutes on 2 CPUs)."""

import json

import numpy as np
import pytest
import torch

from compdiffuser import data, train
from compdiffuser.config import TrainConfig, load_config
from compdiffuser.mazes import get_maze
from compdiffuser.planner import Planner

pytestmark = pytest.mark.slow

TINY_CONFIG = """
name = "e2e-medium"
version = "v0"
threads = 2
[data]
maze = "medium"
episodes = {episodes}
path = "{path}"
[geometry]
horizon = 40
overlap = 14
stride = 4
[denoiser]
base_dim = 16
dim_mults = [1, 2, 4]
time_dim = 16
overlap_feature_dim = 32
token_dim = 8
encoder_base_dim = 8
encoder_dim_mults = [1, 2]
encoder_time_dim = 8
encoder_mlp_dims = [64]
[planner]
steps = {steps}
batch_size = 32
checkpoint_every = 50
log_every = 50
ema_start = 100
[invdyn]
steps = 200
batch_size = 256
[invdyn.network]
hidden_dim = 64
hidden_layers = 2
[planning]
default_num_chunks = 3
num_candidates = 4
denoise_steps = 10
"""


def write_config(directory, steps, dataset, episodes=300):
    path = directory / f"config-{steps}.toml"
    path.write_text(TINY_CONFIG.format(steps=steps, path=dataset, episodes=episodes))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    dataset = root / "medium.npz"
    config = write_config(root, 300, dataset)
    assert (
        train.main(
            [
                "--config",
                str(config),
                "--run-dir",
                str(root / "run"),
                "--models-dir",
                str(root / "models"),
                "--no-progress",
            ]
        )
        == 0
    )
    return root, dataset


def test_dataset_was_generated_with_the_requested_episodes(trained):
    _, dataset = trained
    arrays = data.load(dataset)
    assert arrays["observations"].shape == (300 * 201, 2)


def test_exported_model_plans_from_start_to_goal(trained):
    root, _ = trained
    model_dir = root / "models" / "e2e-medium" / "v0"
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["training_steps"] == {"planner": 300, "invdyn": 200}
    assert manifest["data"] == {
        "env": "pointmaze",
        "maze": "medium",
        "kind": "stitch",
        "seed": 0,
        "episodes": 300,
        "observation_dim": None,  # a point maze plans its whole observation
        "state_fields": None,
        "state_indices": None,
    }
    assert manifest["training"]["planner"]["steps"] == 300
    assert (model_dir / "config.toml").read_text().startswith('\nname = "e2e-medium"')
    assert "config.toml" in manifest["files"]
    planner = Planner.load(model_dir)
    start, goal = get_maze("medium").task_xy(1)
    for mode in ("autoregressive", "parallel"):
        result = planner.plan(start, goal, num_chunks=3, mode=mode, seed=0)
        assert result.trajectory.shape == (26 * 3 + 14, 2)
        assert result.actions.shape == (26 * 3 + 13, 2)
        np.testing.assert_array_equal(result.trajectory[[0, -1]], np.float32([start, goal]))
        assert np.all(np.isfinite(result.trajectory))
    log = (root / "run" / train.LOG_FILE).read_text().splitlines()
    assert (
        log[0] == "phase,step,loss,samples_per_s,phase_seconds" and len(log) == 1 + 6 + 2
    )  # every 50 planner steps, every 100 invdyn steps
    first, last = float(log[1].split(",")[2]), float(log[6].split(",")[2])
    assert last < first  # the loss went down


def test_resume_continues_exactly_where_it_stopped(trained):
    """Training 60 steps straight equals 30 steps, a stop, and a resume to 60."""
    root, dataset = trained

    def fresh_trainer(steps, run_dir):
        config = load_config(write_config(root, steps, dataset))
        return train.Trainer(config, root / run_dir, progress=False)

    straight = fresh_trainer(60, "straight")
    straight.run()
    first = fresh_trainer(30, "split")
    first.run()
    resumed = fresh_trainer(60, "split")
    assert resumed.load_state() and resumed.planner_step == 30 and resumed.invdyn_step == 200
    resumed.run()
    for key, value in straight.ema.state_dict().items():
        torch.testing.assert_close(resumed.ema.state_dict()[key], value, rtol=0, atol=0)
    for key, value in straight.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=0, atol=0)


def test_time_budget_stops_resumably_and_the_same_command_finishes(trained):
    root, dataset = trained
    config = write_config(root, 40, dataset)
    args = [
        "--config",
        str(config),
        "--run-dir",
        str(root / "budget"),
        "--models-dir",
        str(root / "budget-models"),
        "--no-progress",
    ]
    assert train.main([*args, "--time-budget-minutes", "0.0001"]) == 0
    assert (root / "budget" / train.STATE_FILE).exists()
    assert not (root / "budget-models").exists()
    assert train.main(args) == 0
    manifest = json.loads((root / "budget-models" / "e2e-medium" / "v0" / "manifest.json").read_text())
    assert manifest["training_steps"] == {"planner": 40, "invdyn": 200}


def test_resume_refuses_a_changed_config(trained, tmp_path):
    root, dataset = trained
    config = load_config(write_config(root, 30, dataset))
    trainer = train.Trainer(config, root / "split", progress=False)
    changed = TrainConfig.model_validate({**config.model_dump(), "seed": 5})
    trainer.config = changed
    with pytest.raises(SystemExit, match="different config"):
        trainer.load_state()


def _with_planner_decay(config: TrainConfig, decay_from: int) -> TrainConfig:
    dump = config.model_dump()
    planner = {**dump["planner"], "decay_from": decay_from, "final_learning_rate": 1e-5}
    return TrainConfig.model_validate({**dump, "planner": planner})


def test_a_decay_added_on_resume_where_it_begins_trains_as_if_set_from_the_start(trained):
    """60 steps with a decay from step 30 equal 30 constant steps, a stop, and a resume with that decay; a
    decay that would have begun before the checkpoint is refused."""
    root, dataset = trained
    decayed = _with_planner_decay(load_config(write_config(root, 60, dataset)), 30)
    straight = train.Trainer(decayed, root / "decay-straight", progress=False)
    straight.run()
    assert straight.optimizer.param_groups[0]["lr"] == pytest.approx(decayed.planner.learning_rate_at(59))
    assert straight.optimizer.param_groups[0]["lr"] < decayed.planner.learning_rate / 10
    train.Trainer(load_config(write_config(root, 30, dataset)), root / "decay-split", progress=False).run()
    resumed = train.Trainer(decayed, root / "decay-split", progress=False)
    assert resumed.load_state() and resumed.planner_step == 30
    resumed.run()
    for key, value in straight.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=0, atol=0)
    too_early = train.Trainer(_with_planner_decay(decayed, 10), root / "decay-split", progress=False)
    with pytest.raises(SystemExit, match="planner's learning-rate schedule changed, but the checkpoint is at step 60"):
        too_early.load_state()


def test_snapshot_exports_an_unfinished_run_under_its_own_version(trained):
    root, dataset = trained
    train.Trainer(load_config(write_config(root, 20, dataset)), root / "snap", progress=False).run()
    args = ["--config", str(write_config(root, 40, dataset)), "--run-dir", str(root / "snap")]
    args += ["--models-dir", str(root / "snaps"), "--no-progress", "--snapshot", "v0-step20"]
    assert train.main(args) == 0
    model_dir = root / "snaps" / "e2e-medium" / "v0-step20"
    manifest = json.loads((model_dir / "manifest.json").read_text())
    assert manifest["version"] == "v0-step20" and manifest["training_steps"]["planner"] == 20
    assert "planner step 20 of 40" in (model_dir / "card.md").read_text()
    start, goal = get_maze("medium").task_xy(1)
    assert Planner.load(model_dir).plan(start, goal, num_chunks=2, seed=0).trajectory.shape == (26 * 2 + 14, 2)
    with pytest.raises(SystemExit, match="no checkpoint"):
        train.main([*args[:3], str(root / "nothing-here"), *args[4:]])

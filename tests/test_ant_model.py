"""An ant-maze model end to end at toy size: a few stitch episodes rolled out by the expert, a chunk model over
the ant's xy and an inverse dynamics on its whole observation, exported, loaded, acting closed loop in
antmaze-medium-v0, and served.

The ant is the first family whose inverse dynamics sees more than the plan holds (29-d observation, 2-d
planned xy): what that changes (training pairs, the manifest's second normalizer, ``act``'s input width,
plans without open-loop actions) is exercised here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from compdiffuser import ant_episodes, antmaze, train
from compdiffuser.checkpoint import Manifest
from compdiffuser.config import load_config
from compdiffuser.expert import ant
from compdiffuser.windows import LookaheadPairs, Normalizer

ROOT = Path(__file__).resolve().parent.parent
RUN_DIR = ROOT / "training-state" / "ant-expert"

CONFIG = """
name = "tiny-ant"
version = "v0"
threads = 2
[data]
env = "antmaze"
maze = "medium"
path = "{path}"
[geometry]
horizon = 16
overlap = 4
stride = 2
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
steps = 60
batch_size = 64
[invdyn.network]
hidden_dim = 32
hidden_layers = 2
observes = "observation"
max_ahead = 11
[planning]
default_num_chunks = 2
num_candidates = 2
denoise_steps = 3
"""


@pytest.fixture(scope="module")
def ant_model(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("ant")
    if (ROOT / antmaze.DEFAULT_EXPERT / ant.MANIFEST_FILE).exists():
        expert = ROOT / antmaze.DEFAULT_EXPERT
    else:  # before the expert ships: the committed run's current actor
        expert = root / "expert"
        ant.export_expert(RUN_DIR, expert, card="the committed run's checkpoint, for tests\n")
    dataset = root / "antmaze-medium-stitch.npz"
    antmaze.generate("medium", 0, dataset, expert, antmaze.StitchRecipe(episodes=24, validation_episodes=1))
    config = root / "config.toml"
    config.write_text(CONFIG.format(path=dataset))
    argv = ["--config", str(config), "--run-dir", str(root / "run"), "--models-dir", str(root / "models")]
    assert train.main([*argv, "--no-progress"]) == 0
    return root / "models" / "tiny-ant" / "v0", dataset


def test_lookahead_pairs_aim_1_to_max_ahead_steps_ahead_within_the_episode():
    """Every sampled target is the planned state 1..max_ahead steps after its observation, never past its episode."""
    lengths = [5, 30]
    observations = [np.stack([np.arange(n), np.full(n, e), np.zeros(n)], axis=1) + 0.5 for e, n in enumerate(lengths)]
    states = [obs[:, :2] for obs in observations]
    actions = [np.full((n, 1), 0.1 * e) for e, n in enumerate(lengths)]
    identity3 = Normalizer((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))  # x -> x: the examples stay readable
    pairs = LookaheadPairs(observations, states, actions, 11, identity3, Normalizer((-1.0, -1.0), (1.0, 1.0)))
    assert len(pairs) == 4 + 29
    inputs, labels = pairs.sample(4000, torch.Generator().manual_seed(0))
    t, episode, target_t, target_episode = inputs[:, 0], inputs[:, 1], inputs[:, 3], inputs[:, 4]
    ahead = target_t - t
    assert torch.equal(episode, target_episode) and ahead.min() >= 1 and ahead.max() <= 11
    assert target_t[episode == 0.5].max() == 4.5  # the short episode's targets stop at its last state
    assert set(ahead[episode == 1.5].tolist()) == set(range(1, 12))  # every k is drawn where the episode allows
    assert torch.allclose(labels[:, 0], 0.1 * (episode - 0.5))


def test_the_manifest_records_what_the_inverse_dynamics_observes(ant_model):
    model_dir, _ = ant_model
    manifest = Manifest.model_validate(json.loads((model_dir / "manifest.json").read_text()))
    assert manifest.data.env == "antmaze" and manifest.data.state_fields == ["xy"]
    assert manifest.data.state_indices == [0, 1] and manifest.data.observation_dim == antmaze.OBSERVATION_DIM
    assert manifest.invdyn.observes == "observation" and manifest.invdyn.max_ahead == 11
    assert len(manifest.observation_normalizer.low) == antmaze.OBSERVATION_DIM
    assert manifest.state_dim == 2 and manifest.action_dim == antmaze.ACTION_DIM


def test_a_manifest_without_the_observation_normalizer_is_refused(ant_model):
    model_dir, _ = ant_model
    fields = json.loads((model_dir / "manifest.json").read_text())
    fields["observation_normalizer"] = None
    with pytest.raises(ValueError, match="observation_normalizer"):
        Manifest.model_validate(fields)


def test_a_target_ahead_is_refused_where_the_inverse_dynamics_sees_only_the_state(ant_model, tmp_path):
    """``max_ahead`` goes with observing the observation: a state-to-state inverse dynamics aims one frame ahead."""
    _, dataset = ant_model
    edited = CONFIG.format(path=dataset).replace('observes = "observation"', 'observes = "state"')
    (tmp_path / "config.toml").write_text(edited)
    with pytest.raises(ValueError, match=r"invdyn\.network\.max_ahead"):
        train.Trainer(load_config(tmp_path / "config.toml"), tmp_path / "run", progress=False)


def test_progress_along_the_plan_is_in_order_and_never_goes_back():
    """A plan that passes (1, 0) twice: from frame 2 on, the ant at (1.1, 0) is at frame 3, not frame 1."""
    plan = np.array([[0.0, 0], [1, 0], [2, 0], [1, 0]])
    assert ant_episodes.progress_along(plan, np.array([1.1, 0]), 2, 5) == 3
    assert ant_episodes.progress_along(plan, np.array([1.1, 0]), 0, 5) == 1
    assert ant_episodes.progress_along(plan, np.array([2.0, 0]), 0, 0) == 0


def test_a_run_may_start_from_another_models_planner(ant_model, tmp_path):
    """``planner.init_from``: the new run's planner starts as the named model's exported planner (the ant's xy
    planner from the point maze's, in the same layout); a model of another geometry is refused, naming the field."""
    from compdiffuser.checkpoint import load_networks

    model_dir, dataset = ant_model
    text = CONFIG.format(path=dataset).replace("[planner]\n", f'[planner]\ninit_from = "{model_dir}"\n')
    (tmp_path / "config.toml").write_text(text)
    trainer = train.Trainer(load_config(tmp_path / "config.toml"), tmp_path / "run", progress=False)
    _, exported, _ = load_networks(model_dir)
    mine, theirs = trainer.model.state_dict(), exported.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert all(torch.equal(a, b) for a, b in zip(trainer.ema.state_dict().values(), mine.values(), strict=True))
    (tmp_path / "other.toml").write_text(text.replace("stride = 2", "stride = 1"))
    with pytest.raises(ValueError, match=r"planner\.init_from"):
        train.Trainer(load_config(tmp_path / "other.toml"), tmp_path / "other-run", progress=False)


def test_a_baseline_may_act_through_another_models_inverse_dynamics(ant_model, tmp_path):
    """``invdyn.init_from`` with 0 steps: the exported inverse dynamics is the named model's, weight for weight,
    and the planner is trained anew; one of another network is refused, naming the field."""
    from compdiffuser.checkpoint import load_networks

    model_dir, dataset = ant_model
    text = CONFIG.format(path=dataset).replace(
        "[invdyn]\nsteps = 60\n", f'[invdyn]\ninit_from = "{model_dir}"\nsteps = 0\n'
    )
    assert "init_from" in text
    (tmp_path / "config.toml").write_text(text.replace('version = "v0"', 'version = "v1"'))
    trainer = train.Trainer(load_config(tmp_path / "config.toml"), tmp_path / "run", progress=False)
    assert trainer.run()
    exported = trainer.export(tmp_path / "models")
    _, _, theirs = load_networks(model_dir)
    manifest, _, mine = load_networks(exported)
    assert manifest.training_steps == {"planner": 30, "invdyn": 0}
    assert all(torch.equal(a, b) for a, b in zip(mine.state_dict().values(), theirs.state_dict().values(), strict=True))
    assert f"taken as is from the inverse dynamics of `{model_dir}`" in (exported / "card.md").read_text()
    (tmp_path / "wide.toml").write_text(text.replace("hidden_dim = 32", "hidden_dim = 48"))
    with pytest.raises(ValueError, match=r"invdyn\.init_from: expected the network"):
        train.Trainer(load_config(tmp_path / "wide.toml"), tmp_path / "wide-run", progress=False)
    (tmp_path / "none.toml").write_text(text.replace(f'init_from = "{model_dir}"\n', ""))
    with pytest.raises(ValueError, match=r"invdyn\.steps"):
        load_config(tmp_path / "none.toml")


def test_the_target_lies_a_path_length_past_the_progress_whatever_the_plans_pace():
    """A slow plan (0.1 a frame) and a fast one (0.5 a frame) along the same line aim at the same point."""
    tracking = ant_episodes.Tracking(distance=1.0)
    for pace in (0.1, 0.5):
        plan = np.stack([np.arange(0, 10, pace), np.zeros(len(np.arange(0, 10, pace)))], axis=1)
        target = tracking.target(plan, ant_episodes.arc_length(plan), round(2.0 / pace))
        assert np.allclose(target, [3.0, 0.0])
    plan = np.array([[0.0, 0.0], [0.5, 0.0]])
    assert np.allclose(tracking.target(plan, ant_episodes.arc_length(plan), 0), [0.5, 0.0])  # past the end: its end


@pytest.fixture(scope="module")
def ant_planner(ant_model):
    from compdiffuser.planner import Planner

    return Planner.load(ant_model[0])


def _first_observation(dataset: Path) -> np.ndarray:
    return np.load(dataset)["observations"][0].astype(np.float64)


def test_plans_carry_no_actions_and_act_takes_the_whole_observation(ant_planner, ant_model):
    """The ant's inverse dynamics needs its legs: plans are xy only, and ``act`` reads 29-d observations."""
    from compdiffuser.errors import PlanArgumentError

    observations = np.load(ant_model[1])["observations"]
    start, goal = observations[0, :2], observations[150, :2]  # within the toy data's range
    result = ant_planner.plan(start, goal, seed=0)
    assert result.trajectory.shape[1] == 2 and result.actions.shape == (0, antmaze.ACTION_DIM)
    observation = _first_observation(ant_model[1])
    action = ant_planner.act(observation, result.trajectory[3])
    assert action.shape == (1, antmaze.ACTION_DIM) and np.all(np.abs(action) <= 1.0)
    two = ant_planner.act(np.stack([observation, observation]), result.trajectory[[3, 6]])
    np.testing.assert_allclose(two[0], action[0], atol=1e-6)
    with pytest.raises(PlanArgumentError, match=r"states.*\(rows, 29\)"):
        ant_planner.act(observation[:2], result.trajectory[3])  # a planned state is not an observation
    with pytest.raises(PlanArgumentError, match="states"):
        ant_planner.inverse_dynamics(result.trajectory[:-1], result.trajectory[1:])


def test_an_episode_acts_closed_loop_and_keeps_the_torso_height(ant_planner, tmp_path):
    """A short episode with the toy model: the runner plans, acts every step through ``act``, and records the
    ant's xy, its torso height and its plans; the family draws it."""
    from compdiffuser.envs import get_env

    family = get_env("antmaze")
    data = ant_planner.manifest.data
    low, high = ant_planner.accepted_low, ant_planner.accepted_high
    inside = [
        t for t in range(1, 6) if all(np.all((p > low + 1) & (p < high - 1)) for p in family.task_problem(data, t))
    ]
    assert inside, "the toy dataset covers no task's start and goal"  # deterministic: the slice is seeded
    state_of = lambda o: np.asarray(o)[..., :2]  # noqa: E731
    result = ant_episodes.run_episode(ant_planner, "medium", state_of, inside[0], seed=0, max_steps=40)
    assert result.steps == 40 and result.path.shape == (41, 2) and result.heights.shape == (41,)
    assert 0.2 < result.heights[0] < 1.0 and result.plans and result.plans[0][0] == 0
    assert set(result.outcome()) == {"fell", "stuck", "min_height"}
    assert result.outcome()["min_height"] == result.heights.min()
    figure = family.draw_episode(data, result, tmp_path / "episode.png", "toy ant", 0)
    assert figure.stat().st_size > 10_000


def test_served_the_ant_acts_over_grpc_as_in_process_and_says_what_act_takes(ant_planner, ant_model, tmp_path):
    from client.client import PlannerClient
    from server.app import PlanningServer
    from server.settings import ServerSettings

    models = tmp_path / "models"
    models.mkdir()
    (models / "tiny-ant").symlink_to(ant_model[0].parent)
    settings = ServerSettings(models=models, port=0, metrics_port=0, grace_seconds=5, max_request_cost=10**7)
    server = PlanningServer(settings).start()
    try:
        with PlannerClient(f"127.0.0.1:{server.port}", model="tiny-ant", timeout=30, retries=0) as client:
            info = client.get_model()
            assert (info.env, info.maze, info.state_dim, info.observation_dim) == ("antmaze", "medium", 2, 29)
            assert (info.act_input, info.act_max_ahead, list(info.state_indices)) == ("observation", 11, [0, 1])
            assert info.act_aim == 0.0  # unset in this model's manifest: the controller's own default
            observation = _first_observation(ant_model[1])
            target = observation[:2] + np.array([0.5, 0.0])
            np.testing.assert_allclose(client.act(observation, target), ant_planner.act(observation, target), atol=1e-6)
            served = client.plan(observation[:2], observation[:2] + np.array([4.0, 0.0]), seed=1)
            assert served.actions.shape == (0, antmaze.ACTION_DIM)
    finally:
        server.stop(grace=0)


def test_the_evaluation_reports_falls_and_stalls(ant_model, tmp_path, capsys):
    """client.evaluate runs ant episodes through the family and counts how they ended beyond success."""
    from client import evaluate

    out = tmp_path / "report.json"
    argv = ["--model", str(ant_model[0]), "--episodes-per-task", "1", "--seeds", "0", "--tasks", "2"]
    assert evaluate.main([*argv, "--json", str(out), "--no-progress", "--aim", "1.5"]) == 0
    report = json.loads(out.read_text())
    assert report["env"] == "antmaze" and report["control"] == "track"
    assert "--aim 1.5" in report["command"]  # the aim the episodes were driven with reproduces the report
    record = report["episodes"][0]
    assert {"fell", "stuck", "min_height"} <= set(record)
    assert report["episodes_fell"] == int(record["fell"]) and report["episodes_stuck"] == int(record["stuck"])
    assert "fell" in capsys.readouterr().out


def test_a_model_carries_the_aim_it_was_evaluated_at_and_a_flag_overrides_it(ant_model, tmp_path):
    """``planning.act_aim`` in the manifest is what ModelInfo says and what an evaluation's closed loop uses when
    ``--aim`` is not given; the flag wins, and the report's command says which aim ran."""
    import shutil

    from client import evaluate
    from compdiffuser.model_info import describe
    from compdiffuser.planner import Planner

    aimed = tmp_path / "tiny-ant" / "v0"
    shutil.copytree(ant_model[0], aimed)
    manifest = json.loads((aimed / "manifest.json").read_text())
    manifest["planning"]["act_aim"] = 1.7
    (aimed / "manifest.json").write_text(json.dumps(manifest))
    planner = Planner.load(aimed)
    assert describe(planner).act_aim == 1.7 and evaluate.ModelFacts.of(planner).act_aim == 1.7
    argv = ["--model", str(aimed), "--episodes-per-task", "1", "--seeds", "0", "--tasks", "2", "--no-progress"]
    for extra, aim in (([], "1.7"), (["--aim", "1.2"], "1.2")):
        out = tmp_path / f"report-{aim}.json"
        assert evaluate.main([*argv, *extra, "--json", str(out)]) == 0
        report = json.loads(out.read_text())
        assert f"--aim {aim}" in report["command"]
    manifest["invdyn"]["max_ahead"] = None
    with pytest.raises(ValueError, match=r"planning\.act_aim: only for an inverse dynamics that takes a target ahead"):
        Manifest.model_validate(manifest)


def test_a_config_may_set_the_aim_only_where_the_inverse_dynamics_takes_a_target_ahead(tmp_path):
    from compdiffuser.config import TrainConfig

    path = tmp_path / "c.toml"
    path.write_text(CONFIG.format(path=tmp_path / "d.npz"))
    config = load_config(path)
    dump = config.model_dump()
    aimed = TrainConfig.model_validate({**dump, "planning": {**dump["planning"], "act_aim": 1.5}})
    assert aimed.planning.act_aim == 1.5
    invdyn = {**dump["invdyn"], "network": {**dump["invdyn"]["network"], "max_ahead": None, "observes": "state"}}
    with pytest.raises(ValueError, match=r"planning\.act_aim: only for an inverse dynamics that takes a target ahead"):
        TrainConfig.model_validate({**dump, "invdyn": invdyn, "planning": aimed.planning.model_dump()})


def test_the_aim_is_the_ants_and_must_be_a_length():
    """``--aim`` sets how far along the plan the ant's inverse dynamics is aimed; other families refuse it, and the
    runner aims where the policy says."""
    from compdiffuser.checkpoint import DataInfo
    from compdiffuser.envs import get_env

    ant = get_env("antmaze")
    data = DataInfo(
        env="antmaze",
        maze="giant",
        kind="stitch",
        seed=0,
        episodes=1,
        observation_dim=29,
        state_fields=["xy"],
        state_indices=[0, 1],
    )
    control, policy = ant.episode_settings(data, None, True, aim=1.5)
    assert (control, policy.aim, policy.max_replans) == ("track", 1.5, ant_episodes.ANT_REPLAN.max_replans)
    assert ant.episode_settings(data, None, True)[1].aim == ant_episodes.ANT_REPLAN.aim == 1.0
    with pytest.raises(ValueError, match="--aim"):
        ant.episode_settings(data, None, True, aim=0.0)
    point = DataInfo(env="pointmaze", maze="giant", kind="stitch", seed=0, episodes=1)
    with pytest.raises(ValueError, match="--aim: not for point-maze models"):
        get_env("pointmaze").episode_settings(point, None, True, aim=1.5)

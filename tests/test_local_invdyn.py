"""A controller's own inverse dynamics: ``PlannerClient.inverse_dynamics()`` fetches the served model's weights
(``GetInverseDynamics``) into ``compdiffuser_api.invdyn.LocalInverseDynamics``, NumPy only, whose actions are
``Act``'s and ``Planner.act``'s to float32 rounding: for a point maze's state-to-state inverse dynamics and for an
ant-like one that observes the whole observation (29-d, its target up to 11 steps ahead).

The networks' heads are re-drawn large (an untrained head is near zero, which would make any two MLPs agree),
so the actions spread over [-1, 1] and some clip."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import HORIZON, OVERLAP, TINY_DENOISER, TINY_INVDYN, build_model_dir, manifest_fields
from test_service import start_server

from client.client import NotFound, PlannerClient
from compdiffuser.checkpoint import write_model_dir
from compdiffuser.networks import ChunkDenoiser, InverseDynamics
from compdiffuser.planner import Planner
from compdiffuser_api import convert
from compdiffuser_api.invdyn import LocalInverseDynamics

ROOT = Path(__file__).resolve().parent.parent
OBSERVATION_DIM, ANT_ACTIONS = 29, 8
ANT_INVDYN = TINY_INVDYN.model_copy(update={"observes": "observation", "max_ahead": 11})


def spread_head(invdyn: InverseDynamics) -> InverseDynamics:
    """The network with its head re-drawn at unit scale, so that actions are large enough to tell apart."""
    with torch.no_grad():
        invdyn.net[-1].weight.normal_(0.0, 1.0)
        invdyn.net[-1].bias.normal_(0.0, 0.3)
    return invdyn


def build_point_model(root: Path) -> Path:
    """A tiny point-maze model ("tiny-point"): the planned state is what the inverse dynamics observes."""
    torch.manual_seed(1)
    invdyn = spread_head(InverseDynamics(2, 2, TINY_INVDYN))
    directory = root / "tiny-point" / "v1"
    write_model_dir(
        directory,
        manifest_fields("tiny-point", "v1"),
        ChunkDenoiser(2, HORIZON, OVERLAP, TINY_DENOISER),
        invdyn,
        "# test model\n",
    )
    return directory


def build_ant_like_model(root: Path) -> Path:
    """A tiny antmaze model ("tiny-ant"): xy planned, the inverse dynamics on the 29-d observation with its own
    normalizer (bounds unlike the planned state's, so that mixing the two up would show)."""
    torch.manual_seed(2)
    invdyn = spread_head(InverseDynamics(2, ANT_ACTIONS, ANT_INVDYN, observation_dim=OBSERVATION_DIM))
    fields = manifest_fields("tiny-ant", "v1")
    rng = np.random.default_rng(0)
    low = rng.uniform(-3.0, 0.0, OBSERVATION_DIM)
    fields.update(
        action_dim=ANT_ACTIONS,
        invdyn=ANT_INVDYN.model_dump(mode="json"),
        observation_normalizer={"low": low.tolist(), "high": (low + rng.uniform(0.5, 4.0, OBSERVATION_DIM)).tolist()},
    )
    fields["data"].update(
        env="antmaze", kind="stitch", state_fields=["xy"], state_indices=[0, 1], observation_dim=OBSERVATION_DIM
    )
    directory = root / "tiny-ant" / "v1"
    write_model_dir(directory, fields, ChunkDenoiser(2, HORIZON, OVERLAP, TINY_DENOISER), invdyn, "# test model\n")
    return directory


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("models")
    build_point_model(root)
    build_ant_like_model(root)
    return root


@pytest.fixture(scope="module")
def planners(models) -> dict[str, Planner]:
    return {name: Planner.load(models / name / "v1") for name in ("tiny-point", "tiny-ant")}


@pytest.fixture(scope="module")
def server(models):
    running = start_server(models)
    yield running
    running.stop(grace=0)


@pytest.fixture(scope="module")
def client(server):
    with PlannerClient(f"127.0.0.1:{server.port}", timeout=30, retries=0) as planner_client:
        yield planner_client


def random_rows(planner: Planner, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States (observations for the ant) and targets drawn over their bounds and a little beyond."""
    rng = np.random.default_rng(seed)

    def draw(normalizer):
        low, high = np.asarray(normalizer.low), np.asarray(normalizer.high)
        return rng.uniform(-1.2, 1.2, (rows, len(low))) * (high - low) / 2 + (high + low) / 2

    return draw(planner.act_normalizer), draw(planner.normalizer)


@pytest.mark.parametrize("name", ["tiny-point", "tiny-ant"])
def test_the_fetched_inverse_dynamics_acts_as_act_served_and_in_process(planners, client, name):
    planner = planners[name]
    local = client.inverse_dynamics(model=name)
    assert isinstance(local, LocalInverseDynamics)
    assert (local.model, local.version) == (name, "v1")
    states, targets = random_rows(planner, 64, seed=3)
    actions = local.act(states, targets)
    assert actions.shape == (64, planner.action_dim) and actions.dtype == np.float32
    assert np.abs(actions).mean() > 0.2 and np.any(np.abs(actions) == 1.0)  # spread out, some clipped
    np.testing.assert_allclose(actions, planner.act(states, targets), atol=1e-5)
    np.testing.assert_allclose(actions, client.act(states, targets, model=name), atol=1e-5)
    np.testing.assert_allclose(local.act(states[0], targets[0]), actions[:1], atol=1e-6)  # one row as 1-D


def test_it_says_what_it_observes_and_how_far_ahead_as_get_model_does(client):
    for name, observes, input_dim, max_ahead in (("tiny-point", "state", 2, None), ("tiny-ant", "observation", 29, 11)):
        local, info = client.inverse_dynamics(model=name), client.get_model(model=name)
        assert (local.observes, local.input_dim, local.target_dim) == (observes, input_dim, 2)
        assert (info.act_input, info.act_max_ahead, info.action_dim) == (observes, max_ahead or 0, local.action_dim)
        assert local.max_ahead == max_ahead


def test_the_wire_round_trip_keeps_weights_and_bounds_exactly(planners):
    """Weights are float32 on the wire as in the network, the bounds doubles as ``act`` normalizes with."""
    sent = planners["tiny-ant"].local_inverse_dynamics()
    received = convert.local_inverse_dynamics(convert.inverse_dynamics_message(sent))
    for mine, theirs in zip(sent.weights + sent.biases, received.weights + received.biases, strict=True):
        assert mine.dtype == theirs.dtype == np.float32 and np.array_equal(mine, theirs)
    for side in ("input_low", "input_high", "target_low", "target_high"):
        assert np.array_equal(getattr(sent, side), getattr(received, side))
    assert (received.observes, received.max_ahead, received.model) == ("observation", 11, "tiny-ant")


def test_an_unknown_model_or_version_is_not_found(client):
    with pytest.raises(NotFound, match="model: expected one of"):
        client.inverse_dynamics(model="nope")
    with pytest.raises(NotFound, match="version: model tiny-point serves version 'v1', got 'v7'"):
        client.inverse_dynamics(model="tiny-point", version="v7")


def test_layers_that_do_not_chain_are_refused_on_arrival(planners):
    message = convert.inverse_dynamics_message(planners["tiny-point"].local_inverse_dynamics())
    del message.biases[-1]
    with pytest.raises(ValueError, match="as many biases as weights"):
        convert.local_inverse_dynamics(message)
    message = convert.inverse_dynamics_message(planners["tiny-point"].local_inverse_dynamics())
    message.input_low.append(0.0)
    message.input_high.append(1.0)
    with pytest.raises(ValueError, match=r"layer 0: expected weights \(out, 5\)"):
        convert.local_inverse_dynamics(message)


def test_wrong_widths_are_refused_naming_the_argument(planners):
    local = planners["tiny-ant"].local_inverse_dynamics()
    with pytest.raises(ValueError, match=r"states: expected shape \(rows, 29\)"):
        local.act(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="targets: expected 1 rows"):
        local.act(np.zeros((1, 29)), np.zeros((2, 2)))


CONTROLLER = """
import json, sys
for name in ("torch", "scipy", "safetensors", "mujoco"):
    sys.modules[name] = None  # any import of them fails
from client.client import PlannerClient

with PlannerClient(sys.argv[1], model="tiny-point", timeout=30, retries=0) as planner:
    local = planner.inverse_dynamics()
print(json.dumps(local.act([[1.0, 2.0], [15.0, 3.0]], [[2.0, 2.5], [14.0, 9.0]]).tolist()))
"""


def test_the_client_fetches_and_acts_without_torch_or_scipy(planners, server):
    """The controller's path imports neither PyTorch nor SciPy (``erf`` is the invdyn module's own)."""
    run = subprocess.run(
        [sys.executable, "-c", CONTROLLER, f"127.0.0.1:{server.port}"], cwd=ROOT, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    actions = np.asarray(json.loads(run.stdout.splitlines()[-1]))
    expected = planners["tiny-point"].act([[1.0, 2.0], [15.0, 3.0]], [[2.0, 2.5], [14.0, 9.0]])
    np.testing.assert_allclose(actions, expected, atol=1e-5)


def test_the_default_tiny_model_serves_its_inverse_dynamics_too(tmp_path):
    """The conftest model (its head as initialised) through a server of its own: the plain path, one model."""
    build_model_dir(tmp_path, name="tiny")
    running = start_server(tmp_path)
    try:
        with PlannerClient(f"127.0.0.1:{running.port}", timeout=30, retries=0) as only:
            local = only.inverse_dynamics()
            states, targets = np.array([[3.0, 4.0]]), np.array([[4.0, 4.5]])
            np.testing.assert_allclose(local.act(states, targets), only.act(states, targets), atol=1e-6)
    finally:
        running.stop(grace=0)

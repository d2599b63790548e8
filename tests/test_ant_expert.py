"""The ant expert: SAC's pieces against hand-checkable references, a short real run on online-ant-xy (the
losses fall, a stopped run resumes bit for bit), the export's hashes, and the committed run's policy walking
along the commanded direction."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import distributions as D

from compdiffuser.expert import ant
from compdiffuser.expert.sac import SAC, CriticEnsemble, SACConfig, SquashedGaussianActor

# Small networks for fast runs. Without the entropy term in the backup, the critic's targets are the rewards'
# returns alone, so its loss on a short run measures the fit (with it, the targets move with the temperature,
# which falls from 1 over the first updates); the term itself has its own test (test_the_backup_carries_...).
SMALL = SACConfig(hidden=(64, 64), batch_size=64, backup_entropy=False)
RUN_DIR = Path(__file__).resolve().parent.parent / "training-state" / "ant-expert"
SHIPPED = Path(__file__).resolve().parent.parent / "experts" / "online-ant-xy" / "v1"


def test_squashed_log_prob_is_the_tanh_transformed_gaussian():
    actor = SquashedGaussianActor(5, 3, SMALL)
    obs = torch.randn(16, 5)
    action, log_prob = actor.sample(obs, torch.Generator().manual_seed(0))
    mean, log_std = actor(obs)
    reference = D.TransformedDistribution(D.Normal(mean, log_std.exp()), [D.TanhTransform(cache_size=1)])
    expected = reference.log_prob(action.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    assert action.abs().max() < 1
    torch.testing.assert_close(log_prob, expected, atol=2e-3, rtol=1e-4)


def test_critic_ensemble_is_independent_mlps():
    critic = CriticEnsemble(4, 2, SMALL)
    obs, act = torch.randn(7, 4), torch.randn(7, 2)
    q = critic(obs, act)
    assert q.shape == (2, 7)
    x = torch.cat([obs, act], -1)
    width = SMALL.hidden[0]
    for m in range(2):
        h = x @ critic.first[:, m * width : (m + 1) * width] + critic.first_bias[m * width : (m + 1) * width]
        for w, b in zip(critic.rest, critic.rest_bias, strict=True):
            h = torch.nn.functional.gelu(h, approximate="tanh") @ w[m] + b[m, 0]
        torch.testing.assert_close(q[m], h.squeeze(-1))


def test_the_backup_carries_the_entropy_term_as_ogbench_s_does():
    """OGBench's critic target: r + γ·m·(min Q'(s', a') − α·log π(a'|s')), a' drawn from the actor at s'."""
    torch.manual_seed(0)
    batch = {
        "observations": torch.randn(32, 6),
        "actions": torch.rand(32, 2) * 2 - 1,
        "rewards": torch.randn(32),
        "masks": (torch.rand(32) > 0.2).float(),
        "next_observations": torch.randn(32, 6),
    }
    for backup_entropy in (True, False):
        sac = SAC(6, 2, SACConfig(hidden=(16, 16), batch_size=32, backup_entropy=backup_entropy), seed=0)
        with torch.no_grad():
            sac.log_temperature.fill_(math.log(0.3))  # a temperature the term visibly moves
            loss = sac.losses(batch, torch.Generator().manual_seed(5))["critic_loss"]
            next_action, next_log_prob = sac.actor.sample(batch["next_observations"], torch.Generator().manual_seed(5))
            next_q = sac.target_critic(batch["next_observations"], next_action).min(0).values
            if backup_entropy:
                next_q = next_q - 0.3 * next_log_prob
            target = batch["rewards"] + 0.99 * batch["masks"] * next_q
            expected = (sac.critic(batch["observations"], batch["actions"]) - target).square().mean()
        assert torch.allclose(loss, expected, rtol=1e-5), (backup_entropy, loss, expected)


def test_one_update_steps_the_targets_by_tau_and_lowers_the_temperature_when_entropy_is_high():
    sac = SAC(6, 2, SMALL, seed=0)
    batch = {
        "observations": torch.randn(64, 6),
        "actions": torch.rand(64, 2) * 2 - 1,
        "next_observations": torch.randn(64, 6),
        "rewards": torch.randn(64),
        "masks": torch.ones(64),
    }
    before = [w.detach().clone() for w in sac.target_critic.weights()]
    out = sac.update(batch, torch.Generator().manual_seed(0))
    for old, target, online in zip(before, sac.target_critic.weights(), sac.critic.weights(), strict=True):
        torch.testing.assert_close(target, old + SMALL.tau * (online - old))
    # a fresh actor's entropy is far above the target -0.5 |A|, so the temperature must fall
    assert out["entropy"] > sac.target_entropy and out["temperature"] < SMALL.init_temperature


def _short_run(run_dir: Path, steps: int) -> ant.ExpertRun:
    config = ant.RunConfig(steps=steps, seed_steps=1000, replay_size=5000, checkpoint_every=1000, eval_every=10**9)
    run = ant.ExpertRun(run_dir, config, SMALL, threads=torch.get_num_threads())
    run.train(progress=False)
    return run


def test_a_short_run_learns_and_a_stopped_run_resumes_exactly(tmp_path):
    straight = _short_run(tmp_path / "straight", 2500)
    _short_run(tmp_path / "split", 1200)  # stops at the end of its second episode (step 2000)
    resumed = _short_run(tmp_path / "split", 2500)
    assert straight.step == resumed.step == 3000
    for key, value in straight.agent.state_dict().items():
        assert torch.equal(value, resumed.agent.state_dict()[key]), key
    with open(tmp_path / "straight" / ant.LOG_FILE) as handle:
        rows = [line.split(",") for line in handle.read().splitlines()]
    column = rows[0].index("critic_loss")
    losses = [float(r[column]) for r in rows[1:] if r[column]]
    assert losses[-1] < 0.5 * losses[0], losses  # the critic fits the seed data's returns
    shards = sorted((tmp_path / "split" / ant.REPLAY_DIR).glob("*.npz"))
    assert [p.name for p in shards] == ["0000000.npz", "0001000.npz", "0002000.npz"]


def test_export_records_hashes_and_refuses_a_changed_file(tmp_path):
    _short_run(tmp_path / "run", 1000)
    manifest = ant.export_expert(tmp_path / "run", tmp_path / "expert", card="card\n")
    assert manifest["steps"] == 1000 and set(manifest["files"]) == {ant.ACTOR_FILE, ant.CARD_FILE}
    actor = ant.load_expert(tmp_path / "expert")
    obs = torch.randn(3, ant.OBS_DIM)
    _, original = ant.checkpoint_actor(tmp_path / "run")
    torch.testing.assert_close(actor.act(obs, deterministic=True), original.act(obs, deterministic=True))
    (tmp_path / "expert" / ant.CARD_FILE).write_text("edited\n")
    with pytest.raises(ValueError, match="sha256"):
        ant.load_expert(tmp_path / "expert")


def test_the_shipped_expert_walks_along_the_commanded_direction():
    """The shipped expert's mean action moves the ant along z at about its card's speed (1.35 units/s over 50
    episodes; random actions move it about 0). Two seeded episodes here: on another machine the matmuls may
    round differently and a contact-rich rollout then parts from this one, so the bound leaves room for a fall
    late in an episode (a fallen episode ends and counts its distance so far)."""
    actor = ant.load_expert(SHIPPED)
    summary = ant.evaluate(actor, episodes=2, seed=123)
    assert summary["speed_along_z"] > 0.8, summary  # units per second of simulated time


def test_the_committed_run_is_the_shipped_expert():
    """The run's last checkpoint is what was exported: the same actor weights."""
    _, actor = ant.checkpoint_actor(RUN_DIR)
    shipped = ant.load_expert(SHIPPED)
    mine, theirs = actor.state_dict(), shipped.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


def test_evaluate_measures_speed_along_z():
    """A policy that does nothing gets a return near 0 (the ant settles where it is)."""

    class Still:
        @staticmethod
        def act(obs, deterministic=True):
            return torch.zeros(1, ant.ACTION_DIM)

    summary = ant.evaluate(Still(), episodes=1, seed=0)
    assert abs(summary["mean_return"]) < 0.5 and math.isclose(summary["speed_along_z"], summary["mean_return"] / 100)
    assert np.isfinite(summary["std_return"])

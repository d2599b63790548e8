"""OGBench's ant locomotion expert, rebuilt: SAC on ``online-ant-xy`` (walk along a commanded direction).

OGBench generates its antmaze datasets with an ant that was trained to walk in a given xy direction: the
``online-ant-v0`` env inside its ``GymXYWrapper``, whose observation is the ant's 27-d state without its xy
position followed by a unit direction ``z`` (resampled every 100 steps), and whose reward is the step's xy
displacement along ``z``. OGBench ships the env and the wrapper, not the trained expert; this module trains
one with OGBench's settings (``SACConfig``, docs/ANTMAZE.md), checks it and exports it.

    python -m compdiffuser.expert.ant train --run-dir training-state/ant-expert        # resumable, hours
    python -m compdiffuser.expert.ant evaluate --expert experts/online-ant-xy/v1      # 50 episodes + figure
    python -m compdiffuser.expert.ant export --run-dir training-state/ant-expert --out experts/online-ant-xy/v1

The run is seeded and resumes exactly: it checkpoints only between episodes, every episode seeds the env
and NumPy's global RNG (which the wrapper draws ``z`` from) from ``(seed, episode)``, acting draws from a
generator seeded the same way, and the update's generator is saved with the weights. The replay buffer is
saved in shards of whole episodes, each written once (``replay/<first step>.npz``), and rebuilt on resume.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from compdiffuser.checkpoint import optimizer_tensors, restore_optimizer, sha256_file
from compdiffuser.expert.sac import SAC, SACConfig, SquashedGaussianActor
from compdiffuser.runtime import available_cpus

ENV_ID = "online-ant-v0"
OBS_DIM = 29  # qpos[2:] (13) + qvel (14) + the unit direction (2)
ACTION_DIM = 8
EPISODE_STEPS = 1000  # online-ant-v0's time limit
DIRECTION_STEPS = 100  # GymXYWrapper's resample interval
STATE_FILE = "state.safetensors"
LOG_FILE = "train_log.csv"
EVAL_FILE = "eval_log.csv"
REPLAY_DIR = "replay"


@dataclass(frozen=True)
class RunConfig:
    """What a run does besides the SAC update: OGBench's ``main_sac.py`` defaults, plus our cadences."""

    steps: int = 400_000
    seed_steps: int = 10_000  # uniform random actions before the first update
    replay_size: int = 1_000_000
    seed: int = 0
    checkpoint_every: int = 10_000  # env steps; a checkpoint waits for the episode to end
    eval_every: int = 50_000
    eval_episodes: int = 5

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def episode_seed(seed: int, episode: int, stream: int = 0) -> int:
    """A 32-bit seed for one episode of one stream (0 training, 1 evaluation), independent of the others."""
    return int(np.random.SeedSequence([seed, stream, episode]).generate_state(1)[0])


def make_env():
    """``GymXYWrapper(online-ant-v0)``, exactly as OGBench trains its ant expert."""
    import gymnasium
    import ogbench.online_locomotion  # noqa: F401  (registers online-ant-v0)
    from ogbench.online_locomotion.wrappers import GymXYWrapper

    return GymXYWrapper(gymnasium.make(ENV_ID))


def reset(env, seed: int) -> np.ndarray:
    """Seed NumPy's global RNG (the wrapper's directions) and the env's own (the reset noise), then reset."""
    np.random.seed(seed)
    obs, _ = env.reset(seed=seed)
    return obs.astype(np.float32)


class Replay:
    """A ring of transitions in float32 NumPy arrays; ``sample`` draws uniform indices from a torch generator."""

    def __init__(self, capacity: int, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM):
        self.capacity, self.size, self.pointer = capacity, 0, 0
        self.observations = np.zeros((capacity, obs_dim), np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.masks = np.zeros(capacity, np.float32)

    def add(self, obs, action, reward, next_obs, terminated: bool) -> None:
        i = self.pointer
        self.observations[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_observations[i], self.masks[i] = next_obs, 0.0 if terminated else 1.0
        self.pointer = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        index = torch.randint(self.size, (batch_size,), generator=generator).numpy()
        return {
            "observations": torch.from_numpy(self.observations[index]),
            "actions": torch.from_numpy(self.actions[index]),
            "rewards": torch.from_numpy(self.rewards[index]),
            "next_observations": torch.from_numpy(self.next_observations[index]),
            "masks": torch.from_numpy(self.masks[index]),
        }


class EpisodeRecord:
    """One episode as the shard stores it: ``T + 1`` observations, ``T`` actions, rewards and terminal flags."""

    def __init__(self, first_obs: np.ndarray):
        self.observations, self.actions, self.rewards, self.terminals = [first_obs], [], [], []

    def step(self, action, reward, next_obs, terminated) -> None:
        self.actions.append(action)
        self.rewards.append(reward)
        self.observations.append(next_obs)
        self.terminals.append(terminated)


def write_shard(path: Path, episodes: list[EpisodeRecord]) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        observations=np.concatenate([np.asarray(e.observations, np.float32) for e in episodes]),
        actions=np.concatenate([np.asarray(e.actions, np.float32) for e in episodes]),
        rewards=np.concatenate([np.asarray(e.rewards, np.float32) for e in episodes]),
        terminals=np.concatenate([np.asarray(e.terminals, bool) for e in episodes]),
        lengths=np.array([len(e.actions) for e in episodes], np.int64),
    )
    os.replace(tmp, path)


def read_shard_into(path: Path, replay: Replay) -> int:
    """Add a shard's transitions to the replay in order; returns how many."""
    with np.load(path) as shard:
        obs, actions, rewards, terminals = shard["observations"], shard["actions"], shard["rewards"], shard["terminals"]
        start_obs = start_step = 0
        for length in shard["lengths"]:
            for t in range(length):
                s = start_step + t
                replay.add(obs[start_obs + t], actions[s], rewards[s], obs[start_obs + t + 1], terminals[s])
            start_obs += length + 1
            start_step += length
    return int(start_step)


class ExpertRun:
    """A resumable SAC run on online-ant-xy: environment loop, replay shards, checkpoints, logs."""

    def __init__(
        self, run_dir: Path, run: RunConfig | None = None, sac: SACConfig | None = None, threads: int | None = None
    ):
        self.run_dir = Path(run_dir)
        self.threads = threads or available_cpus()
        self.run_config, self.sac_config = run or RunConfig(), sac or SACConfig(bf16=True)
        self.agent = SAC(OBS_DIM, ACTION_DIM, self.sac_config, seed=self.run_config.seed)
        self.update_generator = torch.Generator().manual_seed(self.run_config.seed + 1)
        self.replay = Replay(self.run_config.replay_size)
        self.step = self.episode = self.updates = 0
        self.seconds = 0.0
        self.pending: list[EpisodeRecord] = []  # episodes since the last shard
        self.shard_start = 0
        self.env = make_env()
        self.stop_requested = False
        self.last = {}

    # ------------------------------------------------------------------ checkpoint
    def save(self) -> None:
        replay_dir = self.run_dir / REPLAY_DIR
        replay_dir.mkdir(parents=True, exist_ok=True)
        if self.pending:
            write_shard(replay_dir / f"{self.shard_start:07d}.npz", self.pending)
            self.pending, self.shard_start = [], self.step
        tensors = {f"agent.{k}": v.detach().clone() for k, v in self.agent.state_dict().items()}
        optim_tensors, optim_groups = optimizer_tensors(self.agent.optimizer, "optim")
        tensors.update(optim_tensors)
        tensors["rng.update"] = self.update_generator.get_state()
        meta = {
            "step": self.step,
            "episode": self.episode,
            "updates": self.updates,
            "seconds": self.seconds,
            "run": self.run_config.as_dict(),
            "sac": self.sac_config.as_dict(),
            "optim_groups": optim_groups,
        }
        tmp = self.run_dir / (STATE_FILE + ".tmp")
        save_file(tensors, str(tmp), metadata={"expert_run": json.dumps(meta)})
        os.replace(tmp, self.run_dir / STATE_FILE)

    def load(self) -> bool:
        path = self.run_dir / STATE_FILE
        if not path.exists():
            return False
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads(handle.metadata()["expert_run"])
        saved_sac = SACConfig.from_dict(meta["sac"])
        if saved_sac != self.sac_config:
            raise SystemExit(f"{path}: written with SAC settings {saved_sac}, this run has {self.sac_config}")
        fixed = ("seed_steps", "replay_size", "seed")
        if any(meta["run"][k] != getattr(self.run_config, k) for k in fixed):
            raise SystemExit(f"{path}: written with {meta['run']}; only steps and cadences may change on resume")
        tensors = load_file(str(path))
        self.agent.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("agent.")})
        restore_optimizer(self.agent.optimizer, tensors, "optim", meta["optim_groups"])
        self.update_generator.set_state(tensors["rng.update"])
        self.step, self.episode, self.updates = meta["step"], meta["episode"], meta["updates"]
        self.seconds = meta["seconds"]
        restored = sum(read_shard_into(p, self.replay) for p in sorted((self.run_dir / REPLAY_DIR).glob("*.npz")))
        if restored != self.step:
            raise SystemExit(f"{self.run_dir / REPLAY_DIR}: shards hold {restored} transitions, checkpoint {self.step}")
        self.shard_start = self.step
        return True

    # ------------------------------------------------------------------ loop
    def _act(self, obs: np.ndarray, rng: np.random.Generator, generator: torch.Generator) -> np.ndarray:
        if self.step < self.run_config.seed_steps:
            return rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)
        return self.agent.actor.act(torch.from_numpy(obs)[None], generator)[0].numpy()

    def run_episode(self) -> dict:
        seed = episode_seed(self.run_config.seed, self.episode)
        rng, generator = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        obs = reset(self.env, seed)
        record, ret, losses = EpisodeRecord(obs), 0.0, {}
        for _ in range(EPISODE_STEPS):
            action = self._act(obs, rng, generator)
            next_obs, reward, terminated, truncated, _ = self.env.step(action)
            next_obs = next_obs.astype(np.float32)
            self.replay.add(obs, action, reward, next_obs, terminated)
            record.step(action, reward, next_obs, terminated)
            self.step += 1
            ret += reward
            if self.step >= self.run_config.seed_steps:
                batch = self.replay.sample(self.sac_config.batch_size, self.update_generator)
                losses = self.agent.update(batch, self.update_generator)
                self.updates += 1
            obs = next_obs
            if terminated or truncated:
                break
        self.pending.append(record)
        self.episode += 1
        return {"return": ret, "length": len(record.actions), "terminated": bool(record.terminals[-1]), **losses}

    def train(self, time_budget_s: float | None = None, progress: bool = True) -> bool:
        """Run until ``steps`` (True) or the time budget / a SIGTERM (False), checkpointing between episodes.

        Episodes are never cut short, so the run ends at the first episode end at or after ``steps`` and a
        run resumed with more steps continues exactly as one that was asked for them from the start.
        """
        torch.set_num_threads(self.threads)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resumed = self.load()
        started = time.monotonic()
        next_checkpoint = _next_multiple(self.step, self.run_config.checkpoint_every)
        next_eval = _next_multiple(self.step, self.run_config.eval_every)

        def request_stop(signum, frame):
            self.stop_requested = True

        previous = {s: signal.signal(s, request_stop) for s in (signal.SIGTERM, signal.SIGINT)}
        say = print if progress else (lambda *a, **k: None)
        say(f"{'resumed at' if resumed else 'starting'} step {self.step:,} of {self.run_config.steps:,}", flush=True)
        try:
            while self.step < self.run_config.steps:
                t0, s0 = time.monotonic(), self.step
                info = self.run_episode()
                elapsed = time.monotonic() - t0
                self.seconds += elapsed
                self._log(info, (self.step - s0) / max(elapsed, 1e-9))
                say(self._line(info, (self.step - s0) / max(elapsed, 1e-9)), flush=True)
                if self.step >= next_eval or self.step >= self.run_config.steps:
                    self._eval_log(evaluate(self.agent.actor, self.run_config.eval_episodes, self.run_config.seed))
                    next_eval += self.run_config.eval_every
                over = time_budget_s is not None and time.monotonic() - started > time_budget_s
                if self.step >= next_checkpoint or self.step >= self.run_config.steps or over or self.stop_requested:
                    self.save()
                    next_checkpoint = _next_multiple(self.step, self.run_config.checkpoint_every)
                if over or self.stop_requested:
                    say(f"stopped at step {self.step:,}; the same command resumes", flush=True)
                    return False
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        return True

    def _line(self, info: dict, steps_per_s: float) -> str:
        extra = "".join(f" {k} {info[k]:.3g}" for k in ("critic_loss", "q", "temperature") if k in info)
        return (
            f"step {self.step:,} ep {self.episode} return {info['return']:.1f} len {info['length']}"
            f"{extra} {steps_per_s:.1f} steps/s"
        )

    def _log(self, info: dict, steps_per_s: float) -> None:
        fields = ["step", "episode", "return", "length", "terminated", "critic_loss", "actor_loss",
                  "temperature_loss", "entropy", "q", "temperature", "steps_per_s", "seconds"]  # fmt: skip
        row = {**info, "step": self.step, "episode": self.episode, "steps_per_s": steps_per_s, "seconds": self.seconds}
        _append_csv(self.run_dir / LOG_FILE, fields, row)

    def _eval_log(self, summary: dict) -> None:
        fields = ["step", "episodes", "mean_return", "std_return", "speed_along_z", "falls"]
        _append_csv(self.run_dir / EVAL_FILE, fields, {"step": self.step, **summary})


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


def _append_csv(path: Path, fields: list[str], row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items() if k in fields})


def evaluate(actor: SquashedGaussianActor, episodes: int, seed: int = 0, env=None) -> dict:
    """OGBench's check of the expert: deterministic episodes (temperature 0) on online-ant-xy.

    Returns the mean and std of the return (the displacement along the commanded directions over the
    episode), the mean speed along the direction in units per second of simulated time, and how many
    episodes ended early because the ant fell (the env's unhealthy termination).
    """
    env = env or make_env()
    dt = env.unwrapped.dt
    returns, speeds, falls = [], [], 0
    for episode in range(episodes):
        obs = reset(env, episode_seed(seed, episode, stream=1))
        total, steps = 0.0, 0
        for _ in range(EPISODE_STEPS):
            action = actor.act(torch.from_numpy(obs)[None], deterministic=True)[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            obs = obs.astype(np.float32)
            total, steps = total + reward, steps + 1
            if terminated or truncated:
                falls += int(terminated)
                break
        returns.append(total)
        speeds.append(total / (steps * dt))
    return {
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "speed_along_z": float(np.mean(speeds)),
        "falls": falls,
    }


def direction_paths(actor, directions: int = 8, steps: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The xy paths of deterministic episodes that hold one commanded direction each (evenly spaced angles):
    ``(directions, 2)`` unit directions and ``(directions, steps + 1, 2)`` paths from the origin."""
    env = make_env()
    angles = 2 * np.pi * np.arange(directions) / directions
    units = np.stack([np.cos(angles), np.sin(angles)], 1)
    paths = []
    for index, unit in enumerate(units):
        reset(env, episode_seed(seed, index, stream=2))
        env.resample_interval = 10**9  # hold the direction for the whole episode
        env.z = unit
        obs = np.concatenate([env.unwrapped._get_obs(), unit]).astype(np.float32)
        path = [env.unwrapped.data.qpos[:2].copy()]
        for _ in range(steps):
            action = actor.act(torch.from_numpy(obs)[None], deterministic=True)[0].numpy()
            obs, _, terminated, _, _ = env.step(action)
            obs = obs.astype(np.float32)
            path.append(env.unwrapped.data.qpos[:2].copy())
            if terminated:
                break
        path += [path[-1]] * (steps + 1 - len(path))  # a fallen ant stays where it fell
        paths.append(np.asarray(path))
    env.close()
    return units, np.stack(paths) - np.stack(paths)[:, :1]


def plot_direction_paths(units: np.ndarray, paths: np.ndarray, out: Path, title: str) -> None:
    """Each held direction's path from the origin, with the commanded direction as a dashed ray."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    reach = max(float(np.abs(paths).max()), 1.0) * 1.1
    for index, (unit, path) in enumerate(zip(units, paths, strict=True)):
        color = plt.cm.hsv(index / len(units))
        ax.plot([0, unit[0] * reach], [0, unit[1] * reach], "--", color=color, linewidth=0.8, alpha=0.6)
        ax.plot(path[:, 0], path[:, 1], color=color, linewidth=1.6)
        ax.plot(*path[-1], "o", color=color, markersize=4)
    ax.set_xlim(-reach, reach)
    ax.set_ylim(-reach, reach)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


ACTOR_FILE = "actor.safetensors"
MANIFEST_FILE = "manifest.json"
CARD_FILE = "card.md"
EXPERT_FORMAT = 1


def checkpoint_actor(run_dir: Path) -> tuple[dict, SquashedGaussianActor]:
    """A run's checkpoint metadata and its current actor, without an env or a replay."""
    path = Path(run_dir) / STATE_FILE
    with safe_open(str(path), framework="pt") as handle:
        meta = json.loads(handle.metadata()["expert_run"])
    actor = SquashedGaussianActor(OBS_DIM, ACTION_DIM, SACConfig.from_dict(meta["sac"]))
    prefix = "agent.actor."
    actor.load_state_dict({k[len(prefix) :]: v for k, v in load_file(str(path)).items() if k.startswith(prefix)})
    return meta, actor.eval().requires_grad_(False)


def export_expert(run_dir: Path, out: Path, evaluation: dict | None = None, card: str = "") -> dict:
    """Write the run's actor (the only part the datasets need) and ``card`` into ``out``, and a manifest of
    its settings, the run's counters, ``evaluation`` and the sha256 of every file in ``out``."""
    meta, actor = checkpoint_actor(run_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in actor.state_dict().items()}, str(out / ACTOR_FILE))
    (out / CARD_FILE).write_text(card)
    manifest = {
        "format": EXPERT_FORMAT,
        "env": "online-ant-xy (GymXYWrapper(online-ant-v0))",
        "observation": "qpos[2:] (13) + qvel (14) + unit direction (2)",
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "sac": meta["sac"],
        "run": meta["run"],
        "steps": meta["step"],
        "updates": meta["updates"],
        "episodes": meta["episode"],
        "train_seconds": meta["seconds"],
        "evaluation": evaluation or {},
        "files": {p.name: sha256_file(p) for p in sorted(out.iterdir()) if p.is_file() and p.name != MANIFEST_FILE},
    }
    (out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_expert(directory: Path) -> SquashedGaussianActor:
    """The exported actor, after checking every file against the manifest's hashes."""
    directory = Path(directory)
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    if manifest.get("format") != EXPERT_FORMAT:
        raise ValueError(f"{directory / MANIFEST_FILE}: expected format {EXPERT_FORMAT}, got {manifest.get('format')}")
    for name, digest in manifest["files"].items():
        if sha256_file(directory / name) != digest:
            raise ValueError(f"{directory / name}: sha256 does not match {directory / MANIFEST_FILE}")
    actor = SquashedGaussianActor(manifest["obs_dim"], manifest["action_dim"], SACConfig.from_dict(manifest["sac"]))
    actor.load_state_dict(load_file(str(directory / ACTOR_FILE)))
    return actor.eval().requires_grad_(False)


def _card(meta: dict, summary: dict) -> str:
    hours, seed_steps = meta["seconds"] / 3600, meta["run"]["seed_steps"]
    return f"""# online-ant-xy expert (SAC)

OGBench's ant locomotion expert, rebuilt: SAC on `GymXYWrapper(online-ant-v0)` with OGBench's settings
(`compdiffuser/expert/sac.py`, docs/ANTMAZE.md), trained by `python -m compdiffuser.expert.ant train`.
The antmaze stitch datasets are generated with it (`python -m compdiffuser.antmaze generate`).

| | |
|---|---|
| env steps | {meta["step"]:,} ({meta["episode"]:,} episodes) |
| updates | {meta["updates"]:,} (batch {meta["sac"]["batch_size"]}, one per env step after the first {seed_steps:,}) |
| bfloat16 matmuls | {meta["sac"]["bf16"]} |
| wall time of the run | {hours:.1f} h on this project's 2-core machine (its own log: `train_log.csv`) |
| evaluation | {summary["episodes"]} deterministic episodes of 1,000 steps, seeds from `episode_seed(0, i, stream=1)` |
| mean return (displacement along z) | {summary["mean_return"]:.1f} ± {summary["std_return"]:.1f} |
| speed along the commanded direction | {summary["speed_along_z"]:.2f} units/s of simulated time |
| episodes ended by a fall | {summary["falls"]} |

Reproduce the evaluation: `python -m compdiffuser.expert.ant evaluate --expert THIS_DIR --episodes
{summary["episodes"]} --figure paths.png` (`paths.png`: the xy paths of 8 held directions, 300 steps each).
"""


def _export(run_dir: Path, out: Path, episodes: int) -> int:
    meta, actor = checkpoint_actor(run_dir)
    summary = evaluate(actor, episodes)
    plot_direction_paths(*direction_paths(actor), out / "paths.png", f"ant expert, {meta['step']:,} steps")
    manifest = export_expert(run_dir, out, summary, _card(meta, summary))
    print(json.dumps(manifest["evaluation"], indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.expert.ant", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train (or resume) the SAC expert")
    train.add_argument("--run-dir", type=Path, required=True)
    train.add_argument("--steps", type=int, default=RunConfig.steps)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--time-budget-minutes", type=float, default=None)
    train.add_argument("--fp32", action="store_true", help="no bfloat16 autocast (the default uses it)")
    train.add_argument("--threads", type=int, default=None, help="torch threads (default: the CPUs this may use)")
    check = sub.add_parser("evaluate", help="OGBench's check: deterministic episodes, return, speed along z")
    source = check.add_mutually_exclusive_group(required=True)
    source.add_argument("--run-dir", type=Path, help="a run's current checkpoint")
    source.add_argument("--expert", type=Path, help="an exported expert")
    check.add_argument("--episodes", type=int, default=50)
    check.add_argument("--figure", type=Path, default=None, help="also draw the paths of 8 held directions")
    export = sub.add_parser("export", help="evaluate a run's actor and write it with its card and manifest")
    export.add_argument("--run-dir", type=Path, required=True)
    export.add_argument("--out", type=Path, required=True)
    export.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args(argv)
    if args.command == "evaluate":
        actor = load_expert(args.expert) if args.expert else checkpoint_actor(args.run_dir)[1]
        print(json.dumps(evaluate(actor, args.episodes), indent=2))
        if args.figure:
            plot_direction_paths(*direction_paths(actor), args.figure, f"{args.expert or args.run_dir}")
        return 0
    if args.command == "export":
        return _export(args.run_dir, args.out, args.episodes)
    if args.command == "train":
        config = RunConfig(steps=args.steps, seed=args.seed)
        run = ExpertRun(args.run_dir, config, SACConfig(bf16=not args.fp32), threads=args.threads)
        budget = None if args.time_budget_minutes is None else args.time_budget_minutes * 60
        return 0 if run.train(budget) else 3
    return 2


if __name__ == "__main__":
    sys.exit(main())

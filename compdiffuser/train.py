"""Train a planner (chunk denoiser or monolithic baseline) and its inverse dynamics, then export a model dir.

    python -m compdiffuser.train --config configs/pointmaze-medium-stitch.toml

Progress goes to a tqdm bar and to ``<run-dir>/train_log.csv``. The run directory holds one resumable
checkpoint (``state.safetensors``: weights, EMA, optimizer moments, RNG states, counters in its metadata);
running the same command again continues from it. ``--time-budget-minutes`` stops cleanly after that much
training so a long run can be split over several sessions. When both phases are done the EMA planner and
the inverse dynamics are exported to ``<models-dir>/<name>/<version>/``.

Data-parallel over several processes: ``torchrun --nproc-per-node N -m compdiffuser.train --config ...``
(``compdiffuser.distributed``): the global batch stays the config's, rank 0 alone writes the checkpoint,
the log and the export, and the run resumes exactly as a single-process one does.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from compdiffuser import data as datasets
from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import code_commit, load_networks, optimizer_tensors, restore_optimizer, write_model_dir
from compdiffuser.config import PhaseConfig, TrainConfig, load_config
from compdiffuser.diffusion import NoiseSchedule
from compdiffuser.distributed import DataParallel, threads_per_process
from compdiffuser.envs import ensure_dataset, get_env
from compdiffuser.networks import InverseDynamics, count_parameters
from compdiffuser.windows import InverseDynamicsPairs, LookaheadPairs, Normalizer, TrajectoryWindows, WindowGeometry

STATE_FILE = "state.safetensors"
LOG_FILE = "train_log.csv"
# Config fields that may change between a checkpoint and its resumption: none of them alters what was trained
# before it (a learning-rate schedule may change only where it has not yet begun: _check_schedules).
SCHEDULE_FIELDS = {"decay_from", "final_learning_rate"}
RESUMABLE_CHANGES = {
    "version": True,  # a longer continuation of a run is exported as a new version
    "threads": True,
    "planning": True,
    "planner": {"steps", "log_every", "checkpoint_every", *SCHEDULE_FIELDS},
    "invdyn": {"steps", "log_every", "checkpoint_every", *SCHEDULE_FIELDS},
}


def _check_schedules(saved: TrainConfig, config: TrainConfig, steps: dict[str, int], path: Path) -> None:
    """A changed learning-rate schedule (or step count under a decay) is refused once the checkpoint is past the
    step where the old or the new schedule first differs from the constant rate."""
    for phase in ("planner", "invdyn"):
        old, new = getattr(saved, phase), getattr(config, phase)
        moved = old.decay_from is not None and old.steps != new.steps  # a decay ends at the last step
        if old.model_dump(include=SCHEDULE_FIELDS) == new.model_dump(include=SCHEDULE_FIELDS) and not moved:
            continue
        starts = [c.decay_from for c in (old, new) if c.decay_from is not None]
        if starts and steps[phase] > min(starts):
            raise SystemExit(
                f"{path}: {phase}'s learning-rate schedule changed, but the checkpoint is at step {steps[phase]}, "
                f"past the decay's start ({min(starts)}); use --fresh or another --run-dir"
            )


def _prefixed(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}


def _unprefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}


def _rate_text(phase: PhaseConfig) -> str:
    """A card's words for a phase's learning rate and its decay."""
    decay = (
        ""
        if phase.decay_from is None
        else f", from step {phase.decay_from:,} a half cosine to {phase.final_learning_rate:g}"
    )
    return f", learning rate {phase.learning_rate:g}{decay}"


def _generate_command(config: TrainConfig) -> str:
    d = config.data
    episodes = f" --episodes {d.episodes}" if d.episodes is not None else ""
    out = f" --out {d.path}" if d.path is not None else ""
    return f"{get_env(d.env).generate_command(d)}{episodes}{out}"


class Trainer:
    """Both training phases, the resumable checkpoint and the export."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path,
        progress: bool = True,
        config_text: str | None = None,
        parallel: DataParallel | None = None,
        device: str | None = None,
    ):
        """``device``: where the networks train (``cpu``, ``cuda``, ``cuda:N``, ``auto``; under torchrun each
        process takes its local rank's GPU, ``compdiffuser.distributed.device_for``). Batches, noise and
        conditions are drawn on the CPU from the same generators whatever the device, and checkpoints and
        exports hold CPU tensors, so a run can be resumed or served on either. Default: ``cpu``. An explicit
        ``parallel`` brings its own device, so giving ``device`` too is refused (one of them would be ignored)."""
        if parallel is not None and device is not None:
            raise ValueError(
                f"Trainer: expected either device or parallel, got both (device={device!r}, and a parallel on "
                f"{parallel.device}); a DataParallel brings its own device: DataParallel.from_environment(device)"
            )
        self.parallel = DataParallel.from_environment(device or "cpu") if parallel is None else parallel
        self.device = self.parallel.device
        self.config, self.run_dir, self.progress = config, run_dir, progress and self.parallel.is_main
        self.config_text = config_text  # the TOML as written, exported beside the model
        # Processes on one machine share its CPUs: each takes its part unless the config says otherwise.
        torch.set_num_threads(config.threads or threads_per_process(self.parallel.local_world_size))
        self._load_data()
        self._build_networks()
        # What the training steps call: DistributedDataParallel wrappers under torchrun, else the modules.
        self._planner_net = self.parallel.wrap(self.model)
        self._invdyn_net = self.parallel.wrap(self.invdyn)
        self._planner_rows = self.parallel.share(config.planner.batch_size, "planner.batch_size")
        self._invdyn_rows = self.parallel.share(config.invdyn.batch_size, "invdyn.batch_size")
        # One generator per phase, so a resumed phase draws exactly what an uninterrupted one would.
        self.generator = torch.Generator().manual_seed(config.seed + 1)
        self.invdyn_generator = torch.Generator().manual_seed(config.seed + 2)
        self.planner_step = 0
        self.invdyn_step = 0
        self.seconds = {"planner": 0.0, "invdyn": 0.0}
        self.code_commits = [code_commit()]  # the commit each run (start, then every resume) trained with
        self.hardware = [self._hardware()]  # and what it trained on
        self._stop_requested = False
        self.run_dir.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ data and networks
    def _load_data(self) -> None:
        """The dataset's episodes as training windows and inverse-dynamics pairs, and their normalizers."""
        config = self.config
        self.dataset_path = config.data.path or get_env(config.data.env).dataset_path(config.data)
        arrays = self._dataset()
        observations = whole = datasets.split_episodes(arrays, "observations")
        self.observation_dim = arrays["observations"].shape[1]
        self.state_indices = config.data.state_indices()
        if self.state_indices is not None:  # manipulation: the planned state is a few fields of the observation
            if max(self.state_indices) >= self.observation_dim:
                raise ValueError(
                    f"data.state: expected fields of a {self.observation_dim}-d observation, got indices "
                    f"{self.state_indices} ({self.dataset_path})"
                )
            observations = [episode[:, self.state_indices] for episode in observations]
        actions = datasets.split_episodes(arrays, "actions")
        self.normalizer = Normalizer.fit(np.concatenate(observations))  # terminal rows dropped (method.md §1.2)
        self.episodes = len(observations)
        g = config.geometry
        self.geometry = WindowGeometry(g.horizon, g.overlap, g.stride, g.pad)
        self.windows = TrajectoryWindows(observations, self.geometry, self.normalizer)
        self.state_dim = observations[0].shape[1]
        self.observation_normalizer: Normalizer | None = None  # fitted where the inverse dynamics sees observations
        self.pairs = self._invdyn_pairs(whole, observations, actions)
        self.action_dim = arrays["actions"].shape[1]
        self.schedule = NoiseSchedule()

    def _build_networks(self) -> None:
        """The planner (from the seed, or from ``planner.init_from``), its EMA and the inverse dynamics, with their
        optimizers; the initial weights depend on the seed only, whatever the device."""
        config = self.config
        torch.manual_seed(config.seed)  # initial weights
        self.architecture = architecture(config.architecture)
        g = config.geometry
        self.model = self.architecture.build(self.state_dim, g.horizon, g.overlap, self.architecture.config_of(config))
        if config.planner.init_from is not None:
            with torch.random.fork_rng(devices=[]):  # loading builds networks: the inverse dynamics' init stays
                self._start_from(config.planner.init_from)
        self.model.to(self.device)  # initialised on the CPU from the seed, so every device starts from these weights
        self.ema = copy.deepcopy(self.model).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.planner.learning_rate)
        self.invdyn = InverseDynamics(
            self.state_dim, self.action_dim, config.invdyn.network, observation_dim=self.observation_dim
        )
        if config.invdyn.init_from is not None:
            self._invdyn_from(config.invdyn.init_from)
        self.invdyn.to(self.device)
        self.invdyn_optimizer = torch.optim.Adam(self.invdyn.parameters(), lr=config.invdyn.learning_rate)

    def _start_from(self, directory: Path) -> None:
        """Start the planner from another model's exported (EMA) planner weights: same architecture, network and
        geometry required, the data may differ (the point maze's planner for the ant's xy in the same maze)."""
        manifest, denoiser, _ = load_networks(Path(directory))
        g = self.config.geometry
        mine = (self.config.architecture, self.architecture.config_of(self.config).model_dump(mode="json"))
        theirs = (manifest.architecture, manifest.denoiser_config().model_dump(mode="json"))
        geometry = (g.horizon, g.overlap, g.stride)
        their_geometry = (manifest.geometry.horizon, manifest.geometry.overlap, manifest.geometry.stride)
        if mine != theirs or geometry != their_geometry or manifest.state_dim != self.state_dim:
            raise ValueError(
                f"planner.init_from: expected a model with this config's architecture, network, geometry and a "
                f"{self.state_dim}-d state, got {directory} ({manifest.architecture}, geometry {their_geometry}, "
                f"state_dim {manifest.state_dim})"
            )
        self.model.load_state_dict(denoiser.state_dict())

    def _invdyn_from(self, directory: Path) -> None:
        """Start the inverse dynamics from another model's: the same network and what it observes, and the same
        normalizers (the same data), so that its inputs mean here what they meant there."""
        manifest, _, invdyn = load_networks(Path(directory))
        mine = self.config.invdyn.network.model_dump(mode="json")
        theirs = manifest.invdyn.model_dump(mode="json")
        if mine != theirs:
            raise ValueError(f"invdyn.init_from: expected the network {mine}, got {directory} with {theirs}")
        pairs = [("normalizer", self.normalizer, manifest.normalizer)]
        if self.observation_normalizer is not None:
            pairs.append(("observation_normalizer", self.observation_normalizer, manifest.observation_normalizer))
        for field, here, there in pairs:
            if there is None or not (
                np.allclose(here.low, there.low, atol=1e-6) and np.allclose(here.high, there.high, atol=1e-6)
            ):
                raise ValueError(
                    f"invdyn.init_from: {directory}'s {field} differs from this run's data ({self.dataset_path}); "
                    "expected a model trained on the same data"
                )
        self.invdyn.load_state_dict(invdyn.state_dict())

    def _dataset(self) -> dict[str, np.ndarray]:
        return ensure_dataset(self.config.data, self.dataset_path, progress=self.progress)

    def _invdyn_pairs(self, whole: list[np.ndarray], states: list[np.ndarray], actions: list[np.ndarray]):
        """The inverse dynamics' examples: state to the state one planner frame later, or (``observes =
        'observation'``) the whole observation to a planned state 1..``max_ahead`` env steps later."""
        network = self.config.invdyn.network
        if network.observes == "state":
            if network.max_ahead is not None:
                raise ValueError(
                    f"invdyn.network.max_ahead: expected none where the inverse dynamics observes the planned state "
                    f"(its target is one planner frame ahead), got {network.max_ahead}"
                )
            return InverseDynamicsPairs(states, actions, self.config.geometry.stride, self.normalizer)
        if self.state_indices is None or network.max_ahead is None:
            raise ValueError(
                "invdyn.network.observes: 'observation' needs a planned state that is part of the observation "
                f"(data.state, got {self.config.data.state}) and a max_ahead (got {network.max_ahead})"
            )
        self.observation_normalizer = Normalizer.fit(np.concatenate(whole))
        return LookaheadPairs(whole, states, actions, network.max_ahead, self.observation_normalizer, self.normalizer)

    # ------------------------------------------------------------------ checkpoint
    def save_state(self) -> None:
        if not self.parallel.is_main:  # every process holds the same state; one writes it
            return
        opt_tensors, opt_groups = optimizer_tensors(self.optimizer, "optim")
        inv_tensors, inv_groups = optimizer_tensors(self.invdyn_optimizer, "invdyn_optim")
        tensors = {
            **_prefixed(self.model, "model"),
            **_prefixed(self.ema, "ema"),
            **_prefixed(self.invdyn, "invdyn"),
            **opt_tensors,
            **inv_tensors,
            "rng.generator": self.generator.get_state(),
            "rng.invdyn_generator": self.invdyn_generator.get_state(),
        }
        meta = {
            "planner_step": self.planner_step,
            "invdyn_step": self.invdyn_step,
            "seconds": self.seconds,
            "code_commits": self.code_commits,
            "hardware": self.hardware,
            "optim_groups": opt_groups,
            "invdyn_optim_groups": inv_groups,
            "config": self.config.model_dump(mode="json"),
        }
        tmp = self.run_dir / (STATE_FILE + ".tmp")
        save_file(tensors, str(tmp), metadata={"trainer": json.dumps(meta)})
        os.replace(tmp, self.run_dir / STATE_FILE)  # atomic: a crash leaves the previous checkpoint

    def load_state(self) -> bool:
        path = self.run_dir / STATE_FILE
        if not path.exists():
            return False
        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads(handle.metadata()["trainer"])
        saved = TrainConfig.model_validate(meta["config"])
        if saved.model_dump(exclude=RESUMABLE_CHANGES) != self.config.model_dump(exclude=RESUMABLE_CHANGES):
            raise SystemExit(
                f"{path}: checkpoint was written with a different config (only the version, step counts, threads, "
                "logging, checkpoint cadence, planning defaults and a learning-rate schedule not yet begun may "
                "change); use --fresh to start over or another --run-dir"
            )
        _check_schedules(saved, self.config, {"planner": meta["planner_step"], "invdyn": meta["invdyn_step"]}, path)
        tensors = load_file(str(path))
        self.model.load_state_dict(_unprefixed(tensors, "model"))
        self.ema.load_state_dict(_unprefixed(tensors, "ema"))
        self.invdyn.load_state_dict(_unprefixed(tensors, "invdyn"))
        restore_optimizer(self.optimizer, tensors, "optim", meta["optim_groups"])
        restore_optimizer(self.invdyn_optimizer, tensors, "invdyn_optim", meta["invdyn_optim_groups"])
        self.generator.set_state(tensors["rng.generator"])
        self.invdyn_generator.set_state(tensors["rng.invdyn_generator"])
        self.planner_step, self.invdyn_step = meta["planner_step"], meta["invdyn_step"]
        self.seconds = meta["seconds"]
        earlier = meta.get("code_commits") or ["unrecorded"]  # checkpoints older than the field lack it
        self.code_commits = [*earlier, self.code_commits[-1]]
        self.hardware = [*(meta.get("hardware") or ["unrecorded"]), self.hardware[-1]]
        return True

    def _log(self, phase: str, step: int, loss: float, samples_per_s: float) -> None:
        if not self.parallel.is_main:
            return
        path = self.run_dir / LOG_FILE
        new = not path.exists()
        with open(path, "a") as handle:
            if new:
                handle.write("phase,step,loss,samples_per_s,phase_seconds\n")
            handle.write(f"{phase},{step},{loss:.6f},{samples_per_s:.1f},{self.seconds[phase]:.1f}\n")

    # ------------------------------------------------------------------ training
    def _update_ema(self) -> None:
        cfg = self.config.planner
        with torch.no_grad():
            if self.planner_step < cfg.ema_start:
                self.ema.load_state_dict(self.model.state_dict())
                return
            for ema_param, param in zip(self.ema.parameters(), self.model.parameters(), strict=True):
                ema_param.lerp_(param, 1.0 - cfg.ema_decay)

    def _planner_loss(self, x0: torch.Tensor) -> torch.Tensor:
        overlap = self.config.geometry.overlap
        return self.architecture.loss(
            self._planner_net, x0, self.schedule, self.generator, self._planner_rows, overlap, self.device
        )

    def _invdyn_loss(self) -> torch.Tensor:
        inputs, actions = self.pairs.sample(self.config.invdyn.batch_size, self.invdyn_generator)
        inputs, actions = inputs[self._invdyn_rows].to(self.device), actions[self._invdyn_rows].to(self.device)
        width = self.invdyn.input_dim
        prediction = self._invdyn_net(inputs[:, :width], inputs[:, width:])
        return torch.nn.functional.mse_loss(prediction, actions)

    def _run_phase(self, phase: str, deadline: float) -> bool:
        """Train one phase until its step count or the deadline; returns whether it finished."""
        if phase == "planner":
            cfg, total, module, optimizer = (
                self.config.planner,
                self.config.planner.steps,
                self.model,
                self.optimizer,
            )
        else:
            cfg, total, module, optimizer = (
                self.config.invdyn,
                self.config.invdyn.steps,
                self.invdyn,
                self.invdyn_optimizer,
            )
        step_attr = f"{phase}_step"
        module.train()
        bar = tqdm(
            total=total,
            initial=getattr(self, step_attr),
            desc=phase,
            unit="step",
            disable=not self.progress,
            dynamic_ncols=True,
        )
        window_start, window_samples, losses = time.perf_counter(), 0, []
        try:
            while getattr(self, step_attr) < total:
                if self.parallel.any(self._stop_requested or time.time() >= deadline):
                    return False
                began = time.perf_counter()
                if phase == "planner":
                    loss = self._planner_loss(self.windows.sample(cfg.batch_size, self.generator))
                else:
                    loss = self._invdyn_loss()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                for group in optimizer.param_groups:
                    group["lr"] = cfg.learning_rate_at(getattr(self, step_attr))
                optimizer.step()
                step = getattr(self, step_attr) + 1
                setattr(self, step_attr, step)
                if phase == "planner" and step % cfg.ema_every == 0:
                    self._update_ema()
                self.seconds[phase] += time.perf_counter() - began
                losses.append(loss.item())
                window_samples += cfg.batch_size
                bar.update(1)
                if step % cfg.log_every == 0 or step == total:
                    rate = window_samples / max(time.perf_counter() - window_start, 1e-9)
                    mean_loss = self.parallel.mean(float(np.mean(losses)))  # over every process's rows
                    bar.set_postfix(loss=f"{mean_loss:.4f}", samples_per_s=f"{rate:.0f}")
                    self._log(phase, step, mean_loss, rate)
                    window_start, window_samples, losses = time.perf_counter(), 0, []
                if step % cfg.checkpoint_every == 0:
                    self.save_state()
        finally:
            bar.close()
            module.eval()
        return True

    def run(self, time_budget_s: float | None = None) -> bool:
        """Train what is left; returns True when both phases are complete."""
        deadline = time.time() + time_budget_s if time_budget_s else float("inf")
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

        def request_stop(signum, frame):  # finish the current step, checkpoint, exit
            self._stop_requested = True

        for sig in previous:
            signal.signal(sig, request_stop)
        try:
            done = self._run_phase("planner", deadline) and self._run_phase("invdyn", deadline)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self.save_state()
        return done

    # ------------------------------------------------------------------ export
    def export(self, models_dir: Path, version: str | None = None) -> Path:
        """Write ``models_dir/<name>/<version>/`` from the EMA weights; ``version`` overrides the config's
        (snapshots of an unfinished run are exported under their own version, e.g. ``v1-step20000``)."""
        cfg = self.config
        version = version or cfg.version
        directory = models_dir / cfg.name / version
        g = self.geometry
        manifest_fields = {
            "name": cfg.name,
            "version": version,
            "architecture": cfg.architecture,
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "geometry": {"horizon": g.horizon, "overlap": g.overlap, "stride": g.stride, "pad": g.pad},
            "diffusion": {"steps": self.schedule.steps},
            "denoiser": self.architecture.config_of(cfg).model_dump(mode="json"),
            "invdyn": cfg.invdyn.network.model_dump(mode="json"),
            "normalizer": {"low": list(self.normalizer.low), "high": list(self.normalizer.high)},
            "observation_normalizer": None
            if self.observation_normalizer is None
            else {"low": list(self.observation_normalizer.low), "high": list(self.observation_normalizer.high)},
            "planning": cfg.planning.model_dump(mode="json"),
            "data": {
                "env": cfg.data.env,
                "maze": cfg.data.maze,
                "kind": cfg.data.kind,
                "seed": cfg.data.seed,
                "episodes": self.episodes,
                **(
                    {
                        "observation_dim": self.observation_dim,
                        "state_fields": cfg.data.state,
                        "state_indices": self.state_indices,
                    }
                    if self.state_indices is not None
                    else {}
                ),
            },
            "parameters": {"planner": count_parameters(self.ema), "invdyn": count_parameters(self.invdyn)},
            "training": cfg.model_dump(mode="json"),
            "training_steps": {"planner": self.planner_step, "invdyn": self.invdyn_step},
            "code_commit": " then ".join(dict.fromkeys(self.code_commits)),
        }
        extra = {"config.toml": self.config_text} if self.config_text else None
        planner, invdyn = (copy.deepcopy(m).cpu() for m in (self.ema, self.invdyn))  # CPU tensors in the files
        write_model_dir(directory, manifest_fields, planner, invdyn, self.model_card(version), extra)
        return directory

    def _hardware(self) -> str:
        """What this run trains on, in the card's words: ``2 CPU threads`` or ``2 × NVIDIA H100 (nccl)``."""
        processes = f"{self.parallel.world_size} × " if self.parallel.enabled else ""
        if self.device.type == "cuda":
            backend = f" ({self.parallel.backend})" if self.parallel.enabled else ""
            return f"{processes}{torch.cuda.get_device_name(self.device)}{backend}"
        threads = torch.get_num_threads()
        return f"{processes}{threads} CPU thread{'s' if threads != 1 else ''}"

    def _invdyn_origin(self) -> str:
        source = self.config.invdyn.init_from
        if source is None:
            return ""
        how = "taken as is" if self.config.invdyn.steps == 0 else "started"
        return f", {how} from the inverse dynamics of `{source}`"

    def model_card(self, version: str | None = None) -> str:
        cfg = self.config
        hours = (self.seconds["planner"] + self.seconds["invdyn"]) / 3600
        dataset = get_env(cfg.data.env).dataset_name(cfg.data.maze, cfg.data.kind)
        unfinished = ""
        if self.planner_step < cfg.planner.steps or self.invdyn_step < cfg.invdyn.steps:
            unfinished = (
                f"**Snapshot of an unfinished run**: planner step {self.planner_step:,} of {cfg.planner.steps:,}, "
                f"inverse dynamics step {self.invdyn_step:,} of {cfg.invdyn.steps:,}.\n\n"
            )
        return (
            f"# {cfg.name} {version or cfg.version}\n\n"
            + unfinished
            + self.architecture.description
            + f" for OGBench {dataset}, with an inverse-dynamics head.\n\n"
            "## Training\n\n"
            f"- data: {self.episodes} episodes regenerated with `{_generate_command(cfg)}`\n"
            + (
                f"- planned state: {self.state_dim} of the {self.observation_dim} observation dimensions "
                f"({', '.join(cfg.data.state)}; observation indices {self.state_indices})\n"
                if self.state_indices is not None
                else ""
            )
            + f"- geometry: chunk {cfg.geometry.horizon} frames, overlap {cfg.geometry.overlap}, "
            f"stride {cfg.geometry.stride} env steps per frame\n"
            f"- planner: {count_parameters(self.ema):,} parameters, {self.planner_step:,} steps × batch "
            f"{cfg.planner.batch_size}{_rate_text(cfg.planner)}, {self.seconds['planner'] / 60:.1f} min"
            + ("" if cfg.planner.init_from is None else f", started from the planner of `{cfg.planner.init_from}`")
            + "\n"
            f"- inverse dynamics: {count_parameters(self.invdyn):,} parameters, {self.invdyn_step:,} steps × batch "
            f"{cfg.invdyn.batch_size}{_rate_text(cfg.invdyn)}, {self.seconds['invdyn'] / 60:.1f} min"
            + self._invdyn_origin()
            + (
                ""
                if cfg.planning.act_aim is None
                else f"; a closed loop aims it {cfg.planning.act_aim:g} units along the plan (`planning.act_aim`)"
            )
            + "\n"
            f"- total training time {hours:.2f} h on {' then '.join(dict.fromkeys(self.hardware))}; "
            f"training seed {cfg.seed}; code {' then '.join(dict.fromkeys(self.code_commits))}\n"
            "- reproduce: `python -m compdiffuser.train --config config.toml` with the config.toml beside "
            "this card (also in manifest.json under `training`)\n\n"
            "## Evaluation\n\n"
            "Not evaluated at export time; evaluation results are added with the command that produced them.\n"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, required=True, help="TOML training config")
    parser.add_argument("--run-dir", type=Path, default=None, help="resumable state (default runs/<name>-<version>)")
    parser.add_argument("--models-dir", type=Path, default=Path("models"), help="where the model dir is exported")
    parser.add_argument("--time-budget-minutes", type=float, default=None, help="stop (resumably) after this long")
    parser.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in the run dir")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--device",
        default="cpu",
        help="where the networks train: cpu (default), cuda, cuda:N or auto; under torchrun each process takes "
        "the GPU of its local rank and the processes talk over nccl (gloo on the CPU)",
    )
    parser.add_argument(
        "--snapshot",
        metavar="VERSION",
        default=None,
        help="train nothing: export the run's current EMA weights as <models-dir>/<name>/VERSION (to evaluate an "
        "unfinished run, e.g. --snapshot v1-step20000 --models-dir out/snapshots)",
    )
    args = parser.parse_args(argv)

    config = load_config(args.config)
    run_dir = args.run_dir or Path("runs") / f"{config.name}-{config.version}"
    try:  # a device that is not there, or that torchrun's processes cannot share, fails before any work
        parallel = DataParallel.from_environment(args.device)
    except ValueError as error:
        message = str(error)  # resolve_device says "device: ...", device_for "--device: ..."
        parser.error(message if message.startswith("--") else f"--{message}")
    trainer = Trainer(
        config, run_dir, progress=not args.no_progress, config_text=args.config.read_text(), parallel=parallel
    )
    try:
        code = _train(trainer, args, config, run_dir)
        # Every way out of a run (finished, stopped, snapshot) meets here: the others wait for rank 0's export,
        # and all processes tear the group down together (one that left early was seen to abort gloo).
        trainer.parallel.barrier()
        return code
    finally:
        trainer.parallel.close()


def _train(trainer: Trainer, args: argparse.Namespace, config: TrainConfig, run_dir: Path) -> int:
    main_process = trainer.parallel.is_main

    def say(message: str) -> None:
        if main_process:
            print(message, file=sys.stderr)

    if not args.fresh and trainer.load_state():
        say(
            f"resumed {run_dir / STATE_FILE} at planner step {trainer.planner_step}, "
            f"inverse-dynamics step {trainer.invdyn_step}"
        )
    if trainer.parallel.enabled:
        threads = torch.get_num_threads()
        say(
            f"data-parallel over {trainer.parallel.world_size} processes ({trainer.parallel.backend}, "
            f"{trainer.device.type}), {threads} threads each"
        )
    if args.snapshot is not None:
        if trainer.planner_step == 0:
            raise SystemExit(f"--snapshot: no checkpoint in {run_dir} to export")
        if main_process:
            directory = trainer.export(args.models_dir, version=args.snapshot)
            say(f"exported {directory} (planner step {trainer.planner_step})")
        return 0
    budget = args.time_budget_minutes * 60 if args.time_budget_minutes else None
    done = trainer.run(budget)
    for phase in ("planner", "invdyn"):
        steps = trainer.planner_step if phase == "planner" else trainer.invdyn_step
        batch = config.planner.batch_size if phase == "planner" else config.invdyn.batch_size
        seconds = trainer.seconds[phase]
        if seconds > 0:
            say(f"{phase}: {steps} steps, {steps * batch / seconds:.0f} samples/s over {seconds / 60:.1f} min")
    if not done:
        say(f"stopped before the end; checkpoint in {run_dir / STATE_FILE}: run the same command to resume")
        return 0
    if main_process:
        directory = trainer.export(args.models_dir)
        say(f"exported {directory}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

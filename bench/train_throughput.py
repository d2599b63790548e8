"""Training throughput (samples/s) of every shipped config on this machine, beside the reference-size network.

    python -m bench.train_throughput [--repeats 3] [--steps 5] [--no-reference] [--json OUT.json]

Each config's planner and inverse-dynamics training steps are timed on synthetic windows of the config's
shape (throughput does not depend on the values), in interleaved rounds so that machine noise hits every
config alike; the table shows medians. The last line is the headline: how many times more samples per
second the shipped medium recipe trains than the reference's 92.9M-parameter network (method.md §2.8).
A row with the medium network at stride 1 shows what temporal striding saves on its own, and one with the
medium network's trunks in the 1-D layout what the channels-last layout (compdiffuser.runtime) saves.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from bench import write_report
from compdiffuser.architectures import CHUNK, architecture
from compdiffuser.config import TrainConfig, load_config
from compdiffuser.diffusion import NoiseSchedule
from compdiffuser.networks import (
    DenoiserConfig,
    InverseDynamics,
    count_parameters,
)
from compdiffuser.runtime import available_cpus, inference_shortcuts

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
REFERENCE = "reference (method.md §2.8)"
UNSTRIDED = "medium net at stride 1"
ONE_D = "medium net, 1-D layout"  # the trunks' convolutions without the channels-last layout


class Workload:
    """One config's planner and inverse-dynamics training step on synthetic data."""

    def __init__(self, name: str, config: TrainConfig, channels_last: bool = True):
        self.name, self.config, self.channels_last = name, config, channels_last
        g = config.geometry
        self.architecture = architecture(config.architecture)
        # the planned state and action sizes of the config's env: a point (2, 2), or cube-single's fields and 5
        indices = config.data.state_indices()
        state_dim, action_dim = (2, 2) if indices is None else (len(indices), 5)
        self.state_dim = state_dim
        self.model = self.architecture.build(state_dim, g.horizon, g.overlap, self.architecture.config_of(config))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.planner.learning_rate)
        self.invdyn = InverseDynamics(state_dim, action_dim, config.invdyn.network)
        self.invdyn_optimizer = torch.optim.Adam(self.invdyn.parameters(), lr=config.invdyn.learning_rate)
        self.generator = torch.Generator().manual_seed(0)
        self.batch = torch.rand(config.planner.batch_size, g.horizon, state_dim, generator=self.generator) * 2 - 1
        self.pairs = torch.rand(config.invdyn.batch_size, 2 * state_dim, generator=self.generator) * 2 - 1
        self.actions = torch.rand(config.invdyn.batch_size, action_dim, generator=self.generator) * 2 - 1
        self.schedule = NoiseSchedule()
        self.planner_rates: list[float] = []
        self.invdyn_rates: list[float] = []

    def planner_step(self) -> None:
        overlap = self.config.geometry.overlap
        loss = self.architecture.loss(self.model, self.batch, self.schedule, self.generator, slice(None), overlap)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def invdyn_step(self) -> None:
        d = self.state_dim
        loss = torch.nn.functional.mse_loss(self.invdyn(self.pairs[:, :d], self.pairs[:, d:]), self.actions)
        self.invdyn_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.invdyn_optimizer.step()

    def measure(self, steps: int) -> None:
        for step, batch, rates in (
            (self.planner_step, self.config.planner.batch_size, self.planner_rates),
            (self.invdyn_step, self.config.invdyn.batch_size, self.invdyn_rates),
        ):
            step()  # warm-up outside the timing
            began = time.perf_counter()
            for _ in range(steps):
                step()
            rates.append(steps * batch / (time.perf_counter() - began))


def reference_config(like: TrainConfig) -> TrainConfig:
    """The reference recipe: 92.9M-parameter denoiser, 160-frame chunks at stride 1, batch 128."""
    return TrainConfig.model_validate(
        {
            **like.model_dump(),
            "name": "reference",
            "geometry": {"horizon": 160, "overlap": 56, "stride": 1, "pad": 64},
            "denoiser": DenoiserConfig.reference().model_dump(),
            "planner": {**like.planner.model_dump(), "batch_size": 128, "steps": 2_000_000},
        }
    )


def unstrided_config(like: TrainConfig) -> TrainConfig:
    """The same network without temporal striding: 160-frame chunks, 56-frame overlaps (what stride 4 saves)."""
    return TrainConfig.model_validate(
        {**like.model_dump(), "name": "unstrided", "geometry": {"horizon": 160, "overlap": 56, "stride": 1, "pad": 64}}
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.train_throughput", description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", type=Path, nargs="*", default=sorted(CONFIG_DIR.glob("*.toml")))
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds; medians are reported")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per config per round")
    parser.add_argument("--no-reference", action="store_true", help="skip the 92.9M-parameter reference network")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: available CPUs)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)

    threads = args.threads or available_cpus()
    torch.set_num_threads(threads)
    workloads = [Workload(path.stem, load_config(path)) for path in args.configs]
    if not workloads:
        raise SystemExit(f"no configs found in {CONFIG_DIR}")
    medium = next((w for w in workloads if w.architecture is CHUNK and w.config.data.maze == "medium"), workloads[0])
    workloads.append(Workload(UNSTRIDED, unstrided_config(medium.config)))
    workloads.append(Workload(ONE_D, medium.config, channels_last=False))
    if not args.no_reference:
        workloads.append(Workload(REFERENCE, reference_config(medium.config)))
    for _ in range(args.repeats):
        for workload in workloads:
            with inference_shortcuts(channels_last=workload.channels_last):
                workload.measure(1 if workload.name == REFERENCE else args.steps)

    rows = []
    for w in workloads:
        planner_rate = statistics.median(w.planner_rates)
        steps = w.config.planner.steps
        rows.append(
            {
                "config": w.name,
                "parameters": count_parameters(w.model),
                "batch_size": w.config.planner.batch_size,
                "planner_samples_per_s": planner_rate,
                "planner_steps": steps,
                "planner_hours": steps * w.config.planner.batch_size / planner_rate / 3600,
                "invdyn_samples_per_s": statistics.median(w.invdyn_rates),
            }
        )
    print(f"training throughput on {threads} CPU threads, median of {args.repeats} interleaved rounds")
    header = f"{'config':<30} {'params':>11} {'batch':>5} {'samples/s':>10} {'steps':>9} {'hours':>7} {'invdyn/s':>10}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['config']:<30} {r['parameters']:>11,} {r['batch_size']:>5} {r['planner_samples_per_s']:>10.0f} "
            f"{r['planner_steps']:>9,} {r['planner_hours']:>7.2f} {r['invdyn_samples_per_s']:>10.0f}"
        )
    result = {"threads": threads, "repeats": args.repeats, "steps": args.steps, "rows": rows}
    one_d = next(r for r in rows if r["config"] == ONE_D)
    shipped = next(r for r in rows if r["config"] == medium.name)
    result["layout_ratio"] = shipped["planner_samples_per_s"] / one_d["planner_samples_per_s"]
    print(
        f"channels-last layout: {medium.name} trains {result['layout_ratio']:.2f}x the planner samples/s of the "
        "same network in the 1-D layout"
    )
    if not args.no_reference:
        reference = rows[-1]
        ratio = shipped["planner_samples_per_s"] / reference["planner_samples_per_s"]
        result["headline_ratio"] = ratio
        print(
            f"headline: {shipped['config']} trains {ratio:.1f}x the samples/s of the reference-size network "
            f"({shipped['planner_samples_per_s']:.0f} vs {reference['planner_samples_per_s']:.1f})"
        )
    write_report(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

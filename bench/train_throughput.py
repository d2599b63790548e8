"""Training throughput (samples/s) of every shipped config on this machine, beside the reference-size network.

    python -m bench.train_throughput [--repeats 3] [--steps 5] [--no-reference] [--json OUT.json]

Each config's planner and inverse-dynamics training steps are timed on synthetic windows of the config's
shape (throughput does not depend on the values), in interleaved rounds so that machine noise hits every
config alike; the table shows medians. The last line is the headline: how many times more samples per
second the shipped medium recipe trains than the reference's 92.9M-parameter network (method.md §2.8).
A row with the medium network at stride 1 shows what temporal striding saves on its own, and one with the
medium network's trunks in the 1-D layout what the channels-last layout (compdiffuser.runtime) saves.

Every row also gets its FLOPs per sample (PyTorch's ``FlopCounterMode`` over one whole training step:
forward, backward; matmuls and convolutions) and the share of this machine's fp32 matmul peak its
samples/s reach, against the median of one peak sample per round. Below the configs, the ant expert's SAC
update (``compdiffuser.expert.sac``, batch 256, OGBench's sizes) in float32 and under bfloat16 autocast.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench import peak_text, sample_peak, write_report
from compdiffuser.architectures import CHUNK, architecture
from compdiffuser.config import TrainConfig, load_config
from compdiffuser.diffusion import NoiseSchedule
from compdiffuser.envs import get_env
from compdiffuser.networks import (
    DenoiserConfig,
    InverseDynamics,
    count_parameters,
)
from compdiffuser.runtime import available_cpus, inference_shortcuts, machine_line, matmul_peak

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
        # the planned state, observation and action sizes of the config's env (its family's)
        family, indices = get_env(config.data.env), config.data.state_indices()
        state_dim = family.observation_dim if indices is None else len(indices)
        action_dim, observation_dim = family.action_dim, family.observation_dim
        self.state_dim = state_dim
        self.model = self.architecture.build(state_dim, g.horizon, g.overlap, self.architecture.config_of(config))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.planner.learning_rate)
        self.invdyn = InverseDynamics(state_dim, action_dim, config.invdyn.network, observation_dim=observation_dim)
        self.invdyn_optimizer = torch.optim.Adam(self.invdyn.parameters(), lr=config.invdyn.learning_rate)
        self.generator = torch.Generator().manual_seed(0)
        self.batch = torch.rand(config.planner.batch_size, g.horizon, state_dim, generator=self.generator) * 2 - 1
        width = self.invdyn.input_dim + state_dim
        self.pairs = torch.rand(config.invdyn.batch_size, width, generator=self.generator) * 2 - 1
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
        d = self.invdyn.input_dim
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


def flops_per_sample(step, batch_size: int) -> float:
    """FLOPs of one training step (forward and backward), per sample of its batch."""
    with FlopCounterMode(display=False) as counter:
        step()
    return counter.get_total_flops() / batch_size


class SACWorkload:
    """The ant expert's SAC update (actor, two critics, targets, temperature) on a synthetic batch."""

    def __init__(self, bf16: bool):
        from compdiffuser.expert.ant import ACTION_DIM, OBS_DIM
        from compdiffuser.expert.sac import SAC, SACConfig

        config = SACConfig(bf16=bf16)
        self.name = f"ant expert SAC update ({'bf16 autocast' if bf16 else 'fp32'})"
        self.batch_size = config.batch_size
        self.agent = SAC(OBS_DIM, ACTION_DIM, config, seed=0)
        self.generator = torch.Generator().manual_seed(0)
        b = config.batch_size
        self.batch = {
            "observations": torch.randn(b, OBS_DIM, generator=self.generator),
            "actions": torch.rand(b, ACTION_DIM, generator=self.generator) * 2 - 1,
            "next_observations": torch.randn(b, OBS_DIM, generator=self.generator),
            "rewards": torch.randn(b, generator=self.generator),
            "masks": torch.ones(b),
        }
        self.rates: list[float] = []

    def step(self) -> None:
        self.agent.update(self.batch, self.generator)

    def measure(self, steps: int) -> None:
        self.step()
        began = time.perf_counter()
        for _ in range(steps):
            self.step()
        self.rates.append(steps * self.batch_size / (time.perf_counter() - began))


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


def _config_row(w: Workload, peak: float) -> dict:
    planner_rate, invdyn_rate = statistics.median(w.planner_rates), statistics.median(w.invdyn_rates)
    with inference_shortcuts(channels_last=w.channels_last):
        planner_flops = flops_per_sample(w.planner_step, w.config.planner.batch_size)
    invdyn_flops = flops_per_sample(w.invdyn_step, w.config.invdyn.batch_size)
    steps = w.config.planner.steps
    return {
        "config": w.name,
        "parameters": count_parameters(w.model),
        "batch_size": w.config.planner.batch_size,
        "planner_samples_per_s": planner_rate,
        "planner_flops_per_sample": planner_flops,
        "planner_peak_share": planner_rate * planner_flops / peak,
        "planner_steps": steps,
        "planner_hours": steps * w.config.planner.batch_size / planner_rate / 3600,
        "invdyn_samples_per_s": invdyn_rate,
        "invdyn_flops_per_sample": invdyn_flops,
        "invdyn_peak_share": invdyn_rate * invdyn_flops / peak,
    }


def _sac_row(w: SACWorkload, peak: float) -> dict:
    rate = statistics.median(w.rates)
    flops = flops_per_sample(w.step, w.batch_size)
    return {
        "trainer": w.name,
        "samples_per_s": rate,
        "ms_per_update": 1000 * w.batch_size / rate,
        "flops_per_sample": flops,
        "peak_share": rate * flops / peak,
    }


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
    sac = [SACWorkload(bf16=False), SACWorkload(bf16=True)]
    print(machine_line(matmul_peak()), flush=True)
    peaks: list[float] = []
    for _ in range(args.repeats):
        sample_peak(peaks)
        for workload in workloads:
            with inference_shortcuts(channels_last=workload.channels_last):
                workload.measure(1 if workload.name == REFERENCE else args.steps)
        for workload in sac:
            workload.measure(args.steps)
    peak = statistics.median(peaks)

    rows = [_config_row(w, peak) for w in workloads]
    print(f"training throughput on {threads} CPU threads, median of {args.repeats} interleaved rounds")
    print(f"fp32 matmul peak in the rounds: {peak_text(peaks)}")
    header = (
        f"{'config':<30} {'params':>11} {'batch':>5} {'samples/s':>10} {'MFLOP/smp':>9} {'peak':>5} {'steps':>9} "
        f"{'hours':>7} {'invdyn/s':>10} {'MFLOP/smp':>9} {'peak':>5}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['config']:<30} {r['parameters']:>11,} {r['batch_size']:>5} {r['planner_samples_per_s']:>10.0f} "
            f"{r['planner_flops_per_sample'] / 1e6:>9.1f} {r['planner_peak_share']:>5.0%} {r['planner_steps']:>9,} "
            f"{r['planner_hours']:>7.2f} {r['invdyn_samples_per_s']:>10.0f} {r['invdyn_flops_per_sample'] / 1e6:>9.3f} "
            f"{r['invdyn_peak_share']:>5.0%}"
        )
    sac_rows = [_sac_row(w, peak) for w in sac]
    for r in sac_rows:
        print(
            f"{r['trainer']:<42} {r['samples_per_s']:>8.0f} samples/s {r['flops_per_sample'] / 1e6:>6.1f} MFLOP/sample "
            f"{r['peak_share']:>5.0%} of the fp32 peak, {r['ms_per_update']:.1f} ms/update"
        )
    result = {
        "threads": threads,
        "repeats": args.repeats,
        "steps": args.steps,
        "peak_flops": peak,
        "peaks": peaks,
        "rows": rows,
        "sac": sac_rows,
        "sac_bf16_ratio": sac_rows[1]["samples_per_s"] / sac_rows[0]["samples_per_s"],
    }
    print(f"SAC: bfloat16 autocast runs {result['sac_bf16_ratio']:.2f}x the updates/s of float32")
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

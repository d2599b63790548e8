"""The two kinds of planner network, each as one object chosen once (from a config or a manifest's
``architecture`` name): what it builds, how it trains and samples, which modes and limits it has. Code
that differs between them asks the object instead of comparing the name.

- ``CHUNK``: CompDiffuser's chunk denoiser, composed at plan time (method.md §2–§4): every composition
  mode, candidates ranked by junction inconsistency, classifier-free guidance, route graphs.
- ``MONOLITHIC``: the Decision-Diffuser baseline (method.md §6.1): one sample over the whole horizon, one
  candidate (no junctions to rank by), no guidance, no routes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from compdiffuser.compose import StepHook, X0Refiner, compose, sample_monolithic
from compdiffuser.diffusion import DDIMSampler, NoiseSchedule, chunk_denoiser_loss, monolithic_loss
from compdiffuser.networks import ChunkDenoiser, DenoiserConfig, MonolithicConfig, MonolithicDenoiser
from compdiffuser.types import CHUNK_MODES, Mode


@dataclass(frozen=True)
class Architecture:
    name: str
    description: str  # for model cards
    modes: tuple[Mode, ...]
    config_type: type  # the network's config class (DenoiserConfig / MonolithicConfig)
    config_section: str  # its section of a training config (``[denoiser]`` / ``[monolithic]``)
    rounds_length: bool  # the plan's length is rounded up to a multiple of the U-Net's downsampling
    guided: bool  # has a classifier-free guidance weight
    composes: bool  # samples chunks and composes them: modes, candidates ranked by junctions, blending
    routes: bool  # can plan along a route graph
    _build: Callable[[int, int, int, object], torch.nn.Module]
    _loss: Callable[..., torch.Tensor]
    _sample: Callable[..., torch.Tensor]

    def config_of(self, train_config) -> DenoiserConfig | MonolithicConfig:
        """This architecture's network section of a ``TrainConfig``."""
        return getattr(train_config, self.config_section)

    def build(self, state_dim: int, horizon: int, overlap: int, config) -> torch.nn.Module:
        return self._build(state_dim, horizon, overlap, config)

    def default_mode(self, manifest_default: str) -> Mode:
        return Mode(manifest_default) if self.composes else Mode.MONOLITHIC

    def candidate_limits(self, default: int, maximum: int) -> tuple[int, int]:
        """(default, maximum) candidates per plan: the manifest's, or exactly one when nothing ranks them."""
        return (default, maximum) if self.composes else (1, 1)

    def plan_frames(self, geometry, denoiser: torch.nn.Module, num_chunks: int) -> int:
        """Frames of a merged plan of ``num_chunks`` chunks' length (a monolithic U-Net rounds it up)."""
        frames = geometry.plan_length(num_chunks)
        if self.rounds_length:
            multiple = denoiser.unet.length_multiple
            frames = math.ceil(frames / multiple) * multiple
        return frames

    def loss(
        self,
        network: torch.nn.Module,
        x0: torch.Tensor,
        schedule: NoiseSchedule,
        generator: torch.Generator,
        rows: slice,
        overlap: int,
        device: torch.device | str = "cpu",
    ) -> torch.Tensor:
        """The training loss of one batch (``rows``: this process's share, ``compdiffuser.distributed``;
        ``device``: where the network runs, the draws staying on the CPU)."""
        return self._loss(network, x0, schedule, generator, rows, overlap, device)

    def sample(
        self,
        network,
        sampler: DDIMSampler,
        starts: torch.Tensor,
        goals: torch.Tensor,
        num_chunks: int | torch.Tensor,
        mode: Mode,
        denoise_steps: int,
        noise: torch.Tensor,
        guidance_weight: float,
        on_step: StepHook | None,
        refine: X0Refiner | None,
    ) -> torch.Tensor:
        """Normalized samples (chunks, rows, horizon, dim): ``num_chunks`` composed chunks (one count for every
        row, or one per row: ``compose``), or one sample."""
        return self._sample(
            network, sampler, starts, goals, num_chunks, mode, denoise_steps, noise, guidance_weight, on_step, refine
        )


def _one_sample(network, sampler, starts, goals, n, mode, steps, noise, weight, on_step, refine):
    return sample_monolithic(network, sampler, starts, goals, steps, noise, on_step, refine)[None]


CHUNK = Architecture(
    name="chunk",
    description="CompDiffuser chunk denoiser",
    modes=CHUNK_MODES,
    config_type=DenoiserConfig,
    config_section="denoiser",
    rounds_length=False,
    guided=True,
    composes=True,
    routes=True,
    _build=lambda state_dim, horizon, overlap, config: ChunkDenoiser(state_dim, horizon, overlap, config),
    _loss=lambda net, x0, schedule, gen, rows, overlap, device: chunk_denoiser_loss(
        net, x0, schedule, gen, rows=rows, overlap=overlap, device=device
    ),
    _sample=compose,  # takes exactly Architecture.sample's arguments
)
MONOLITHIC = Architecture(
    name="monolithic",
    description="Decision-Diffuser baseline (one monolithic denoiser, no composition)",
    modes=(Mode.MONOLITHIC,),
    config_type=MonolithicConfig,
    config_section="monolithic",
    rounds_length=True,
    guided=False,
    composes=False,
    routes=False,
    _build=lambda state_dim, horizon, overlap, config: MonolithicDenoiser(state_dim, horizon, config),
    _loss=lambda net, x0, schedule, gen, rows, overlap, device: monolithic_loss(
        net, x0, schedule, gen, rows=rows, device=device
    ),
    _sample=_one_sample,
)
ARCHITECTURES = {a.name: a for a in (CHUNK, MONOLITHIC)}


def architecture(name: str) -> Architecture:
    try:
        return ARCHITECTURES[name]
    except KeyError:
        raise ValueError(f"architecture: expected one of {sorted(ARCHITECTURES)}, got {name!r}") from None

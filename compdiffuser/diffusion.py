"""Diffusion process: cosine schedule, forward noising, the masked x0 loss with training-time condition
sampling, classifier-free guidance in x0 space, and the noise-free DDIM sampler (method.md §2.7, §3, §4.1-4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from compdiffuser.networks import ChunkConditions, ChunkDenoiser, MonolithicDenoiser

DIFFUSION_STEPS = 512


def cosine_betas(steps: int = DIFFUSION_STEPS, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """Nichol & Dhariwal's cosine schedule: ``f(k) = cos^2((k/T + s)/(1 + s) * pi/2)``, k = 0..T,
    ``beta_t = clip(1 - f(t+1)/f(t), 0, max_beta)``; float32 like the reference."""
    k = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((k + s) / (1 + s) * math.pi / 2) ** 2
    f = f / f[0]
    return torch.clip(1 - f[1:] / f[:-1], 0, max_beta).to(torch.float32)


class NoiseSchedule:
    """Precomputed ᾱ_t and its square roots for ``steps`` diffusion steps."""

    def __init__(self, steps: int = DIFFUSION_STEPS):
        self.steps = steps
        self.betas = cosine_betas(steps)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)
        self.sqrt_alphas_cumprod = self.alphas_cumprod.sqrt()
        self.sqrt_one_minus_alphas_cumprod = (1.0 - self.alphas_cumprod).sqrt()

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(ᾱ_t) x0 + sqrt(1 - ᾱ_t) ε, per-row t (batch,)."""
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return self.sqrt_alphas_cumprod[t].view(shape) * x0 + self.sqrt_one_minus_alphas_cumprod[t].view(shape) * noise


@dataclass(frozen=True)
class ConditionProbabilities:
    """Per-side training condition draw (method.md §2.7): drop with ``drop``, else overlap with
    ``overlap``, else inpaint. The defaults give 0.2 / 0.4 / 0.4."""

    drop: float = 0.2
    overlap: float = 0.5


def sample_training_conditions(
    x0: torch.Tensor,
    x_t: torch.Tensor,
    t: torch.Tensor,
    overlap: int,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    probabilities: ConditionProbabilities = ConditionProbabilities(),
) -> tuple[torch.Tensor, ChunkConditions, torch.Tensor]:
    """Draw each row's start/end conditions and apply them.

    Returns the network input (x_t with the inpainted frames overwritten by the clean endpoints), the
    conditions, and the (batch, horizon) loss weights (0 on inpainted frames).
    """
    batch, horizon, _ = x0.shape

    def side() -> tuple[torch.Tensor, torch.Tensor]:
        keep = torch.rand(batch, generator=generator) >= probabilities.drop
        use_overlap = keep & (torch.rand(batch, generator=generator) < probabilities.overlap)
        return use_overlap, keep & ~use_overlap

    use_start, start_inpainted = side()
    use_end, end_inpainted = side()

    def noisy_overlap(frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        level = (t - torch.randint(0, 2, (batch,), generator=generator)).clamp(0, schedule.steps - 1)
        noise = torch.randn(frames.shape, generator=generator)
        return schedule.q_sample(frames, level, noise), level

    start_overlap, start_t = noisy_overlap(x0[:, :overlap])
    end_overlap, end_t = noisy_overlap(x0[:, horizon - overlap :])

    x_in = x_t.clone()
    x_in[start_inpainted, 0] = x0[start_inpainted, 0]
    x_in[end_inpainted, -1] = x0[end_inpainted, -1]
    weights = torch.ones(batch, horizon)
    weights[start_inpainted, 0] = 0.0
    weights[end_inpainted, -1] = 0.0
    conditions = ChunkConditions(
        start_overlap, start_t, use_start, end_overlap, end_t, use_end, start_inpainted, end_inpainted
    )
    return x_in, conditions, weights


def chunk_denoiser_loss(
    model: ChunkDenoiser,
    x0: torch.Tensor,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    probabilities: ConditionProbabilities = ConditionProbabilities(),
    rows: slice = slice(None),
    overlap: int | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Masked x0-prediction MSE of one batch of clean windows (batch, horizon, dim) (method.md §3.2).

    The mean divides by every element, masked ones included, as the reference's loss does. ``rows``: the
    rows this process computes (data-parallel training): every draw is made for the whole batch, so each
    rank's share is exactly the single-process batch's rows, and the mean of equal shares' gradients is
    the whole batch's gradient. ``overlap``: the denoiser's, when ``model`` is a wrapper without it.
    ``device``: where the network runs (a GPU): the draws stay on the CPU, from the CPU ``generator``, so a
    run on a GPU draws exactly what a CPU run draws; only the network's inputs and the loss move.
    """
    batch = x0.shape[0]
    t = torch.randint(0, schedule.steps, (batch,), generator=generator)
    x_t = schedule.q_sample(x0, t, torch.randn(x0.shape, generator=generator))
    x_in, conditions, weights = sample_training_conditions(
        x0, x_t, t, model.overlap if overlap is None else overlap, schedule, generator, probabilities
    )
    prediction = model(x_in[rows].to(device), t[rows].to(device), conditions.rows(rows).to(device))
    return (weights[rows, :, None].to(device) * (prediction - x0[rows].to(device)) ** 2).mean()


def monolithic_loss(
    model: MonolithicDenoiser,
    x0: torch.Tensor,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    rows: slice = slice(None),
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Decision-Diffuser baseline loss: always inpaint both endpoints and mask them (method.md §6.1).
    ``rows`` and ``device`` as in ``chunk_denoiser_loss``."""
    batch = x0.shape[0]
    t = torch.randint(0, schedule.steps, (batch,), generator=generator)
    x_t = schedule.q_sample(x0, t, torch.randn(x0.shape, generator=generator))
    x_t[:, 0], x_t[:, -1] = x0[:, 0], x0[:, -1]
    weights = torch.ones(x0.shape[:2])
    weights[:, 0] = weights[:, -1] = 0.0
    prediction = model(x_t[rows].to(device), t[rows].to(device))
    return (weights[rows, :, None].to(device) * (prediction - x0[rows].to(device)) ** 2).mean()


def guided_x0(model: ChunkDenoiser, x: torch.Tensor, t: torch.Tensor, cond: ChunkConditions, weight: float):
    """Classifier-free guidance in x0 space, ``x0_u + w (x0_c - x0_u)``, clamped to [-1, 1] (method.md §4.1).

    The unconditional half keeps the inpainting tokens and drops only the overlap features; both halves
    run as one fused batch. Rows without any overlap conditioning are identical in both halves, so when no
    row has one a single pass is made.
    """
    if not bool((cond.use_start | cond.use_end).any()):
        return model(x, t, cond).clamp(-1.0, 1.0)
    both = model(torch.cat([x, x]), torch.cat([t, t]), ChunkConditions.cat([cond, cond.without_overlaps()]))
    conditional, unconditional = both.chunk(2)
    return (unconditional + weight * (conditional - unconditional)).clamp(-1.0, 1.0)


class DDIMSampler:
    """The reference's DDIM walk: η = 1 in the variance term but no noise added (method.md §4.2).

    ``timesteps(n)`` gives the visited grid (t = 490, 480, …, 0 for n = 50 on T = 512) and
    ``step(x_t, x0_hat, t, t_prev)`` one update; no network involved, so both are unit-testable.
    """

    def __init__(self, schedule: NoiseSchedule, eta: float = 1.0):
        self.schedule = schedule
        self.eta = eta

    def timesteps(self, num_steps: int) -> list[tuple[int, int]]:
        """(t, t_prev) pairs from the noisiest visited step to 0; t_prev < 0 means ᾱ = 1."""
        steps = self.schedule.steps
        if not 1 <= num_steps <= steps:
            raise ValueError(f"denoise_steps: expected 1..{steps}, got {num_steps}")
        ratio = steps // num_steps
        grid = [i * ratio for i in reversed(range(num_steps))]
        return [(t, t - ratio) for t in grid]

    def alpha_bar(self, t: int) -> float:
        return 1.0 if t < 0 else float(self.schedule.alphas_cumprod[t])

    def step(self, x_t: torch.Tensor, x0_hat: torch.Tensor, t: int, t_prev: int) -> torch.Tensor:
        a_t, a_prev = self.alpha_bar(t), self.alpha_bar(t_prev)
        eps = (x_t - math.sqrt(a_t) * x0_hat) / math.sqrt(1.0 - a_t)
        sigma2 = self.eta**2 * (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
        return math.sqrt(a_prev) * x0_hat + math.sqrt(max(1.0 - a_prev - sigma2, 0.0)) * eps

"""Composing several chunks into one long plan (method.md §4.3-4.6, §6.1-6.2).

Chunk k of n covers plan frames ``[k (H - L), k (H - L) + H)``, so neighbours share L frames. At every
denoising step each chunk is conditioned on its neighbours' *current noisy* overlaps; the modes differ in
which version of a neighbour a chunk sees:

- ``parallel``: every chunk sees its neighbours from the previous step; one batched network call per step.
- ``autoregressive`` (forward, the reference's default): chunks are updated 0 → n-1 in place, so chunk k
  sees chunk k-1 already updated this step (labelled t - 1) and chunk k+1 not yet (labelled t).
- ``backward_autoregressive``: the mirror image, n-1 → 0.
- ``gsc``: no overlap conditioning; before each step the two copies of every junction are averaged
  (only for n > 2, as the reference does), then each chunk is denoised unguided.

All tensors are normalized; rows of one call may belong to different problems (different starts and
goals), which is how the service batches requests.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from compdiffuser.diffusion import DDIMSampler, guided_x0
from compdiffuser.networks import ChunkConditions, ChunkDenoiser, MonolithicDenoiser
from compdiffuser.types import CHUNK_MODES, Mode

MODES = CHUNK_MODES  # the composition modes of a chunk model, in the order ModelInfo lists them
MONOLITHIC_MODE = Mode.MONOLITHIC

StepHook = Callable[[int, int], None]
"""Called as ``hook(step_index, total_steps)`` before every denoising step; raise to abort sampling."""

X0Refiner = Callable[[torch.Tensor], torch.Tensor]
"""Maps every step's (clamped) x0 estimate (rows, horizon, dim), normalized, to a corrected one before the
DDIM update, e.g. ``compdiffuser.obstacles`` guidance."""


def _chunk_conditions(
    chunks: list[torch.Tensor], k: int, overlap: int, start_level: int, end_level: int, use_overlaps: bool
) -> ChunkConditions:
    """Conditions of chunk k: inpainted start (k = 0) or the previous chunk's tail, inpainted goal (the
    row's last chunk) or the next chunk's head. With ``use_overlaps=False`` middle sides stay unconditioned.

    Rows may have different chunk counts (``compose``): they are sorted by count, most first, so chunk k
    holds the first rows of chunk k - 1 and the rows of chunk k beyond chunk k + 1's are at their last."""
    rows, horizon, dim = chunks[k].shape
    next_rows = chunks[k + 1].shape[0] if k + 1 < len(chunks) else 0
    first = k == 0
    device = chunks[k].device
    zeros = chunks[k].new_zeros(rows, overlap, dim)
    start_overlap = zeros if first else chunks[k - 1][:rows, horizon - overlap :]
    if next_rows == rows:
        end_overlap = chunks[k + 1][:, :overlap]
    elif next_rows == 0:
        end_overlap = zeros
    else:
        end_overlap = torch.cat([chunks[k + 1][:, :overlap], zeros[next_rows:]])
    last = torch.arange(rows, device=device) >= next_rows
    return ChunkConditions(
        start_overlap=start_overlap,
        start_t=torch.full((rows,), start_level, dtype=torch.long, device=device),
        use_start=torch.full((rows,), use_overlaps and not first, device=device),
        end_overlap=end_overlap,
        end_t=torch.full((rows,), end_level, dtype=torch.long, device=device),
        use_end=~last if use_overlaps else torch.zeros(rows, dtype=torch.bool, device=device),
        start_inpainted=torch.full((rows,), first, device=device),
        end_inpainted=last,
    )


def chunk_counts(num_chunks: int | Sequence[int] | torch.Tensor, rows: int) -> torch.Tensor:
    """Every row's chunk count (rows,) from one count for all rows or one per row, checked."""
    counts = torch.as_tensor(num_chunks, dtype=torch.long).flatten()
    if counts.numel() == 1:
        counts = counts.expand(rows)
    if counts.numel() != rows or bool((counts < 1).any()):
        raise ValueError(f"num_chunks: expected a count >= 1, or one per row ({rows}), got {num_chunks!r}")
    return counts


def compose(
    model: ChunkDenoiser,
    sampler: DDIMSampler,
    starts: torch.Tensor,
    goals: torch.Tensor,
    num_chunks: int | Sequence[int] | torch.Tensor,
    mode: Mode | str,
    denoise_steps: int,
    noise: torch.Tensor,
    guidance_weight: float = 2.0,
    on_step: StepHook | None = None,
    refine_x0: X0Refiner | None = None,
) -> torch.Tensor:
    """Sample mutually conditioned chunks for every row: ``num_chunks`` for all rows, or one count per row
    (rows with different counts share every network call, so problems that differ only in their chunk
    count batch into one pass; a row's result is what it would be alone, up to float rounding).

    starts, goals: (rows, dim) normalized; noise: (max count, rows, horizon, dim) initial samples (a row
    uses the first entries of its count). ``refine_x0``, if given, corrects every x0 estimate before its DDIM
    update. Returns (max count, rows, horizon, dim) normalized, with the start written exactly at the first
    frame of chunk 0 and the goal at the last frame of each row's last chunk; a row's chunks beyond its count
    are zero.
    """
    if mode not in _MODE_STEPS:
        raise ValueError(f"mode: expected one of {[m.value for m in MODES]}, got {mode!r}")
    rows = _Rows.of(starts, goals, num_chunks, noise)
    sampling = _ChunkSampling(model, sampler, rows, guidance_weight, refine_x0)
    schedule_pairs = sampler.timesteps(denoise_steps)
    step_all = _MODE_STEPS[Mode(mode)]
    for index, (t, t_prev) in enumerate(schedule_pairs):
        if on_step is not None:
            on_step(index, len(schedule_pairs))
        step_all(sampling.chunks, model.overlap, sampling.update, t, t_prev)
    return rows.assemble(sampling.chunks)


@dataclass(frozen=True)
class _Rows:
    """The rows of one ``compose`` call, in the order it samples them: sorted by chunk count, most first, when
    the counts differ (``order`` maps back; ``None`` when they are all equal), so that chunk k holds a prefix of
    the rows, ``sizes[k]`` of them (with a trailing 0 for the chunk after the last)."""

    counts: torch.Tensor
    starts: torch.Tensor
    goals: torch.Tensor
    noise: torch.Tensor
    order: torch.Tensor | None
    sizes: list[int]

    @classmethod
    def of(cls, starts: torch.Tensor, goals: torch.Tensor, num_chunks, noise: torch.Tensor) -> _Rows:
        """The rows checked against ``noise`` and sorted when their chunk counts differ."""
        rows = starts.shape[0]
        counts = chunk_counts(num_chunks, rows)
        n = int(counts.max()) if rows else 1
        if noise.shape[:2] != (n, rows):
            raise ValueError(f"noise: expected shape ({n}, {rows}, H, D), got {tuple(noise.shape)}")
        order = None
        if bool((counts != n).any()):  # most chunks first: chunk k then holds a prefix of the rows
            order = torch.sort(counts, descending=True, stable=True).indices
            counts, starts, goals, noise = counts[order], starts[order], goals[order], noise[:, order]
        sizes = [int((counts > k).sum()) for k in range(n)] + [0]  # rows that have chunk k
        return cls(counts, starts, goals, noise, order, sizes)

    def initial_chunks(self) -> list[torch.Tensor]:
        """Every chunk's starting sample: its rows' share of the noise, copied (sampling updates chunks)."""
        return [self.noise[k, : self.sizes[k]].clone() for k in range(len(self.sizes) - 1)]

    def inpaint(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Chunk ``k`` (``x``, in place) with the start at the first frame of chunk 0 and the goal at the last
        frame of every row whose last chunk it is."""
        if k == 0:
            x[:, 0] = self.starts
        if self.sizes[k + 1] < self.sizes[k]:  # some rows end at this chunk
            ending = slice(self.sizes[k + 1], self.sizes[k])
            x[ending, -1] = self.goals[ending]
        return x

    def assemble(self, chunks: list[torch.Tensor]) -> torch.Tensor:
        """The sampled chunks as (max count, rows, horizon, dim) in the caller's row order, zero beyond a row's
        count, with its start and goal written exactly."""
        if self.order is None:
            out = torch.stack(chunks)
            out[0, :, 0] = self.starts
            out[-1, :, -1] = self.goals
            return out
        out = self.noise.new_zeros(self.noise.shape)
        for k, chunk in enumerate(chunks):
            out[k, : self.sizes[k]] = chunk
        out[0, :, 0] = self.starts
        out[self.counts - 1, torch.arange(len(self.counts)), -1] = self.goals
        return out[:, torch.argsort(self.order)]


class _ChunkSampling:
    """The chunks being sampled, and the one way a mode's step changes them: ``update`` denoises the listed
    chunks in one network call, each inpainted first, and writes back the DDIM step."""

    def __init__(self, model: ChunkDenoiser, sampler: DDIMSampler, rows: _Rows, guidance_weight, refine_x0):
        self.model, self.sampler, self.rows = model, sampler, rows
        self.guidance_weight, self.refine_x0 = guidance_weight, refine_x0
        self.chunks = rows.initial_chunks()

    def update(self, indices: list[int], conditions: list[ChunkConditions], t: int, t_prev: int, guided: bool):
        """One DDIM step (t -> t_prev) of the chunks ``indices`` under ``conditions``; ``guided``: with
        classifier-free guidance (the overlap-conditioned modes), else the plain clamped prediction (GSC)."""
        chunks, sizes = self.chunks, self.rows.sizes
        x_in = torch.cat([self.rows.inpaint(k, chunks[k]) for k in indices])
        cond = ChunkConditions.cat(conditions)
        t_vec = torch.full((x_in.shape[0],), t, dtype=torch.long, device=x_in.device)
        if guided:
            x0 = guided_x0(self.model, x_in, t_vec, cond, self.guidance_weight)
        else:
            x0 = self.model(x_in, t_vec, cond).clamp(-1.0, 1.0)
        if self.refine_x0 is not None:
            x0 = self.refine_x0(x0)
        updated = self.sampler.step(x_in, x0, t, t_prev).split([sizes[k] for k in indices])
        for k, x in zip(indices, updated, strict=True):
            chunks[k] = x


# One denoising step of every chunk, per mode: (chunks, overlap, update, t, t_prev). ``update(indices,
# conditions, t, t_prev, guided)`` denoises the listed chunks in one call. A neighbour updated earlier in the
# same step is labelled t - 1 (method.md §8.4).
def _step_parallel(chunks, overlap, update, t, t_prev) -> None:
    n = len(chunks)
    update(list(range(n)), [_chunk_conditions(chunks, k, overlap, t, t, True) for k in range(n)], t, t_prev, True)


def _step_autoregressive(chunks, overlap, update, t, t_prev) -> None:
    fresh = max(t - 1, 0)
    for k in range(len(chunks)):
        update([k], [_chunk_conditions(chunks, k, overlap, fresh, t, True)], t, t_prev, True)


def _step_backward_autoregressive(chunks, overlap, update, t, t_prev) -> None:
    fresh = max(t - 1, 0)
    for k in reversed(range(len(chunks))):
        update([k], [_chunk_conditions(chunks, k, overlap, t, fresh, True)], t, t_prev, True)


def _step_gsc(chunks, overlap, update, t, t_prev) -> None:
    n = len(chunks)
    # Average the overlapping frames' estimates (GSC; only for rows of more than 2 chunks, as the reference
    # does), then denoise unconditioned. Rows are sorted by chunk count: those of chunk k + 1 are a prefix.
    averaged = chunks[2].shape[0] if n > 2 else 0  # the rows with more than 2 chunks
    for k in range(n - 1):
        m = min(averaged, chunks[k + 1].shape[0])
        if m == 0:
            break
        mean = 0.5 * (chunks[k][:m, -overlap:] + chunks[k + 1][:m, :overlap])
        chunks[k][:m, -overlap:] = mean
        chunks[k + 1][:m, :overlap] = mean
    update(list(range(n)), [_chunk_conditions(chunks, k, overlap, t, t, False) for k in range(n)], t, t_prev, False)


_MODE_STEPS = {
    Mode.PARALLEL: _step_parallel,
    Mode.AUTOREGRESSIVE: _step_autoregressive,
    Mode.BACKWARD_AUTOREGRESSIVE: _step_backward_autoregressive,
    Mode.GSC: _step_gsc,
}


def sample_monolithic(
    model: MonolithicDenoiser,
    sampler: DDIMSampler,
    starts: torch.Tensor,
    goals: torch.Tensor,
    denoise_steps: int,
    noise: torch.Tensor,
    on_step: StepHook | None = None,
    refine_x0: X0Refiner | None = None,
) -> torch.Tensor:
    """Decision-Diffuser baseline: one sample at the full horizon of ``noise`` (rows, horizon, dim), start
    and goal inpainted before every step and once more at the end (method.md §6.1)."""
    x = noise.clone()
    pairs = sampler.timesteps(denoise_steps)
    for index, (t, t_prev) in enumerate(pairs):
        if on_step is not None:
            on_step(index, len(pairs))
        x[:, 0], x[:, -1] = starts, goals
        t_vec = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        x0 = model(x, t_vec).clamp(-1.0, 1.0)
        x = sampler.step(x, x0 if refine_x0 is None else refine_x0(x0), t, t_prev)
    x[:, 0], x[:, -1] = starts, goals
    return x


def junction_scores(chunks: torch.Tensor, overlap: int) -> torch.Tensor:
    """Overlap inconsistency of every candidate: the sum over junctions of the mean squared difference
    between the two chunks' copies of the shared frames (world units). chunks: (n, rows, H, D) -> (rows,)."""
    if chunks.shape[0] < 2:
        return chunks.new_zeros(chunks.shape[1])
    tails, heads = chunks[:-1, :, -overlap:], chunks[1:, :, :overlap]
    return ((tails - heads) ** 2).mean(dim=(2, 3)).sum(dim=0)


def rank_candidates(scores: torch.Tensor, violations: torch.Tensor | None = None) -> torch.Tensor:
    """Candidate indices, most consistent (lowest score) first; ties keep the original order. With
    ``violations`` (rows,) (map-aware ranking), fewer violations come first and the score breaks ties."""
    order = torch.sort(scores, stable=True).indices
    if violations is None:
        return order
    return order[torch.sort(violations[order], stable=True).indices]


def blend_weights(overlap: int, beta: float = 2.0) -> torch.Tensor:
    """Weight of the earlier chunk over the L shared frames: 1 at the first, 0 at the last, decaying as
    ``(exp(-beta tau / (L-1)) - exp(-beta)) / (1 - exp(-beta))``."""
    if overlap == 1:
        return torch.ones(1)
    tau = torch.arange(overlap, dtype=torch.float64)
    w = (torch.exp(-beta * tau / (overlap - 1)) - math.exp(-beta)) / (1.0 - math.exp(-beta))
    return w.to(torch.float32)


def blend_chunks(chunks: torch.Tensor, overlap: int, beta: float = 2.0) -> torch.Tensor:
    """Merge chunks (n, ..., H, D) into one trajectory (..., (H - L) n + L, D).

    Unshared frames are copied from their chunk; each junction mixes the earlier chunk's tail and the
    later chunk's head with ``blend_weights``. Every output frame is written exactly once.
    """
    n, horizon = chunks.shape[0], chunks.shape[-2]
    step = horizon - overlap
    length = step * n + overlap
    out = chunks.new_empty((*chunks.shape[1:-2], length, chunks.shape[-1]))
    w = blend_weights(overlap, beta).to(chunks.dtype)[:, None]
    covered = 0
    for k in range(n):
        lo = 0 if k == 0 else overlap
        hi = horizon if k == n - 1 else step
        if k * step + lo != covered:
            raise AssertionError("blend: output frames not tiled in order")
        out[..., k * step + lo : k * step + hi, :] = chunks[k, ..., lo:hi, :]
        covered = k * step + hi
        if k < n - 1:
            junction = slice((k + 1) * step, (k + 1) * step + overlap)
            out[..., junction, :] = w * chunks[k, ..., step:, :] + (1 - w) * chunks[k + 1, ..., :overlap, :]
            covered = junction.stop
    if covered != length:
        raise AssertionError(f"blend: wrote {covered} of {length} frames")
    return out

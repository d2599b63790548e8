import math

import pytest
import torch
from conftest import HORIZON, OVERLAP, tiny_denoiser

from compdiffuser.compose import (
    MODES,
    blend_chunks,
    blend_weights,
    compose,
    junction_scores,
    rank_candidates,
)
from compdiffuser.diffusion import DDIMSampler, NoiseSchedule
from compdiffuser.types import Mode

SAMPLER = DDIMSampler(NoiseSchedule())
STEP = HORIZON - OVERLAP


class SpyDenoiser(torch.nn.Module):
    """Wraps a denoiser and records every call's inputs."""

    def __init__(self):
        super().__init__()
        self.inner = tiny_denoiser()
        self.overlap = self.inner.overlap
        self.calls = []

    def forward(self, x, t, cond):
        self.calls.append((x.clone(), t.clone(), cond))
        return self.inner(x, t, cond)


def run(mode, n, rows=3, model=None, seed=0, steps=4):
    g = torch.Generator().manual_seed(seed)
    starts, goals = torch.rand(rows, 2, generator=g) - 0.5, torch.rand(rows, 2, generator=g) - 0.5
    noise = torch.randn(n, rows, HORIZON, 2, generator=g)
    with torch.no_grad():
        out = compose(model or tiny_denoiser(), SAMPLER, starts, goals, n, mode, steps, noise)
    return out, starts, goals


def test_blend_weights_at_both_ends():
    w = blend_weights(56, beta=2.0)
    assert float(w[0]) == pytest.approx(1.0) and float(w[-1]) == pytest.approx(0.0, abs=1e-7)
    assert torch.all(w[1:] < w[:-1])
    tau = 20
    expected = (math.exp(-2 * tau / 55) - math.exp(-2)) / (1 - math.exp(-2))
    assert float(w[tau]) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize(("horizon", "overlap"), [(160, 56), (40, 14), (16, 6), (8, 4)])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_blend_writes_every_frame_once(horizon, overlap, n):
    step = horizon - overlap
    # chunk k holds the value 10^k everywhere, so each output frame reveals which chunks it came from
    chunks = torch.stack([torch.full((horizon, 1), 10.0**k) for k in range(n)])
    out = blend_chunks(chunks, overlap)[:, 0]
    assert out.shape == (step * n + overlap,)
    w = blend_weights(overlap)
    expected = torch.empty_like(out)
    for frame in range(len(out)):
        owners = [k for k in range(n) if k * step <= frame < k * step + horizon]
        if len(owners) == 1:
            expected[frame] = 10.0 ** owners[0]
        else:
            k = owners[0]
            tau = frame - (k + 1) * step
            expected[frame] = w[tau] * 10.0**k + (1 - w[tau]) * 10.0 ** (k + 1)
    torch.testing.assert_close(out, expected)


def test_blend_of_consistent_chunks_reproduces_the_trajectory():
    full = torch.randn(STEP * 4 + OVERLAP, 2)
    chunks = torch.stack([full[k * STEP : k * STEP + HORIZON] for k in range(4)])
    torch.testing.assert_close(blend_chunks(chunks, OVERLAP), full)


def test_junction_scores_and_ranking():
    chunks = torch.zeros(3, 2, HORIZON, 2)
    chunks[1, 0, :OVERLAP] = 1.0  # candidate 0: junction 0 off by 1 everywhere -> MSE 1
    chunks[2, 0, :OVERLAP] = 2.0  # ... and junction 1 off by 1 (chunk 1 tail is 0) -> MSE 4
    chunks[1, 1, -OVERLAP:] = 0.5  # candidate 1: junction 0 exact, junction 1 MSE 0.25
    scores = junction_scores(chunks, OVERLAP)
    torch.testing.assert_close(scores, torch.tensor([5.0, 0.25]))
    assert rank_candidates(scores).tolist() == [1, 0]
    assert rank_candidates(torch.tensor([0.2, 0.1, 0.2, 0.05])).tolist() == [3, 1, 0, 2]
    assert junction_scores(chunks[:1], OVERLAP).tolist() == [0.0, 0.0]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n", [1, 2, 3, 8])
def test_compose_shapes_and_endpoints(mode, n):
    out, starts, goals = run(mode, n)
    assert out.shape == (n, 3, HORIZON, 2)
    torch.testing.assert_close(out[0, :, 0], starts, rtol=0, atol=0)
    torch.testing.assert_close(out[-1, :, -1], goals, rtol=0, atol=0)
    assert out.abs().max() <= 1.0 + 1e-5
    again, _, _ = run(mode, n)
    torch.testing.assert_close(out, again, rtol=0, atol=0)


def test_parallel_is_one_call_per_step_with_neighbours_from_the_previous_step():
    spy = SpyDenoiser()
    run("parallel", 3, rows=2, model=spy, steps=4)
    assert len(spy.calls) == 4
    x, t, cond = spy.calls[0]
    assert x.shape[0] == 2 * 3 * 2  # (conditional + unconditional) x chunks x rows
    assert torch.all(cond.start_t == t) and torch.all(cond.end_t == t)
    half = 3 * 2
    assert cond.use_start[:half].tolist() == [False] * 2 + [True] * 4
    assert cond.use_end[:half].tolist() == [True] * 4 + [False] * 2
    assert not bool(cond.use_start[half:].any() or cond.use_end[half:].any())
    assert cond.start_inpainted[:half].tolist() == [True] * 2 + [False] * 4  # kept in the unguided half too
    assert cond.start_inpainted[half:].tolist() == [True] * 2 + [False] * 4


@pytest.mark.parametrize(("mode", "order"), [("autoregressive", [0, 1, 2]), ("backward_autoregressive", [2, 1, 0])])
def test_autoregressive_order_and_labels(mode, order):
    spy = SpyDenoiser()
    run(mode, 3, rows=2, model=spy, steps=3)
    assert len(spy.calls) == 3 * 3
    t0 = int(spy.calls[0][1][0])
    for position, k in enumerate(order):
        x, _, cond = spy.calls[position]
        rows = x.shape[0] // 2 if bool((cond.use_start | cond.use_end).any()) else x.shape[0]
        assert bool(cond.start_inpainted[0]) == (k == 0) and bool(cond.end_inpainted[0]) == (k == 2)
        forward = mode == "autoregressive"
        if k > 0:
            assert int(cond.start_t[0]) == (t0 - 1 if forward else t0)
        if k < 2:
            assert int(cond.end_t[0]) == (t0 if forward else t0 - 1)
        assert rows == 2


def test_forward_autoregressive_sees_the_updated_previous_chunk():
    spy = SpyDenoiser()
    run("autoregressive", 2, rows=1, model=spy, steps=2)
    # call 0 updates chunk 0; call 1 conditions chunk 1 on chunk 0's tail as just updated
    (x0_in, t0, c0), (_, _, c1) = spy.calls[0], spy.calls[1]
    with torch.no_grad():
        prediction = spy.inner(x0_in, t0, c0)
        uncond = spy.inner(x0_in, t0, c0.without_overlaps())
    conditional, unconditional = prediction[:1], uncond[:1]
    guided = (unconditional + 2.0 * (conditional - unconditional)).clamp(-1, 1)
    t, t_prev = SAMPLER.timesteps(2)[0]
    updated = SAMPLER.step(x0_in[:1], guided, t, t_prev)
    torch.testing.assert_close(c1.start_overlap[:1], updated[:, -OVERLAP:])


def test_gsc_averages_junctions_only_beyond_two_chunks():
    spy = SpyDenoiser()
    run("gsc", 3, rows=2, model=spy, steps=2)
    x, _, cond = spy.calls[0]
    assert x.shape[0] == 3 * 2  # unguided: one pass
    assert not bool((cond.use_start | cond.use_end).any())
    chunks = x.view(3, 2, HORIZON, 2)
    for k in range(2):
        torch.testing.assert_close(chunks[k, :, -OVERLAP:], chunks[k + 1, :, :OVERLAP])
    spy = SpyDenoiser()
    run("gsc", 2, rows=2, model=spy, steps=2)
    chunks = spy.calls[0][0].view(2, 2, HORIZON, 2)
    assert not torch.allclose(chunks[0, :, -OVERLAP:], chunks[1, :, :OVERLAP])


def test_unknown_mode_and_bad_noise_are_refused():
    with pytest.raises(ValueError, match="mode: expected"):
        run("sideways", 2)
    with pytest.raises(ValueError, match="noise: expected shape"):
        compose(
            tiny_denoiser(),
            SAMPLER,
            torch.zeros(2, 2),
            torch.zeros(2, 2),
            3,
            "parallel",
            2,
            torch.zeros(2, 2, HORIZON, 2),
        )


@pytest.mark.parametrize("mode", MODES)
def test_rows_with_different_chunk_counts_compose_as_each_alone(mode):
    """Problems that differ only in their chunk count share every network call; each row's chunks are the
    ones it gets alone (float64: bit for bit up to batched-kernel rounding), its goal at its own last chunk."""
    model = tiny_denoiser().double()
    counts = [2, 5, 1, 3, 5, 3]  # unsorted on purpose: compose sorts and restores the rows
    rows, top = len(counts), max(counts)
    g = torch.Generator().manual_seed(3)
    starts = (torch.rand(rows, 2, generator=g) - 0.5).double()
    goals = (torch.rand(rows, 2, generator=g) - 0.5).double()
    noise = torch.randn(top, rows, HORIZON, 2, generator=g).double()
    spy = SpyDenoiser()
    spy.inner = model
    with torch.no_grad():
        together = compose(spy, SAMPLER, starts, goals, counts, mode, 4, noise)
        for r, n in enumerate(counts):
            alone = compose(model, SAMPLER, starts[r : r + 1], goals[r : r + 1], n, mode, 4, noise[:n, r : r + 1])
            torch.testing.assert_close(together[:n, r : r + 1], alone, rtol=0, atol=1e-9)
            assert torch.all(together[n:, r] == 0)
            assert torch.equal(together[n - 1, r, -1], goals[r]) and torch.equal(together[0, r, 0], starts[r])
    # one call per step (parallel, GSC) or per chunk position and step (autoregressive), as for equal counts
    per_step = 1 if Mode(mode) in (Mode.PARALLEL, Mode.GSC) else top
    assert len(spy.calls) == 4 * per_step


def test_chunk_counts_are_checked():
    starts = torch.zeros(2, 2)
    with pytest.raises(ValueError, match="num_chunks"):
        compose(tiny_denoiser(), SAMPLER, starts, starts, [2, 0], "parallel", 2, torch.zeros(2, 2, HORIZON, 2))
    with pytest.raises(ValueError, match="num_chunks"):
        compose(tiny_denoiser(), SAMPLER, starts, starts, [2, 2, 2], "parallel", 2, torch.zeros(2, 2, HORIZON, 2))

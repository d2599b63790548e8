import math

import pytest
import torch
from conftest import HORIZON, OVERLAP, tiny_denoiser

from compdiffuser.diffusion import (
    ConditionProbabilities,
    DDIMSampler,
    NoiseSchedule,
    chunk_denoiser_loss,
    guided_x0,
    sample_training_conditions,
)
from compdiffuser.networks import ChunkConditions


@pytest.fixture(scope="module")
def schedule():
    return NoiseSchedule()


def test_cosine_schedule_reference_values(schedule):
    """method.md §3.1."""
    a = schedule.alphas_cumprod
    assert schedule.betas.dtype == torch.float32 and len(a) == 512
    assert float(a[0]) == pytest.approx(0.99991, abs=1e-5)
    assert float(a[100]) == pytest.approx(0.9013, abs=1e-4)
    assert float(a[255]) == pytest.approx(0.4938, abs=1e-4)
    assert float(a[490]) == pytest.approx(0.00408, abs=1e-5)
    assert float(a[511]) == pytest.approx(9e-9, rel=0.5)
    assert float(schedule.betas[511]) == pytest.approx(0.999)


def test_q_sample(schedule):
    x0, noise = torch.ones(2, 3, 2), torch.full((2, 3, 2), 2.0)
    t = torch.tensor([0, 255])
    out = schedule.q_sample(x0, t, noise)
    for row in range(2):
        a = float(schedule.alphas_cumprod[t[row]])
        torch.testing.assert_close(out[row], torch.full((3, 2), math.sqrt(a) + 2 * math.sqrt(1 - a)))


def test_ddim_time_grid(schedule):
    sampler = DDIMSampler(schedule)
    pairs = sampler.timesteps(50)
    assert [t for t, _ in pairs] == list(range(490, -1, -10))
    assert pairs[0] == (490, 480) and pairs[-1] == (0, -10)
    assert [t for t, _ in sampler.timesteps(10)] == list(range(459, -1, -51))
    with pytest.raises(ValueError, match="denoise_steps"):
        sampler.timesteps(0)


def test_one_ddim_step_by_hand(schedule):
    """x_t' = sqrt(a') x0 + sqrt(1 - a' - s2) eps, eps from the clamped x0, s2 the eta = 1 variance."""
    sampler = DDIMSampler(schedule)
    x_t, x0 = torch.tensor([[[0.3, -1.2]]]), torch.tensor([[[0.5, -0.25]]])
    a, a_prev = float(schedule.alphas_cumprod[490]), float(schedule.alphas_cumprod[480])
    expected = []
    for xt, x0v in ((0.3, 0.5), (-1.2, -0.25)):
        eps = (xt - math.sqrt(a) * x0v) / math.sqrt(1 - a)
        s2 = (1 - a_prev) / (1 - a) * (1 - a / a_prev)
        expected.append(math.sqrt(a_prev) * x0v + math.sqrt(1 - a_prev - s2) * eps)
    torch.testing.assert_close(sampler.step(x_t, x0, 490, 480), torch.tensor([[expected]]))
    torch.testing.assert_close(sampler.step(x_t, x0, 0, -10), x0)  # the last step returns x0


def test_training_condition_draw(schedule):
    rows = 20_000
    x0 = torch.rand(rows, HORIZON, 2) * 2 - 1
    t = torch.randint(0, 512, (rows,), generator=torch.Generator().manual_seed(0))
    x_t = schedule.q_sample(x0, t, torch.randn(x0.shape))
    x_in, cond, weights = sample_training_conditions(
        x0, x_t, t, OVERLAP, schedule, torch.Generator().manual_seed(1), ConditionProbabilities()
    )
    for use, inpaint in ((cond.use_start, cond.start_inpainted), (cond.use_end, cond.end_inpainted)):
        assert float(use.float().mean()) == pytest.approx(0.4, abs=0.015)
        assert float(inpaint.float().mean()) == pytest.approx(0.4, abs=0.015)
        assert not bool((use & inpaint).any())
    both_dropped = ~(cond.use_start | cond.start_inpainted) & ~(cond.use_end | cond.end_inpainted)
    assert float(both_dropped.float().mean()) == pytest.approx(0.04, abs=0.006)
    torch.testing.assert_close(x_in[cond.start_inpainted, 0], x0[cond.start_inpainted, 0])
    torch.testing.assert_close(x_in[~cond.start_inpainted, 0], x_t[~cond.start_inpainted, 0])
    assert torch.all(weights[cond.end_inpainted, -1] == 0) and torch.all(weights[~cond.end_inpainted, -1] == 1)
    assert torch.all(weights[:, 1:-1] == 1)
    assert set((t - cond.start_t).unique().tolist()) <= {0, 1} and torch.all(cond.end_t >= 0)


def test_loss_is_finite_and_trains():
    model = tiny_denoiser().train()
    schedule = NoiseSchedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.linspace(-1, 1, HORIZON)[None, :, None].repeat(8, 1, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        loss = chunk_denoiser_loss(model, x0, schedule, g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert math.isfinite(losses[0]) and sum(losses[-5:]) < sum(losses[:5])


def test_guidance_interpolates_in_x0_space():
    model = tiny_denoiser()
    rows = 2
    cond = ChunkConditions(
        torch.randn(rows, OVERLAP, 2),
        torch.full((rows,), 3),
        torch.ones(rows, dtype=torch.bool),
        torch.randn(rows, OVERLAP, 2),
        torch.full((rows,), 3),
        torch.zeros(rows, dtype=torch.bool),
        torch.zeros(rows, dtype=torch.bool),
        torch.ones(rows, dtype=torch.bool),
    )
    x, t = torch.randn(rows, HORIZON, 2), torch.tensor([10, 10])
    with torch.no_grad():
        conditional = model(x, t, cond).clamp(-1, 1)
        unconditional = model(x, t, cond.without_overlaps())
        torch.testing.assert_close(guided_x0(model, x, t, cond, 1.0), conditional)
        torch.testing.assert_close(guided_x0(model, x, t, cond, 0.0), unconditional.clamp(-1, 1))
        raw = model(x, t, cond)
        expected = (unconditional + 2.0 * (raw - unconditional)).clamp(-1, 1)
        torch.testing.assert_close(guided_x0(model, x, t, cond, 2.0), expected)

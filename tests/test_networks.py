import pytest
import torch
from conftest import HORIZON, OVERLAP, tiny_denoiser

from compdiffuser.networks import (
    ChunkConditions,
    ChunkDenoiser,
    DenoiserConfig,
    InverseDynamics,
    InverseDynamicsConfig,
    MonolithicConfig,
    MonolithicDenoiser,
    SinusoidalEmbedding,
    count_parameters,
)


def conditions(rows, use_start=True, use_end=True, start_inpainted=False, end_inpainted=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    flag = lambda v: torch.full((rows,), v)  # noqa: E731
    return ChunkConditions(
        torch.randn(rows, OVERLAP, 2, generator=g),
        torch.full((rows,), 7),
        flag(use_start),
        torch.randn(rows, OVERLAP, 2, generator=g),
        torch.full((rows,), 7),
        flag(use_end),
        flag(start_inpainted),
        flag(end_inpainted),
    )


def test_reference_parameter_counts():
    """method.md §2.8: the reference denoiser, one overlap encoder and the DD baseline."""
    reference = ChunkDenoiser(2, 160, 56, DenoiserConfig.reference())
    assert count_parameters(reference) == 92_927_138
    assert count_parameters(reference.start_encoder) == 3_049_760
    assert count_parameters(reference.start_encoder.head) == 1_935_360
    assert count_parameters(reference.time) == 74_208
    assert count_parameters(MonolithicDenoiser(2, 160, MonolithicConfig())) == 63_806_050


def test_sinusoidal_embedding_sine_first():
    emb = SinusoidalEmbedding(8)(torch.tensor([0.0, 1.0]))
    assert emb.shape == (2, 8)
    torch.testing.assert_close(emb[0], torch.tensor([0, 0, 0, 0, 1, 1, 1, 1.0]))
    torch.testing.assert_close(emb[1, 0], torch.sin(torch.tensor(1.0)))  # f_0 = 1


def test_fully_convolutional_shapes():
    model = tiny_denoiser()
    for horizon in (HORIZON, 2 * HORIZON):
        x = torch.randn(3, horizon, 2)
        assert model(x, torch.tensor([0, 5, 511]), conditions(3)).shape == (3, horizon, 2)
    with pytest.raises(ValueError, match="multiple of"):
        model(torch.randn(1, HORIZON + 1, 2), torch.tensor([0]), conditions(1))


def test_dropped_overlaps_are_ignored_and_used_ones_matter():
    model = tiny_denoiser()
    x, t = torch.randn(2, HORIZON, 2), torch.tensor([100, 100])
    with torch.no_grad():
        dropped_a = model(x, t, conditions(2, use_start=False, use_end=False, seed=1))
        dropped_b = model(x, t, conditions(2, use_start=False, use_end=False, seed=2))
        used_a = model(x, t, conditions(2, seed=1))
        used_b = model(x, t, conditions(2, seed=2))
    torch.testing.assert_close(dropped_a, dropped_b)
    assert not torch.allclose(used_a, used_b)


def test_inpainting_tokens_change_the_prediction():
    model = tiny_denoiser()
    x, t = torch.randn(1, HORIZON, 2), torch.tensor([50])
    with torch.no_grad():
        plain = model(x, t, conditions(1, use_start=False))
        token = model(x, t, conditions(1, use_start=False, start_inpainted=True))
    assert not torch.allclose(plain, token)


def test_a_side_cannot_be_both_conditioned_and_inpainted():
    with pytest.raises(ValueError, match="both overlap-conditioned and inpainted"):
        conditions(1, use_start=True, start_inpainted=True)


def test_monolithic_and_inverse_dynamics_shapes():
    mono = MonolithicDenoiser(2, 16, MonolithicConfig(base_dim=8, dim_mults=(1, 2), time_dim=8))
    assert mono(torch.randn(2, 24, 2), torch.tensor([1, 2])).shape == (2, 24, 2)
    inv = InverseDynamics(2, 2, InverseDynamicsConfig(hidden_dim=16, hidden_layers=2))
    assert inv(torch.randn(5, 2), torch.randn(5, 2)).shape == (5, 2)

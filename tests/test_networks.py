import math

import pytest
import torch
from conftest import HORIZON, OVERLAP, tiny_denoiser

from compdiffuser import networks
from compdiffuser.networks import (
    ChunkConditions,
    ChunkDenoiser,
    DenoiserConfig,
    FourierFeatures,
    InverseDynamics,
    InverseDynamicsConfig,
    Mish,
    MonolithicConfig,
    MonolithicDenoiser,
    SinusoidalEmbedding,
    count_parameters,
)
from compdiffuser.runtime import inference_shortcuts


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


def test_fourier_features_by_hand():
    x = torch.tensor([[[0.25, -0.5]]])  # (batch, frames, state_dim)
    features = FourierFeatures(2, octaves=2)(x)
    pi = torch.pi
    expected = [0.25, -0.5]
    expected += [math.sin(pi * 0.25), math.sin(2 * pi * 0.25), math.sin(-pi * 0.5), math.sin(-2 * pi * 0.5)]
    expected += [math.cos(pi * 0.25), math.cos(2 * pi * 0.25), math.cos(-pi * 0.5), math.cos(-2 * pi * 0.5)]
    torch.testing.assert_close(features, torch.tensor([[expected]]))
    assert FourierFeatures(2, octaves=0)(x) is x  # the reference's raw input


def test_fourier_inputs_widen_only_the_first_layers():
    plain = tiny_denoiser()
    fourier = tiny_denoiser(input_octaves=3)
    assert fourier.unet.downs[0][0].block1[0].in_channels == 2 * 7
    assert fourier.start_encoder.levels[0][0].block1[0].in_channels == 2 * 7
    x = torch.randn(3, HORIZON, 2)
    assert fourier(x, torch.tensor([0, 5, 511]), conditions(3)).shape == (3, HORIZON, 2)
    extra = count_parameters(fourier) - count_parameters(plain)
    first_convs = [fourier.unet.downs[0][0], fourier.start_encoder.levels[0][0], fourier.end_encoder.levels[0][0]]
    # each first block: its conv kernel and its 1x1 residual see 12 more input channels
    assert extra == sum(12 * b.block1[0].out_channels * (b.block1[0].kernel_size[0] + 1) for b in first_convs)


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


def test_inference_mish_is_torchs_mish():
    x = torch.cat([torch.linspace(-60.0, 60.0, 200_001), torch.tensor([0.0, -0.0, 1e-30, -1e-30, 88.0, -104.0])])
    exact = torch.nn.functional.mish(x)
    with torch.inference_mode():
        fast = Mish()(x)
        with inference_shortcuts(mish=False):
            assert torch.equal(Mish()(x), exact)
    assert (fast - exact).abs().max().item() <= 2e-6
    far = (x.abs() > 1e-3) & (x.abs() < 20.0)  # relative error where mish(x) is well away from 0
    assert ((fast - exact).abs()[far] / exact.abs()[far]).max().item() <= 1e-5
    with torch.inference_mode():
        assert torch.isnan(Mish()(torch.full((8192,), float("nan")))).all()
        small = torch.linspace(-5.0, 5.0, 100)  # below MISH_MIN_ELEMENTS: PyTorch's kernel, bit for bit
        assert torch.equal(Mish()(small), torch.nn.functional.mish(small))
        half = x.to(torch.bfloat16)  # bfloat16 too
        assert torch.equal(Mish()(half), torch.nn.functional.mish(half))


def test_a_traced_mish_is_the_one_sigmoid_form():
    # What a compiled trunk's graph computes (compdiffuser.compiled, graph revision 2): the same function as
    # F.mish to float rounding, as one sigmoid and elementwise arithmetic a compiler fuses, at any size.
    x = torch.cat([torch.linspace(-60.0, 60.0, 200_001), torch.tensor([0.0, -0.0, 1e-30, -1e-30, 88.0, -104.0])])
    exact = torch.nn.functional.mish(x)
    traced = networks.mish_fusable_form(x)
    assert (traced - exact).abs().max().item() <= 2e-6
    far = (x.abs() > 1e-3) & (x.abs() < 20.0)
    assert ((traced - exact).abs()[far] / exact.abs()[far]).max().item() <= 1e-5
    with torch.no_grad():
        graph = torch.export.export(Mish(), (torch.randn(2, 8),)).graph_module.code
    training = torch.export.export(Mish(), (torch.randn(2, 8, requires_grad=True),)).graph_module.code
    assert "sigmoid" in graph and "mish" not in graph
    assert "mish" in training  # with gradients (training) it stays F.mish


def test_mish_gradients_are_torchs_and_the_input_is_untouched():
    x = torch.randn(4, 8, 10, requires_grad=True)
    before = x.detach().clone()
    Mish()(x).sum().backward()
    y = before.clone().requires_grad_(True)
    torch.nn.functional.mish(y).sum().backward()
    assert torch.equal(x.grad, y.grad)
    with torch.no_grad():
        Mish()(x)
    assert torch.equal(x.detach(), before)


@pytest.mark.parametrize(
    "shortcuts", [(True, False, False), (False, True, False), (False, False, True), (True, True, True)]
)
def test_inference_shortcuts_compute_the_same_function(shortcuts):
    model = tiny_denoiser().eval()
    rows = 64  # enough that the first blocks' activations take the fast Mish (MISH_MIN_ELEMENTS)
    g = torch.Generator().manual_seed(0)
    x, t = torch.randn(rows, HORIZON, 2, generator=g), torch.randint(0, 512, (rows,), generator=g)
    cond = conditions(rows)
    # every mix of sides: both overlaps, one, none (GSC), and inpainted ends in place of an overlap
    cond.use_start[::2] = False
    cond.use_end[::3] = False
    cond.start_inpainted[::4] = True
    cond.use_start[::4] = False
    seen, layouts = [], []
    model.start_encoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].shape[0]))
    model.unet.final[0][0].register_forward_pre_hook(lambda module, args: layouts.append(args[0].dim()))
    with torch.inference_mode():
        with inference_shortcuts(*shortcuts):
            fast = model(x, t, cond)
        assert seen == [int(cond.use_start.sum()) if shortcuts[1] else rows]  # unused rows skipped, or not
        assert layouts == [4 if shortcuts[2] else 3]  # (batch, channels, 1, length) channels-last, or 1-D
        with inference_shortcuts(False, False, False):
            exact = model(x, t, cond)
        none_used = cond.without_overlaps()
        with inference_shortcuts(*shortcuts):
            fast_none = model(x, t, none_used)
        with inference_shortcuts(False, False, False):
            exact_none = model(x, t, none_used)
    if shortcuts[0]:
        assert not torch.equal(fast, exact)  # our Mish did run (it rounds differently)
    assert (fast - exact).abs().max().item() < 1e-5
    assert (fast_none - exact_none).abs().max().item() < 1e-5
    assert model.training is False


@pytest.mark.parametrize("kind", ["chunk", "monolithic"])
def test_the_channels_last_layout_trains_the_same_function(kind):
    """The layout is used in training too: the same loss and the same gradients, to float rounding, and
    the same parameters (names and shapes: checkpoints do not change)."""
    from compdiffuser.networks import MonolithicConfig, MonolithicDenoiser

    torch.manual_seed(0)
    if kind == "chunk":
        model = tiny_denoiser().train()
    else:
        model = MonolithicDenoiser(2, HORIZON, MonolithicConfig(base_dim=8, dim_mults=(1, 2), time_dim=8)).train()
    g = torch.Generator().manual_seed(1)
    x, t = torch.randn(6, HORIZON, 2, generator=g), torch.randint(0, 512, (6,), generator=g)
    results = []
    for layout in (False, True):
        model.zero_grad()
        with inference_shortcuts(channels_last=layout):
            out = model(x, t, conditions(6)) if kind == "chunk" else model(x, t)
        out.square().mean().backward()
        results.append((out.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (out_1d, grads_1d), (out_cl, grads_cl) = results
    torch.testing.assert_close(out_cl, out_1d, rtol=1e-5, atol=1e-5)
    assert set(grads_cl) == set(grads_1d) and len(grads_1d) > 10
    for name, grad in grads_1d.items():
        torch.testing.assert_close(grads_cl[name], grad, rtol=1e-4, atol=1e-5, msg=name)
    conv = model.unet.downs[0][0].block1[0]
    assert isinstance(conv, torch.nn.Conv1d) and conv.weight.dim() == 3  # checkpoints are unchanged


def test_the_laid_out_weights_follow_the_parameters():
    """Inference reuses a channels-last copy of each convolution weight; a load or an optimiser step that
    changes the parameters is seen at once, and a copy (the EMA's deepcopy) computes with its own weights."""
    import copy

    torch.manual_seed(0)
    model, other = tiny_denoiser().eval(), tiny_denoiser().eval()
    x, t, cond = torch.randn(3, HORIZON, 2), torch.full((3,), 40), conditions(3)
    with torch.inference_mode():
        first = model(x, t, cond)
        assert torch.equal(model(x, t, cond), first)  # the cached kernels, reused
    twin = copy.deepcopy(model)
    model.load_state_dict(other.state_dict())  # in place: the cached kernels are stale now
    with torch.inference_mode():
        torch.testing.assert_close(model(x, t, cond), other(x, t, cond), rtol=0, atol=0)
        torch.testing.assert_close(twin(x, t, cond), first, rtol=0, atol=0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01)
    with torch.inference_mode():
        moved = model(x, t, cond)
    with inference_shortcuts(channels_last=False), torch.inference_mode():
        torch.testing.assert_close(moved, model(x, t, cond), rtol=1e-5, atol=1e-5)
    assert not torch.equal(moved, other(x, t, cond))


def test_training_runs_every_encoder_row_with_gradients():
    model = tiny_denoiser().train()
    x, t, cond = torch.randn(4, HORIZON, 2), torch.full((4,), 40), conditions(4, use_start=False)
    model(x, t, cond).sum().backward()
    assert all(p.grad is not None for p in model.start_encoder.parameters())  # zeroed rows, but on the graph

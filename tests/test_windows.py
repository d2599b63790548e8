import numpy as np
import pytest
import torch

from compdiffuser.windows import InverseDynamicsPairs, Normalizer, TrajectoryWindows, WindowGeometry


def episodes(count=3, length=200, seed=0):
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.normal(size=(length, 2)), axis=0).astype(np.float32) for _ in range(count)]


def test_normalizer_round_trip_and_range():
    values = np.array([[0.0, -2.0], [10.0, 2.0], [5.0, 0.0]])
    norm = Normalizer.fit(values)
    assert norm.low == (0.0, -2.0) and norm.high == (10.0, 2.0)
    np.testing.assert_allclose(norm.normalize(values), [[-1, -1], [1, 1], [0, 0]])
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(values)), values)
    tensor = torch.tensor([[0.5, -0.5]])
    torch.testing.assert_close(norm.normalize(norm.unnormalize(tensor)), tensor)


def test_unnormalize_clips_out_of_range_values():
    norm = Normalizer((0.0,), (10.0,))
    np.testing.assert_allclose(norm.unnormalize(np.array([[1.5], [0.0], [-3.0]])), [[10.0], [5.0], [0.0]])
    np.testing.assert_allclose(norm.unnormalize(np.array([[1.00005]])), [[10.00025]])  # within tolerance


def test_normalizer_refuses_constant_dimension():
    with pytest.raises(ValueError, match="max > min"):
        Normalizer.fit(np.ones((4, 2)))


def test_reference_window_count_and_front_padding():
    eps = episodes()
    geometry = WindowGeometry(horizon=160, overlap=56)
    windows = TrajectoryWindows(eps, geometry, Normalizer.fit(np.concatenate(eps)))
    assert windows.starts_per_episode == 105  # method.md §1.4: starts 0..104 on 264 padded frames
    assert len(windows) == 3 * 105
    first = windows.normalizer.unnormalize(windows.window(torch.tensor([0])).numpy())[0]
    np.testing.assert_allclose(first[:65], np.repeat(eps[0][:1], 65, axis=0), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(first[65:], eps[0][1:96], rtol=1e-5, atol=1e-4)
    last = windows.normalizer.unnormalize(windows.window(torch.tensor([104])).numpy())[0]
    np.testing.assert_allclose(last, eps[0][40:200], rtol=1e-5, atol=1e-4)


def test_strided_windows_keep_every_kth_state():
    eps = episodes(count=1)
    geometry = WindowGeometry(horizon=40, overlap=14, stride=4)
    windows = TrajectoryWindows(eps, geometry, Normalizer.fit(eps[0]))
    assert windows.starts_per_episode == 264 - 157 + 1
    start = 64 + 7  # a window that begins inside the real trajectory
    frames = windows.normalizer.unnormalize(windows.window(torch.tensor([start])).numpy())[0]
    np.testing.assert_allclose(frames, eps[0][7 : 7 + 157 : 4], rtol=1e-5, atol=1e-4)
    batch = windows.sample(8, torch.Generator().manual_seed(0))
    assert batch.shape == (8, 40, 2) and batch.abs().max() <= 1.0


def test_geometry_rules():
    g = WindowGeometry(horizon=160, overlap=56)
    assert g.step == 104 and g.plan_length(3) == 368 and g.plan_length(8) == 888
    with pytest.raises(ValueError, match="overlap"):
        WindowGeometry(horizon=10, overlap=6)


def test_inverse_dynamics_pairs():
    eps = episodes(count=2, length=50)
    acts = [np.full((50, 2), 0.5, dtype=np.float32) for _ in eps]
    norm = Normalizer.fit(np.concatenate(eps))
    pairs = InverseDynamicsPairs(eps, acts, stride=4, state_normalizer=norm)
    assert len(pairs) == 2 * 46
    np.testing.assert_allclose(pairs.inputs[0, 2:].numpy(), norm.normalize(eps[0][4]), rtol=1e-5)
    inputs, actions = pairs.sample(5, torch.Generator().manual_seed(0))
    assert inputs.shape == (5, 4) and torch.all(actions == 0.5)

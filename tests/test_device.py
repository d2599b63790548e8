"""The device setting: the CPU behaviour is unchanged, GPUs are refused clearly where there are none, and
(where PyTorch sees a GPU) a plan on it is the CPU's plan up to float rounding."""

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from compdiffuser.planner import Planner
from compdiffuser.runtime import resolve_device
from server.settings import ServerSettings

START, GOAL = [1.0, 1.0], [5.0, 9.0]
HAS_CUDA = torch.cuda.is_available()


def test_names_resolve():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if HAS_CUDA else "cpu")
    for bad in ("gpu", "cuda:x", "", "mps:0"):
        with pytest.raises(ValueError, match="device: expected 'cpu', 'cuda', 'cuda:N' or 'auto'"):
            resolve_device(bad)


@pytest.mark.skipif(HAS_CUDA, reason="this machine has a GPU")
def test_a_gpu_that_is_not_there_is_refused(model_dir):
    with pytest.raises(ValueError, match=r"device: 'cuda' asked for, but PyTorch sees 0 CUDA device"):
        Planner.load(model_dir, device="cuda")
    with pytest.raises(ValidationError, match="device"):
        ServerSettings(device="cuda:0")


def test_server_settings_take_a_device():
    assert ServerSettings().device == "cpu"
    assert ServerSettings(device="Auto").device == "auto"
    with pytest.raises(ValidationError, match="device: expected"):
        ServerSettings(device="tpu")


@pytest.mark.parametrize("options", [{}, {"mode": "parallel"}, {"mode": "autoregressive", "obstacle_guidance": 0.5}])
def test_cpu_plans_are_unchanged(model_dir, options):
    default = Planner.load(model_dir).plan(START, GOAL, seed=7, num_chunks=3, **options)
    explicit = Planner.load(model_dir, device="cpu").plan(START, GOAL, seed=7, num_chunks=3, **options)
    assert Planner.load(model_dir).device == torch.device("cpu")
    np.testing.assert_array_equal(default.trajectory, explicit.trajectory)
    np.testing.assert_array_equal(default.actions, explicit.actions)
    np.testing.assert_array_equal(default.candidate_scores, explicit.candidate_scores)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a GPU PyTorch can see")
@pytest.mark.parametrize("options", [{}, {"mode": "parallel"}, {"mode": "autoregressive", "obstacle_guidance": 0.5}])
def test_gpu_plans_match_the_cpu(model_dir, options):
    cpu = Planner.load(model_dir).plan(START, GOAL, seed=7, num_chunks=3, **options)
    gpu_planner = Planner.load(model_dir, device="cuda")
    assert next(gpu_planner.denoiser.parameters()).is_cuda
    gpu = gpu_planner.plan(START, GOAL, seed=7, num_chunks=3, **options)
    np.testing.assert_allclose(gpu.trajectory, cpu.trajectory, atol=5e-2)
    assert gpu.trajectory.shape == cpu.trajectory.shape and gpu.actions.shape == cpu.actions.shape

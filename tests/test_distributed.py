"""Data-parallel training (compdiffuser.distributed) with real processes and a real gloo process group.

Two processes on CPU, tiny configs: the first step's gradient averaged over two ranks equals one process's
gradient on the same global batch (planner and inverse dynamics, chunk and monolithic); ``torchrun`` trains
with the loss falling, rank 0 alone writes the log, the checkpoint and the export, and a stopped run
resumed under torchrun ends with exactly the weights of an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from bench.train_processes import torchrun_executable
from compdiffuser import data, train
from compdiffuser.config import load_config
from compdiffuser.distributed import DataParallel

ROOT = Path(__file__).resolve().parent.parent
CONFIG = """
name = "ddp-tiny"
version = "v0"
architecture = "{architecture}"
threads = 1
[data]
maze = "medium"
episodes = 30
path = "{path}"
[geometry]
horizon = 16
overlap = 6
stride = 4
pad = 8
[denoiser]
base_dim = 8
dim_mults = [1, 2]
time_dim = 8
overlap_feature_dim = 16
token_dim = 4
encoder_base_dim = 8
encoder_dim_mults = [1, 2]
encoder_time_dim = 8
encoder_mlp_dims = [16]
[monolithic]
base_dim = 8
dim_mults = [1, 2]
time_dim = 8
[planner]
steps = {steps}
batch_size = 16
learning_rate = 1e-3
checkpoint_every = 10
log_every = 10
ema_start = 10
ema_every = 2
[invdyn]
steps = 20
batch_size = 64
log_every = 10
checkpoint_every = 10
[invdyn.network]
hidden_dim = 32
hidden_layers = 2
[planning]
default_num_chunks = 2
num_candidates = 2
denoise_steps = 4
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ddp-data") / "medium.npz"
    data.save(path, data.generate("medium", episodes=30, progress=False))
    return path


def write_config(directory: Path, dataset: Path, steps: int = 40, architecture: str = "chunk") -> Path:
    path = directory / f"ddp-{architecture}-{steps}.toml"
    path.write_text(CONFIG.format(steps=steps, path=dataset, architecture=architecture))
    return path


def first_step_gradients(trainer: train.Trainer) -> dict[str, torch.Tensor]:
    """Gradients of one planner step and one inverse-dynamics step (DDP has averaged them over ranks)."""
    trainer._planner_loss(trainer.windows.sample(trainer.config.planner.batch_size, trainer.generator)).backward()
    trainer._invdyn_loss().backward()
    grads = {f"planner.{n}": p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
    grads |= {f"invdyn.{n}": p.grad.clone() for n, p in trainer.invdyn.named_parameters() if p.grad is not None}
    return grads


def _rank_worker(rank: int, world_size: int, config_path: str, rendezvous: str, out: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{rendezvous}", rank=rank, world_size=world_size)
    try:
        trainer = train.Trainer(
            load_config(Path(config_path)),
            Path(out) / f"run-rank{rank}",
            progress=False,
            parallel=DataParallel(rank, world_size, world_size),
        )
        grads = first_step_gradients(trainer)
        shares = [trainer._planner_rows, trainer._invdyn_rows]
        (Path(out) / f"rows-rank{rank}.json").write_text(json.dumps([[s.start, s.stop] for s in shares]))
        if rank == 0:
            torch.save(grads, Path(out) / "grads.pt")
        # Both ranks tear gloo down together: a rank that destroyed its group while the other was still
        # talking to it was seen to abort ("terminate called without an active exception", CI of session 15).
        dist.barrier()
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("architecture", ["chunk", "monolithic"])
def test_two_ranks_average_to_the_single_process_gradient(dataset, tmp_path, architecture):
    config = write_config(tmp_path, dataset, architecture=architecture)
    rendezvous = tmp_path / "rendezvous"
    mp.start_processes(
        _rank_worker,
        args=(2, str(config), str(rendezvous), str(tmp_path)),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    averaged = torch.load(tmp_path / "grads.pt")
    # Each rank ran the network on its own half of the global batch (planner 16 rows, inverse dynamics 64).
    rows = [json.loads((tmp_path / f"rows-rank{rank}.json").read_text()) for rank in (0, 1)]
    assert rows == [[[0, 8], [0, 32]], [[8, 16], [32, 64]]]
    single = first_step_gradients(train.Trainer(load_config(config), tmp_path / "single", progress=False))
    assert set(averaged) == set(single) and len(single) > 10
    assert any(name.startswith("invdyn.") for name in single)
    for name, grad in single.items():
        assert grad.abs().sum() > 0, name
        torch.testing.assert_close(averaged[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_an_uneven_share_is_refused():
    with pytest.raises(SystemExit, match="divisible by the 3 training processes, got 16"):
        DataParallel(0, 3, 3).share(16, "planner.batch_size")


def torchrun(config: Path, run_dir: Path, models: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [torchrun_executable(), "--standalone", "--nproc-per-node", "2", "-m", "compdiffuser.train"]
    command += ["--config", str(config), "--run-dir", str(run_dir), "--models-dir", str(models), "--no-progress"]
    command += list(extra)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def test_torchrun_trains_writes_once_and_resumes_exactly(dataset, tmp_path):
    straight = torchrun(write_config(tmp_path, dataset, steps=40), tmp_path / "straight", tmp_path / "models")
    assert "data-parallel over 2 processes" in straight.stderr
    assert straight.stderr.count("exported ") == 1  # rank 0 alone reports and exports
    log = (tmp_path / "straight" / train.LOG_FILE).read_text().splitlines()
    assert log[0] == "phase,step,loss,samples_per_s,phase_seconds"
    planner_rows = [row.split(",") for row in log[1:] if row.startswith("planner,")]
    assert [int(row[1]) for row in planner_rows] == [10, 20, 30, 40]  # one row per log step: one writer
    assert float(planner_rows[-1][2]) < float(planner_rows[0][2])  # the loss fell
    manifest = json.loads((tmp_path / "models" / "ddp-tiny" / "v0" / "manifest.json").read_text())
    assert manifest["training_steps"] == {"planner": 40, "invdyn": 20}

    torchrun(write_config(tmp_path, dataset, steps=20), tmp_path / "split", tmp_path / "models-split")
    resumed = torchrun(write_config(tmp_path, dataset, steps=40), tmp_path / "split", tmp_path / "models-split")
    assert "resumed" in resumed.stderr and "at planner step 20" in resumed.stderr
    finished = train.Trainer(load_config(write_config(tmp_path, dataset)), tmp_path / "straight", progress=False)
    again = train.Trainer(load_config(write_config(tmp_path, dataset)), tmp_path / "split", progress=False)
    assert finished.load_state() and again.load_state()
    for mine, theirs in ((again.model, finished.model), (again.ema, finished.ema), (again.invdyn, finished.invdyn)):
        for key, value in theirs.state_dict().items():
            torch.testing.assert_close(mine.state_dict()[key], value, rtol=0, atol=0, msg=key)


def test_a_time_budget_stops_every_process_at_the_same_step(dataset, tmp_path):
    """The deadline passes at slightly different moments in the two processes; they agree on one step to
    stop at (else one would wait forever in the other's gradient exchange), and the checkpoint resumes."""
    config = write_config(tmp_path, dataset, steps=100_000)
    stopped = torchrun(config, tmp_path / "run", tmp_path / "models", "--time-budget-minutes", "0.05")
    assert "stopped before the end" in stopped.stderr
    trainer = train.Trainer(load_config(config), tmp_path / "run", progress=False)
    assert trainer.load_state() and 0 < trainer.planner_step < 100_000


# ---------------------------------------------------------------------------------------------- devices
CUDA_DEVICES = torch.cuda.device_count() if torch.cuda.is_available() else 0


def test_each_process_is_placed_on_its_device():
    """Which device and backend every process of a run gets, for every count of GPUs (no GPU needed)."""
    from compdiffuser.distributed import device_for

    assert device_for("cpu", 0, 1, 0) == (torch.device("cpu"), "gloo")
    assert device_for("cpu", 1, 2, 4) == (torch.device("cpu"), "gloo")  # GPUs present, CPU asked for
    assert device_for("auto", 1, 2, 0) == (torch.device("cpu"), "gloo")
    assert device_for("auto", 1, 2, 2) == (torch.device("cuda", 1), "nccl")
    assert device_for("cuda", 0, 2, 2) == (torch.device("cuda", 0), "nccl")
    assert device_for(" CUDA ", 3, 4, 8) == (torch.device("cuda", 3), "nccl")
    with pytest.raises(ValueError, match=r"--device: 'cuda' with 2 processes on this node needs 2 GPUs .* sees 1"):
        device_for("cuda", 1, 2, 1)
    with pytest.raises(ValueError, match=r"--device: expected 'cuda' .* under torchrun, got 'cuda:1'"):
        device_for("cuda:1", 0, 2, 2)
    with pytest.raises(ValueError, match=r"device: expected 'cpu', 'cuda', 'cuda:N' or 'auto', got 'gpu'"):
        device_for("gpu", 0, 2, 2)
    assert DataParallel().backend == "gloo" and DataParallel(device=torch.device("cuda", 1)).backend == "nccl"


@pytest.mark.skipif(CUDA_DEVICES > 0, reason="this machine has a GPU")
def test_a_training_gpu_that_is_not_there_is_refused_before_any_work(dataset, tmp_path, capsys):
    config = write_config(tmp_path, dataset)
    with pytest.raises(SystemExit) as stopped:
        train.main(["--config", str(config), "--run-dir", str(tmp_path / "run"), "--device", "cuda", "--no-progress"])
    assert stopped.value.code == 2
    assert "--device: 'cuda' asked for, but PyTorch sees 0 CUDA device(s)" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match="device: 'cuda:0' asked for"):
        train.Trainer(load_config(config), tmp_path / "lib", progress=False, device="cuda:0")
    with pytest.raises(ValueError, match="expected either device or parallel, got both") as refused:
        train.Trainer(load_config(config), tmp_path / "both", progress=False, device="cuda", parallel=DataParallel())
    assert "device='cuda'" in str(refused.value) and "on cpu" in str(refused.value)  # what was given, both
    assert not (tmp_path / "both").exists()


def test_a_cpu_trainer_says_what_it_trained_on(dataset, tmp_path):
    trainer = train.Trainer(load_config(write_config(tmp_path, dataset)), tmp_path / "run", progress=False)
    assert trainer.device == torch.device("cpu") and trainer.hardware == ["1 CPU thread"]
    trainer.planner_step = 1
    trainer.save_state()
    again = train.Trainer(load_config(write_config(tmp_path, dataset)), tmp_path / "run", progress=False)
    assert again.load_state() and again.hardware == ["1 CPU thread", "1 CPU thread"]
    assert "on 1 CPU thread;" in again.model_card()


@pytest.mark.skipif(CUDA_DEVICES < 1, reason="needs a GPU PyTorch can see")
@pytest.mark.parametrize("architecture", ["chunk", "monolithic"])
def test_a_gpu_trainer_draws_what_the_cpu_draws(dataset, tmp_path, architecture):
    """The same first gradients on the GPU as on the CPU (the draws stay on the CPU), a checkpoint of CPU
    tensors that resumes on the CPU, and an export the CPU planner serves."""
    from compdiffuser.planner import Planner

    config = load_config(write_config(tmp_path, dataset, architecture=architecture))
    gpu = train.Trainer(config, tmp_path / "gpu", progress=False, device="cuda")
    assert next(gpu.model.parameters()).is_cuda and gpu.hardware[0] == torch.cuda.get_device_name(0)
    on_gpu = first_step_gradients(gpu)
    on_cpu = first_step_gradients(train.Trainer(config, tmp_path / "cpu", progress=False))
    assert set(on_gpu) == set(on_cpu)
    for name, grad in on_cpu.items():
        torch.testing.assert_close(on_gpu[name].cpu(), grad, rtol=1e-3, atol=1e-5, msg=name)
    gpu = train.Trainer(config, tmp_path / "gpu", progress=False, device="cuda")
    assert gpu.run()
    gpu.save_state()
    resumed = train.Trainer(config, tmp_path / "gpu", progress=False)  # on the CPU
    assert resumed.load_state() and resumed.planner_step == config.planner.steps
    for key, value in gpu.ema.state_dict().items():
        torch.testing.assert_close(resumed.ema.state_dict()[key], value.cpu(), rtol=0, atol=0, msg=key)
    planner = Planner.load(gpu.export(tmp_path / "models"))
    if architecture == "chunk":
        assert planner.plan([1.0, 1.0], [5.0, 9.0], seed=0, num_chunks=2).trajectory.shape[1] == 2


@pytest.mark.skipif(CUDA_DEVICES < 2, reason="nccl needs a GPU per process: two GPUs")
def test_torchrun_trains_over_nccl_on_two_gpus(dataset, tmp_path):
    straight = torchrun(write_config(tmp_path, dataset), tmp_path / "run", tmp_path / "models", "--device", "cuda")
    assert "data-parallel over 2 processes (nccl, cuda)" in straight.stderr
    assert straight.stderr.count("exported ") == 1
    log = (tmp_path / "run" / train.LOG_FILE).read_text().splitlines()
    planner_rows = [row.split(",") for row in log[1:] if row.startswith("planner,")]
    assert [int(row[1]) for row in planner_rows] == [10, 20, 30, 40]
    assert float(planner_rows[-1][2]) < float(planner_rows[0][2])

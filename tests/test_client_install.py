"""A controller's install: ``pip install '.[client]'`` in a fresh virtualenv, then a Plan call against a real
server. Neither PyTorch nor MuJoCo is installed there, and neither is imported."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import build_model_dir

from compdiffuser.types import TIMING_KEYS
from server.app import PlanningServer
from server.settings import ServerSettings

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent

CONTROLLER = """
import importlib.util, json, sys
from client.client import PlannerClient
from compdiffuser import PlanOptions

with PlannerClient(sys.argv[1], model="tiny", timeout=60) as planner:
    result = planner.plan([0.0, 0.0], [20.0, 20.0], PlanOptions(num_candidates=1, denoise_steps=1), seed=0)
loaded = {name.split(".")[0] for name in sys.modules}
print(json.dumps({
    "shape": list(result.trajectory.shape),
    "mode": result.mode,
    "timings": sorted(result.timings),
    "imported": sorted(loaded & {"torch", "mujoco", "ogbench", "scipy", "matplotlib", "safetensors"}),
    "installed": [name for name in ("torch", "mujoco") if importlib.util.find_spec(name) is not None],
}))
"""


def test_the_client_extra_plans_without_torch_or_mujoco(tmp_path):
    build_model_dir(tmp_path / "models", name="tiny")
    server = PlanningServer(ServerSettings(models=tmp_path / "models", port=0, metrics=False)).start()
    try:
        venv = tmp_path / "venv"
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
        python = venv / "bin" / "python"
        install = subprocess.run(
            [python, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", f"{ROOT}[client]"],
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert install.returncode == 0, install.stdout + install.stderr
        run = subprocess.run(  # outside the repository, so that only the installed copy can be imported
            [python, "-c", CONTROLLER, f"127.0.0.1:{server.port}"], cwd=tmp_path, capture_output=True, text=True
        )
        assert run.returncode == 0, run.stderr
        report = json.loads(run.stdout.splitlines()[-1])
    finally:
        server.stop(grace=0)
    assert report["shape"] == [36, 2] and report["mode"] == "autoregressive"
    assert report["timings"] == sorted(TIMING_KEYS)
    assert report["imported"] == [] and report["installed"] == []

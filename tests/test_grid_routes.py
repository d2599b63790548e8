"""``client.grid`` on a model whose default route is ``direct``: candidates and steps are sampling options, which
a direct route refuses, so the grid says at once to pass ``--route off`` or ``--route segments``, and runs with
either."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import build_model_dir

from client import grid
from compdiffuser import data
from compdiffuser.build_routes import build_for_model
from compdiffuser.routes import GraphSpec

EPISODES = 30


def direct_default_model(root: Path) -> Path:
    """``root/models/tiny/v2``: the conftest model with a route graph over a small medium-stitch dataset, its
    default route ``direct`` (as every shipped model with a graph); returns the models directory."""
    dataset = root / "medium.npz"
    data.save(dataset, data.generate("medium", "stitch", seed=5, episodes=EPISODES, progress=False))
    source = build_model_dir(root / "source")
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["data"]["episodes"] = EPISODES
    (source / "manifest.json").write_text(json.dumps(manifest))
    build_for_model(source, "v2", GraphSpec(every=10), dataset, root / "models" / "tiny", default_route="direct")
    return root / "models"


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    return direct_default_model(tmp_path_factory.mktemp("direct"))


def grid_args(models: Path, out: Path) -> list[str]:
    args = ["--model", str(models / "tiny"), "--candidates", "1", "--steps", "1", "--episodes-per-task", "1"]
    return [*args, "--tasks", "1", "--out", str(out), "--no-progress"]


@pytest.mark.parametrize("route", [None, "direct"])
def test_a_direct_route_is_refused_before_any_cell_runs(models, tmp_path, capsys, route):
    out = tmp_path / "grid"
    with pytest.raises(SystemExit) as refused:
        grid.main(grid_args(models, out) + (["--route", route] if route else []))
    assert refused.value.code == 2
    assert "num_candidates" in capsys.readouterr().err
    assert not list(out.glob("*.json"))


def test_the_help_says_which_routes_sample(capsys):
    with pytest.raises(SystemExit):
        grid.main(["--help"])
    assert "--route off or --route segments" in " ".join(capsys.readouterr().out.split())


def test_with_route_off_the_grid_runs(models, tmp_path):
    out = tmp_path / "grid"
    assert grid.main([*grid_args(models, out), "--route", "off"]) == 0
    assert json.loads((out / "c1-s1.json").read_text())["route"] == "off"

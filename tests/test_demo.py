"""``make demo`` shows the method: every model's default beside plain composition, in its table and figures.

Over a real server on two tiny point-maze models, task 1 only: "tiny-direct" (default route ``direct``, as every
shipped model with a graph) gets both rows and a two-panel figure; "tiny" (default ``off``) already is plain
composition and runs once."""

from __future__ import annotations

import json

import matplotlib.image
import numpy as np
import pytest
from conftest import build_model_dir

from client import demo
from client.evaluate import ModelFacts
from compdiffuser import data
from compdiffuser.build_routes import build_for_model
from compdiffuser.routes import GraphSpec
from compdiffuser.types import Route


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A repository of "tiny" (no graph, default route off) and "tiny-direct" (a route graph over a real
    medium-stitch dataset, default route direct)."""
    dataset = tmp_path_factory.mktemp("data") / "medium.npz"
    data.save(dataset, data.generate("medium", "stitch", seed=5, episodes=150, progress=False))
    root = tmp_path_factory.mktemp("models")
    build_model_dir(root, name="tiny")
    source = build_model_dir(tmp_path_factory.mktemp("source"), name="tiny-direct")
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["data"]["episodes"] = 150
    (source / "manifest.json").write_text(json.dumps(manifest))
    build_for_model(source, "v2", GraphSpec(every=10), dataset, root / "tiny-direct", default_route="direct")
    return root


def test_a_direct_default_gets_composition_beside_it():
    facts = ModelFacts("m", "v1", "medium", default_route="direct")
    runs = demo.runs_of(facts)
    assert [run.label for run in runs] == ["default", "composition"]
    assert runs[0].options is None and runs[1].options.route == Route.OFF and runs[1].options.mode is None


def test_a_composition_default_runs_once():
    assert [run.label for run in demo.runs_of(ModelFacts("m", "v1", "medium", default_route="off"))] == ["default"]


def test_side_by_side_keeps_every_pixel_and_pads_the_shorter_panel(tmp_path):
    rng = np.random.default_rng(0)
    left, right = rng.random((30, 20, 3)), rng.random((25, 10, 3))
    matplotlib.image.imsave(tmp_path / "left.png", left)
    matplotlib.image.imsave(tmp_path / "right.png", right)
    joined = matplotlib.image.imread(
        demo.side_by_side([tmp_path / "left.png", tmp_path / "right.png"], tmp_path / "j.png")
    )
    assert joined.shape[:2] == (30, 30)
    np.testing.assert_array_equal(joined[:, :20], matplotlib.image.imread(tmp_path / "left.png"))
    np.testing.assert_array_equal(joined[:25, 20:], matplotlib.image.imread(tmp_path / "right.png"))
    assert np.all(joined[25:, 20:] == 1.0)  # white below the shorter panel


def test_demo_prints_both_rows_and_draws_both_panels(models, tmp_path, capsys, monkeypatch):
    joined = []
    real = demo.side_by_side
    monkeypatch.setattr(demo, "side_by_side", lambda panels, path: joined.append(path) or real(panels, path))
    assert demo.main(["--models", str(models), "--tasks", "1", "--out", str(tmp_path / "demo")]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("tiny")]
    # name, version, plan, route, mode, episodes, success %, p50, p95: the default samples nothing (mode -)
    assert [row[:6] for row in rows] == [
        ["tiny", "v1", "default", "off", "autoregressive", "1"],
        ["tiny-direct", "v2", "default", "direct", "-", "1"],
        ["tiny-direct", "v2", "composition", "off", "autoregressive", "1"],
    ]
    assert sorted(p.name for p in (tmp_path / "demo").glob("*.png")) == ["tiny-direct-task1.png", "tiny-task1.png"]
    assert joined == [tmp_path / "demo" / "tiny-direct-task1.png"]  # two panels for the direct model only
    single = matplotlib.image.imread(tmp_path / "demo" / "tiny-task1.png")
    assert matplotlib.image.imread(joined[0]).shape[1] > 1.5 * single.shape[1]

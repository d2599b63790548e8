"""Shared fixtures: tiny networks and model directories that build in milliseconds."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from compdiffuser.checkpoint import write_model_dir
from compdiffuser.networks import (
    ChunkDenoiser,
    DenoiserConfig,
    InverseDynamics,
    InverseDynamicsConfig,
    MonolithicConfig,
    MonolithicDenoiser,
)

TEST_THREADS = int(os.environ.get("COMPDIFFUSER_TEST_THREADS", "2"))
torch.set_num_threads(TEST_THREADS)


@pytest.fixture(autouse=True)
def _torch_threads_as_they_were():
    """Every test starts and ends on the suite's torch thread count: a Trainer sets the process's count (its
    config's threads; module fixtures train before a test starts), and a compiled build made afterwards would
    otherwise be keyed to that count, which a fresh process (a CLI the test runs) does not have."""
    if torch.get_num_threads() != TEST_THREADS:
        torch.set_num_threads(TEST_THREADS)
    yield
    if torch.get_num_threads() != TEST_THREADS:
        torch.set_num_threads(TEST_THREADS)


TINY_DENOISER = DenoiserConfig(
    base_dim=8,
    dim_mults=(1, 2),
    time_dim=8,
    overlap_feature_dim=8,
    token_dim=4,
    encoder_base_dim=8,
    encoder_dim_mults=(1, 2),
    encoder_time_dim=8,
    encoder_mlp_dims=(16,),
)
TINY_MONOLITHIC = MonolithicConfig(base_dim=8, dim_mults=(1, 2), time_dim=8)
TINY_INVDYN = InverseDynamicsConfig(hidden_dim=16, hidden_layers=1)
HORIZON, OVERLAP, STRIDE = 16, 6, 4
LOW, HIGH = [-1.3, -1.2], [21.3, 21.2]


def tiny_denoiser(seed: int = 0, **config) -> ChunkDenoiser:
    torch.manual_seed(seed)
    return ChunkDenoiser(2, HORIZON, OVERLAP, TINY_DENOISER.model_copy(update=config)).eval()


def manifest_fields(name: str, version: str, architecture: str = "chunk") -> dict:
    denoiser = TINY_DENOISER if architecture == "chunk" else TINY_MONOLITHIC
    return {
        "name": name,
        "version": version,
        "architecture": architecture,
        "state_dim": 2,
        "action_dim": 2,
        "geometry": {"horizon": HORIZON, "overlap": OVERLAP, "stride": STRIDE, "pad": 64},
        "denoiser": denoiser.model_dump(mode="json"),
        "invdyn": TINY_INVDYN.model_dump(mode="json"),
        "normalizer": {"low": LOW, "high": HIGH},
        "planning": {"default_num_chunks": 3, "num_candidates": 4, "denoise_steps": 5, "max_num_chunks": 8},
        "data": {"maze": "medium", "kind": "stitch", "seed": 0, "episodes": 0},
        "parameters": {},
        "training": {},
        "training_steps": {"planner": 0, "invdyn": 0},
        "code_commit": "test",
    }


def build_model_dir(
    root: Path, name: str = "tiny", version: str = "v1", architecture: str = "chunk", seed: int = 0
) -> Path:
    """An untrained but well-formed model directory: real weights, manifest and hashes."""
    torch.manual_seed(seed)
    if architecture == "chunk":
        planner = ChunkDenoiser(2, HORIZON, OVERLAP, TINY_DENOISER)
    else:
        planner = MonolithicDenoiser(2, HORIZON, TINY_MONOLITHIC)
    invdyn = InverseDynamics(2, 2, TINY_INVDYN)
    directory = root / name / version
    write_model_dir(directory, manifest_fields(name, version, architecture), planner, invdyn, "# test model\n")
    return directory


@pytest.fixture
def model_dir(tmp_path: Path) -> Path:
    return build_model_dir(tmp_path)


@pytest.fixture
def monolithic_dir(tmp_path: Path) -> Path:
    return build_model_dir(tmp_path, name="tiny-dd", architecture="monolithic")


def forward_route(graph, start: np.ndarray, goal: np.ndarray) -> tuple[float, list[int]]:
    """The route's cost and nodes from one Dijkstra search from the start, over the graph with the start and the
    goal added as two nodes linked to their nearest nodes (what routes were before the goal's tree was kept)."""
    spec, n = graph.spec, graph.num_nodes
    links = []
    for point in (start, goal):
        distances, indices = graph.tree.query(point, k=spec.attach_neighbours)
        keep = distances <= spec.attach_radius
        links.append((indices[keep], distances[keep] / spec.link_speed + 1.0))
    (s_idx, s_cost), (g_idx, g_cost) = links
    m = graph.matrix.tocoo()
    rows = np.concatenate([m.row, np.full(len(s_idx), n), g_idx])
    cols = np.concatenate([m.col, s_idx, np.full(len(g_idx), n + 1)])
    full = coo_matrix((np.concatenate([m.data, s_cost, g_cost]), (rows, cols)), shape=(n + 2, n + 2)).tocsr()
    distances, previous = dijkstra(full, indices=n, return_predecessors=True)
    path, node = [], int(previous[n + 1])
    while node != n:
        path.append(node)
        node = int(previous[node])
    return float(distances[n + 1]), path[::-1]

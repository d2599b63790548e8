"""Loading one model version: its verified networks, its route graph, and the checks that the manifest's planning
defaults fit what the directory holds.

``Planner.load`` and ``compdiffuser.compiled.build`` both load through ``load_model``, so a directory one of them
accepts is a directory the other accepts: a build is never made for a model the planner would refuse. Where the
networks then run (device, dtype, compiled trunks) is the planner's business, not the loader's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import MANIFEST, Manifest, ModelLoadError, load_networks
from compdiffuser.envs import get_env
from compdiffuser.networks import InverseDynamics
from compdiffuser.routes import ROUTES_FILE, RouteGraphLike
from compdiffuser.types import Route


@dataclass(frozen=True)
class LoadedModel:
    """A verified model version, in eval mode on the CPU: the networks with the stored weights, and the dataset's
    route graph where the directory has one (of the class its env family reads)."""

    directory: Path
    manifest: Manifest
    denoiser: torch.nn.Module
    invdyn: InverseDynamics
    routes: RouteGraphLike | None


def load_model(directory: str | Path) -> LoadedModel:
    """Load and verify ``models/<name>/<version>/``; raises ``ModelLoadError`` naming the bad file."""
    directory = Path(directory)
    manifest, denoiser, invdyn = load_networks(directory)
    routes = None
    if ROUTES_FILE in manifest.files:
        try:
            routes = get_env(manifest.data.env).load_graph(directory / ROUTES_FILE, manifest.data, manifest.state_dim)
        except ValueError as error:
            raise ModelLoadError(f"{directory / ROUTES_FILE}: invalid route graph: {error}") from None
    check_planning(directory, manifest, routes)
    return LoadedModel(directory, manifest, denoiser, invdyn, routes)


def check_planning(directory: Path, manifest: Manifest, routes: RouteGraphLike | None) -> None:
    """Refuse planning defaults the model cannot honour: a default route without a graph (or on a model that
    cannot plan along one), map-aware planning on an env without walls, a default mode the network lacks."""
    where, planning = directory / MANIFEST, manifest.planning
    arch, env = architecture(manifest.architecture), get_env(manifest.data.env)
    if planning.route != Route.OFF and (routes is None or not arch.routes):
        raise ModelLoadError(
            f"{where}: planning.route is {planning.route!r}, which needs a chunk model with {ROUTES_FILE}; this one "
            f"has none"
        )
    if planning.obstacle_guidance > 0 and env.walls(manifest.data) is None:
        raise ModelLoadError(
            f"{where}: planning.obstacle_guidance: expected 0 for env {manifest.data.env!r} (no walls), got "
            f"{planning.obstacle_guidance}"
        )
    if arch.composes and planning.default_mode not in arch.modes:
        raise ModelLoadError(
            f"{where}: planning.default_mode: expected one of {[m.value for m in arch.modes]}, got "
            f"{planning.default_mode!r}"
        )

"""A loaded planner's ``ModelInfo``: the one place that reads a model's facts for its callers, whether they ask in
process (the evaluation harness) or over gRPC (the service's ``GetModel`` and ``ListModels``, which encode it
through the wire's field table)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from compdiffuser.types import ModelInfo

if TYPE_CHECKING:
    from compdiffuser.planner import Caps, Planner


def describe(planner: Planner, caps: Caps | None = None) -> ModelInfo:
    """``planner``'s facts, with its defaults and bounds under the server's ``caps`` (``Planner.limits_under``: the
    same resolution every plan goes through, so what it says is what a request may ask for)."""
    manifest, data, geometry = planner.manifest, planner.manifest.data, planner.geometry
    limits = planner.limits_under(caps)
    return ModelInfo(
        name=planner.name,
        version=planner.version,
        architecture=manifest.architecture,
        env=data.env,
        state_dim=planner.state_dim,
        action_dim=planner.action_dim,
        observation_dim=data.observation_dim or planner.state_dim,
        state_indices=tuple(data.state_indices or ()),
        state_fields=tuple(data.state_fields or ()),
        maze=data.maze or None,
        chunk_frames=geometry.horizon,
        overlap_frames=geometry.overlap,
        stride=geometry.stride,
        default_num_chunks=limits.default_num_chunks,
        max_num_chunks=limits.max_num_chunks,
        default_num_candidates=limits.default_num_candidates,
        max_num_candidates=limits.max_num_candidates,
        default_denoise_steps=limits.default_denoise_steps,
        max_denoise_steps=limits.max_denoise_steps,
        modes=tuple(limits.modes),
        default_mode=limits.default_mode,
        routes=tuple(limits.routes),
        default_route=limits.default_route,
        state_low=tuple(float(v) for v in planner.accepted_low),
        state_high=tuple(float(v) for v in planner.accepted_high),
        sha256=dict(manifest.files),
        has_route_graph=planner.routes is not None,
        route_graph_nodes=0 if planner.routes is None else planner.routes.num_nodes,
        compiled_build=planner.compiled.key or "",
        compiled_reason=planner.compiled.reason or "",
        act_input=manifest.invdyn.observes,
        act_max_ahead=manifest.invdyn.max_ahead or 0,
        act_aim=manifest.planning.act_aim or 0.0,
    )

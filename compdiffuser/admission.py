"""Admission: one request's arguments turned into one ``Job``, the only form a plan travels in from there on.

``admit(planner, start, goal, options, seed, caps)`` validates the start, goal and seed, resolves every option
against the model's defaults and the server's caps (the one place where that happens), picks the route strategy
(``compdiffuser.strategies``), finds the route and its waypoints once, and prices the plan. The servicer,
``client.lockstep`` and ``Planner.plan`` all admit this way, so they refuse the same arguments with the same
``PlanArgumentError`` and batch by the same key; ``Planner.plan_jobs`` plans what was admitted.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from compdiffuser.errors import PlanArgumentError
from compdiffuser.routes import GraphRoute
from compdiffuser.strategies import BatchKey, RouteStrategy, strategy_for
from compdiffuser.types import Mode, PlanOptions, Route

if TYPE_CHECKING:
    from compdiffuser.planner import Planner

MAX_SEED = 2**63 - 1
MAX_GUIDANCE_WEIGHT = 20.0

# What route 'direct' does not use (it follows the graph's own path and samples nothing), and what the
# caller who set it should ask for instead: route='segments' ... along the route.
UNUSED_BY_DIRECT = {
    "mode": "composes in a mode",
    "num_chunks": "composes chunks",
    "num_candidates": "ranks candidates",
    "denoise_steps": "denoises in steps",
    "guidance_weight": "samples with guidance",
    "obstacle_guidance": "samples clear of the walls",
}


@dataclass(frozen=True)
class Problem:
    """One planning problem: world-unit start and goal, and the seed of its noise."""

    start: np.ndarray
    goal: np.ndarray
    seed: int


@dataclass(frozen=True)
class PlanSettings:
    """Validated settings shared by every problem of one (possibly batched) sampling pass: every option
    (``OPTION_FIELDS``) resolved, as the plan's result reports them."""

    num_chunks: int
    mode: Mode | None  # None: a direct route, which samples nothing
    num_candidates: int
    denoise_steps: int
    obstacle_guidance: float = 0.0
    route: Route = Route.OFF
    guidance_weight: float = 0.0


@dataclass(frozen=True)
class Caps:
    """Upper bounds a server puts on what callers may ask for (``None``: the model's own bound)."""

    max_num_chunks: int | None = None
    max_num_candidates: int | None = None
    max_denoise_steps: int | None = None


@dataclass(frozen=True)
class Limits:
    """What one model accepts under some caps: every default and bound a plan's options are checked
    against (``Planner.limits_under``)."""

    modes: tuple[Mode, ...]
    default_mode: Mode
    routes: tuple[Route, ...]
    default_route: Route
    default_num_chunks: int  # plain composition
    default_segment_chunks: int  # chunks per segment with a route
    max_num_chunks: int
    default_num_candidates: int
    max_num_candidates: int
    default_denoise_steps: int
    max_denoise_steps: int
    default_obstacle_guidance: float
    default_guidance_weight: float | None  # None: the model has no guidance (monolithic)
    capped: frozenset[str] = frozenset()  # the fields whose bound is the server's, not the model's


@dataclass(frozen=True, eq=False)
class Job:
    """One admitted plan: its problem and resolved settings, the strategy that plans its route option, the key of
    the passes it may share (``RouteStrategy.batch_key``), its cost in denoiser rows (and that product spelled out
    for messages), and along a route the route found and its waypoints, with the seconds finding them took."""

    problem: Problem
    settings: PlanSettings
    strategy: RouteStrategy
    key: BatchKey
    cost: int
    cost_spelled: str
    route: GraphRoute | None = None
    waypoints: np.ndarray | None = None  # (segments + 1, state_dim): start, waypoints, goal
    route_s: float = 0.0


def admit(
    planner: Planner,
    start: object,
    goal: object,
    options: PlanOptions | None = None,
    seed: int | None = None,
    caps: Caps | None = None,
) -> Job:
    """One request admitted: ``PlanArgumentError`` naming the field for anything invalid, including a start or
    goal the route graph cannot route (found here, one request at a time, never inside a batch)."""
    settings = resolve(planner, options, caps)
    return job_for(planner, problem(planner, start, goal, seed), settings)


def job_for(planner: Planner, problem: Problem, settings: PlanSettings) -> Job:
    """The job of a validated problem under validated settings: its route and waypoints found, its cost."""
    strategy = strategy_for(settings.route)
    began = time.perf_counter()
    route, waypoints = strategy.find(planner, problem, settings)
    route_s = time.perf_counter() - began
    cost, spelled = strategy.cost(planner, settings, strategy.segments(waypoints))
    key = strategy.batch_key(planner, settings)
    return Job(problem, settings, strategy, key, cost, spelled, route, waypoints, route_s)


def problem(planner: Planner, start: object, goal: object, seed: int | None = None) -> Problem:
    """A validated problem; ``seed=None`` draws one."""
    if seed is None:
        seed = secrets.randbelow(MAX_SEED)
    seed = _integer("seed", seed, 0, MAX_SEED)
    return Problem(_state(planner, "start", start), _state(planner, "goal", goal), seed)


# ---------------------------------------------------------------------------------------------- the options
def limits_under(planner: Planner, caps: Caps | None = None) -> Limits:
    """Every default and bound of ``planner``'s plans, with the server's ``caps`` applied."""
    caps = caps or Caps()
    limits, arch = planner.limits, planner.architecture
    default_candidates, max_candidates = planner.candidate_limits
    capped = set()

    def bound(name: str, model_bound: int, server_bound: int | None) -> int:
        if server_bound is not None and server_bound < model_bound:
            capped.add(name)
            return server_bound
        return model_bound

    return Limits(
        modes=planner.modes,
        default_mode=arch.default_mode(limits.default_mode),
        routes=planner.route_modes,
        default_route=Route(limits.route),
        default_num_chunks=limits.default_num_chunks,
        default_segment_chunks=limits.route_segment_chunks,
        max_num_chunks=bound("num_chunks", limits.max_num_chunks, caps.max_num_chunks),
        default_num_candidates=default_candidates,
        max_num_candidates=bound("num_candidates", max_candidates, caps.max_num_candidates),
        default_denoise_steps=limits.denoise_steps,
        max_denoise_steps=bound("denoise_steps", planner.sampler.schedule.steps, caps.max_denoise_steps),
        default_obstacle_guidance=limits.obstacle_guidance,
        default_guidance_weight=limits.guidance_weight if arch.guided else None,
        capped=frozenset(capped),
    )


def resolve(planner: Planner, options: PlanOptions | None = None, caps: Caps | None = None) -> PlanSettings:
    """Resolve ``options`` against the model's defaults and the server's ``caps``; ``PlanArgumentError`` naming
    the field for anything out of range or not used by the route planned. With a route, ``num_chunks`` counts the
    chunks of each segment."""
    options = options if options is not None else PlanOptions()
    limits = limits_under(planner, caps)
    route, mode = _route_and_mode(planner, options, limits)

    def integer(name: str, default: int, high: int) -> int:
        value = getattr(options, name)
        suffix = " (server limit)" if name in limits.capped else ""
        return _integer(name, default if value is None else value, 1, high, suffix)

    obstacle_guidance, guidance_weight = _obstacle_guidance(planner, options, limits), _guidance_weight(options, limits)
    default_chunks = limits.default_num_chunks if route == Route.OFF else limits.default_segment_chunks
    return PlanSettings(
        num_chunks=integer("num_chunks", default_chunks, limits.max_num_chunks),
        mode=mode,
        num_candidates=integer("num_candidates", limits.default_num_candidates, limits.max_num_candidates),
        denoise_steps=integer("denoise_steps", limits.default_denoise_steps, limits.max_denoise_steps),
        obstacle_guidance=obstacle_guidance,
        route=route,
        guidance_weight=guidance_weight,
    )


def _route_and_mode(planner: Planner, options: PlanOptions, limits: Limits) -> tuple[Route, Mode | None]:
    """The route a plan takes (``PlanOptions.route_for``) and the mode it samples in (``None``: a direct route
    samples nothing). A field the caller sets is used or refused, never dropped: a plan whose route is ``direct``
    (asked for, or the model's default) refuses every sampling option set (``UNUSED_BY_DIRECT``)."""
    route = options.route_for(limits.default_route)  # a direct default implies a graph: segments are accepted
    if route not in limits.routes:
        why = "" if planner.routes is not None else " (this model has no route graph)"
        raise PlanArgumentError("route", f"one of {[r.value for r in limits.routes]}{why}", repr(route.value))
    if route == Route.DIRECT:
        for name, what in UNUSED_BY_DIRECT.items():
            value = getattr(options, name)
            if value is not None:
                expected = (
                    "unset (route 'direct' follows the route graph's own path and samples nothing; "
                    f"route='segments' {what} along it)"
                )
                raise PlanArgumentError(name, expected, repr(value.value) if isinstance(value, Mode) else value)
        return route, None
    mode = limits.default_mode if options.mode is None else options.mode
    if mode not in limits.modes:
        raise PlanArgumentError("mode", f"one of {[m.value for m in limits.modes]}", repr(mode.value))
    return route, mode


def _obstacle_guidance(planner: Planner, options: PlanOptions, limits: Limits) -> float:
    given = options.obstacle_guidance
    weight = _number("obstacle_guidance", limits.default_obstacle_guidance if given is None else given, 0.0, 1.0)
    if weight > 0 and planner.env.walls(planner.manifest.data) is None:
        raise PlanArgumentError(
            "obstacle_guidance",
            f"0 (walls are a maze's, as in the point-maze models; this model plans {planner.env.name}, without)",
            weight,
        )
    return weight


def _guidance_weight(options: PlanOptions, limits: Limits) -> float:
    if limits.default_guidance_weight is None:
        if options.guidance_weight is not None:
            raise PlanArgumentError(
                "guidance_weight", "unset (a monolithic model has no guidance)", options.guidance_weight
            )
        return 0.0
    if options.guidance_weight is None:
        return limits.default_guidance_weight
    return _number("guidance_weight", options.guidance_weight, 0.0, MAX_GUIDANCE_WEIGHT)


# ---------------------------------------------------------------------------------------------- validation
def _state(planner: Planner, name: str, value: object) -> np.ndarray:
    dim = planner.state_dim
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlanArgumentError(name, f"a sequence of {dim} numbers", repr(value)) from None
    if array.shape != (dim,):
        raise PlanArgumentError(name, f"{dim} values", f"shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise PlanArgumentError(name, "finite values", array.tolist())
    low, high = planner.accepted_low, planner.accepted_high
    if np.any((array < low) | (array > high)):
        bounds = [f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(low, high, strict=True)]
        raise PlanArgumentError(name, f"values within {', '.join(bounds)}", array.tolist())
    return array


def _integer(name: str, value: object, low: int, high: int, suffix: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise PlanArgumentError(name, f"an integer in [{low}, {high}]{suffix}", repr(value))
    if not low <= value <= high:
        raise PlanArgumentError(name, f"an integer in [{low}, {high}]{suffix}", int(value))
    return int(value)


def _number(name: str, value: object, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise PlanArgumentError(name, f"a number in [{low:g}, {high:g}]", repr(value))
    if not low <= value <= high:  # also refuses NaN
        raise PlanArgumentError(name, f"a number in [{low:g}, {high:g}]", value)
    return float(value)

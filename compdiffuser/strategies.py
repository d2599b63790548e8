"""The route options as strategy objects: how each one finds its route, what it costs, which plans may share its
passes, and how it plans a batch of admitted jobs.

- ``Plain`` (``route="off"``): the method as published, n chunks from start to goal ranked by their junctions;
  problems that differ in chunk and candidate counts share one pass (their chunks are rows of the same network
  calls, ``compose``).
- ``Segments``: waypoints along the route graph's route, one composition of n chunks per segment with both ends
  pinned at the waypoints (every segment and candidate of every problem in one pass), joined and re-timed.
- ``Direct``: the route's own polyline, re-timed; nothing is sampled.

``strategy_for(route)`` is the one place a ``Route`` value is turned into behaviour: admission
(``compdiffuser.admission``) asks the strategy for the route and its waypoints, the cost and the batch key, and
``Planner.plan_jobs`` asks it for the plans. The strategies hold no state; they read the planner they are given.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
import torch

from compdiffuser.compose import StepHook, X0Refiner, blend_chunks, junction_scores, rank_candidates
from compdiffuser.routes import GraphRoute, interpolate_at, waypoints_along
from compdiffuser.types import Mode, Route

if TYPE_CHECKING:
    from compdiffuser.admission import Job, PlanSettings, Problem
    from compdiffuser.planner import Planner


@dataclass
class Chosen:
    """One problem's outcome before inverse dynamics: the chosen chunks, the merged (and, with a route,
    re-timed) trajectory, the candidates' scores and the chosen one's, and the route's waypoints."""

    chunks: torch.Tensor
    trajectory: torch.Tensor
    scores: torch.Tensor
    score: float
    waypoints: np.ndarray | None = None


class RouteStrategy:
    """What one route option does; subclasses are ``Plain``, ``Segments`` and ``Direct``."""

    route: Route
    spells_segments = True  # its cost names the segments it samples

    def find(
        self, planner: Planner, problem: Problem, settings: PlanSettings
    ) -> tuple[GraphRoute | None, np.ndarray | None]:
        """The route graph's route for ``problem`` and its waypoints, or ``(None, None)`` where the option plans
        without the graph; ``PlanArgumentError`` for a start or goal the graph cannot route."""
        route = planner.route(problem.start, problem.goal)
        return route, route_waypoints(planner, route, settings.num_chunks)

    def segments(self, waypoints: np.ndarray | None) -> int:
        """Compositions one plan samples, given its waypoints."""
        raise NotImplementedError

    def cost(self, planner: Planner, settings: PlanSettings, segments: int) -> tuple[int, str]:
        """What one plan costs the denoiser: rows summed over its network calls (``chunks × candidates ×
        steps``, twice that where classifier-free guidance runs both halves, i.e. the conditioned modes with
        more than one chunk; × the segments of a route), and the product spelled out for messages."""
        n, c, k = settings.num_chunks, settings.num_candidates, settings.denoise_steps
        guided = planner.architecture.guided and settings.mode != Mode.GSC and n > 1
        factors = [_count(n, "chunk"), _count(c, "candidate"), _count(k, "step")]
        if guided:
            factors.append("2 (guidance)")
        if self.spells_segments:
            factors.append(_count(segments, "segment"))
        return n * c * k * (2 if guided else 1) * segments, " × ".join(factors)

    def batch_key(self, planner: Planner, settings: PlanSettings) -> BatchKey:
        """What jobs must share to be planned in one pass: by default, every setting."""
        return batch_key(settings)

    def plan(self, planner: Planner, jobs: list[Job], on_step: StepHook | None, timings: dict) -> list[Chosen]:
        """Every job's chosen plan, in one pass; records ``sample_s`` in ``timings``."""
        raise NotImplementedError


def route_waypoints(planner: Planner, route: GraphRoute, num_chunks: int) -> np.ndarray:
    """The waypoints along ``route`` for segments of ``num_chunks`` chunks: a point's route (cost: env steps at the
    route's speed) is spaced by ``route_spacing`` per chunk, a timed (manipulation) route by the env steps that
    the segment's chunks last (the graph says which it is)."""
    per_chunk = planner.limits.route_spacing * num_chunks
    lasts = (planner.plan_length(num_chunks) - 1) * planner.geometry.stride
    return waypoints_along(route, planner.routes.waypoint_spacing(per_chunk, lasts))


BatchKey = tuple[tuple[str, object], ...]


def batch_key(settings: PlanSettings, free: tuple[str, ...] = ()) -> BatchKey:
    """``settings``' fields as (name, value) pairs, but the ``free`` ones, which jobs of one pass may differ in."""
    return tuple((f.name, getattr(settings, f.name)) for f in fields(settings) if f.name not in free)


def _count(value: int, noun: str) -> str:
    return f"{value} {noun}" if value == 1 else f"{value} {noun}s"


class Plain(RouteStrategy):
    route = Route.OFF
    spells_segments = False

    def find(self, planner, problem, settings):
        return None, None

    def segments(self, waypoints):
        return 1

    def batch_key(self, planner, settings):
        """Plain composition with a chunk model batches problems whose chunk counts and candidate counts differ:
        a controller that replans with fewer chunks as it nears its goal still shares a pass with the others."""
        if planner.architecture.composes:
            return batch_key(settings, free=("num_chunks", "num_candidates"))
        return batch_key(settings)

    def plan(self, planner, jobs, on_step, timings):
        """Problems may differ in chunks and candidates (their ``batch_key`` is equal)."""
        settings = jobs[0].settings
        began = time.perf_counter()
        starts = torch.as_tensor(np.stack([j.problem.start for j in jobs]), dtype=torch.float32)
        goals = torch.as_tensor(np.stack([j.problem.goal for j in jobs]), dtype=torch.float32)
        repeats = torch.as_tensor([j.settings.num_candidates for j in jobs])
        counts, noise = _plain_noise(planner, jobs)
        starts, goals = starts.repeat_interleave(repeats, 0), goals.repeat_interleave(repeats, 0)  # per candidate
        world = sample(planner, starts, goals, counts, noise, settings, on_step)
        timings["sample_s"] = time.perf_counter() - began
        chosen, first = [], 0
        for job in jobs:
            c = job.settings.num_candidates
            chosen.append(_choose_plain(planner, world[:, first : first + c], job.settings))
            first += c
        return chosen


def _plain_noise(planner: Planner, jobs: list[Job]) -> tuple[torch.Tensor, torch.Tensor]:
    """Each candidate row's chunk count and every job's noise from its own seed. A monolithic model draws one
    sample over the whole plan per row (its settings are equal: ``batch_key``); a chunk model's jobs are padded
    with zeros to the largest chunk count."""
    dim, cs = planner.state_dim, [j.settings.num_candidates for j in jobs]
    if not planner.architecture.composes:
        horizon = planner.plan_length(jobs[0].settings.num_chunks)
        noise = torch.cat([_noise(j.problem.seed, (c, horizon, dim)) for j, c in zip(jobs, cs, strict=True)])
        return torch.ones(sum(cs), dtype=torch.long), noise
    ns = [j.settings.num_chunks for j in jobs]
    horizon, top = planner.geometry.horizon, max(ns)
    noise = torch.cat(
        [
            torch.cat([_noise(j.problem.seed, (n, c, horizon, dim)), torch.zeros(top - n, c, horizon, dim)])
            for j, n, c in zip(jobs, ns, cs, strict=True)
        ],
        dim=1,
    )
    return torch.as_tensor(ns).repeat_interleave(torch.as_tensor(cs)), noise


def _choose_plain(planner: Planner, rows: torch.Tensor, settings: PlanSettings) -> Chosen:
    """The best of one problem's candidates ``rows`` (chunks, candidates, H, D), ranked by their junctions, with
    map-aware planning by their merged plans' wall violations first."""
    monolithic = not planner.architecture.composes  # one sample: no junctions to rank or blend
    chunks = rows[: 1 if monolithic else settings.num_chunks]
    scores = torch.zeros(chunks.shape[1]) if monolithic else junction_scores(chunks, planner.geometry.overlap)
    if settings.obstacle_guidance > 0:  # map-aware ranking looks at every candidate's merged plan
        merged = chunks[0] if monolithic else merge(planner, chunks)
        violations = planner.clearance.violations(merged, planner.limits.obstacle_margin)
        best = int(rank_candidates(scores, violations)[0])
        trajectory = merged[best]
    else:
        best = int(rank_candidates(scores)[0])
        trajectory = chunks[0, best] if monolithic else merge(planner, chunks[:, best])
    return Chosen(chunks[:, best], trajectory, scores, float(scores[best]))


class Segments(RouteStrategy):
    route = Route.SEGMENTS

    def segments(self, waypoints):
        if waypoints is None:
            raise ValueError("segments: a routed plan's cost needs its route")
        return len(waypoints) - 1

    def plan(self, planner, jobs, on_step, timings):
        """Every segment and candidate of every job in one pass; per segment the best candidate by junction
        inconsistency (n > 1), wall violations first with map-aware planning, and its distance from the route
        between the segment's waypoints to break ties (single chunks); segments joined at the waypoints and the
        whole re-timed to ``route_speed``."""
        settings = jobs[0].settings
        n, c, dim = settings.num_chunks, settings.num_candidates, planner.state_dim
        horizon, overlap = planner.geometry.horizon, planner.geometry.overlap
        began = time.perf_counter()
        seg_starts = torch.as_tensor(np.concatenate([j.waypoints[:-1] for j in jobs]), dtype=torch.float32)
        seg_goals = torch.as_tensor(np.concatenate([j.waypoints[1:] for j in jobs]), dtype=torch.float32)
        counts = [len(j.waypoints) - 1 for j in jobs]
        noise = torch.cat(
            [_noise(j.problem.seed, (n, k * c, horizon, dim)) for j, k in zip(jobs, counts, strict=True)], dim=1
        )
        seg_starts, seg_goals = seg_starts.repeat_interleave(c, 0), seg_goals.repeat_interleave(c, 0)  # per candidate
        world = sample(planner, seg_starts, seg_goals, torch.full((len(seg_starts),), n), noise, settings, on_step)
        timings["sample_s"] = time.perf_counter() - began
        world = world.view(n, sum(counts), c, horizon, dim)
        merged = merge(planner, world)  # (segments, candidates, T, D)
        junctions = junction_scores(world.reshape(n, -1, horizon, dim), overlap).view(-1, c)
        violations = None
        if settings.obstacle_guidance > 0:
            flat = merged.reshape(-1, *merged.shape[2:])
            violations = planner.clearance.violations(flat, planner.limits.obstacle_margin).view(-1, c)
        chosen, first = [], 0
        for job, k in zip(jobs, counts, strict=True):
            picks = [_best_segment(job.route, world, merged, junctions, violations, first, j, k) for j in range(k)]
            chosen.append(_join(planner, job, first, picks, world, merged, junctions))
            first += k
        return chosen


def _best_segment(route, world, merged, junctions, violations, first: int, j: int, k: int) -> int:
    """The best candidate of segment ``j`` of ``k`` of one route (the batch's segment ``first + j``)."""
    segment, c = first + j, merged.shape[1]
    costs = np.linspace(0.0, route.total_cost, k + 1)
    reference = torch.as_tensor(
        interpolate_at(route.points, route.cost, np.linspace(costs[j], costs[j + 1], 32)), dtype=torch.float32
    )
    deviation = torch.cdist(merged[segment], reference.expand(c, -1, -1)).min(dim=2).values.mean(dim=1)
    order = torch.sort(deviation, stable=True).indices
    order = order[torch.sort(junctions[segment, order], stable=True).indices]
    if violations is not None:
        order = order[torch.sort(violations[segment, order], stable=True).indices]
    return int(order[0])


def _join(planner: Planner, job: Job, first: int, picks: list[int], world, merged, junctions) -> Chosen:
    """One job's chosen segments (the batch's segments from ``first`` on) joined at their waypoints, re-timed."""
    pieces, chunks, scores, total = [], [], [], 0.0
    for j, best in enumerate(picks):
        segment = first + j
        pieces.append(merged[segment, best] if j == 0 else merged[segment, best, 1:])
        chunks.append(world[:, segment, best])
        scores.append(junctions[segment])
        total += float(junctions[segment, best])
    path = torch.cat(pieces).double().numpy()
    frame_distance = planner.limits.route_speed * planner.geometry.stride
    trajectory = torch.as_tensor(planner.routes.segment_frames(path, frame_distance), dtype=torch.float32)
    return Chosen(torch.cat(chunks), trajectory, torch.cat(scores), total, job.waypoints)


class Direct(RouteStrategy):
    route = Route.DIRECT

    def segments(self, waypoints):
        return 0  # the route itself: no denoising

    def plan(self, planner, jobs, on_step, timings):
        """The route's own polyline re-timed to ``route_speed``; its waypoints are reported, nothing sampled."""
        stride = planner.geometry.stride
        frame_distance = planner.limits.route_speed * stride
        no_chunks = torch.zeros(0, planner.geometry.horizon, planner.state_dim)
        chosen = []
        for job in jobs:
            frames = planner.routes.direct_frames(job.route.points, stride, frame_distance)
            trajectory = torch.as_tensor(frames, dtype=torch.float32)
            chosen.append(Chosen(no_chunks, trajectory, torch.zeros(0), 0.0, job.waypoints))
        return chosen


STRATEGIES: dict[Route, RouteStrategy] = {s.route: s for s in (Plain(), Segments(), Direct())}


def strategy_for(route: Route) -> RouteStrategy:
    return STRATEGIES[Route(route)]


# ---------------------------------------------------------------------------------------------- sampling
def sample(
    planner: Planner,
    starts: torch.Tensor,
    goals: torch.Tensor,
    counts: torch.Tensor,
    noise: torch.Tensor,
    settings: PlanSettings,
    on_step: StepHook | None,
) -> torch.Tensor:
    """One denoising pass over rows of world-unit ``starts``/``goals`` (rows, D), the candidates already
    repeated, with ``counts`` chunks per row; returns world-unit chunks (n, rows, H, D) with the endpoints
    written exactly."""
    device = planner.device
    starts_n = planner.normalizer.normalize(starts).to(device)
    goals_n = planner.normalizer.normalize(goals).to(device)
    refine = obstacle_refiner(planner, settings.obstacle_guidance) if settings.obstacle_guidance > 0 else None
    samples = planner.architecture.sample(
        planner._network,
        planner.sampler,
        starts_n,
        goals_n,
        counts,
        settings.mode,
        settings.denoise_steps,
        noise.to(device),
        settings.guidance_weight,
        on_step,
        refine,
    )
    world = planner.normalizer.unnormalize(samples.cpu())
    # The normalize/unnormalize round trip moves the endpoints by float rounding; put them back exactly.
    world[0, :, 0] = starts
    world[counts - 1, torch.arange(len(counts)), -1] = goals
    return world


def merge(planner: Planner, chunks: torch.Tensor) -> torch.Tensor:
    """Blend chunks (n, ..., H, D) into plans (..., T, D)."""
    return blend_chunks(chunks, planner.geometry.overlap, planner.limits.blend_beta)


def obstacle_refiner(planner: Planner, weight: float) -> X0Refiner:
    """Each x0 estimate projected out of the maze's walls (``compdiffuser.obstacles``) before its DDIM update."""
    field, margin, normalizer = planner.clearance, planner.limits.obstacle_margin, planner.normalizer

    def refine(x0: torch.Tensor) -> torch.Tensor:  # on the CPU, where the field lives
        world = field.project(normalizer.unnormalize(x0.cpu()), margin, weight)
        return normalizer.normalize(world).clamp(-1.0, 1.0).to(x0.device)

    return refine


def _noise(seed: int, shape: tuple[int, ...]) -> torch.Tensor:
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed))

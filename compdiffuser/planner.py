"""``Planner``: a loaded model directory that turns (start, goal) into a merged plan and actions.

This is the library's public entry point and the only object the gRPC service wraps::

    planner = Planner.load("models/pointmaze-medium-stitch/v1")
    result = planner.plan(start=[0.0, 0.0], goal=[20.0, 20.0], num_chunks=3, seed=0)
    result.trajectory  # (frames, state_dim) world units

A plan goes through two steps, whoever asks for it (``plan``, the service's servicer, ``client.lockstep``):
``admit`` turns the arguments into one ``Job`` (``compdiffuser.admission``: options resolved against the model's
defaults and any caps, the route strategy chosen, the route and its waypoints found once, the cost and the batch
key), and ``plan_jobs`` plans jobs that share a batch key in one sampling pass, each through its route strategy
(``compdiffuser.strategies``). ``Planner.limits_under(caps)`` says what admission allows (the service's
``ModelInfo`` is built from it). Loading and its checks are ``compdiffuser.loader``'s.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from compdiffuser import admission
from compdiffuser.actions import ClosedLoopActions
from compdiffuser.admission import Caps, Job, Limits, PlanSettings, Problem
from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import PLANNER_WEIGHTS, Manifest, ModelLoadError
from compdiffuser.compiled import MODES as COMPILED_MODES
from compdiffuser.compiled import eager_reason, inherited_build, place_build
from compdiffuser.compose import StepHook
from compdiffuser.diffusion import DDIMSampler, NoiseSchedule
from compdiffuser.envs import get_env
from compdiffuser.errors import PlanArgumentError
from compdiffuser.loader import load_model
from compdiffuser.networks import ChunkDenoiser, InverseDynamics, MonolithicDenoiser, NumpyInverseDynamics
from compdiffuser.obstacles import ClearanceField
from compdiffuser.routes import GraphRoute, RouteGraphLike
from compdiffuser.runtime import PLANNING_THREADS, resolve_device
from compdiffuser.strategies import BatchKey, Chosen, route_waypoints, strategy_for
from compdiffuser.types import OPTION_FIELDS, TIMING_KEYS, Mode, PlanOptions, PlanResult, Route
from compdiffuser.windows import Normalizer, WindowGeometry

ROUTE_MODES = tuple(Route)
COMPUTE_DTYPES = ("float32", "bfloat16")


class BFloat16Autocast:
    """A denoiser run under bfloat16 autocast on its device, its output handed back in float32 so that
    guidance and the DDIM step stay in float32. Attributes (``overlap``, ...) are the wrapped network's."""

    def __init__(self, network: torch.nn.Module, device_type: str = "cpu"):
        self.network, self.device_type = network, device_type

    def __getattr__(self, name: str):
        return getattr(self.network, name)

    def __call__(self, *args) -> torch.Tensor:
        with torch.autocast(self.device_type, dtype=torch.bfloat16):
            return self.network(*args).float()


class Planner(ClosedLoopActions):
    """A trained model ready to plan. Build with ``Planner.load``; thread-safe for sequential calls. Its actions
    (``act``, ``inverse_dynamics``) come from ``compdiffuser.actions.ClosedLoopActions``."""

    def __init__(
        self,
        manifest: Manifest,
        denoiser: ChunkDenoiser | MonolithicDenoiser,
        invdyn: InverseDynamics,
        directory: Path | None = None,
        compute_dtype: str = "float32",
        device: str = "cpu",
    ):
        if compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"compute_dtype: expected one of {list(COMPUTE_DTYPES)}, got {compute_dtype!r}")
        self.compute_dtype = compute_dtype
        self.device = resolve_device(device)  # where the denoiser runs; everything else stays on the CPU
        self.manifest = manifest
        self.architecture = architecture(manifest.architecture)  # what the network is, chosen once
        self.env = get_env(manifest.data.env)  # what the env is (its walls, its route graph's class), chosen once
        self.directory = directory
        self.denoiser = denoiser.eval().to(self.device)
        # What the sampler calls: the denoiser itself, or the denoiser under bfloat16 autocast.
        self._network = (
            BFloat16Autocast(self.denoiser, self.device.type) if compute_dtype == "bfloat16" else self.denoiser
        )
        self.invdyn = invdyn.eval()
        self.normalizer = Normalizer(tuple(manifest.normalizer.low), tuple(manifest.normalizer.high))
        # The inverse dynamics' input where it observes the env's whole observation (the ant), else the planned state.
        bounds = manifest.observation_normalizer
        self.act_normalizer = self.normalizer if bounds is None else Normalizer(tuple(bounds.low), tuple(bounds.high))
        g = manifest.geometry
        self.geometry = WindowGeometry(g.horizon, g.overlap, g.stride, g.pad)
        self.sampler = DDIMSampler(NoiseSchedule(manifest.diffusion.steps))
        self.limits = manifest.planning
        low, high = np.asarray(self.normalizer.low), np.asarray(self.normalizer.high)
        margin = self.limits.input_margin * (high - low)
        self.accepted_low, self.accepted_high = low - margin, high + margin
        self._clearance: ClearanceField | None = None
        # the dataset's waypoint graph, if the model directory has one (of the class the env family reads)
        self.routes: RouteGraphLike | None = None
        self._numpy_invdyn: NumpyInverseDynamics | None = None  # made on the first Act
        # The trunks' compiled build: another planner's where this one calls packages at all (``load`` places its own).
        self.compiled = inherited_build(denoiser, eager_reason(self.device, compute_dtype))

    @classmethod
    def load(
        cls, directory: str | Path, compute_dtype: str = "float32", device: str = "cpu", compiled: str = "auto"
    ) -> Planner:
        """Load and verify ``models/<name>/<version>/`` (``compdiffuser.loader``); raises ``ModelLoadError`` naming
        the bad file.

        ``device``: where the denoiser runs, ``cpu`` (the default), ``cuda`` / ``cuda:N`` or ``auto`` (a GPU
        when PyTorch sees one). Only the denoising loop moves: noise is drawn on the CPU from each problem's
        seed whatever the device (so a seed means the same starting noise everywhere), and ranking,
        blending, the route and inverse dynamics stay on the CPU, where they cost a few milliseconds.

        ``compute_dtype="bfloat16"`` runs the denoiser's convolutions and matmuls under bfloat16 autocast
        (weights and the sampler's arithmetic stay float32). It needs AMX / AVX512-BF16 to be fast at all, and
        even with AMX it measured slower than float32 on the shipped models (docs/BENCHMARKS.md has the figures).

        ``compiled``: whether the denoiser's trunks run this machine's ahead-of-time compiled build from the
        directory's ``compiled/`` (``python -m compdiffuser.compiled build``): ``auto`` (the default) uses one
        where it applies and runs eager otherwise, ``require`` refuses to load without one, ``off`` never loads
        native code from the directory. ``planner.compiled`` says which build is used, or why none."""
        if compiled not in COMPILED_MODES:
            raise ValueError(f"compiled: expected one of {list(COMPILED_MODES)}, got {compiled!r}")
        model = load_model(directory)
        planner = cls(model.manifest, model.denoiser, model.invdyn, model.directory, compute_dtype, device)
        planner.routes = model.routes
        eager = eager_reason(planner.device, compute_dtype)
        weights = model.manifest.files[PLANNER_WEIGHTS]
        planner.compiled = place_build(model.denoiser, model.directory, weights, compiled, eager)
        return planner

    # ---------------------------------------------------------------- facts
    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def state_dim(self) -> int:
        return self.manifest.state_dim

    @property
    def action_dim(self) -> int:
        return self.manifest.action_dim

    @property
    def modes(self) -> tuple[Mode, ...]:
        return self.architecture.modes

    @property
    def route_modes(self) -> tuple[Route, ...]:
        """Route options this model accepts: all of ``ROUTE_MODES`` with a route graph, else ``off``."""
        return ROUTE_MODES if self.routes is not None and self.architecture.routes else (Route.OFF,)

    @property
    def candidate_limits(self) -> tuple[int, int]:
        """(default, maximum) candidates per plan. A monolithic plan has no junctions to rank candidates by,
        so it draws exactly one sample (method.md §6.1)."""
        return self.architecture.candidate_limits(self.limits.num_candidates, self.limits.max_candidates)

    def plan_length(self, num_chunks: int) -> int:
        """Frames of the merged plan for ``num_chunks`` chunks."""
        return self.architecture.plan_frames(self.geometry, self.denoiser, num_chunks)

    @property
    def clearance(self) -> ClearanceField:
        """The signed-distance field of the model's maze, built on first use (about a second)."""
        if self._clearance is None:
            self._clearance = ClearanceField(self.env.walls(self.manifest.data))
        return self._clearance

    # ---------------------------------------------------------------- admission
    def limits_under(self, caps: Caps | None = None) -> Limits:
        """Every default and bound of this model's plans, with the server's ``caps`` applied."""
        return admission.limits_under(self, caps)

    def settings(self, options: PlanOptions | None = None, caps: Caps | None = None, **overrides) -> PlanSettings:
        """``options`` (and keyword overrides of its fields) resolved as admission resolves them
        (``compdiffuser.admission.resolve``); ``PlanArgumentError`` naming the field."""
        return admission.resolve(self, PlanOptions.of(options, **overrides), caps)

    def problem(self, start: object, goal: object, seed: int | None = None) -> Problem:
        """A validated start, goal and seed (``seed=None`` draws one)."""
        return admission.problem(self, start, goal, seed)

    def admit(
        self,
        start: object,
        goal: object,
        options: PlanOptions | None = None,
        seed: int | None = None,
        caps: Caps | None = None,
        **overrides,
    ) -> Job:
        """One plan request admitted as a ``Job`` (``compdiffuser.admission.admit``): everything validated, the
        route found, the cost known; ``PlanArgumentError`` naming the field for anything the plan cannot use."""
        return admission.admit(self, start, goal, PlanOptions.of(options, **overrides), seed, caps)

    def route(self, start: np.ndarray, goal: np.ndarray) -> GraphRoute:
        """The route graph's route from ``start`` to ``goal``; ``PlanArgumentError`` naming the field when the
        graph has none (a point too far from every node, or in a part not connected to the other)."""
        if self.routes is None:
            raise PlanArgumentError("route", "'off' (this model has no route graph)", "a route")
        return self.routes.route(start, goal)  # its RouteError is a PlanArgumentError

    def segments(self, settings: PlanSettings, route: GraphRoute | None) -> int:
        """Compositions one plan along ``route`` samples (``RouteStrategy.segments``: 1 without a route, the
        route's segments with ``segments``, none with ``direct``)."""
        waypoints = None if route is None else route_waypoints(self, route, settings.num_chunks)
        return strategy_for(settings.route).segments(waypoints)

    def cost(self, settings: PlanSettings, segments: int = 1) -> tuple[int, str]:
        """Denoiser rows of one plan of ``segments`` compositions, and the product spelled out
        (``RouteStrategy.cost``; a job carries its own)."""
        return strategy_for(settings.route).cost(self, settings, segments)

    def batch_key(self, settings: PlanSettings) -> BatchKey:
        """What plans must share to be planned in one pass (``RouteStrategy.batch_key``; a job carries its own)."""
        return strategy_for(settings.route).batch_key(self, settings)

    # ---------------------------------------------------------------- planning
    def plan(
        self,
        start: Sequence[float] | np.ndarray,
        goal: Sequence[float] | np.ndarray,
        options: PlanOptions | None = None,
        *,
        seed: int | None = None,
        return_chunks: bool = True,
        on_step: StepHook | None = None,
        **overrides,
    ) -> PlanResult:
        """Plan from ``start`` to ``goal`` (world units) with ``options`` (``PlanOptions``; keyword
        arguments named like its fields override it: ``plan(s, g, num_chunks=3, mode="gsc")``). Unset
        options take the model's defaults; ``seed=None`` draws one, reported in the result. ``on_step`` is
        called before each denoising step and may raise to abandon the plan. ``obstacle_guidance`` > 0
        plans with the maze's wall map (``compdiffuser.obstacles``). ``route`` ("segments" / "direct")
        plans along the model's route graph (``compdiffuser.routes``); a start or goal the graph cannot
        route raises ``PlanArgumentError``."""
        job = self.admit(start, goal, options, seed, **overrides)
        return self.plan_jobs([job], return_chunks=return_chunks, on_step=on_step)[0]

    def plan_batch(
        self,
        problems: list[Problem],
        settings: PlanSettings | Sequence[PlanSettings],
        return_chunks: bool = True,
        on_step: StepHook | None = None,
    ) -> list[PlanResult]:
        """``plan_jobs`` for validated problems under validated settings (one for all, or one per problem; they
        must share their ``batch_key``). A problem the route graph cannot route raises ``PlanArgumentError`` for
        the whole batch (``admit`` refuses it one request at a time instead)."""
        per = [settings] * len(problems) if isinstance(settings, PlanSettings) else list(settings)
        if len(per) != len(problems):
            raise ValueError(f"settings: expected one per problem ({len(problems)}), got {len(per)}")
        jobs = [admission.job_for(self, problem, s) for problem, s in zip(problems, per, strict=True)]
        return self.plan_jobs(jobs, return_chunks=return_chunks, on_step=on_step)

    @torch.inference_mode()
    def plan_jobs(
        self, jobs: list[Job], return_chunks: bool = True, on_step: StepHook | None = None
    ) -> list[PlanResult]:
        """Plan admitted jobs in one batched sampling pass (their candidates side by side, every segment of a
        route too), through their route strategy. Jobs must share their ``key`` (``ValueError`` otherwise).

        Each problem's noise comes from its own seed, so its plan does not depend on its batch mates beyond
        float32 rounding (batched kernels sum in another order; the guided denoising steps amplify that to
        about 1e-2 world units after 20 steps; in float64 batched and single plans are bitwise equal). Each
        result's timings are the pass's, plus its own route search at admission in ``route_s`` and ``compute_s``.
        """
        PLANNING_THREADS.note()
        keys = {job.key for job in jobs}
        if len(keys) > 1:
            raise ValueError(f"settings: problems of one pass must share their batch_key, got {sorted(map(str, keys))}")
        timings: dict[str, float] = dict.fromkeys(TIMING_KEYS, 0.0)
        began = time.perf_counter()
        if not jobs:
            return []
        chosen = jobs[0].strategy.plan(self, jobs, on_step, timings)
        ranked = time.perf_counter()

        actions = self._plan_actions(chosen)
        finished = time.perf_counter()
        timings["rank_blend_s"] = ranked - began - timings["sample_s"]
        timings.update(invdyn_s=finished - ranked, compute_s=finished - began, total_s=finished - began)
        return [
            _result(self, job, c, a, timings, len(jobs), return_chunks)
            for job, c, a in zip(jobs, chosen, actions, strict=True)
        ]


def _result(
    planner: Planner,
    job: Job,
    chosen: Chosen,
    actions: torch.Tensor,
    timings: dict,
    batch_size: int,
    return_chunks: bool,
) -> PlanResult:
    """One job's ``PlanResult``: every option as resolved, the pass's timings plus its own route search."""
    own = dict(timings)
    for key in ("route_s", "compute_s", "total_s"):
        own[key] += job.route_s
    return PlanResult(
        trajectory=chosen.trajectory.numpy().astype(np.float32),
        actions=actions.numpy().astype(np.float32),
        chunks=chosen.chunks.numpy().astype(np.float32) if return_chunks else None,
        score=chosen.score,
        candidate_scores=chosen.scores.numpy().astype(np.float32),
        seed=job.problem.seed,
        stride=planner.geometry.stride,
        model=planner.name,
        version=planner.version,
        timings=own,
        waypoints=None if chosen.waypoints is None else chosen.waypoints.astype(np.float32),
        batch_size=batch_size,
        **{name: getattr(job.settings, name) for name in OPTION_FIELDS},  # every option, as resolved
    )


__all__ = [
    "Caps",
    "Job",
    "Limits",
    "ModelLoadError",
    "PlanArgumentError",
    "PlanOptions",
    "PlanResult",
    "PlanSettings",
    "Planner",
    "Problem",
]

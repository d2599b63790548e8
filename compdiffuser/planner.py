"""``Planner``: a loaded model directory that turns (start, goal) into a merged plan and actions.

This is the library's public entry point and the only object the gRPC service wraps::

    planner = Planner.load("models/pointmaze-medium-stitch/v1")
    result = planner.plan(start=[0.0, 0.0], goal=[20.0, 20.0], num_chunks=3, seed=0)
    result.trajectory  # (frames, state_dim) world units

Options (``compdiffuser.types.PlanOptions``) are resolved against the model's defaults and any caps in one
place, ``Planner.settings``; ``Planner.limits_under(caps)`` says what that resolution allows (the service's
``ModelInfo`` is built from it).
"""

from __future__ import annotations

import logging
import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from compdiffuser.architectures import architecture
from compdiffuser.checkpoint import PLANNER_WEIGHTS, Manifest, ModelLoadError, load_networks
from compdiffuser.compiled import MODES as COMPILED_MODES
from compdiffuser.compiled import Build as CompiledBuild
from compdiffuser.compiled import attach as attach_compiled
from compdiffuser.compose import (
    StepHook,
    X0Refiner,
    blend_chunks,
    junction_scores,
    rank_candidates,
)
from compdiffuser.diffusion import DDIMSampler, NoiseSchedule
from compdiffuser.envs import get_env
from compdiffuser.errors import PlanArgumentError
from compdiffuser.networks import ChunkDenoiser, InverseDynamics, MonolithicDenoiser, NumpyInverseDynamics
from compdiffuser.obstacles import ClearanceField
from compdiffuser.routes import ROUTES_FILE, GraphRoute, RouteGraphLike, interpolate_at, waypoints_along
from compdiffuser.runtime import PLANNING_THREADS, resolve_device
from compdiffuser.types import OPTION_FIELDS, TIMING_KEYS, Mode, PlanOptions, PlanResult, Route
from compdiffuser.windows import Normalizer, WindowGeometry

MAX_SEED = 2**63 - 1
ROUTE_MODES = tuple(Route)
MAX_GUIDANCE_WEIGHT = 20.0

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Problem:
    """One planning problem of a batch: world-unit start and goal, and the seed of its noise. ``route``, if
    given, is the route graph's route from start to goal, already found (the service finds it at admission)."""

    start: np.ndarray
    goal: np.ndarray
    seed: int
    route: GraphRoute | None = field(default=None, compare=False)


__all__ = ["Caps", "Limits", "PlanArgumentError", "PlanOptions", "PlanResult", "Planner"]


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


@dataclass
class _Chosen:
    """One problem's outcome before inverse dynamics: the chosen chunks, the merged (and, with a route,
    re-timed) trajectory, the candidates' scores and the chosen one's, and the route's waypoints."""

    chunks: torch.Tensor
    trajectory: torch.Tensor
    scores: torch.Tensor
    score: float
    waypoints: np.ndarray | None = None


class Planner:
    """A trained model ready to plan. Build with ``Planner.load``; thread-safe for sequential calls."""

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
        # The trunks' compiled build: the one a denoiser was given before (another planner's), where this planner
        # calls packages at all, else none yet.
        eager = self._why_eager()
        inherited = None if eager else getattr(denoiser, "compiled_build", None)
        self.compiled = inherited or CompiledBuild(None, None, eager or "not loaded from a directory")

    def _why_eager(self) -> str:
        """Why this planner never calls compiled packages ("" where it would): they are float32 CPU code, never
        run under autocast or on another device."""
        if self.device.type != "cpu":
            return f"the denoiser runs on {self.device}"
        if self.compute_dtype != "float32":
            return f"the denoiser runs under {self.compute_dtype} autocast"
        return ""

    # ---------------------------------------------------------------- loading
    @classmethod
    def load(
        cls, directory: str | Path, compute_dtype: str = "float32", device: str = "cpu", compiled: str = "auto"
    ) -> Planner:
        """Load and verify ``models/<name>/<version>/``; raises ``ModelLoadError`` naming the bad file.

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
        directory = Path(directory)
        manifest, denoiser, invdyn = load_networks(directory)
        planner = cls(manifest, denoiser, invdyn, directory, compute_dtype, device)
        elsewhere = planner._why_eager()  # then its ``compiled`` already says so
        if not elsewhere or compiled == "off":
            planner.compiled = attach_compiled(denoiser, directory, manifest.files[PLANNER_WEIGHTS], compiled)
        elif compiled == "require":
            raise ModelLoadError(
                f"{directory}: compiled='require', but compiled trunks are float32 CPU code and {elsewhere}"
            )
        if ROUTES_FILE in manifest.files:
            try:
                planner.routes = planner.env.load_graph(directory / ROUTES_FILE, manifest.data, manifest.state_dim)
            except ValueError as error:
                raise ModelLoadError(f"{directory / ROUTES_FILE}: invalid route graph: {error}") from None
        if manifest.planning.route != Route.OFF and (planner.routes is None or not planner.architecture.routes):
            raise ModelLoadError(
                f"{directory / 'manifest.json'}: planning.route is {manifest.planning.route!r}, which needs a chunk "
                f"model with {ROUTES_FILE}; this one has none"
            )
        if manifest.planning.obstacle_guidance > 0 and planner.env.walls(manifest.data) is None:
            raise ModelLoadError(
                f"{directory / 'manifest.json'}: planning.obstacle_guidance: expected 0 for env "
                f"{manifest.data.env!r} (no walls), got {manifest.planning.obstacle_guidance}"
            )
        modes = planner.architecture.modes
        if planner.architecture.composes and manifest.planning.default_mode not in modes:
            raise ModelLoadError(
                f"{directory / 'manifest.json'}: planning.default_mode: expected one of {[m.value for m in modes]}, "
                f"got {manifest.planning.default_mode!r}"
            )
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

    # ---------------------------------------------------------------- validation
    def _state(self, name: str, value: object) -> np.ndarray:
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise PlanArgumentError(name, f"a sequence of {self.state_dim} numbers", repr(value)) from None
        if array.shape != (self.state_dim,):
            raise PlanArgumentError(name, f"{self.state_dim} values", f"shape {array.shape}")
        if not np.all(np.isfinite(array)):
            raise PlanArgumentError(name, "finite values", array.tolist())
        outside = (array < self.accepted_low) | (array > self.accepted_high)
        if np.any(outside):
            bounds = [f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(self.accepted_low, self.accepted_high, strict=True)]
            raise PlanArgumentError(name, f"values within {', '.join(bounds)}", array.tolist())
        return array

    @staticmethod
    def _integer(name: str, value: object, low: int, high: int, suffix: str = "") -> int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise PlanArgumentError(name, f"an integer in [{low}, {high}]{suffix}", repr(value))
        if not low <= value <= high:
            raise PlanArgumentError(name, f"an integer in [{low}, {high}]{suffix}", int(value))
        return int(value)

    def limits_under(self, caps: Caps | None = None) -> Limits:
        """Every default and bound of this model's plans, with the server's ``caps`` applied."""
        caps = caps or Caps()
        limits, arch = self.limits, self.architecture
        default_candidates, max_candidates = self.candidate_limits
        capped = set()

        def bound(name: str, model_bound: int, server_bound: int | None) -> int:
            if server_bound is not None and server_bound < model_bound:
                capped.add(name)
                return server_bound
            return model_bound

        return Limits(
            modes=self.modes,
            default_mode=arch.default_mode(limits.default_mode),
            routes=self.route_modes,
            default_route=Route(limits.route),
            default_num_chunks=limits.default_num_chunks,
            default_segment_chunks=limits.route_segment_chunks,
            max_num_chunks=bound("num_chunks", limits.max_num_chunks, caps.max_num_chunks),
            default_num_candidates=default_candidates,
            max_num_candidates=bound("num_candidates", max_candidates, caps.max_num_candidates),
            default_denoise_steps=limits.denoise_steps,
            max_denoise_steps=bound("denoise_steps", self.sampler.schedule.steps, caps.max_denoise_steps),
            default_obstacle_guidance=limits.obstacle_guidance,
            default_guidance_weight=limits.guidance_weight if arch.guided else None,
            capped=frozenset(capped),
        )

    def settings(self, options: PlanOptions | None = None, caps: Caps | None = None, **overrides) -> PlanSettings:
        """Resolve ``options`` (and keyword overrides of its fields) against the model's defaults and the
        server's ``caps``: the one place where that happens. Raises ``PlanArgumentError`` naming the field
        for anything out of range. With a route, ``num_chunks`` counts the chunks of each segment."""
        options = PlanOptions.of(options, **overrides)
        limits = self.limits_under(caps)
        route, mode = self._route_and_mode(options, limits)
        obstacle_guidance = self._fraction(
            "obstacle_guidance",
            limits.default_obstacle_guidance if options.obstacle_guidance is None else options.obstacle_guidance,
        )
        if obstacle_guidance > 0 and self.env.walls(self.manifest.data) is None:
            raise PlanArgumentError(
                "obstacle_guidance",
                f"0 (walls are a maze's, as in the point-maze models; this model plans {self.env.name}, without)",
                obstacle_guidance,
            )
        if limits.default_guidance_weight is None:
            if options.guidance_weight is not None:
                raise PlanArgumentError(
                    "guidance_weight", "unset (a monolithic model has no guidance)", options.guidance_weight
                )
            guidance_weight = 0.0
        elif options.guidance_weight is None:
            guidance_weight = limits.default_guidance_weight
        else:
            guidance_weight = self._number("guidance_weight", options.guidance_weight, 0.0, MAX_GUIDANCE_WEIGHT)

        def integer(name: str, value: int | None, default: int, high: int) -> int:
            suffix = " (server limit)" if name in limits.capped else ""
            return self._integer(name, default if value is None else value, 1, high, suffix)

        default_chunks = limits.default_num_chunks if route == Route.OFF else limits.default_segment_chunks
        return PlanSettings(
            num_chunks=integer("num_chunks", options.num_chunks, default_chunks, limits.max_num_chunks),
            mode=mode,
            num_candidates=integer(
                "num_candidates", options.num_candidates, limits.default_num_candidates, limits.max_num_candidates
            ),
            denoise_steps=integer(
                "denoise_steps", options.denoise_steps, limits.default_denoise_steps, limits.max_denoise_steps
            ),
            obstacle_guidance=obstacle_guidance,
            route=route,
            guidance_weight=guidance_weight,
        )

    def _route_and_mode(self, options: PlanOptions, limits: Limits) -> tuple[Route, Mode | None]:
        """The route a plan takes (``PlanOptions.route_for``) and the mode it samples in (``None``: a direct route
        samples nothing). A field the caller sets is used or refused, never dropped: with ``route="direct"`` a
        ``mode`` or ``num_chunks`` is refused."""
        route = options.route_for(limits.default_route)  # a direct default implies a graph: segments are accepted
        if route not in limits.routes:
            why = "" if self.routes is not None else " (this model has no route graph)"
            raise PlanArgumentError("route", f"one of {[r.value for r in limits.routes]}{why}", repr(route.value))
        if route == Route.DIRECT:
            unset = "unset (route 'direct' follows the route graph's own path and samples nothing; route='segments'"
            if options.mode is not None:
                raise PlanArgumentError("mode", f"{unset} composes in a mode along it)", repr(options.mode.value))
            if options.num_chunks is not None:
                raise PlanArgumentError("num_chunks", f"{unset} composes chunks along it)", options.num_chunks)
            return route, None
        mode = limits.default_mode if options.mode is None else options.mode
        if mode not in limits.modes:
            raise PlanArgumentError("mode", f"one of {[m.value for m in limits.modes]}", repr(mode.value))
        return route, mode

    @staticmethod
    def _number(name: str, value: object, low: float, high: float) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise PlanArgumentError(name, f"a number in [{low:g}, {high:g}]", repr(value))
        if not low <= value <= high:  # also refuses NaN
            raise PlanArgumentError(name, f"a number in [{low:g}, {high:g}]", value)
        return float(value)

    @classmethod
    def _fraction(cls, name: str, value: object) -> float:
        return cls._number(name, value, 0.0, 1.0)

    def problem(self, start: object, goal: object, seed: int | None = None) -> Problem:
        if seed is None:
            seed = secrets.randbelow(MAX_SEED)
        seed = self._integer("seed", seed, 0, MAX_SEED)
        return Problem(self._state("start", start), self._state("goal", goal), seed)

    # ---------------------------------------------------------------- cost
    def segments(self, settings: PlanSettings, route: GraphRoute | None) -> int:
        """Compositions one plan samples: 1 without a route, the route's segments with ``segments``, none
        with ``direct`` (the route itself, no denoising)."""
        if settings.route == Route.OFF:
            return 1
        if settings.route == Route.DIRECT:
            return 0
        if route is None:
            raise ValueError("segments: a routed plan's cost needs its route")
        return len(waypoints_along(route, self.route_spacing(settings.num_chunks))) - 1

    def route_spacing(self, num_chunks: int) -> float:
        """Route cost between two waypoints for segments of ``num_chunks`` chunks: a point's route (cost: env steps
        at the route's speed) is spaced by ``route_spacing`` per chunk; a timed (manipulation) route by the env
        steps that the segment's chunks last (the graph says which it is)."""
        per_chunk = self.limits.route_spacing * num_chunks
        if self.routes is None:
            return per_chunk
        return self.routes.waypoint_spacing(per_chunk, (self.plan_length(num_chunks) - 1) * self.geometry.stride)

    def cost(self, settings: PlanSettings, segments: int = 1) -> tuple[int, str]:
        """What one plan costs the denoiser: rows summed over its network calls (``chunks × candidates ×
        steps``, twice that where classifier-free guidance runs both halves, i.e. the conditioned modes with
        more than one chunk; × the segments of a route), and the product spelled out for messages."""
        n, c, k = settings.num_chunks, settings.num_candidates, settings.denoise_steps
        guided = self.architecture.guided and settings.mode != Mode.GSC and n > 1

        def count(value: int, noun: str) -> str:
            return f"{value} {noun}" if value == 1 else f"{value} {noun}s"

        factors = [count(n, "chunk"), count(c, "candidate"), count(k, "step")]
        if guided:
            factors.append("2 (guidance)")
        if settings.route != Route.OFF:
            factors.append(count(segments, "segment"))
        return n * c * k * (2 if guided else 1) * segments, " × ".join(factors)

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
        settings = self.settings(options, **overrides)
        problem = self.problem(start, goal, seed)
        return self.plan_batch([problem], settings, return_chunks=return_chunks, on_step=on_step)[0]

    def _invdyn_actions(self, normalized_from: torch.Tensor, normalized_to: torch.Tensor) -> torch.Tensor:
        return self.invdyn(normalized_from, normalized_to).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def inverse_dynamics(self, states, next_states) -> np.ndarray:
        """The actions that take ``states`` to ``next_states`` ((N, state_dim) world units each), as the plans'
        actions are made: for a controller that acts from where it is toward the plan's next state."""
        pairs = [torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (states, next_states)]
        return self._invdyn_actions(*(self.normalizer.normalize(x) for x in pairs)).numpy()

    MAX_ACT_ROWS = 1024

    def act(self, states, targets) -> np.ndarray:
        """Closed-loop actions: the inverse dynamics from each observed state (rows, state_dim) toward its target
        (rows, state_dim), world units; a single state and target may be given as two 1-D sequences. Shapes and
        finiteness are checked (``PlanArgumentError`` naming ``states`` or ``targets``), the range is not: an arm
        observed outside the training data's range still gets an action (the network extrapolates there)."""
        rows = []
        for name, value in (("states", states), ("targets", targets)):
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise PlanArgumentError(name, f"rows of {self.state_dim} numbers", repr(value)) from None
            array = array[None] if array.ndim == 1 else array
            if array.ndim != 2 or array.shape[1] != self.state_dim or not 1 <= len(array) <= self.MAX_ACT_ROWS:
                raise PlanArgumentError(
                    name,
                    f"shape (rows, {self.state_dim}) with 1 <= rows <= {self.MAX_ACT_ROWS}",
                    f"shape {array.shape}",
                )
            if not np.all(np.isfinite(array)):
                raise PlanArgumentError(name, "finite values", array.tolist())
            rows.append(array)
        if len(rows[0]) != len(rows[1]):
            raise PlanArgumentError("targets", f"{len(rows[0])} rows (one per state)", f"{len(rows[1])} rows")
        if self._numpy_invdyn is None:
            self._numpy_invdyn = self.invdyn.to_numpy()
        raw = self._numpy_invdyn(*(self.normalizer.normalize(r) for r in rows))
        return np.clip(raw, -1.0, 1.0).astype(np.float32)

    def batch_key(self, settings: PlanSettings) -> PlanSettings:
        """What problems must share to be planned in one ``plan_batch`` pass. Plain composition with a chunk
        model batches problems whose chunk counts and candidate counts differ (their chunks are rows of the
        same network calls, ``compose``): a controller that replans with fewer chunks as it nears its goal
        still shares a pass with the others. Everything else needs equal settings."""
        if self.architecture.composes and settings.route == Route.OFF:
            return replace(settings, num_chunks=0, num_candidates=0)
        return settings

    @torch.inference_mode()
    def plan_batch(
        self,
        problems: list[Problem],
        settings: PlanSettings | Sequence[PlanSettings],
        return_chunks: bool = True,
        on_step: StepHook | None = None,
    ) -> list[PlanResult]:
        """Plan several validated problems in one batched sampling pass (their candidates side by side).

        ``settings`` holds for every problem, or is one per problem; those must share their ``batch_key``
        (``ValueError`` otherwise).

        Each problem's noise comes from its own seed, so its plan does not depend on its batch mates beyond
        float32 rounding (batched kernels sum in another order; the guided denoising steps amplify that to
        about 1e-2 world units after 20 steps; in float64 batched and single plans are bitwise equal).
        With a route, every problem's segments are sampled in the same pass. A problem the route graph
        cannot route raises ``PlanArgumentError`` for the whole batch (the service validates routes at
        admission, one request at a time, so a batch never meets one).
        """
        PLANNING_THREADS.note()
        per = [settings] * len(problems) if isinstance(settings, PlanSettings) else list(settings)
        if len(per) != len(problems):
            raise ValueError(f"settings: expected one per problem ({len(problems)}), got {len(per)}")
        keys = {self.batch_key(s) for s in per}
        if len(keys) > 1:
            raise ValueError(f"settings: problems of one pass must share their batch_key, got {sorted(map(str, keys))}")
        timings: dict[str, float] = dict.fromkeys(TIMING_KEYS, 0.0)
        began = time.perf_counter()
        if not problems:
            return []
        if per[0].route == Route.OFF:
            chosen = self._plan_plain(problems, per, on_step, timings)
        else:
            chosen = self._plan_routes(problems, per[0], on_step, timings)
        ranked = time.perf_counter()

        # Inverse dynamics on every consecutive frame pair of every plan, in one call (plans may differ in length).
        normalized = [self.normalizer.normalize(c.trajectory) for c in chosen]
        pairs_from = torch.cat([t[:-1] for t in normalized])
        pairs_to = torch.cat([t[1:] for t in normalized])
        actions = self._invdyn_actions(pairs_from, pairs_to).split([len(t) - 1 for t in normalized])
        finished = time.perf_counter()
        timings["rank_blend_s"] = ranked - began - timings["sample_s"] - timings["route_s"]
        timings.update(invdyn_s=finished - ranked, compute_s=finished - began, total_s=finished - began)
        return [
            PlanResult(
                trajectory=c.trajectory.numpy().astype(np.float32),
                actions=actions[i].numpy().astype(np.float32),
                chunks=c.chunks.numpy().astype(np.float32) if return_chunks else None,
                score=c.score,
                candidate_scores=c.scores.numpy().astype(np.float32),
                seed=problem.seed,
                stride=self.geometry.stride,
                model=self.name,
                version=self.version,
                timings=dict(timings),
                waypoints=None if c.waypoints is None else c.waypoints.astype(np.float32),
                batch_size=len(problems),
                **{name: getattr(settings, name) for name in OPTION_FIELDS},  # every option, as resolved
            )
            for i, (problem, c, settings) in enumerate(zip(problems, chosen, per, strict=True))
        ]

    def _sample(
        self,
        starts: torch.Tensor,
        goals: torch.Tensor,
        noise: torch.Tensor,
        settings: PlanSettings,
        on_step: StepHook | None,
        counts: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One denoising pass over rows of world-unit ``starts``/``goals`` (rows, D), the candidates already
        repeated, with ``settings.num_chunks`` chunks or ``counts`` per row; returns world-unit chunks
        (n, rows, H, D) with the endpoints written exactly."""
        device = self.device
        starts_n, goals_n = self.normalizer.normalize(starts).to(device), self.normalizer.normalize(goals).to(device)
        refine = self._obstacle_refiner(settings.obstacle_guidance) if settings.obstacle_guidance > 0 else None
        samples = self.architecture.sample(
            self._network,
            self.sampler,
            starts_n,
            goals_n,
            settings.num_chunks if counts is None else counts,
            settings.mode,
            settings.denoise_steps,
            noise.to(device),
            settings.guidance_weight,
            on_step,
            refine,
        )
        world = self.normalizer.unnormalize(samples.cpu())
        # The normalize/unnormalize round trip moves the endpoints by float rounding; put them back exactly.
        world[0, :, 0] = starts
        if counts is None:
            world[-1, :, -1] = goals
        else:
            world[counts - 1, torch.arange(len(counts)), -1] = goals
        return world

    def _plan_plain(self, problems, per: list[PlanSettings], on_step, timings: dict) -> list[_Chosen]:
        """Plain composition (the method as published): n chunks from start to goal, ranked by junctions.
        Problems may differ in chunks and candidates (``per``: their settings; ``batch_key`` equal)."""
        settings, dim = per[0], self.state_dim
        ns, cs = [s.num_chunks for s in per], [s.num_candidates for s in per]
        began = time.perf_counter()
        starts = torch.as_tensor(np.stack([p.start for p in problems]), dtype=torch.float32)
        goals = torch.as_tensor(np.stack([p.goal for p in problems]), dtype=torch.float32)
        repeats = torch.as_tensor(cs)
        monolithic = not self.architecture.composes  # one sample: no junctions to rank or blend
        counts = None
        if monolithic:  # batch_key: every problem has the same settings
            horizon = self.plan_length(settings.num_chunks)
            noise = torch.cat([self._noise(p.seed, (c, horizon, dim)) for p, c in zip(problems, cs, strict=True)])
        else:
            horizon, top = self.geometry.horizon, max(ns)
            noise = torch.cat(
                [
                    torch.cat([self._noise(p.seed, (n, c, horizon, dim)), torch.zeros(top - n, c, horizon, dim)])
                    for p, n, c in zip(problems, ns, cs, strict=True)
                ],
                dim=1,
            )
            if len(set(ns)) > 1:
                counts = torch.as_tensor(ns).repeat_interleave(repeats)
        world = self._sample(
            starts.repeat_interleave(repeats, 0), goals.repeat_interleave(repeats, 0), noise, settings, on_step, counts
        )
        timings["sample_s"] = time.perf_counter() - began
        chosen, first = [], 0
        for n, c in zip(ns, cs, strict=True):
            chunks = world[: 1 if monolithic else n, first : first + c]  # (n, candidates, H, D)
            first += c
            scores = torch.zeros(c) if monolithic else junction_scores(chunks, self.geometry.overlap)
            if settings.obstacle_guidance > 0:  # map-aware ranking looks at every candidate's merged plan
                merged = chunks[0] if monolithic else self._merge(chunks)
                best = int(rank_candidates(scores, self.clearance.violations(merged, self.limits.obstacle_margin))[0])
                trajectory = merged[best]
            else:
                best = int(rank_candidates(scores)[0])
                trajectory = chunks[0, best] if monolithic else self._merge(chunks[:, best])
            chosen.append(_Chosen(chunks[:, best], trajectory, scores, float(scores[best])))
        return chosen

    def route(self, start: np.ndarray, goal: np.ndarray) -> GraphRoute:
        """The route graph's route from ``start`` to ``goal``; ``PlanArgumentError`` naming the field when the
        graph has none (a point too far from every node, or in a part not connected to the other)."""
        if self.routes is None:
            raise PlanArgumentError("route", "'off' (this model has no route graph)", "a route")
        return self.routes.route(start, goal)  # its RouteError is a PlanArgumentError

    def _plan_routes(self, problems, settings: PlanSettings, on_step, timings: dict) -> list[_Chosen]:
        """Plan along the route graph: waypoints every ``route_spacing`` × n env steps of route cost, one
        composition of n chunks per segment with both ends pinned at the waypoints (every segment and candidate
        of every problem in one pass), the best candidate of each segment, segments joined at the waypoints,
        and the whole re-timed to ``route_speed``. ``direct`` follows the route's own polyline instead."""
        n, c, dim = settings.num_chunks, settings.num_candidates, self.state_dim
        began = time.perf_counter()
        routes = [p.route if p.route is not None else self.route(p.start, p.goal) for p in problems]
        spacing = self.route_spacing(n)
        waypoints = [waypoints_along(r, spacing) for r in routes]
        frame_distance = self.limits.route_speed * self.geometry.stride
        timings["route_s"] = time.perf_counter() - began
        if settings.route == Route.DIRECT:
            chosen = []
            for route, points in zip(routes, waypoints, strict=True):
                frames = self.routes.direct_frames(route.points, self.geometry.stride, frame_distance)
                trajectory = torch.as_tensor(frames, dtype=torch.float32)
                no_chunks = torch.zeros(0, self.geometry.horizon, dim)
                chosen.append(_Chosen(no_chunks, trajectory, torch.zeros(0), 0.0, points))
            return chosen

        sampled = time.perf_counter()
        horizon, overlap = self.geometry.horizon, self.geometry.overlap
        seg_starts = torch.as_tensor(np.concatenate([w[:-1] for w in waypoints]), dtype=torch.float32)
        seg_goals = torch.as_tensor(np.concatenate([w[1:] for w in waypoints]), dtype=torch.float32)
        counts = [len(w) - 1 for w in waypoints]
        noise = torch.cat(
            [self._noise(p.seed, (n, k * c, horizon, dim)) for p, k in zip(problems, counts, strict=True)], dim=1
        )
        world = self._sample(
            seg_starts.repeat_interleave(c, 0), seg_goals.repeat_interleave(c, 0), noise, settings, on_step
        )
        timings["sample_s"] = time.perf_counter() - sampled
        world = world.view(n, sum(counts), c, horizon, dim)
        merged = self._merge(world)  # (segments, candidates, T, D)
        # Ranking per segment: junction inconsistency (n > 1), wall violations first with map-aware planning,
        # and the distance from the route between the segment's waypoints to break ties (single chunks).
        junctions = junction_scores(world.reshape(n, -1, horizon, dim), overlap).view(-1, c)
        violations = None
        if settings.obstacle_guidance > 0:
            violations = self.clearance.violations(merged.reshape(-1, *merged.shape[2:]), self.limits.obstacle_margin)
            violations = violations.view(-1, c)
        chosen, first = [], 0
        for route, points, k in zip(routes, waypoints, counts, strict=True):
            costs = np.linspace(0.0, route.total_cost, k + 1)
            pieces, chunks, scores, total = [], [], [], 0.0
            for j in range(k):
                segment = first + j
                reference = torch.as_tensor(
                    interpolate_at(route.points, route.cost, np.linspace(costs[j], costs[j + 1], 32)),
                    dtype=torch.float32,
                )
                deviation = torch.cdist(merged[segment], reference.expand(c, -1, -1)).min(dim=2).values.mean(dim=1)
                order = torch.sort(deviation, stable=True).indices
                order = order[torch.sort(junctions[segment, order], stable=True).indices]
                if violations is not None:
                    order = order[torch.sort(violations[segment, order], stable=True).indices]
                best = int(order[0])
                pieces.append(merged[segment, best] if j == 0 else merged[segment, best, 1:])
                chunks.append(world[:, segment, best])
                scores.append(junctions[segment])
                total += float(junctions[segment, best])
            first += k
            path = torch.cat(pieces).double().numpy()
            trajectory = torch.as_tensor(self.routes.segment_frames(path, frame_distance), dtype=torch.float32)
            chosen.append(_Chosen(torch.cat(chunks), trajectory, torch.cat(scores), total, points))
        return chosen

    def _merge(self, chunks: torch.Tensor) -> torch.Tensor:
        """Blend chunks (n, ..., H, D) into plans (..., T, D)."""
        return blend_chunks(chunks, self.geometry.overlap, self.limits.blend_beta)

    @property
    def clearance(self) -> ClearanceField:
        """The signed-distance field of the model's maze, built on first use (about a second)."""
        if self._clearance is None:
            self._clearance = ClearanceField(self.env.walls(self.manifest.data))
        return self._clearance

    def _obstacle_refiner(self, weight: float) -> X0Refiner:
        field, margin, normalizer = self.clearance, self.limits.obstacle_margin, self.normalizer

        def refine(x0: torch.Tensor) -> torch.Tensor:  # on the CPU, where the field lives
            world = field.project(normalizer.unnormalize(x0.cpu()), margin, weight)
            return normalizer.normalize(world).clamp(-1.0, 1.0).to(x0.device)

        return refine

    @staticmethod
    def _noise(seed: int, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randn(shape, generator=torch.Generator().manual_seed(seed))


__all__ = ["ModelLoadError", "PlanArgumentError", "PlanResult", "PlanSettings", "Planner", "Problem"]

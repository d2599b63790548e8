"""The planning vocabulary shared by the library, the service and the client, with numpy as the only
dependency (a controller that calls the service imports this, never PyTorch):

- ``Mode`` and ``Route``: the composition modes and route options, as string enums (``Mode("gsc")``;
  a member compares equal to its string, so ``result.mode == "gsc"`` holds);
- ``PlanOptions``: every optional setting of one plan, ``None`` meaning the model's default;
- ``PlanResult``: a merged plan, the same type in process (``Planner.plan``) and over gRPC
  (``PlannerClient.plan``), with the same fields and the same timing keys (``TIMING_KEYS``);
- ``ModelInfo``: what a model is and accepts, the same in process (``compdiffuser.model_info.describe``) and from a
  server (``compdiffuser_api.convert.model_info``).

The wire carries both field for field through one table (``compdiffuser_api.convert``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from compdiffuser.errors import PlanArgumentError


class _Choice(StrEnum):
    """A string enum whose ``parse`` refuses an unknown name with a ``PlanArgumentError`` naming the field."""

    @classmethod
    def parse(cls, value: object, field_name: str):
        try:
            return cls(value)
        except ValueError:
            raise PlanArgumentError(field_name, f"one of {[m.value for m in cls]}", repr(value)) from None


class Mode(_Choice):
    PARALLEL = "parallel"  # every chunk denoised together, conditioned on its neighbours' previous step
    AUTOREGRESSIVE = "autoregressive"  # first to last within each step (the reference's default)
    BACKWARD_AUTOREGRESSIVE = "backward_autoregressive"  # last to first
    GSC = "gsc"  # baseline: score averaging over the overlaps, no neighbour conditioning
    MONOLITHIC = "monolithic"  # Decision-Diffuser baseline models: one sample over the whole horizon


CHUNK_MODES = (Mode.PARALLEL, Mode.AUTOREGRESSIVE, Mode.BACKWARD_AUTOREGRESSIVE, Mode.GSC)


class Route(_Choice):
    OFF = "off"  # plain composition from start to goal (the method as published)
    SEGMENTS = "segments"  # composed chunks between waypoints along the route graph
    DIRECT = "direct"  # the route graph's path itself, re-timed; no diffusion


@dataclass(frozen=True)
class PlanOptions:
    """The optional settings of one plan; ``None`` takes the model's default (its manifest), and the
    server's caps bound what a caller may ask for. Resolved in one place: ``compdiffuser.admission.resolve``
    (``Planner.admit``, ``Planner.settings``); a field the planned route does not use is refused, never dropped.

    With a route, ``num_chunks`` counts the chunks of each segment between two waypoints.
    ``guidance_weight`` overrides the model's classifier-free guidance weight (chunk models only).
    """

    num_chunks: int | None = None
    mode: Mode | None = None
    num_candidates: int | None = None
    denoise_steps: int | None = None
    obstacle_guidance: float | None = None
    guidance_weight: float | None = None
    route: Route | None = None

    def __post_init__(self) -> None:  # strings are accepted and kept as enum members
        if self.mode is not None and not isinstance(self.mode, Mode):
            object.__setattr__(self, "mode", Mode.parse(self.mode, "mode"))
        if self.route is not None and not isinstance(self.route, Route):
            object.__setattr__(self, "route", Route.parse(self.route, "route"))

    @classmethod
    def of(cls, options: PlanOptions | None = None, **overrides) -> PlanOptions:
        """``options`` (or the defaults) with the keyword arguments that are not ``None`` replacing its
        fields; an unknown keyword is a ``TypeError`` naming it."""
        unknown = set(overrides) - set(OPTION_FIELDS)
        if unknown:
            raise TypeError(f"unknown plan options {sorted(unknown)}; the options are {list(OPTION_FIELDS)}")
        base = options if options is not None else cls()
        given = {name: value for name, value in overrides.items() if value is not None}
        return dataclasses.replace(base, **given) if given else base

    def route_for(self, default: Route) -> Route:
        """The route these options plan on a model whose default route is ``default``: the one asked for, else the
        default, except that a ``mode`` or ``num_chunks`` set on a model whose default is ``direct`` (which samples
        nothing) asks for a composition, so it composes ``segments`` along the route. The one statement of the
        rule, for the planner and for a client that reports what a server planned."""
        if self.route is not None:
            return self.route
        if default == Route.DIRECT and (self.mode is not None or self.num_chunks is not None):
            return Route.SEGMENTS
        return default


OPTION_FIELDS = tuple(f.name for f in dataclasses.fields(PlanOptions))

# Every PlanResult's ``timings``, in process and served alike (seconds). In process ``queue_s`` is 0 and
# ``total_s`` equals ``compute_s``; served, the breakdown is the server's for the batch that computed the
# plan, ``queue_s`` its wait for that batch, and ``total_s`` the caller's whole round trip.
TIMING_KEYS = ("queue_s", "route_s", "sample_s", "rank_blend_s", "invdyn_s", "compute_s", "total_s")


@dataclass
class PlanResult:
    """A merged plan. ``trajectory`` (frames, state_dim) and ``actions`` (frames - 1, action_dim) are in
    world units; consecutive frames are ``stride`` environment steps apart. ``chunks`` (n, H, state_dim)
    are the chosen candidate's chunks before blending. ``score`` is its junction inconsistency (lower is
    better), ``candidate_scores`` those of all candidates in sampling order. ``batch_size``: the plans
    computed in the same sampling pass (merged requests on a server)."""

    trajectory: np.ndarray
    actions: np.ndarray
    chunks: np.ndarray | None
    score: float
    candidate_scores: np.ndarray
    num_chunks: int
    mode: Mode | None  # None: nothing was sampled (a direct route)
    num_candidates: int
    denoise_steps: int
    seed: int
    stride: int
    model: str
    version: str
    timings: dict[str, float] = field(default_factory=dict)  # TIMING_KEYS
    request_id: str = ""  # set by the service's client: the server-side id of the call that produced it
    obstacle_guidance: float = 0.0  # the map-aware planning weight the plan used (0 = off)
    route: Route = Route.OFF  # planning over the route graph
    waypoints: np.ndarray | None = None  # (segments + 1, state_dim) with a route: start, waypoints, goal
    guidance_weight: float = 0.0  # the classifier-free guidance weight the plan used (0: none, monolithic)
    batch_size: int = 1


def result_options(result: PlanResult) -> dict[str, object]:
    """The options a plan was made with, as its result reports them (every ``OPTION_FIELDS`` name, resolved): what
    an episode records of its first plan. A stand-in result without the optional fields gets their defaults."""
    defaults = {f.name: f.default for f in dataclasses.fields(PlanResult) if f.default is not dataclasses.MISSING}
    return {name: getattr(result, name, defaults.get(name)) for name in OPTION_FIELDS}


@dataclass(frozen=True)
class ModelInfo:
    """What one model is and what its plans accept, with any server caps applied (the wire's ``ModelInfo``, field for
    field; the proto documents each). ``maze`` is ``None`` for an env without one."""

    name: str
    version: str
    architecture: str  # "chunk" or "monolithic"
    env: str
    state_dim: int
    action_dim: int
    observation_dim: int
    state_indices: tuple[int, ...]  # observation indices of the planned state (empty: all of it)
    state_fields: tuple[str, ...]
    maze: str | None
    chunk_frames: int
    overlap_frames: int
    stride: int
    default_num_chunks: int
    max_num_chunks: int
    default_num_candidates: int
    max_num_candidates: int
    default_denoise_steps: int
    max_denoise_steps: int
    modes: tuple[Mode, ...]
    default_mode: Mode
    routes: tuple[Route, ...]
    default_route: Route
    state_low: tuple[float, ...]  # accepted start/goal range, per dimension
    state_high: tuple[float, ...]
    sha256: dict[str, str]  # file name -> sha256 of the model directory's files
    has_route_graph: bool
    route_graph_nodes: int
    compiled_build: str  # empty when the trunks run eager; compiled_reason says why
    compiled_reason: str
    act_input: str = "state"  # what Act's states are: planned states, or env observations ("observation")
    act_max_ahead: int = 0  # how many env steps ahead Act's targets may be (0: one planner frame)
    act_aim: float = 0.0  # how far along a plan a closed loop should aim Act's target (0: the controller's default)

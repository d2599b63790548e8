"""Routes over the training data: a waypoint graph built from the dataset's own states (map-free).

The diffusion model composes a few chunks reliably; it does not find a route through a maze many times
longer than its chunks (README, "Giant"). The dataset does know which states are reachable from which:
consecutive states of one episode are reachable within their step distance. A ``RouteGraph`` stores

- nodes: a subsample of dataset states, either every k-th state of every episode (``dense``) or k-means
  centres of all states (``sparse``);
- edges: ``dense``: consecutive nodes of one episode in both directions (cost: the env steps between them)
  and short links between nearby nodes of different episodes (cost: distance / ``link_speed`` + 1);
  ``sparse``: centres whose cells an episode passes between, in consecutive states (cost: the centres'
  distance / ``link_speed``).

Nothing here reads the maze's wall map; ``tests/test_routes.py`` measures with it that no edge cuts a wall.
``RouteGraph.route`` links a start and a goal to their nearest nodes and finds the shortest route between them.
The search runs backwards from the goal over the reversed edges (Dijkstra), and the tree it finds, every
node's cost to that goal and its next node on the way, is kept for the last ``GOAL_TREES`` goals: a
controller replans from a new start toward the same goal many times, and every plan after its first only
attaches the start and walks the tree (about 0.06 ms on the shipped graphs instead of 15-20 ms for a search
over the whole graph; ``bench.plan_latency --sections routes`` times whole plans). The planner then
places waypoints along the route (``waypoints_along``) and plans every segment between them with the chunk
model (``compdiffuser.planner``), or follows the route itself (the ablation). ``retime`` re-times a path by
arc length, so that a plan of many short segments keeps a speed the agent can follow.

Build the graph for an existing model (a new version directory beside it) with ``compdiffuser.build_routes``::

    python -m compdiffuser.build_routes --model models/pointmaze-giant-stitch/v1 --version v2
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file, save_file
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from compdiffuser.errors import PlanArgumentError

ROUTES_FILE = "routes.safetensors"
ROUTES_FORMAT = "compdiffuser-routes-1"
GRAPH_KINDS = ("dense", "sparse")
GOAL_TREES = 16  # goals whose search trees a graph keeps (each: a float64 and an int32 per node)


class RouteError(PlanArgumentError):
    """No route for this start or goal; ``field`` names which one (``start``/``goal``) and why."""


@dataclass(frozen=True)
class GraphSpec:
    """How a graph is built. ``every``: dense node spacing in env steps; ``centres``: sparse node count."""

    kind: str = "dense"
    every: int = 20
    link_radius: float = 0.5
    max_links: int = 6
    link_speed: float = 0.2
    centres: int = 200
    attach_neighbours: int = 8
    attach_radius: float = 2.0
    seed: int = 0

    def __post_init__(self):
        if self.kind not in GRAPH_KINDS:
            raise ValueError(f"kind: expected one of {list(GRAPH_KINDS)}, got {self.kind!r}")
        for name in ("every", "max_links", "centres", "attach_neighbours"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {getattr(self, name)}")
        for name in ("link_radius", "link_speed", "attach_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a number > 0, got {getattr(self, name)}")


@dataclass
class GraphRoute:
    """A route from start to goal: ``points`` (P, D) world units, ``cost`` (P,) cumulative env steps
    (cost[0] = 0), and the graph ``nodes`` it passes (indices, start and goal excluded)."""

    points: np.ndarray
    cost: np.ndarray
    nodes: np.ndarray

    @property
    def total_cost(self) -> float:
        return float(self.cost[-1])


class _Flight:
    """One search in progress for a goal: its waiters take the tree from here (None if the search failed)."""

    def __init__(self):
        self.done = threading.Event()
        self.tree: tuple[np.ndarray, np.ndarray] | None = None

    def wait(self) -> tuple[np.ndarray, np.ndarray] | None:
        self.done.wait()
        return self.tree


class GoalTrees:
    """Shortest-route trees toward goals over a graph's reversed edges, kept for the last ``capacity`` goals
    (a controller replans toward one goal from many starts; each tree is a float64 and an int32 per node), the
    one used longest ago dropped first. Safe to share between threads (the server searches on several handler
    threads): callers asking for one new goal at once wait for the first one's search instead of each running
    their own (eight robots sent to one goal cost one search, not eight). The trees are read-only arrays shared
    by every caller."""

    def __init__(self, matrix: csr_matrix, capacity: int = GOAL_TREES):
        self.reversed = matrix.transpose().tocsr()  # edge u -> v as v -> u: one search from the goal
        self.capacity = capacity
        self._trees: OrderedDict[Hashable, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()
        self._searching: dict[Hashable, _Flight] = {}  # goals being searched now

    def __len__(self) -> int:
        return len(self._trees)

    def clear(self) -> None:
        with self._lock:
            self._trees.clear()

    def toward(self, key: Hashable, ends: np.ndarray, end_costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For the goal ``key``, reached from the nodes ``ends`` at ``end_costs`` (>= 0): every node's route cost
        to it and its next node on that route (the goal itself: index N; -9999 where none leads there). The key
        must name all that ``ends`` and ``end_costs`` follow from (the goal and the settings that attach it).
        The goal joins the reversed graph as one extra node: a row appended to the CSR arrays (the other rows
        are untouched, so nothing is re-sorted), searched once and kept. A caller who asks while another
        searches the same key waits for that search and takes its tree."""
        flight = None  # this caller's search, once it is the one searching
        try:
            while True:
                with self._lock:
                    tree = self._trees.get(key)
                    if tree is not None:
                        self._trees.move_to_end(key)
                        return tree
                    running = self._searching.get(key)
                    if running is None:
                        flight = self._searching[key] = _Flight()
                        break
                # Another caller is searching this goal: take its tree (kept or not by now); if its search
                # failed, look again and search, as the first caller.
                tree = running.wait()
                if tree is not None:
                    return tree
            flight.tree = self._search(ends, end_costs)
            with self._lock:
                self._trees[key] = flight.tree
                self._trees.move_to_end(key)
                while len(self._trees) > self.capacity:
                    self._trees.popitem(last=False)
            return flight.tree
        finally:
            if flight is not None:  # whatever happened, the waiters are woken and the goal is no longer in flight
                with self._lock:
                    if self._searching.get(key) is flight:
                        del self._searching[key]
                flight.done.set()

    def _search(self, ends: np.ndarray, end_costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        base = self.reversed
        n = base.shape[0]
        order = np.argsort(ends, kind="stable")
        graph = csr_matrix(
            (
                np.concatenate([base.data, np.asarray(end_costs, dtype=np.float64)[order]]),
                np.concatenate([base.indices, np.asarray(ends)[order].astype(base.indices.dtype)]),
                np.concatenate([base.indptr, np.array([base.nnz + len(ends)], dtype=base.indptr.dtype)]),
            ),
            shape=(n + 1, n + 1),
        )
        tree = dijkstra(graph, directed=True, indices=n, return_predecessors=True)
        for array in tree:
            array.setflags(write=False)
        return tree


def follow(successor: np.ndarray, node: int) -> np.ndarray:
    """The nodes from ``node`` to the goal of a ``GoalTrees`` tree (the goal, index N, left out)."""
    path, end = [], len(successor) - 1
    while node != end:
        path.append(node)
        node = int(successor[node])
    return np.asarray(path, dtype=np.int64)


class RouteGraphLike(Protocol):
    """What the planner and ``compdiffuser.build_routes`` ask of a route graph: a point maze's ``RouteGraph`` or
    cube-single's ``compdiffuser.manip_routes.ManipulationGraph`` (an env family says which, ``compdiffuser.envs``).
    The two differ in how a route becomes plan frames: a point route is a polyline, re-timed by arc length; a
    manipulation route is already time-indexed, one state per env step."""

    spec: object
    num_nodes: int
    num_edges: int

    def route(self, start: np.ndarray, goal: np.ndarray) -> GraphRoute:
        """The route from ``start`` to ``goal``; ``RouteError`` naming the field where there is none."""

    def waypoint_spacing(self, chunk_spacing: float, segment_steps: int) -> float:
        """Route cost between two waypoints: ``chunk_spacing`` (the model's ``route_spacing`` × chunks) for a route
        whose cost is distance, ``segment_steps`` (the env steps a segment's chunks last) for a timed one."""

    def direct_frames(self, points: np.ndarray, stride: int, frame_distance: float) -> np.ndarray:
        """A route's points as plan frames, one every ``stride`` env steps (``frame_distance`` apart at the
        model's route speed)."""

    def segment_frames(self, path: np.ndarray, frame_distance: float) -> np.ndarray:
        """Composed segments joined along the route (plan frames already) as the plan's frames."""

    def save(self, path: Path) -> None:
        """Write the graph file that the family's ``load_graph`` reads."""

    def rebuild_flags(self) -> str:
        """The ``compdiffuser.build_routes`` flags that rebuild this graph ("" where the spec is fixed)."""

    def card_text(self, size_mb: float, seconds: float, source: Path, rebuild: str) -> str:
        """The model card's paragraph on this graph: what was built, from what, and the command that rebuilds it."""


class RouteGraph:
    """Nodes (N, D) and a directed edge list in CSR form; see the module docstring."""

    def __init__(self, nodes: np.ndarray, indptr: np.ndarray, indices: np.ndarray, costs: np.ndarray, spec: GraphSpec):
        self.nodes = np.ascontiguousarray(nodes, dtype=np.float32)
        self.spec = spec
        n = len(self.nodes)
        self.matrix = csr_matrix((costs.astype(np.float64), indices.astype(np.int64), indptr.astype(np.int64)), (n, n))
        self.tree = cKDTree(self.nodes.astype(np.float64))
        # Weakly connected components, to tell "not connected" from "too far from the graph".
        self.components = connected_components(self.matrix, directed=True, connection="weak")[1]
        self.trees = GoalTrees(self.matrix)

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    @property
    def num_edges(self) -> int:
        return int(self.matrix.nnz)

    # ------------------------------------------------------------------ routing
    def _attach(self, field: str, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = min(self.spec.attach_neighbours, self.num_nodes)
        distances, indices = self.tree.query(point, k=k)
        distances, indices = np.atleast_1d(distances), np.atleast_1d(indices)
        keep = distances <= self.spec.attach_radius
        if not np.any(keep):
            raise RouteError(
                field,
                f"a state within {self.spec.attach_radius:g} of the route graph's {self.num_nodes} dataset states "
                f"(the nearest is {distances[0]:.3f} away)",
                np.round(point, 4).tolist(),
            )
        return indices[keep], distances[keep]

    def route(self, start: np.ndarray, goal: np.ndarray) -> GraphRoute:
        """Shortest route start -> goal. Raises ``RouteError`` naming ``start`` or ``goal`` when one is too
        far from every node, or ``goal`` when the two lie in parts of the graph that are not connected."""
        start, goal = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        s_idx, s_dist = self._attach("start", start)
        g_idx, g_dist = self._attach("goal", goal)
        speed = self.spec.link_speed
        direct = float(np.linalg.norm(goal - start))
        if direct <= self.spec.link_radius:  # as close as a link between two episodes: no detour through the graph
            return GraphRoute(np.stack([start, goal]), np.array([0.0, direct / speed]), np.zeros(0, dtype=np.int64))
        if not set(self.components[s_idx]) & set(self.components[g_idx]):
            raise RouteError(
                "goal",
                "a state connected to the start through the route graph (they lie in parts of the dataset no "
                "episode joins)",
                np.round(goal, 4).tolist(),
            )
        # the goal's nodes and link costs follow from the goal and the spec's attach settings: both name the tree
        to_goal, successor = self.trees.toward((goal.tobytes(), self.spec), g_idx, g_dist / speed + 1.0)
        arrivals = s_dist / speed + 1.0 + to_goal[s_idx]
        best = int(np.argmin(arrivals))
        if not np.isfinite(arrivals[best]):
            raise RouteError("goal", "a state reachable from the start through the route graph", goal.tolist())
        total = float(arrivals[best])
        path = follow(successor, int(s_idx[best]))
        points = np.concatenate([start[None], self.nodes[path].astype(np.float64), goal[None]])
        cost = np.concatenate([[0.0], total - to_goal[path], [total]])
        return GraphRoute(points, cost, path)

    # ------------------------------------------------------------------ plan frames (polylines: by arc length)
    def waypoint_spacing(self, chunk_spacing: float, segment_steps: int) -> float:
        return chunk_spacing

    def direct_frames(self, points: np.ndarray, stride: int, frame_distance: float) -> np.ndarray:
        return retime(points, frame_distance)

    def segment_frames(self, path: np.ndarray, frame_distance: float) -> np.ndarray:
        return retime(path, frame_distance)

    # ------------------------------------------------------------------ storage
    def save(self, path: Path) -> None:
        write_graph_file(path, ROUTES_FORMAT, self.nodes, self.matrix, spec=json.dumps(self.spec.__dict__))

    def rebuild_flags(self) -> str:
        spec = self.spec
        nodes_flag = f"--every {spec.every}" if spec.kind == "dense" else f"--centres {spec.centres}"
        radii = f"--link-radius {spec.link_radius:g} --attach-radius {spec.attach_radius:g}"
        return f" --kind {spec.kind} {nodes_flag} {radii}"

    def card_text(self, size_mb: float, seconds: float, source: Path, rebuild: str) -> str:
        spec = self.spec
        if spec.kind == "dense":
            nodes = f"every {spec.every}th state of every episode (and its last)"
            edges = (
                f"consecutive nodes of one episode both ways (cost: env steps), and up to {spec.max_links} links per "
                f"node to nodes of other episodes within {spec.link_radius:g} units (cost: distance / "
                f"{spec.link_speed:g} + 1)"
            )
        else:
            nodes = f"{spec.centres} k-means centres of all dataset states (seed {spec.seed})"
            edges = (
                "centres whose cells an episode passes between in consecutive states "
                f"(cost: distance / {spec.link_speed:g})"
            )
        return (
            f"`{ROUTES_FILE}` ({size_mb:.2f} MB, built in {seconds:.1f} s from the training dataset, without the wall "
            f"map): {self.num_nodes:,} nodes, {self.num_edges:,} directed edges. Nodes: {nodes}. Edges: {edges}. "
            f"Start and goal link to their {spec.attach_neighbours} nearest nodes within {spec.attach_radius:g} units. "
            f"The planner's weights are those of `{source}`. Rebuild: `{rebuild}`"
        )

    @classmethod
    def load(cls, path: Path, state_dim: int) -> RouteGraph:
        """Read and check a graph file; raises ``ValueError`` saying what is wrong (the planner turns it into
        a ``ModelLoadError`` naming the file)."""
        tensors, metadata = read_graph_file(path, ROUTES_FORMAT)
        try:
            spec = GraphSpec(**json.loads(metadata["spec"]))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"invalid build spec in the metadata: {error}") from None
        return cls(*check_graph_tensors(tensors, state_dim), spec)


def write_graph_file(path: Path, format_name: str, nodes: np.ndarray, matrix: csr_matrix, **metadata: str) -> None:
    """Write a graph as ``read_graph_file`` and ``check_graph_tensors`` read it: nodes as given, the CSR's
    indptr and indices as int32 and its costs as float32, ``format_name`` and ``metadata`` in the header."""
    tensors = {
        "nodes": nodes,
        "indptr": matrix.indptr.astype(np.int32),
        "indices": matrix.indices.astype(np.int32),
        "costs": matrix.data.astype(np.float32),
    }
    save_file(tensors, str(path), metadata={"format": format_name, **metadata})


def read_graph_file(path: Path, expected_format: str) -> tuple[dict[str, np.ndarray], dict]:
    """A graph file's tensors and metadata, with the format named in the metadata checked (the tensors are
    checked by ``check_graph_tensors``, once the caller has checked what its metadata says). ``ValueError``."""
    try:
        tensors = load_file(str(path))
        with safe_open(str(path), "np") as handle:
            metadata = handle.metadata() or {}
    except (SafetensorError, OSError) as error:
        raise ValueError(f"not a readable safetensors file: {error}") from None
    if metadata.get("format") != expected_format:
        raise ValueError(f"expected metadata format {expected_format!r}, got {metadata.get('format')!r}")
    return tensors, metadata


def check_graph_tensors(tensors: dict[str, np.ndarray], state_dim: int) -> tuple[np.ndarray, ...]:
    """(nodes, indptr, indices, costs), checked: these four tensors and nothing else, finite (N, state_dim)
    nodes and a well-formed CSR of positive costs. ``ValueError`` naming the tensor that is wrong."""
    expected = {"nodes", "indptr", "indices", "costs"}
    if set(tensors) != expected:
        raise ValueError(f"expected tensors {sorted(expected)}, got {sorted(tensors)}")
    nodes, indptr, indices, costs = (tensors[k] for k in ("nodes", "indptr", "indices", "costs"))
    n = len(nodes)
    if indptr.dtype != np.int32 or indices.dtype != np.int32 or costs.dtype != np.float32:
        raise ValueError(
            f"indptr/indices/costs: expected int32, int32, float32, got {indptr.dtype}, {indices.dtype}, {costs.dtype}"
        )
    if nodes.ndim != 2 or nodes.shape[1] != state_dim or n < 1 or not np.all(np.isfinite(nodes)):
        raise ValueError(f"nodes: expected finite (N >= 1, {state_dim}), got {nodes.shape}")
    if indptr.shape != (n + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0) or indptr[-1] != len(indices):
        raise ValueError(f"indptr: expected a non-decreasing ({n + 1},) from 0 to {len(indices)}")
    if costs.shape != indices.shape or np.any(indices < 0) or np.any(indices >= n):
        raise ValueError(f"indices/costs: expected equal lengths and node indices in [0, {n})")
    if not np.all(np.isfinite(costs)) or np.any(costs <= 0):
        raise ValueError("costs: expected finite positive values")
    return nodes, indptr, indices, costs


# ---------------------------------------------------------------------- building
def _min_csr(rows: np.ndarray, cols: np.ndarray, costs: np.ndarray, n: int) -> csr_matrix:
    """CSR of directed edges keeping the cheapest of any duplicates (and no self loops)."""
    keep = rows != cols
    rows, cols, costs = rows[keep], cols[keep], costs[keep]
    order = np.lexsort((costs, cols, rows))
    rows, cols, costs = rows[order], cols[order], costs[order]
    first = np.ones(len(rows), dtype=bool)
    first[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1])
    return coo_matrix((costs[first], (rows[first], cols[first])), shape=(n, n)).tocsr()


def build_dense(episodes: list[np.ndarray], spec: GraphSpec) -> RouteGraph:
    nodes, owner, rows, cols, costs = [], [], [], [], []
    offset = 0
    for e, states in enumerate(episodes):
        picks = np.arange(0, len(states), spec.every)
        if picks[-1] != len(states) - 1:
            picks = np.append(picks, len(states) - 1)
        nodes.append(states[picks])
        owner.append(np.full(len(picks), e))
        ids = offset + np.arange(len(picks))
        gaps = np.diff(picks).astype(np.float64)
        rows += [ids[:-1], ids[1:]]
        cols += [ids[1:], ids[:-1]]
        costs += [gaps, gaps]
        offset += len(picks)
    nodes, owner = np.concatenate(nodes).astype(np.float64), np.concatenate(owner)
    link_rows, link_cols, link_costs = cross_episode_links(
        nodes, owner, spec.link_radius, spec.max_links, spec.link_speed, candidates=spec.max_links + 9
    )
    rows = np.concatenate([*rows, link_rows, link_cols])  # links go both ways
    cols = np.concatenate([*cols, link_cols, link_rows])
    costs = np.concatenate([*costs, link_costs, link_costs])
    m = _min_csr(rows, cols, costs, len(nodes))
    return RouteGraph(nodes, m.indptr, m.indices, m.data, spec)


def cross_episode_links(
    points: np.ndarray, owner: np.ndarray, radius: float, max_links: int, speed: float, candidates: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed links (rows, cols, costs) from each point to at most ``max_links`` of its nearest points of
    other episodes (``owner``) within ``radius``, nearest first, cost distance / ``speed`` + 1 env steps. The
    ``candidates`` nearest points are looked at (the point itself and its own episode's neighbours among them)."""
    n = len(points)
    distances, neighbours = cKDTree(points).query(points, k=min(candidates, n), distance_upper_bound=radius)
    distances, neighbours = distances.reshape(n, -1), neighbours.reshape(n, -1)
    rows, cols, costs = [], [], []
    for column in range(1, neighbours.shape[1]):  # column 0 is the point itself
        valid = np.isfinite(distances[:, column])
        valid &= owner[np.minimum(neighbours[:, column], n - 1)] != owner
        rows.append(np.flatnonzero(valid))
        cols.append(neighbours[valid, column])
        costs.append(distances[valid, column] / speed + 1.0)
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    rows, cols, costs = map(np.concatenate, (rows, cols, costs))
    order = np.lexsort((costs, rows))
    rows, cols, costs = rows[order], cols[order], costs[order]
    rank = np.arange(len(rows)) - np.searchsorted(rows, rows)
    keep = rank < max_links
    return rows[keep], cols[keep], costs[keep]


def kmeans(points: np.ndarray, k: int, seed: int, iterations: int = 30, sample: int = 200_000) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding, on a random subsample of at most ``sample`` points."""
    rng = np.random.default_rng(seed)
    if len(points) > sample:
        points = points[rng.choice(len(points), sample, replace=False)]
    centres = [points[rng.integers(len(points))]]
    nearest = np.sum((points - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        centres.append(points[rng.choice(len(points), p=nearest / nearest.sum())])
        nearest = np.minimum(nearest, np.sum((points - centres[-1]) ** 2, axis=1))
    centres = np.stack(centres)
    for _ in range(iterations):
        labels = cKDTree(centres).query(points)[1]
        counts = np.bincount(labels, minlength=k)
        sums = np.stack([np.bincount(labels, points[:, d], minlength=k) for d in range(points.shape[1])], axis=1)
        moved = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres)
        if np.allclose(moved, centres):
            break
        centres = moved
    return centres


def build_sparse(episodes: list[np.ndarray], spec: GraphSpec) -> RouteGraph:
    centres = kmeans(np.concatenate(episodes).astype(np.float64), spec.centres, spec.seed)
    tree = cKDTree(centres)
    rows, cols = [], []
    for states in episodes:
        labels = tree.query(states)[1]
        change = labels[1:] != labels[:-1]
        rows.append(labels[:-1][change])
        cols.append(labels[1:][change])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    costs = np.linalg.norm(centres[rows] - centres[cols], axis=1) / spec.link_speed
    rows, cols, costs = np.concatenate([rows, cols]), np.concatenate([cols, rows]), np.concatenate([costs, costs])
    m = _min_csr(rows, cols, np.maximum(costs, 1e-3), len(centres))
    return RouteGraph(centres, m.indptr, m.indices, m.data, spec)


def build_graph(episodes: list[np.ndarray], spec: GraphSpec) -> RouteGraph:
    """Build from the dataset's episodes (a list of (T, D) state arrays, terminal rows included)."""
    return build_dense(episodes, spec) if spec.kind == "dense" else build_sparse(episodes, spec)


# ---------------------------------------------------------------------- along a route
def interpolate_at(points: np.ndarray, cost: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Positions at cumulative costs ``at`` along the polyline (linear between vertices)."""
    return np.stack([np.interp(at, cost, points[:, d]) for d in range(points.shape[1])], axis=1)


def waypoints_along(route: GraphRoute, spacing: float) -> np.ndarray:
    """Start, evenly spaced points at most ``spacing`` env steps of route cost apart, and goal: (K + 1, D)
    for K segments."""
    segments = max(1, int(np.ceil(route.total_cost / spacing - 1e-9)))
    at = np.linspace(0.0, route.total_cost, segments + 1)
    waypoints = interpolate_at(route.points, route.cost, at)
    waypoints[0], waypoints[-1] = route.points[0], route.points[-1]
    return waypoints


def retime(path: np.ndarray, frame_distance: float) -> np.ndarray:
    """Resample a polyline (P, D) at equal arc length, ``frame_distance`` apart (the last step may be
    shorter); keeps the first and last point exactly. At least two frames."""
    path = np.asarray(path, dtype=np.float64)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    frames = max(1, int(np.ceil(arc[-1] / frame_distance - 1e-9)))
    at = np.minimum(np.arange(frames + 1) * frame_distance, arc[-1])
    keep = np.concatenate([[True], steps > 0])  # np.interp needs increasing arc lengths
    out = interpolate_at(path[keep], arc[keep], at)
    out[0], out[-1] = path[0], path[-1]
    return out

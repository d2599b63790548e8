"""What a controller pays for a plan: MuJoCo steps, then Plan, back to back, in process and served.

    python -m bench.controller_loop [--models models] [--model NAME ...] [--cycles 40] [--steps 300]
                                    [--block 1] [--plans composed default] [--json OUT.json]

A controller's loop, as our users run it: step the OGBench point maze ``--steps`` times following the
current plan with the waypoint controller (the episode runner's), then plan again from where the point is,
with no pause. The same loop runs with an in-process ``Planner`` and with a ``PlannerClient`` against a
server process on loopback (``python -m server``, as in production), alternating call by call (``--block``
cycles per side) so that both see the same machine state. ``composed`` plans with the route off (the model's composition
mode, candidates and steps: what the diffusion model costs); ``default`` is the model's own default (the
route where the model has a graph). Point-maze models only: without ``--model`` the others are skipped with
a note, and naming one is an error.

Each row gives the plan call's p50 in process and served and their ratio (target ≤ 1.05), the served
call's parts from the server's own timings (queue, compute) and what is left for the transport and the
two conversions, and the whole cycle's p50; under it, the same p50s over each episode's first plan and over
the replans after it (toward the same goal: a route graph keeps the goal's search tree, so a routed
replan skips the search). Beside them, unless ``--no-floor``, the floor of a served call: a bare grpcio
server (``bench.echo_server``, its own process) answering with a reply of the served plan's size, called in
the same turns after the same MuJoCo steps; what the served plan costs beyond the in-process one and that floor
is our server's and client's own. The first line is the machine: its fp32 matmul peak on the
threads the planner uses, so that figures from two machines can be compared.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from bench import write_report
from bench.echo_server import EchoServer, response_bytes
from client.client import PlannerClient
from compdiffuser.checkpoint import find_model_dirs, read_manifest
from compdiffuser.envs import get_env
from compdiffuser.envs.pointmaze import POINT_MAZE
from compdiffuser.episodes import P_GAIN, densify, reset_task
from compdiffuser.mazes import get_maze, make_env
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus, machine_line, matmul_peak
from server.launch import ServerProcess

BLOCK = 1  # cycles per side before switching (the machine drifts over seconds: BENCHMARKS.md)
PLANS = {"composed": {"route": "off"}, "default": {}}


class Controller:
    """One simulated robot: a point-maze env reset to task 1 under a seed, following its last plan."""

    def __init__(self, maze: str, seed: int):
        self.maze, self.spec = maze, get_maze(maze)
        self.env = make_env(maze, terminate_at_goal=False, max_episode_steps=None)
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        # Seeded as the episode runner seeds it (the maze's reset noise comes from NumPy's global RNG), so that
        # every side's controller starts its n-th episode at the same point.
        self.xy, self.goal = reset_task(self.env, self.maze, 1, self.seed)
        self.seed += 1
        self.targets = self.xy[None]
        self.new_goal = True  # the next plan is this episode's first (a route graph has no tree for its goal yet)

    def follow(self, steps: int) -> None:
        unwrapped = self.env.unwrapped
        for step in range(steps):
            target = self.targets[min(step, len(self.targets) - 1)]
            observation, _, _, _, info = unwrapped.step(np.clip(P_GAIN * (target - self.xy), -1.0, 1.0))
            self.xy = np.asarray(observation, dtype=np.float64)
            if info["success"]:
                self.reset()  # a new episode: the loop keeps planning real problems
                return

    def take(self, result) -> None:
        self.targets = densify(result.trajectory, result.stride)
        self.new_goal = False

    def close(self) -> None:
        self.env.close()


def run_block(call, controller: Controller, cycles: int, steps: int, seed: int, rows: dict) -> None:
    for cycle in range(cycles):
        began = time.perf_counter()
        controller.follow(steps)
        rows["first"].append(controller.new_goal)
        planned = time.perf_counter()
        result = call(controller.xy, controller.goal, seed=seed + cycle)
        done = time.perf_counter()
        controller.take(result)
        rows["plan_s"].append(done - planned)
        rows["cycle_s"].append(done - began)
        rows["queue_s"].append(result.timings.get("queue_s", 0.0))
        rows["compute_s"].append(result.timings.get("compute_s", done - planned))


def measure(
    planner: Planner,
    client: PlannerClient,
    plan: dict,
    cycles: int,
    steps: int,
    block: int = BLOCK,
    compared: PlannerClient | None = None,
    floor: EchoServer | None = None,
) -> dict:
    """The loop in process and against ``client``'s server (and ``compared``'s, a second server started
    differently, when given), the sides taking turns ``block`` cycles at a time. With ``floor``, a fourth side
    makes the same MuJoCo steps (its controller, seeded like the others, follows the served plans in order, so
    its episodes are the served side's) and then one call to the echo server for a reply of the served plan's
    size (the warm-up's response, encoded about as the server does)."""
    sides = {"in_process": planner.plan, "served": client.plan}
    if compared is not None:
        sides["compared"] = compared.plan
    reply = {}
    if floor is not None:
        unfollowed = deque()  # served results the floor side has not followed yet, oldest first

        def served(start, goal, **kwargs):
            unfollowed.append(result := client.plan(start, goal, **kwargs))
            return result

        def echo(start, goal, **kwargs):
            plan = unfollowed.popleft()  # the served plan of the same cycle (the sides keep step)
            if "bytes" not in reply:  # the warm-up cycle (not counted) sizes the reply once
                reply["bytes"] = response_bytes(plan)
            floor.call(reply["bytes"])
            return plan

        sides["served"] = served
        sides["floor"] = echo  # after "served" in the turns, so that a served plan exists when it first runs
    rows = {side: {"plan_s": [], "cycle_s": [], "queue_s": [], "compute_s": [], "first": []} for side in sides}
    controllers = {side: Controller(planner.manifest.data.maze, seed=1000) for side in sides}
    try:
        for side, call in sides.items():  # warm-up, not counted
            run_block(
                lambda s, g, seed, call=call: call(s, g, seed=seed, **plan),
                controllers[side],
                1,
                steps,
                0,
                {k: [] for k in rows[side]},
            )
        for first in range(0, cycles, block):
            for side, call in sides.items():
                run_block(
                    lambda s, g, seed, call=call: call(s, g, seed=seed, **plan),
                    controllers[side],
                    min(block, cycles - first),
                    steps,
                    first,
                    rows[side],
                )
    finally:
        for controller in controllers.values():
            controller.close()
    row = {
        "in_process_plan_p50_s": statistics.median(rows["in_process"]["plan_s"]),
        "in_process_cycle_p50_s": statistics.median(rows["in_process"]["cycle_s"]),
        **served_summary(rows, "served"),
    }
    if compared is not None:
        row["compared"] = served_summary(rows, "compared")
    if floor is not None:
        row.update(floor_summary(row, rows["floor"]["plan_s"], reply["bytes"]))
        # the floor's controller followed the served plans from the same seeded starts: same episodes
        row["floor_in_step"] = rows["floor"]["first"] == rows["served"]["first"]
    row["samples"] = rows
    return row


def floor_summary(row: dict, floor_s: list[float], reply_bytes: int) -> dict:
    """The echo call's p50 and what the served plans cost beyond the in-process ones and that floor (all
    plans, and each subset with the same plans on both sides: where the two sides' counts differ, their
    medians are over different plans and the difference means nothing, so it is left out)."""
    floor = statistics.median(floor_s)
    beyond = {"served_beyond_floor_p50_s": row["served_plan_p50_s"] - row["in_process_plan_p50_s"] - floor}
    for kind in SUBSETS:
        if row[kind + "_n"] and row[kind + "_n_in_process"] == row[kind + "_n_served"]:
            beyond[kind + "_beyond_floor_p50_s"] = row[kind + "_served_extra_p50_s"] - floor
    return {"floor_p50_s": floor, "floor_reply_bytes": reply_bytes, **beyond}


def floor_line(row: dict) -> str:
    """The floor and what is beyond it, per subset (a row's p50 over both subsets mixes two distributions,
    a first plan's search and a replan's walk, so it is in the JSON only)."""
    parts = [
        f"{kind.replace('_', ' ')} {row[kind + '_beyond_floor_p50_s'] * 1e3:.1f} ms"
        for kind in SUBSETS
        if kind + "_beyond_floor_p50_s" in row
    ]
    skipped = [
        kind.replace("_", " ") for kind in SUBSETS if row[kind + "_n"] and kind + "_beyond_floor_p50_s" not in row
    ]
    if skipped:
        parts.append(f"not for {' and '.join(skipped)} (the sides' counts differ)")
    step = "" if row["floor_in_step"] else "; the floor side's episodes were out of step"
    return (
        f"gRPC floor (bare echo, {row['floor_reply_bytes']:,} B reply): p50 {row['floor_p50_s'] * 1e3:.2f} ms; "
        f"served - in process - floor: {', '.join(parts)}{step}"
    )


SUBSETS = {"first_plans": True, "replans": False}  # an episode's first plan; the plans after it (same goal)


def served_summary(rows: dict, side: str) -> dict:
    """One served side against the in-process one: plan p50s and their ratio, the server's own parts of the
    call, the cycle, and the same p50s over each episode's first plans and over the replans after them."""
    local, served = rows["in_process"], rows[side]
    p50 = statistics.median
    return {
        "served_plan_p50_s": p50(served["plan_s"]),
        "ratio": p50(served["plan_s"]) / p50(local["plan_s"]),
        "served_queue_p50_s": p50(served["queue_s"]),
        "served_compute_p50_s": p50(served["compute_s"]),
        "served_rest_p50_s": p50(
            [a - b - c for a, b, c in zip(served["plan_s"], served["queue_s"], served["compute_s"], strict=True)]
        ),
        "served_cycle_p50_s": p50(served["cycle_s"]),
        **{
            f"{kind}_{key}": value
            for kind, first in SUBSETS.items()
            for key, value in subset(rows, side, first).items()
        },
    }


def subset(rows: dict, side: str, first: bool) -> dict:
    """p50s and their ratio over an episode's first plans (``first``) or over the replans after them. Both
    sides see the same episodes (the same seeds and reset order), so the two subsets hold the same plans
    as long as the two controllers keep step; each side's count is reported, and printed where they differ
    (then the two medians are over different plans)."""
    picked = {
        name: [t for t, f in zip(rows[name]["plan_s"], rows[name]["first"], strict=True) if f == first]
        for name in ("in_process", side)
    }
    if not all(picked.values()):
        return {"n": 0, "n_in_process": len(picked["in_process"]), "n_served": len(picked[side])}
    local, served = (statistics.median(picked[name]) for name in ("in_process", side))
    return {
        "n": min(len(v) for v in picked.values()),
        "n_in_process": len(picked["in_process"]),
        "n_served": len(picked[side]),
        "in_process_p50_s": local,
        "served_p50_s": served,
        "ratio": served / local,
        "served_extra_p50_s": served - local,
    }


def subsets_line(summary: dict) -> str:
    def count(kind: str) -> str:
        local, served = summary[kind + "_n_in_process"], summary[kind + "_n_served"]
        return f"n={local}" if local == served else f"n={local} in process, {served} served"

    return "; ".join(
        f"{kind.replace('_', ' ')} ({count(kind)}): in process {summary[kind + '_in_process_p50_s']:.4f} s, "
        f"served {summary[kind + '_served_p50_s']:.4f} s, ratio {summary[kind + '_ratio']:.2f}"
        for kind in SUBSETS
        if summary[kind + "_n"]
    )


def parse_env(pairs: list[str] | None) -> dict[str, str] | None:
    """``NAME=VALUE`` pairs as a dict (None for None); a pair without ``=`` or a name is refused."""
    if pairs is None:
        return None
    env = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name:
            raise SystemExit(f"--compare-server-env: expected NAME=VALUE, got {pair!r}")
        env[name] = value
    return env


def point_maze_models(found: dict[str, list[Path]], named: list[str] | None) -> list[str]:
    """The models to drive: ``named`` (each must be a point-maze model), or every point-maze model found; the
    controller is a point maze's, so other envs' models are left out with a note."""
    envs = {name: read_manifest(versions[-1]).data.env for name, versions in found.items()}
    pointmaze = {name for name, env in envs.items() if get_env(env) is POINT_MAZE}  # the controller is this family's
    if named:
        others = [f"{name} ({envs[name]})" for name in named if name in envs and name not in pointmaze]
        if others:
            raise SystemExit(f"--model: this loop drives the point-maze controller; not a point-maze model: {others}")
        return named
    for name in sorted(found):
        if name not in pointmaze:
            print(f"skipping {name}: env {envs[name]}, and this loop drives the point-maze controller")
    return [name for name in sorted(found) if name in pointmaze]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.controller_loop", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--model", nargs="+", default=None, help="model names (default: every point-maze model)")
    parser.add_argument("--cycles", type=int, default=40, help="plans per side and row")
    parser.add_argument("--steps", type=int, default=300, help="env steps between two plans")
    parser.add_argument("--block", type=int, default=BLOCK, help="cycles per side before switching")
    parser.add_argument("--plans", nargs="+", choices=tuple(PLANS), default=list(PLANS))
    parser.add_argument("--device", default="cpu", help="where the denoisers run: cpu, cuda, cuda:N, auto")
    parser.add_argument(
        "--compare-server-env",
        nargs="+",
        default=None,
        metavar="NAME=VALUE",
        help="also start a second server with these environment variables and run its side in the same "
        "turns (e.g. GOMP_SPINCOUNT=100000: a shorter OpenMP spin than libgomp's 300,000)",
    )
    parser.add_argument(
        "--floor",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="time a bare grpcio echo (bench.echo_server) in the same turns: the floor of a served call",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    compare_env = parse_env(args.compare_server_env)

    found = find_model_dirs(args.models)
    names = point_maze_models(found, args.model)
    if not names:
        raise SystemExit(f"no point-maze models under {args.models}/")
    planners = [Planner.load(found[name][-1], device=args.device) for name in names]
    peak = matmul_peak()
    print(machine_line(peak))
    print(f"{args.steps} env steps then one Plan, back to back; {args.cycles} plans per side, blocks of {args.block}")
    report: dict = {
        "matmul_peak_flops": peak,
        "steps": args.steps,
        "cycles": args.cycles,
        "block": args.block,
        "compare_server_env": compare_env,
        "floor": args.floor,
        "rows": [],
    }
    servers: list[ServerProcess] = []  # every one started is stopped below, whatever fails after it
    echo = EchoServer() if args.floor else None
    try:
        if echo is not None:
            echo.start()
        servers.append(ServerProcess(args.models, "--device", args.device, metrics_port=None).start(wait=False))
        if compare_env is not None:
            compared = ServerProcess(args.models, "--device", args.device, metrics_port=None, env=compare_env)
            servers.append(compared.start(wait=False))
            print(f"compared: a second server with {' '.join(args.compare_server_env)}")
        for server in servers:
            server.wait_started()
        header = (
            f"{'model':<25} {'plan':<9} {'in-proc p50':>11} {'served p50':>10} {'ratio':>6} | "
            f"{'queue':>6} {'compute':>8} {'rest':>6} | {'cycle in/served':>16}"
        )
        print(header)
        for planner in planners:
            clients = [PlannerClient(s.target, model=planner.name, timeout=300, retries=0) for s in servers]
            try:
                for plan_name in args.plans:
                    second = clients[1] if len(clients) > 1 else None
                    row = measure(
                        planner, clients[0], PLANS[plan_name], args.cycles, args.steps, args.block, second, echo
                    )
                    report["rows"].append({"model": planner.name, "plan": plan_name, **row})
                    print(
                        f"{planner.name:<25} {plan_name:<9} {row['in_process_plan_p50_s']:>11.4f} "
                        f"{row['served_plan_p50_s']:>10.4f} {row['ratio']:>6.3f} | "
                        f"{row['served_queue_p50_s']:>6.4f} {row['served_compute_p50_s']:>8.4f} "
                        f"{row['served_rest_p50_s']:>6.4f} | "
                        f"{row['in_process_cycle_p50_s']:>7.3f}/{row['served_cycle_p50_s']:.3f}",
                        flush=True,
                    )
                    print("    " + subsets_line(row), flush=True)
                    if echo is not None:
                        print("    " + floor_line(row), flush=True)
                    if "compared" in row:
                        other = row["compared"]
                        print(
                            f"    compared server: served p50 {other['served_plan_p50_s']:.4f} s, ratio "
                            f"{other['ratio']:.3f}; {subsets_line(other)}",
                            flush=True,
                        )
            finally:
                for client in clients:
                    client.close()
    finally:
        for server in servers:
            server.stop()
        if echo is not None:
            echo.stop()
    composed = [r for r in report["rows"] if r["plan"] == "composed"] or report["rows"]
    worst = max(composed, key=lambda r: r["ratio"])
    print(
        f"headline: served / in-process plan p50 in the controller loop {worst['ratio']:.3f} "
        f"(worst: {worst['model']} {worst['plan']}; target <= 1.05)"
    )
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""One greedy caller against a polite one: a flood at 10× its share, and one request as large as allowed.

    python -m bench.fairness [--models models] [--model pointmaze-medium-stitch] [--seconds 30]
                             [--max-request-seconds 10] [--max-request-cost N] [--json OUT.json]

A server process with its default queue (32, so a caller's share is 8) plans the model's composed plan
(route off, its mode, candidates and steps). Two scenes, each for ``--seconds``:

- flood: caller A keeps 10 × its share in flight from one connection (each refused request is retried after
  0.2 s), caller B plans back to back; B's p50/p99 beside B alone (first) and A's admitted and shed counts;
- greedy: caller A sends one request within the cost limit but as long as it gets (autoregressive, the
  model's most chunks, 64 candidates, steps up to the limit, no deadline), caller B plans back to back; A
  is stopped by the server's ``--max-request-seconds`` and B's worst wait is bounded by it.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from pathlib import Path

import numpy as np

from bench import write_report
from client.client import DeadlineExceeded, PlannerClient, PlannerError, ResourceExhausted
from compdiffuser.checkpoint import find_model_dirs, read_manifest
from compdiffuser.tasks import task_problem
from server.launch import ServerProcess
from server.settings import ServerSettings

COMPOSED = {"route": "off"}
RETRY_S = 0.2  # a refused flooder call is sent again after this


def polite_loop(target: str, model: str, start, goal, stop: threading.Event, out: list[float], errors: list) -> None:
    with PlannerClient(target, model=model, retries=0, timeout=600) as client:
        seed = 0
        while not stop.is_set():
            began = time.perf_counter()
            try:
                client.plan(start, goal, seed=seed, return_chunks=False, **COMPOSED)
            except PlannerError as error:  # counted: a polite caller should see none
                errors.append(f"{error.code.name}: {error.details}")
                continue
            finally:
                seed += 1
            out.append(time.perf_counter() - began)


def served_task(models: Path, info) -> tuple[np.ndarray, np.ndarray]:
    """Task 1 of the served model's env (``info``: its ModelInfo), from the manifest of the served version in
    the server's model repository ``models`` (the newest version's if none there is the served one)."""
    manifests = [read_manifest(directory) for directory in find_model_dirs(models)[info.name]]
    manifest = next((m for m in manifests if m.version == info.version), manifests[-1])
    return task_problem(manifest.data, 1)


def summary(latencies: list[float]) -> dict:
    if not latencies:
        return {"n": 0, "p50_s": float("nan"), "p99_s": float("nan")}
    return {
        "n": len(latencies),
        "p50_s": statistics.median(latencies),
        "p99_s": float(np.percentile(latencies, 99)),
        "max_s": max(latencies),
    }


def flood_scene(target: str, model: str, start, goal, seconds: float, in_flight: int) -> dict:
    stop = threading.Event()
    polite: list[float] = []
    errors: list[str] = []
    counts = {"admitted": 0, "shed": 0, "other": 0}
    admitted: list[float] = []  # the flooder's answered calls
    lock = threading.Lock()
    flooder = PlannerClient(target, model=model, retries=0, timeout=600)  # one connection: one caller

    def flood(index: int) -> None:
        seed = 1_000_000 * (index + 1)
        while not stop.is_set():
            began = time.perf_counter()
            try:
                flooder.plan(start, goal, seed=seed, return_chunks=False, **COMPOSED)
                key = "admitted"
                with lock:
                    admitted.append(time.perf_counter() - began)
            except ResourceExhausted:
                key = "shed"
                time.sleep(RETRY_S)
            except PlannerError:
                key = "other"
            with lock:
                counts[key] += 1
            seed += 1

    threads = [threading.Thread(target=flood, args=(i,)) for i in range(in_flight)]
    threads.append(threading.Thread(target=polite_loop, args=(target, model, start, goal, stop, polite, errors)))
    for thread in threads:
        thread.start()
    time.sleep(seconds)
    stop.set()
    for thread in threads:
        thread.join()
    flooder.close()
    return {
        "polite": summary(polite),
        "polite_errors": errors,
        "flooder": counts,
        "flooder_admitted": summary(admitted),
        "flooder_in_flight": in_flight,
    }


def greedy_scene(target: str, model: str, info, start, goal, seconds: float, cost_limit: int) -> dict:
    chunks, candidates = info.max_num_chunks, min(64, info.max_num_candidates)
    steps = max(1, min(info.max_denoise_steps, cost_limit // (2 * chunks * candidates)))
    request = {"route": "off", "mode": "autoregressive", "num_chunks": chunks, "num_candidates": candidates}
    outcome: dict = {"settings": {**request, "denoise_steps": steps}}
    stop = threading.Event()
    polite: list[float] = []
    errors: list[str] = []

    def greedy() -> None:
        with PlannerClient(target, model=model, retries=0, timeout=None) as client:
            began = time.perf_counter()
            try:
                client.plan(start, goal, seed=7, return_chunks=False, denoise_steps=steps, **request)
                outcome["greedy"] = "finished"
            except DeadlineExceeded as error:
                outcome["greedy"] = f"DEADLINE_EXCEEDED: {error.details}"
            outcome["greedy_s"] = time.perf_counter() - began

    heavy = threading.Thread(target=greedy)
    heavy.start()
    time.sleep(0.5)
    light = threading.Thread(target=polite_loop, args=(target, model, start, goal, stop, polite, errors))
    light.start()
    time.sleep(seconds)
    stop.set()
    heavy.join()
    light.join()
    outcome["polite"], outcome["polite_errors"] = summary(polite), errors
    return outcome


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fairness", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--model", default="pointmaze-medium-stitch")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--max-request-seconds", type=float, default=10.0)
    parser.add_argument("--max-request-cost", type=int, default=ServerSettings().max_request_cost)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    defaults = ServerSettings()
    share = defaults.max_requests_per_caller
    server = ServerProcess(
        args.models,
        "--max-request-seconds",
        str(args.max_request_seconds),
        "--max-request-cost",
        str(args.max_request_cost),
        metrics_port=None,
    ).start()
    report: dict = {"model": args.model, "seconds": args.seconds, "share": share, "queue_size": defaults.queue_size}
    try:
        with PlannerClient(server.target, model=args.model, retries=0) as probe:
            info = probe.get_model()
        start, goal = served_task(args.models, info)
        alone: list[float] = []
        stop = threading.Event()
        thread = threading.Thread(
            target=polite_loop,
            args=(server.target, args.model, start, goal, stop, alone, report.setdefault("errors", [])),
        )
        thread.start()
        time.sleep(min(args.seconds, 10.0))
        stop.set()
        thread.join()
        report["alone"] = summary(alone)
        report["flood"] = flood_scene(server.target, args.model, start, goal, args.seconds, 10 * share)
        report["greedy"] = greedy_scene(
            server.target, args.model, info, start, goal, args.seconds, args.max_request_cost
        )
    finally:
        server.stop()

    alone, flood, greedy = report["alone"], report["flood"], report["greedy"]
    print(f"{args.model}, composed plan; queue {defaults.queue_size}, a caller's share {share}")
    print(f"caller B alone:                      p50 {alone['p50_s']:.3f} s  p99 {alone['p99_s']:.3f} s")
    print(
        f"B beside A flooding ({flood['flooder_in_flight']} in flight): p50 {flood['polite']['p50_s']:.3f} s  p99 "
        f"{flood['polite']['p99_s']:.3f} s; A admitted {flood['flooder']['admitted']} (p50 "
        f"{flood['flooder_admitted']['p50_s']:.3f} s, p99 {flood['flooder_admitted']['p99_s']:.3f} s), shed "
        f"{flood['flooder']['shed']}"
    )
    print(
        f"B beside A's largest request ({greedy['settings']}): p50 {greedy['polite']['p50_s']:.3f} s  max "
        f"{greedy['polite'].get('max_s', float('nan')):.3f} s; A: {greedy.get('greedy')} after "
        f"{greedy.get('greedy_s', float('nan')):.1f} s"
    )
    print(
        f"headline: flooded, B's p99 is {flood['polite']['p99_s'] / alone['p50_s']:.1f}x its p50 alone; beside the "
        f"largest request, B's worst call {greedy['polite'].get('max_s', float('nan')):.1f} s (bound: "
        f"max_request_seconds {args.max_request_seconds:g} s + one plan)"
    )
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

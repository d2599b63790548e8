"""Several episodes side by side, their plans computed together: faster evaluations of the modes that
make small network calls.

An autoregressive plan denoises one chunk at a time, 10 candidate rows per call, which uses a small part of
the CPU (docs/BENCHMARKS.md: 7-19 % of the matmul peak, against about 40 % for 80 rows). ``run_lockstep``
runs ``workers`` episodes at once, each on its own thread with its own env, and computes their plans on the
calling thread (the one thread that runs PyTorch, as in the server: ``compdiffuser.runtime``): once every
running episode is waiting for a plan, their requests are admitted (``Planner.admit``, as the server admits them)
and planned together (``Planner.plan_jobs``), one pass per distinct batch key (replans of a plain plan use fewer
chunks and still share one).

Deterministic: episodes are dealt to workers round-robin in the order given, and each pass holds the next
plan of every worker that still has episodes, in worker order, so that the same jobs give the same
batches (a resumed evaluation runs fewer jobs, so its batches, and its rounding, differ from an uninterrupted
run's). Each plan's noise comes from its own seed, as in a plan alone; what batching changes is float32
rounding (``Planner.plan_jobs``), so an episode's outcome equals the one-at-a-time run's in distribution,
not bit for bit. The time an episode waits for a plan includes its batch mates' simulation, so the plan's
latency is its pass's compute time (``PlanResult.timings``), which ``client.evaluate`` reports.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from compdiffuser.errors import PlanArgumentError
from compdiffuser.types import PlanOptions


class _Abandoned(BaseException):
    """Raised in a worker waiting for a plan once another worker (or the caller) has failed; a
    ``BaseException`` so that an episode's own ``except Exception`` does not take it for its failure."""


@dataclass
class _Request:
    start: Any
    goal: Any
    options: Any
    seed: int | None


class _WorkerPlanner:
    """What one episode sees: ``plan(start, goal, options, seed=..., **overrides)`` as in ``Planner.plan``
    (without its ``return_chunks`` and ``on_step``), answered by the batch."""

    reports_compute_time = True  # compdiffuser.episodes records the pass's compute time, not the wait

    def __init__(self, lockstep: _Lockstep, worker: int):
        self._lockstep, self._worker = lockstep, worker

    def plan(self, start, goal, options: PlanOptions | None = None, *, seed: int | None = None, **overrides):
        options = PlanOptions.of(options, **overrides)
        return self._lockstep.request(self._worker, _Request(start, goal, options, seed))


@dataclass
class _Round:
    """What the calling thread takes each time it wakes: the jobs finished since it last woke, a worker's error,
    the requests to plan now (every running worker waits for one) and whether every worker has gone."""

    finished: list[tuple[int, Any]]
    error: BaseException | None
    batch: dict[int, _Request]
    done: bool


class _InOrder:
    """Hands results to ``on_result`` in the jobs' order, however the workers finish them."""

    def __init__(self, on_result: Callable[[int, Any], None]):
        self.on_result = on_result
        self.pending: dict[int, Any] = {}
        self.delivered = 0

    def add(self, index: int, result: Any) -> None:
        self.pending[index] = result

    def deliver(self) -> None:
        while self.delivered in self.pending:
            self.on_result(self.delivered, self.pending.pop(self.delivered))
            self.delivered += 1


class _Lockstep:
    def __init__(self, planner, workers: int):
        self.planner = planner
        self.cond = threading.Condition()
        self.workers = workers
        self.live = workers  # workers that still have episodes to run
        self.waiting: dict[int, _Request] = {}
        self.answers: dict[int, Any] = {}
        self.finished: list[tuple[int, Any]] = []  # (job index, result) not yet handed to on_result
        self.error: BaseException | None = None
        self.passes = 0
        self.batched_problems = 0

    # ---------------------------------------------------------------- worker side
    def request(self, worker: int, request: _Request):
        with self.cond:
            if self.error is not None:
                raise _Abandoned()
            self.waiting[worker] = request
            self.cond.notify_all()
            while worker not in self.answers:
                if self.error is not None:
                    raise _Abandoned()
                self.cond.wait()
            answer = self.answers.pop(worker)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def work(self, worker: int, jobs: list[tuple[int, Any]], run_one: Callable, resource: Callable) -> None:
        planner = _WorkerPlanner(self, worker)
        try:
            with resource() as held:
                for index, job in jobs:
                    with self.cond:
                        if self.error is not None:
                            return
                    result = run_one(planner, job, held)
                    with self.cond:
                        self.finished.append((index, result))
                        self.cond.notify_all()
        except _Abandoned:
            pass
        except BaseException as error:  # handed to the calling thread, which raises it
            with self.cond:
                self.error = self.error or error
                self.cond.notify_all()
        finally:
            with self.cond:
                self.live -= 1
                self.cond.notify_all()

    # ---------------------------------------------------------------- compute side
    def compute(self, requests: dict[int, _Request]) -> dict[int, Any]:
        """The waiting workers' requests admitted as the server admits them (``Planner.admit``), then one pass per
        distinct batch key, in worker order (plain composition: plans with different chunk counts share a pass).
        A request that admission refuses (an invalid option, a start the route graph cannot route) gets its own
        error; its batch mates get their plans."""
        answers: dict[int, Any] = {}
        groups: dict[Any, list[tuple[int, Any]]] = {}
        for worker in sorted(requests):
            request = requests[worker]
            try:
                job = self.planner.admit(request.start, request.goal, request.options, request.seed)
            except PlanArgumentError as error:
                answers[worker] = error
                continue
            groups.setdefault(job.key, []).append((worker, job))
        for members in groups.values():
            self.passes += 1
            plans = self.planner.plan_jobs([job for _, job in members])
            self.batched_problems += len(members)
            answers.update((worker, plan) for (worker, _), plan in zip(members, plans, strict=True))
        return answers

    def answer(self, batch: dict[int, _Request]) -> None:
        """Plan for every waiting worker, outside the lock (they all wait for this thread), then wake them."""
        answers = self.compute(batch)
        with self.cond:
            self.answers.update(answers)
            self.cond.notify_all()

    def _all_waiting(self) -> bool:
        return bool(self.waiting) and len(self.waiting) == self.live

    def _ready(self) -> bool:
        return self.error is not None or bool(self.finished) or self.live == 0 or self._all_waiting()

    def next_round(self, idle_timeout: float) -> _Round:
        """Wait until a job finished, a worker failed or left, or every running worker waits for a plan; take
        what there is. ``TimeoutError`` when nothing happens for ``idle_timeout`` seconds."""
        with self.cond:
            if not self.cond.wait_for(self._ready, timeout=idle_timeout):
                raise TimeoutError(f"no episode made progress for {idle_timeout:.0f} s")
            finished, self.finished = self.finished, []
            batch: dict[int, _Request] = {}
            if self.error is None and self._all_waiting():
                batch, self.waiting = self.waiting, {}
            return _Round(finished, self.error, batch, done=self.live == 0 and not batch)

    # ---------------------------------------------------------------- the workers' threads
    def start(self, jobs: list[tuple[int, Any]], run_one: Callable, resource: Callable) -> list[threading.Thread]:
        """One thread per worker, the jobs dealt round-robin in the order given (module docstring)."""
        threads = [
            threading.Thread(
                target=self.work, args=(w, jobs[w :: self.workers], run_one, resource), name=f"episode-{w}", daemon=True
            )
            for w in range(self.workers)
        ]
        for thread in threads:
            thread.start()
        return threads

    def stop(self, threads: list[threading.Thread]) -> None:
        """Stop the workers at their next plan or job, whatever ended the calling thread's loop, and join them."""
        with self.cond:
            if self.live:
                self.error = self.error or _Abandoned()
            self.cond.notify_all()
        deadline = time.monotonic() + 30
        for thread in threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))


def run_lockstep(
    planner,
    jobs: Iterable[Any],
    run_one: Callable[[Any, Any, Any], Any],
    on_result: Callable[[int, Any], None],
    workers: int,
    *,
    resource: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
    on_finished: Callable[[int, Any], None] | None = None,
    idle_timeout: float = 600.0,
) -> dict[str, int]:
    """Run ``run_one(plan_source, job, held)`` for every job, ``workers`` at a time, with every plan computed
    on this thread in batches (module docstring). Each worker enters ``resource()`` once and passes what it
    yields as ``held`` to each of its jobs (an env per worker). On this thread: ``on_finished(index, result)``
    as each job finishes, in any order (a journal), and ``on_result(index, result)`` in the jobs' order.
    A job that raises stops the others before their next plan or job; the results finished by then are
    handed to ``on_finished`` and the error is raised here. Returns the passes made (``plan_jobs`` calls) and the
    problems they held."""
    if workers < 1:
        raise ValueError(f"workers: expected at least 1, got {workers}")
    jobs = list(enumerate(jobs))
    if not jobs:
        return {"passes": 0, "problems": 0}
    lockstep = _Lockstep(planner, min(workers, len(jobs)))
    threads = lockstep.start(jobs, run_one, resource)
    try:
        _serve(lockstep, len(jobs), _InOrder(on_result), on_finished, idle_timeout)
    finally:
        lockstep.stop(threads)
    return {"passes": lockstep.passes, "problems": lockstep.batched_problems}


def _serve(
    lockstep: _Lockstep,
    total: int,
    in_order: _InOrder,
    on_finished: Callable[[int, Any], None] | None,
    idle_timeout: float,
) -> None:
    """The calling thread's loop: hand finished jobs on, plan whenever every running worker waits, raise a
    worker's error; until all ``total`` results have gone to ``on_result``."""
    while True:
        found = lockstep.next_round(idle_timeout)
        for index, result in found.finished:
            if on_finished is not None:
                on_finished(index, result)
            in_order.add(index, result)
        if found.error is not None:
            raise found.error
        if found.batch:
            lockstep.answer(found.batch)
        in_order.deliver()
        if found.done and in_order.delivered == total:
            return
        if found.done and not found.finished:  # every worker gone, yet results are missing: cannot happen
            raise RuntimeError(f"episodes stopped after {in_order.delivered} of {total} results")

"""Admission queue and dynamic batching of Plan requests.

Admitted requests wait in one bounded queue (overflow is refused at once). One compute thread takes the
oldest request, waits up to the batch window for more requests with the same model version and settings
(the admitted job's batch key: plain composition also batches requests that differ only in chunk and candidate
counts; at most ``max_batch`` requests and ``max_batch_candidates`` candidates in all; the wait ends as soon
as as many are in as were answered with those settings since their last batch, so a lone caller never
waits), and plans them in one batched denoising pass; each request keeps its own seed, result and error.
A caller who leaves — cancels or runs out of deadline — is withdrawn at once if still queued (its slot is
freed), and between denoising steps a running batch drops such requests and stops computing when none is
left.

The compute thread is the only thread of the server that runs PyTorch: model loading and warm-up are handed
to it too (``run``), between batches. With OpenMP (the CPU wheels), every thread that runs a parallel
region keeps a team of worker threads for as long as it lives; once two such teams exist on a machine with
fewer cores than their threads, OpenMP stops spinning at its barriers and every parallel region pays for
a sleep and a wake-up (docs/BENCHMARKS.md, "Service overhead", has what that cost before this was done).
`tests/test_batching.py::test_torch_runs_only_on_the_compute_thread` guards it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from compdiffuser.planner import Job, PlanResult, PlanSettings, Problem
from server.errors import CallerShareExceeded, Cancelled, DeadlineExceeded, QueueFull, Unavailable
from server.metrics import ServiceMetrics
from server.repository import ServedModel

log = logging.getLogger("compdiffuser.server.batching")


class _BatchAbandoned(Exception):
    """Every request of a batch has left; stop denoising."""


@dataclass(eq=False)
class PendingPlan:
    """One admitted request, from admission until ``future`` holds its result or error."""

    model: ServedModel
    job: Job  # Planner.admit's: the problem, its settings, its batch key, its cost, its route
    return_chunks: bool
    request_id: str
    deadline: float | None = None  # time.monotonic() seconds
    enqueued: float = field(default_factory=time.monotonic)
    started: float | None = None
    finished: float | None = None
    batch_size: int = 0
    caller: str = ""  # who asked: the client certificate's subject with mutual TLS, else the peer
    compute_limit_s: float | None = None  # the server's bound on this request's compute time
    left: Exception | None = None  # why the caller left, once it has
    future: Future = field(default_factory=Future)  # the PlanResult, or the error that answers the caller

    @property
    def done(self) -> bool:
        return self.future.done()

    @property
    def problem(self) -> Problem:
        return self.job.problem

    @property
    def settings(self) -> PlanSettings:
        return self.job.settings

    @cached_property
    def key(self) -> tuple:
        """Requests with equal keys can share one pass: the same model version and the job's batch key (plain
        composition batches different chunk and candidate counts together). Computed once: batch forming
        compares it for every queued request on every wake-up."""
        return (id(self.model), self.job.key)

    def leave(self, deadline_passed: bool) -> None:
        """The RPC ended on the caller's side (cancelled, or its deadline passed)."""
        if self.left is None:
            self.left = (
                DeadlineExceeded("deadline passed before the plan was finished")
                if deadline_passed
                else Cancelled("the caller cancelled the request")
            )

    def gone(self) -> Exception | None:
        """Why the caller no longer wants this plan, if it does not."""
        if self.left is not None:
            return self.left
        now = time.monotonic()
        if self.deadline is not None and now >= self.deadline:
            return DeadlineExceeded("deadline passed before the plan was finished")
        if self.compute_limit_s is not None and self.started is not None and now - self.started >= self.compute_limit_s:
            return DeadlineExceeded(
                f"the server's max_request_seconds ({self.compute_limit_s:g} s of computing) passed before the plan "
                f"was finished; ask for fewer candidates, steps or chunks"
            )
        return None

    def finish(self, result: PlanResult | None = None, error: Exception | None = None) -> None:
        """Answer the caller once: the first answer wins (a caller who left is answered at once)."""
        with _FINISH_LOCK:
            if self.future.done():
                return
            self.finished = time.monotonic()
            if error is not None:
                self.future.set_exception(error)
            else:
                self.future.set_result(result)


MAX_REMEMBERED_KEYS = 256  # distinct (model, settings) keys whose answered count is kept

_FINISH_LOCK = threading.Lock()  # finish() runs on the compute thread and on gRPC's callback threads


class Batcher:
    def __init__(
        self,
        metrics: ServiceMetrics,
        queue_size: int,
        window_s: float,
        max_batch: int,
        max_batch_candidates: int,
        max_per_caller: int | None = None,
    ):
        self.metrics = metrics
        self.max_per_caller = max_per_caller or queue_size  # admitted requests one caller may hold
        self._held: dict[str, int] = {}  # per caller: requests admitted (queued + computing)
        self._turn: dict[str, int] = {}  # per caller: when it last had a batch started for it (a counter)
        self._turns = 0
        self.queue_size, self.window_s = queue_size, window_s
        self.max_batch, self.max_batch_candidates = max_batch, max_batch_candidates
        self._queue: list[PendingPlan] = []
        self._jobs: list[tuple[Callable[[], Any], Future]] = []
        self._admitted = 0  # queued + computing
        self._answered: dict[tuple, int] = {}  # per settings key: plans answered since its last batch was taken
        self._cond = threading.Condition()
        self._running = True
        self._thread = threading.Thread(target=self._work, name="plan-compute", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- admission
    def submit(self, pending: PendingPlan) -> None:
        with self._cond:
            if not self._running:
                raise Unavailable("the server is shutting down")
            if self._admitted >= self.queue_size:
                raise QueueFull(f"server busy: {self._admitted} requests admitted, queue size {self.queue_size}")
            held = self._held.get(pending.caller, 0)
            if held >= self.max_per_caller:
                raise CallerShareExceeded(
                    f"caller {pending.caller}: {held} requests admitted, which is this caller's share of the queue "
                    f"({self.max_per_caller} of {self.queue_size}); wait for an answer before sending more"
                )
            self._queue.append(pending)
            self._admitted += 1
            self._held[pending.caller] = held + 1
            self._update_gauges()
            self._cond.notify()

    def run(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` on the compute thread, between batches, and return its result (or raise its error).
        Batches queued meanwhile wait until it returns."""
        if threading.current_thread() is self._thread:
            return fn()
        future: Future = Future()
        with self._cond:
            if not self._running:
                raise Unavailable("the server is shutting down")
            self._jobs.append((fn, future))
            self._cond.notify()
        return future.result()

    def _run_jobs(self) -> None:
        with self._cond:
            jobs, self._jobs = self._jobs, []
        for fn, future in jobs:
            try:
                future.set_result(fn())
            except BaseException as error:  # handed back to the caller of run()
                future.set_exception(error)

    def withdraw(self, pending: PendingPlan, deadline_passed: bool) -> None:
        """The caller left: answer it and free its slot now if it is still queued; a running batch notices
        at its next denoising step."""
        pending.leave(deadline_passed)
        with self._cond:
            if pending in self._queue:
                self._queue.remove(pending)
                self._admitted -= 1
                self._drop_held(pending.caller)
                self._update_gauges()
                pending.finish(error=pending.left)

    def _update_gauges(self) -> None:
        self.metrics.queue_depth.set(len(self._queue))
        self.metrics.inflight.set(self._admitted)

    def _drop_held(self, caller: str) -> None:
        held = self._held.get(caller, 0) - 1
        if held > 0:
            self._held[caller] = held
        else:  # no entry for a caller with nothing admitted: the dict stays as small as the queue
            self._held.pop(caller, None)
            self._turn.pop(caller, None)

    def _release(self, batch: list[PendingPlan]) -> None:
        with self._cond:
            self._admitted -= len(batch)
            for pending in batch:
                self._drop_held(pending.caller)
            self._update_gauges()

    # ---------------------------------------------------------------- compute
    def _take_batch(self) -> list[PendingPlan] | None:
        with self._cond:
            while self._running and not self._queue and not self._jobs:
                self._cond.wait()
            if self._jobs:
                return []  # other work first
            if not self._queue:
                return None
            # Fair between callers: the oldest request of the caller whose last turn is the longest ago goes
            # first (a caller with many queued requests cannot keep the others waiting behind all of them).
            first = min(range(len(self._queue)), key=lambda i: (self._turn.get(self._queue[i].caller, -1), i))
            batch = [self._queue.pop(first)]
            self._turns += 1
            self._turn[batch[0].caller] = self._turns
            key = batch[0].key
            candidates = batch[0].settings.num_candidates
            closes = time.monotonic() + self.window_s
            # The window closes early once as many requests are in as were answered with these settings since
            # the last batch of them was taken (the callers who will be back soon): a lone caller never waits,
            # and callers who were answered together stop waiting as soon as they are all back.
            expected = min(self.max_batch, max(1, self._answered.pop(key, 0)))
            while True:
                for pending in [p for p in self._queue if p.key == key]:
                    if len(batch) >= self.max_batch or candidates + pending.settings.num_candidates > (
                        self.max_batch_candidates
                    ):
                        break
                    self._queue.remove(pending)
                    batch.append(pending)
                    candidates += pending.settings.num_candidates
                remaining = closes - time.monotonic()
                if len(batch) >= expected or remaining <= 0 or not self._running:
                    break
                self._cond.wait(remaining)
            self._update_gauges()
            return batch

    def _work(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            if not batch:
                self._run_jobs()
                continue
            try:
                self._compute(batch)
            except Exception as error:  # never let one batch take the compute thread down
                log.exception("batch failed", extra={"request_ids": [p.request_id for p in batch]})
                for pending in batch:
                    pending.finish(error=error)
            finally:
                self._release(batch)

    def _compute(self, batch: list[PendingPlan]) -> None:
        live = []
        now = time.monotonic()
        for pending in batch:
            reason = pending.gone()
            if reason is not None:
                pending.finish(error=reason)
            else:
                pending.started = now
                self.metrics.queue_wait.observe(now - pending.enqueued)
                live.append(pending)
        if not live:
            return
        for pending in live:
            pending.batch_size = len(live)
        self.metrics.batch_size.observe(len(live))

        def between_steps(step: int, total: int) -> None:
            remaining = 0
            for pending in live:
                if not pending.done:
                    reason = pending.gone()
                    if reason is not None:
                        pending.finish(error=reason)
                    else:
                        remaining += 1
            if remaining == 0:
                raise _BatchAbandoned

        model, settings = live[0].model, live[0].settings
        began = time.monotonic()
        try:
            results = model.planner.plan_jobs(
                [p.job for p in live], return_chunks=any(p.return_chunks for p in live), on_step=between_steps
            )
        except _BatchAbandoned:
            log.info("batch abandoned by every caller", extra={"request_ids": [p.request_id for p in live]})
            return
        seconds = time.monotonic() - began
        answered = 0
        for pending, result in zip(live, results, strict=True):
            if pending.done:
                continue  # left during the batch; already answered
            if not pending.return_chunks:
                result.chunks = None
            self.metrics.plan_seconds.labels(model=model.name, mode=settings.mode or "none").observe(seconds)
            pending.finish(result=result)
            answered += 1
        key = live[0].key
        with self._cond:
            if len(self._answered) >= MAX_REMEMBERED_KEYS and key not in self._answered:
                self._answered.clear()  # many distinct settings: forget them (their next batches wait the window)
            self._answered[key] = self._answered.get(key, 0) + answered

    # ---------------------------------------------------------------- shutdown
    def stop(self) -> None:
        """Refuse new work, let queued and running batches finish, join the compute thread."""
        with self._cond:
            self._running = False
            self._cond.notify_all()
        self._thread.join()

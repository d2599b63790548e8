"""Admission queue and dynamic batching of Plan requests.

Admitted requests wait in one bounded queue (overflow is refused at once). A compute thread takes the
oldest request, waits up to the batch window for more requests with the same model version and settings,
and plans them in one batched denoising pass; each request keeps its own seed, result and error. Between
denoising steps the batch drops requests whose caller cancelled or whose deadline passed, answering them
at once, and stops computing when none is left.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from compdiffuser.planner import PlanResult, PlanSettings, Problem
from server.errors import Cancelled, DeadlineExceeded, QueueFull, Unavailable
from server.metrics import ServiceMetrics
from server.repository import ServedModel

log = logging.getLogger("compdiffuser.server.batching")


class _BatchAbandoned(Exception):
    """Every request of a batch has left; stop denoising."""


@dataclass(eq=False)
class PendingPlan:
    """One admitted request, from admission until its result or error is set."""

    model: ServedModel
    problem: Problem
    settings: PlanSettings
    return_chunks: bool
    request_id: str
    deadline: float | None = None  # time.monotonic() seconds
    enqueued: float = field(default_factory=time.monotonic)
    started: float | None = None
    finished: float | None = None
    batch_size: int = 0
    result: PlanResult | None = None
    error: Exception | None = None
    cancelled: bool = False
    done: threading.Event = field(default_factory=threading.Event)

    def key(self) -> tuple:
        return (id(self.model), self.settings)

    def cancel(self) -> None:
        self.cancelled = True

    def gone(self) -> Exception | None:
        """Why the caller no longer wants this plan, if it does not."""
        if self.deadline is not None and time.monotonic() >= self.deadline:
            return DeadlineExceeded("deadline passed before the plan was finished")
        if self.cancelled:
            return Cancelled("the caller cancelled the request")
        return None

    def finish(self, result: PlanResult | None = None, error: Exception | None = None) -> None:
        if self.done.is_set():
            return
        self.result, self.error, self.finished = result, error, time.monotonic()
        self.done.set()


class Batcher:
    def __init__(self, metrics: ServiceMetrics, queue_size: int, window_s: float, max_batch: int, workers: int = 1):
        self.metrics = metrics
        self.queue_size, self.window_s, self.max_batch = queue_size, window_s, max_batch
        self._queue: list[PendingPlan] = []
        self._admitted = 0  # queued + computing
        self._cond = threading.Condition()
        self._running = True
        self._threads = [
            threading.Thread(target=self._work, name=f"plan-compute-{i}", daemon=True) for i in range(workers)
        ]
        for thread in self._threads:
            thread.start()

    # ---------------------------------------------------------------- admission
    def submit(self, pending: PendingPlan) -> None:
        with self._cond:
            if not self._running:
                raise Unavailable("the server is shutting down")
            if self._admitted >= self.queue_size:
                raise QueueFull(f"server busy: {self._admitted} requests admitted, queue size {self.queue_size}")
            self._queue.append(pending)
            self._admitted += 1
            self.metrics.queue_depth.set(len(self._queue))
            self.metrics.inflight.set(self._admitted)
            self._cond.notify()

    def _release(self, count: int) -> None:
        with self._cond:
            self._admitted -= count
            self.metrics.inflight.set(self._admitted)

    # ---------------------------------------------------------------- compute
    def _take_batch(self) -> list[PendingPlan] | None:
        with self._cond:
            while self._running and not self._queue:
                self._cond.wait(0.5)
            if not self._queue:
                return None
            batch = [self._queue.pop(0)]
            key = batch[0].key()
            closes = time.monotonic() + self.window_s
            while len(batch) < self.max_batch:
                for pending in [p for p in self._queue if p.key() == key][: self.max_batch - len(batch)]:
                    self._queue.remove(pending)
                    batch.append(pending)
                remaining = closes - time.monotonic()
                if len(batch) >= self.max_batch or remaining <= 0 or not self._running:
                    break
                self._cond.wait(remaining)
            self.metrics.queue_depth.set(len(self._queue))
            return batch

    def _work(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            try:
                self._compute(batch)
            except Exception as error:  # never let one batch take the compute thread down
                log.exception("batch failed", extra={"request_ids": [p.request_id for p in batch]})
                for pending in batch:
                    pending.finish(error=error)
            finally:
                self._release(len(batch))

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
                if not pending.done.is_set():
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
            results = model.planner.plan_batch(
                [p.problem for p in live],
                settings,
                return_chunks=any(p.return_chunks for p in live),
                on_step=between_steps,
            )
        except _BatchAbandoned:
            log.info("batch abandoned by every caller", extra={"request_ids": [p.request_id for p in live]})
            return
        seconds = time.monotonic() - began
        for pending, result in zip(live, results, strict=True):
            if not pending.return_chunks:
                result.chunks = None
            self.metrics.plan_seconds.labels(model=model.name, mode=settings.mode).observe(seconds)
            pending.finish(result=result)

    # ---------------------------------------------------------------- shutdown
    def stop(self) -> None:
        """Refuse new work, let queued and running batches finish, join the compute threads."""
        with self._cond:
            self._running = False
            self._cond.notify_all()
        for thread in self._threads:
            thread.join()

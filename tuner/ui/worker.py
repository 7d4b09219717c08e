"""Background re-evaluation: one thread, a one-slot mailbox, debounce, newest wins.

Why this shape: a slider being dragged produces tens of values per second, but planning and
simulating a walk takes a good fraction of a second on two cores. Queueing every value would make the
UI fall further and further behind; running them in parallel would starve the web server. So the
worker keeps only the *newest* submitted value (older pending values are simply overwritten), waits
until the user has paused for ``debounce`` seconds before starting it (an isolated change — a click,
a key press, a release after a pause — starts at once; a value pending for ``max_wait`` starts even
while a drag goes on, so a long drag still shows results), and runs one evaluation at a time. Work that
was superseded while it ran is discarded instead of shown, and long jobs can poll
:meth:`CancelToken.stale` to stop early. The consequence the UI relies on: the last result delivered
always belongs to the last value submitted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

P = TypeVar("P")
R = TypeVar("R")


class CancelToken:
    """Tells a running job whether a newer submission (or a cancel) has superseded it."""

    def __init__(self, worker: LatestWorker, generation: int) -> None:
        self._worker = worker
        self.generation = generation

    def stale(self) -> bool:
        """True once this job's result would be discarded anyway."""
        return self._worker.generation != self.generation


@dataclass
class WorkerStats:
    """What the worker did so far (for tests, benchmarks and the status line)."""

    submitted: int = 0
    """Values submitted; count."""
    started: int = 0
    """Jobs actually run; count."""
    delivered: int = 0
    """Results handed to ``on_result``; count."""
    discarded: int = 0
    """Results (or errors) thrown away because a newer submission superseded them; count."""
    failed: int = 0
    """Jobs that raised; count."""


class LatestWorker(Generic[P, R]):
    """Run ``job(value, token)`` in a background thread for the newest submitted value only.

    ``on_result(generation, value, result)`` and ``on_error(generation, value, exc)`` are called in the
    worker thread, only for jobs that were still current when they finished. ``on_busy(busy)`` is
    called whenever the worker switches between idle and busy (pending or running).
    """

    def __init__(
        self,
        job: Callable[[P, CancelToken], R],
        on_result: Callable[[int, P, R], None],
        on_error: Callable[[int, P, BaseException], None],
        *,
        debounce: float = 0.15,
        max_wait: float = 1.0,
        on_busy: Callable[[bool], None] | None = None,
        name: str = "worker",
    ) -> None:
        self._job = job
        self._on_result = on_result
        self._on_error = on_error
        self._on_busy = on_busy
        self.debounce = debounce
        self.max_wait = max_wait
        """A value pending this long starts even while changes keep coming (live feedback during a
        long drag); s."""
        self._pending_since = 0.0
        self.stats = WorkerStats()
        self._cond = threading.Condition()
        self._pending: tuple[int, P] | None = None
        self._ready_at = 0.0
        self._last_submit = -float("inf")
        self._running = False
        self._closed = False
        self._busy_reported = False
        self._report_lock = threading.Lock()
        self.generation = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    # -- public ------------------------------------------------------------------------------------
    def submit(self, value: P) -> int:
        """Queue ``value`` (replacing any pending one) and return its generation number."""
        now = time.monotonic()
        with self._cond:
            if self._closed:
                raise RuntimeError(f"{self._thread.name} is closed")
            self.generation += 1
            self.stats.submitted += 1
            isolated = now - self._last_submit >= self.debounce
            self._last_submit = now
            if self._pending is None:
                self._pending_since = now
            self._ready_at = (
                now if isolated else min(now + self.debounce, self._pending_since + self.max_wait)
            )
            self._pending = (self.generation, value)
            self._cond.notify_all()
        self._report_busy()
        return self.generation

    def cancel(self) -> None:
        """Drop the pending value and mark the running job stale."""
        with self._cond:
            self.generation += 1
            self._pending = None
            self._cond.notify_all()
        self._report_busy()

    @property
    def busy(self) -> bool:
        """A value is pending or a job is running."""
        with self._cond:
            return self._pending is not None or self._running

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing is pending or running; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._running:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread after the running job (which is marked stale) returns."""
        with self._cond:
            self._closed = True
            self.generation += 1
            self._pending = None
            self._cond.notify_all()
        self._thread.join(timeout)

    # -- thread ------------------------------------------------------------------------------------
    def _report_busy(self) -> None:
        if self._on_busy is None:
            return
        with self._report_lock:
            busy = self.busy
            if busy != self._busy_reported:
                self._busy_reported = busy
                self._on_busy(busy)

    def _take(self) -> tuple[int, P] | None:
        with self._cond:
            while not self._closed:
                if self._pending is None:
                    self._cond.wait()
                    continue
                delay = self._ready_at - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                item, self._pending = self._pending, None
                self._running = True
                self.stats.started += 1
                return item
            return None

    def _loop(self) -> None:
        while (item := self._take()) is not None:
            generation, value = item
            token = CancelToken(self, generation)
            try:
                result = self._job(value, token)
            except Exception as exc:  # every failure is shown to the user, never kills the worker
                self._finish(generation, value, None, exc)
            else:
                self._finish(generation, value, result, None)

    def _finish(self, generation: int, value: P, result: R | None, exc: Exception | None) -> None:
        try:
            if generation != self.generation:
                self.stats.discarded += 1
            elif exc is not None:
                self.stats.failed += 1
                self._on_error(generation, value, exc)
            else:
                self.stats.delivered += 1
                try:
                    self._on_result(generation, value, result)  # type: ignore[arg-type]
                except Exception as publish_exc:  # showing a result failed: show that instead
                    self.stats.failed += 1
                    self._on_error(generation, value, publish_exc)
        finally:
            with self._cond:
                self._running = False
                self._cond.notify_all()
            self._report_busy()

"""Admission bounded by the time a request would wait, not only by how many are in flight.

The length bound (`queue_size + workers x max_batch` in flight) caps the wait at that many
service times, whatever a service time is: 40 x 25 ms is a second, 40 x 200 ms eight. This bound
measures the service time as the server runs (an exponential average of each request's own work
plus its share of its batch's model call) and refuses a request at once when the wait it would
see, `in flight x service time / workers`, is over the limit: a fixed `max_queue_wait_ms`, or
`queue_wait_factor` service times; the work the running requests have done is taken off (`check`).
A request accepted with a factor of 0.5, the default, waits at most about half a service time (the
rest of the request in hand) and is answered in about one and a half. The refusal says when to come
back (`Retry-After`, the expected wait rounded up to whole seconds).

With the factor alone the service time scales out of the comparison (`in flight x s - done >
F x s`): what it admits is a number of requests ahead and how far the one in hand has got, the same
on any machine and model; the measured time sets the `Retry-After` and, with `max_queue_wait_ms`,
which of the two limits is the smaller.
"""

from __future__ import annotations

import math
import threading

from service.api.inference import QueueFull

__all__ = ["Overloaded", "WaitBound"]


class Overloaded(QueueFull):
    """Refused because the expected wait is over the limit (429 / RESOURCE_EXHAUSTED), with when to retry."""

    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class WaitBound:
    def __init__(self, workers: int, max_wait_ms: float = 0.0, factor: float = 0.0, smoothing: float = 0.2):
        self.workers = max(workers, 1)
        self.max_wait_s = max_wait_ms / 1e3
        self.factor = factor
        self.smoothing = smoothing
        self.service_s: float | None = None  # None until a request (the second warm-up) was measured
        self._lock = threading.Lock()  # the workers observe, the event loop reads

    @property
    def enabled(self) -> bool:
        return self.max_wait_s > 0 or self.factor > 0

    def observe(self, seconds: float) -> None:
        """One request's service time (its own work and its share of the batched model call)."""
        with self._lock:
            prev = self.service_s
            self.service_s = seconds if prev is None else prev + self.smoothing * (seconds - prev)

    def forget(self) -> None:
        """Drop what was measured (the next request's time starts the average again)."""
        with self._lock:
            self.service_s = None

    def limit_s(self) -> float | None:
        """The longest wait a request is admitted to: the fixed limit, the factor's, or the smaller of both."""
        limits = []
        if self.max_wait_s > 0:
            limits.append(self.max_wait_s)
        if self.factor > 0 and self.service_s is not None:
            limits.append(self.factor * self.service_s)
        return min(limits) if limits else None

    def describe(self, max_in_flight: int) -> str:
        """The bound in force, for the start-up log: the factor, the service time measured so far, the limit."""
        length = f"at most {max_in_flight} in flight"
        if not self.enabled:
            return f"{length}; no wait bound (--queue-wait-factor 0, --max-queue-wait-ms 0)"
        parts = []
        if self.factor > 0:
            measured = "not yet measured" if self.service_s is None else f"{self.service_s * 1e3:.1f} ms"
            parts.append(
                f"{self.factor:g} x the service time (measured by the warm-up: {measured}; updated as it runs)"
            )
        if self.max_wait_s > 0:
            parts.append(f"{self.max_wait_s * 1e3:g} ms")
        limit = self.limit_s()
        now = "" if limit is None else f" = {limit * 1e3:.0f} ms now"
        return (
            f"{length}; refusing at once what would wait over {' or '.join(parts)}{now}, with {self.workers} worker(s)"
        )

    def expected_wait_s(self, in_flight: int, elapsed_s: float = 0.0) -> float:
        """The work ahead, `in flight x service time`, less what the running requests have done, per worker."""
        return max(in_flight * (self.service_s or 0.0) - elapsed_s, 0.0) / self.workers

    def check(self, in_flight: int, elapsed_s: float = 0.0) -> None:
        """Raise `Overloaded` if a request arriving now, with `in_flight` ahead of it, would wait too long.

        `elapsed_s`: how long the requests being computed now have run, summed over the workers, each
        credited up to half a service time (`Runtime._elapsed_s`): a request half done leaves half a
        service time of wait, not a whole one. One that has run longer is taken to have at least half
        left (it is slow for a reason, a busy machine), so a whole factor admits exactly what it did
        without the credit (`F x workers` ahead), and F = 0.5, the default, admits the next request
        once the one in hand is half done: it is read and parsed meanwhile, and the worker is not left
        waiting for it.
        """
        if not self.enabled or in_flight == 0:
            return  # a request alone never waits; one always gets through
        limit = self.limit_s()
        wait = self.expected_wait_s(in_flight, elapsed_s)
        if limit is not None and wait > limit:
            raise Overloaded(
                f"the server is overloaded: a request now would wait about {wait * 1e3:.0f} ms "
                f"(limit {limit * 1e3:.0f} ms); retry later",
                retry_after_s=wait,
            )

    @staticmethod
    def retry_after_header(exc: BaseException) -> str:
        """`Retry-After` in whole seconds (at least 1): the expected wait, or 1 for other refusals."""
        seconds = getattr(exc, "retry_after_s", 1.0)
        return str(max(1, math.ceil(seconds)))

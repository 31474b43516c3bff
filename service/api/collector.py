"""Keeping CPython's cyclic garbage collector away from requests' objects while they are alive.

A planner request parses into ~10,000 pydantic objects that live until its answer is sent. Any
collection that runs meanwhile scans (and promotes) all of them for nothing: they are not
garbage, and reference counting frees them the moment the request ends (what those collections
cost a `/pora` request: docs/server.md, Measurements).

`CollectorGate` turns the (process-wide) collector off while at least one request is in
flight and back on when none is, so at low concurrency collections run between requests, on
whatever little garbage survived them. Under sustained overlap it gives up after `max_hold_s`
and lets the collector run as usual until the server is next idle: cyclic garbage (exception
tracebacks of refused requests, say) is never held back for long.
"""

from __future__ import annotations

import contextlib
import gc
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

__all__ = ["CollectorGate", "collector_paused"]

T = TypeVar("T")


def collector_paused(fn: Callable[..., T], *args: Any) -> T:
    """`fn(*args)` with the cyclic collector off: for parsing a body into its pydantic objects.

    Every young collection during a parse (CPython starts one each 700 allocations) would scan
    and promote the objects parsed so far, a good share of the parse (docs/server.md, Measurements).
    A no-op while a `CollectorGate` already holds the collector off.
    """
    if not gc.isenabled():
        return fn(*args)
    gc.disable()
    try:
        return fn(*args)
    finally:
        gc.enable()


class CollectorGate:
    """The collector off while requests are in flight, on when none is (or after `max_hold_s`)."""

    def __init__(self, max_hold_s: float = 0.5, clock: Callable[[], float] = time.monotonic):
        self.max_hold_s = max_hold_s
        self._clock = clock
        self._lock = threading.Lock()
        self._live = 0
        self._held_since: float | None = None  # when this gate turned the collector off; None: it does not hold it

    @property
    def live(self) -> int:
        return self._live

    @property
    def holding(self) -> bool:
        return self._held_since is not None

    def enter(self) -> None:
        with self._lock:
            self._live += 1
            now = self._clock()
            if self._held_since is None:
                # Only from idle, and never over someone else's gc.disable() (it is theirs to undo).
                if self._live == 1 and gc.isenabled():
                    gc.disable()
                    self._held_since = now
            elif now - self._held_since > self.max_hold_s:
                self._release()

    def exit(self) -> None:
        with self._lock:
            self._live -= 1
            if self._held_since is not None and (self._live == 0 or self._clock() - self._held_since > self.max_hold_s):
                self._release()

    def _release(self) -> None:
        gc.enable()
        self._held_since = None

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Around everything a request keeps alive: enter before its body is parsed, exit once it is freed."""
        self.enter()
        try:
            yield
        finally:
            self.exit()

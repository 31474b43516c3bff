"""Where a body converts: on the event loop when small or alone, on the parsing thread otherwise."""

from __future__ import annotations

import asyncio
import threading

from service.api.model_loader import load_model
from service.api.runtime import INLINE_ALONE_BYTES, INLINE_PARSE_BYTES, Runtime
from service.api.settings import ServerSettings


def _thread_of(rt: Runtime, size: int, others_in_flight: int) -> str:
    async def main() -> str:
        with rt.admission():  # as both transports do before converting
            for _ in range(others_in_flight):
                rt.in_flight += 1
            try:
                return await rt.convert(lambda: threading.current_thread().name, size)
            finally:
                rt.in_flight -= others_in_flight

    return asyncio.run(main())


def test_small_bodies_and_lone_planner_requests_convert_on_the_loop_the_rest_on_the_parsing_thread() -> None:
    rt = Runtime(ServerSettings(), load_model("kinematic"))
    try:
        loop_thread = threading.current_thread().name
        big = INLINE_PARSE_BYTES + 1
        assert _thread_of(rt, INLINE_PARSE_BYTES, others_in_flight=3) == loop_thread
        assert _thread_of(rt, big, others_in_flight=0) == loop_thread  # alone: a hop would only add its cost
        assert _thread_of(rt, big, others_in_flight=1).startswith("pora-parse")
        # A huge body goes to the thread even alone: parsing it on the loop would stall health checks.
        assert _thread_of(rt, INLINE_ALONE_BYTES + 1, others_in_flight=0).startswith("pora-parse")
        assert rt.in_flight == 0
    finally:
        rt.parser.shutdown(wait=True)

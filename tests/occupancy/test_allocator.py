"""Serving keeps freed memory mapped: a repeated predict takes (almost) no page faults."""

from __future__ import annotations

import resource

import numpy as np

from service.occupancy.allocator import keep_freed_memory
from service.occupancy.grid import GridSpec
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from tests.occupancy.test_scene_vectorised import _random_scene


def test_repeated_predicts_do_not_page_memory_in_again() -> None:
    # CI and the Docker image run on glibc, whose mallopt this is: elsewhere fail, not skip.
    assert keep_freed_memory() and keep_freed_memory()  # idempotent
    pred = LearnedPredictor(OccupancyNet(ModelConfig()))
    sc = _random_scene(11)
    times = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    first = pred.predict([sc], GridSpec(), times)
    for _ in range(3):
        pred.predict([sc], GridSpec(), times)
    faults = []
    for _ in range(11):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        again = pred.predict([sc], GridSpec(), times)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        np.testing.assert_array_equal(again, first)
    # glibc's defaults give several hundred to a thousand in every call (the heap trimmed and
    # grown back each time); kept, only the odd call still grows the heap.
    assert float(np.median(faults)) < 50, faults

"""Timing helper shared by the benchmarks (and the ratio checks in the tests)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable


def best_time(function: Callable[[], object], repeats: int = 5, number: int = 1) -> float:
    """Best wall time [s] of ``number`` calls, over ``repeats`` (after one warm-up call)."""
    function()
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            function()
        best = min(best, (time.perf_counter() - start) / number)
    return best

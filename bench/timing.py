"""Timing helpers shared by the benchmarks (and the ratio checks in the tests): best-of-N wall
times, and the machine's floating-point rate measured on the trials' own arithmetic shape,
so that every figure can be printed beside its floor (flops / rate) from the same run."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from numba import njit, prange

#: Independent 8-state streams of the rate kernel (SIMD across streams, as a batch could be).
RATE_STREAMS = 64
_RATE_STATES = 8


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


@njit(cache=True, fastmath={"contract"})
def _rate_chunk(a, b, x, steps):
    """``x <- A x + b u`` for every stream (columns of ``x``), ``steps`` times: the trials'
    8x8 matrix-vector step, laid out so that the streams vectorise. Returns a checksum."""
    n, lanes = x.shape
    y = np.empty_like(x)
    for k in range(steps):
        u = 1e-3 * (k & 7)
        for i in range(n):
            for lane in range(lanes):
                y[i, lane] = b[i] * u
        for j in range(n):
            for i in range(n):
                aij = a[i, j]
                for lane in range(lanes):
                    y[i, lane] += aij * x[j, lane]
        x[:, :] = y
    return x.sum()


@njit(cache=True, parallel=True)
def _rate_parallel(a, b, xs, steps):
    total = 0.0
    for c in prange(xs.shape[0]):
        total += _rate_chunk(a, b, xs[c], steps)
    return total


def flops_per_rate_step(streams: int = RATE_STREAMS) -> int:
    """Flops of one step of the rate kernel: per stream 64 multiply-adds and 8 multiplies."""
    return streams * (2 * _RATE_STATES * _RATE_STATES + _RATE_STATES)


def machine_flop_rate(threads: int = 1, steps: int = 20_000, repeats: int = 5) -> float:
    """Measured floating-point rate [flop/s] of this machine on the trials' arithmetic shape.

    An 8x8 matrix-vector recurrence (the continuous trial's step; the deployed trial's is
    7x7), :data:`RATE_STREAMS` independent streams per thread so that SIMD and pipelining
    reach what the core can do (a single trial is one dependent stream: it cannot). Best of
    ``repeats``, compiled once first.

    Parameters
    ----------
    threads : int
        1: one core; more: that many chunks in ``numba.prange`` (the batch's parallelism).
    steps : int
        Steps per stream.
    repeats : int
        Timed runs.

    Returns
    -------
    float
        Flop per second (a multiply-add counts 2).
    """
    rng = np.random.default_rng(0)
    a = 0.1 * rng.standard_normal((_RATE_STATES, _RATE_STATES)) / math.sqrt(_RATE_STATES)
    b = rng.standard_normal(_RATE_STATES)
    xs = rng.standard_normal((threads, _RATE_STATES, RATE_STREAMS))
    if threads == 1:
        run = lambda: _rate_chunk(a, b, xs[0], steps)  # noqa: E731
    else:
        run = lambda: _rate_parallel(a, b, xs, steps)  # noqa: E731
    seconds = best_time(run, repeats=repeats)
    return threads * steps * flops_per_rate_step() / seconds

"""Elementary functions whose bits do not depend on the CPU the run is on.

numpy picks a ufunc's inner loop by the CPU at run time: on machines with AVX-512 its
float64 ``exp``, ``log``, ``arctan2`` and ``arcsin`` take vectorised paths whose results
differ from the other machines' in the last bit. The particle filter turns one such bit
into another trajectory (a weight crosses a resampling threshold), so a run resumed on a
worker with another CPU, or a benchmark repeated on another machine, would not give the
same bytes. These ufuncs run the C library's scalar functions element by element (numba
has no vector maths library here), the same code on every x86-64 with AVX2 and FMA. The
names below are the plain numpy ufuncs numba builds (its DUFunc wrapper costs ~2 us a
call, and the filter calls ``exp`` on every scan).
Measured with ``NPY_DISABLE_CPU_FEATURES`` (bench/RESULTS.md, session 12). ``sin``,
``cos``, ``sqrt`` and ``hypot`` give the same bits on every path and stay numpy's.
"""

from __future__ import annotations

import math

import numpy as np
from numba import vectorize


@vectorize(["float64(float64)"], cache=True)
def _exp(x: float) -> float:
    """e**x of float64 input."""
    return math.exp(x)


@vectorize(["float64(float64)"], cache=True)
def _log(x: float) -> float:
    """Natural logarithm; -inf at 0 and NaN below, as numpy's."""
    if x > 0.0:
        return math.log(x)
    return -math.inf if x == 0.0 else math.nan


@vectorize(["float64(float64, float64)"], cache=True)
def _arctan2(y: float, x: float) -> float:
    """The angle of (x, y) in [-pi, pi]."""
    return math.atan2(y, x)


@vectorize(["float64(float64)"], cache=True)
def _arcsin(x: float) -> float:
    """Inverse sine; NaN outside [-1, 1], as numpy's."""
    if -1.0 <= x <= 1.0:
        return math.asin(x)
    return math.nan


exp: np.ufunc = _exp.ufunc
log: np.ufunc = _log.ufunc
arctan2: np.ufunc = _arctan2.ufunc
arcsin: np.ufunc = _arcsin.ufunc

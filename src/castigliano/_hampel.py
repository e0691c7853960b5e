"""Sliding-window medians of the spike detector (:func:`castigliano.io.outlier_rows`), compiled.

``numpy.median`` over ``sliding_window_view`` partitions a copy of every window, for the three
medians of every signal column of every window of every pass of the chunked pipeline; compiled they
cost 2–3x less (``benchmarks/long_log.py`` prints both). Here each window is sorted in place in a
small buffer (insertion sort: 10-11 values), and the medians are the same numbers to the bit: the
middle value of an odd window, the mean ``(a + b) / 2`` of the two middle values of an even one, as
``numpy.median`` computes them.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _sorted_median(buf, n):  # pragma: no cover - numba
    """The median of ``buf[:n]``, sorting it in place (insertion sort: ``n`` is a dozen)."""
    for i in range(1, n):
        v = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > v:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = v
    if n % 2 == 1:
        return buf[n // 2]
    return (buf[n // 2 - 1] + buf[n // 2]) / 2.0


@njit(cache=True)
def hampel_medians(pad, half_window):  # pragma: no cover - numba
    """For a finite column padded by ``half_window`` samples on each side (``pad``, length
    ``S + 2 h``): the median ``m_i`` and the median absolute deviation (unscaled) of the ``2 h + 1``
    samples centred on each ``i``, and the median of the ``2 h`` steps ``|pad[j+1] - pad[j]|`` of
    the window starting at ``i``. Returns three ``(S,)`` arrays."""
    w = 2 * half_window + 1
    S = pad.size - 2 * half_window
    med = np.empty(S)
    mad = np.empty(S)
    step = np.empty(S)
    buf = np.empty(w)
    for i in range(S):
        for j in range(w):
            buf[j] = pad[i + j]
        m = _sorted_median(buf, w)
        med[i] = m
        for j in range(w):
            buf[j] = abs(pad[i + j] - m)
        mad[i] = _sorted_median(buf, w)
        for j in range(w - 1):
            buf[j] = abs(pad[i + j + 1] - pad[i + j])
        step[i] = _sorted_median(buf, w - 1)
    return med, mad, step

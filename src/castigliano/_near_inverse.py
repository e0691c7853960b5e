"""Inversion of a law from a close start: the fused solve's hot path (docs/design.md §5, *Speed*).

:func:`castigliano._piecewise.deflection_piece` inverts a law from nothing: a bracketed search
of the load table, then a safeguarded Newton in the piece (~100 ns on exo2d's 16-piece laws).
Inside the fused solve the answer is nearly known — the last evaluation's deflection moved to
first order, the measured deflection for its equivalent — and plain Newton in the piece from
there meets the same stopping rule in 2-3 evaluations of the piece (~15 ns).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from castigliano._piecewise import deflection_piece, piece_of_deflection

#: Newton steps of an inversion from a close start (:func:`deflection_near`) before it falls back
#: to the bracketed inversion: from a first-order start 2 (a step, and a round-off step), 3-4 from
#: the last sample's deflections at 1 kHz
NEAR_INVERSE_MAX_ITER = 6
_EPS = 2.220446049250313e-16


@njit(cache=True, inline="always")
def deflection_near(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load, guess):  # pragma: no cover
    """``(f^-1(load), piece)`` by Newton from ``guess``, a deflection near the answer (the last
    evaluation's, moved to first order): exact to round-off like :func:`deflection_piece`, with
    its stopping rule (a step below 4 ulp of the piece's scale), in 2-3 evaluations of the piece
    instead of a bracketed search of the load table (~8x faster, measured). Falls back to
    :func:`deflection_piece` off the table (the straight continuations: exact there), when a step
    leaves the piece at convergence, or after ``NEAR_INVERSE_MAX_ITER`` steps."""
    if np.isfinite(guess):
        x = guess
        K = n_pieces[e]
        for _ in range(NEAR_INVERSE_MAX_ITER):
            k = piece_of_deflection(knots, n_pieces, e, x)
            if k < 0 or k >= K:
                break
            xa = knots[e, k + anchor_offset[e, k]]
            t = x - xa
            f = coef[e, k, 0] + t * (coef[e, k, 1] + t * (coef[e, k, 2] + t * coef[e, k, 3]))
            fp = coef[e, k, 1] + t * (2.0 * coef[e, k, 2] + 3.0 * coef[e, k, 3] * t)
            if not fp > 0.0:
                break
            d = (load - f) / fp
            x = x + d
            if abs(d) <= 4.0 * _EPS * (abs(xa) + (knots[e, k + 1] - knots[e, k])):
                if knots[e, k] <= x <= knots[e, k + 1]:
                    return x, k
                break
    return deflection_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load)

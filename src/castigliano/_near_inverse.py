"""Inversion of a law from a close start: the fused solve's hot path (docs/design.md §5, *Speed*).

:func:`castigliano._piecewise.deflection_piece` inverts a law from nothing: a bracketed search
of the load table, then a safeguarded Newton in the piece, as a compiled call (~90-250 ns on
exo2d's 16-piece laws, a loaded machine). Inside the fused solve the answer is nearly known — the
last evaluation's deflection moved to first order, the measured deflection for its equivalent —
and plain Newton in the piece from there meets the same stopping rule in 2-4 evaluations of the
piece, inline (measured 1.5-4x faster per inversion, same loads, same run).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from castigliano._piecewise import deflection_piece, end_slope_hi, end_slope_lo, piece_of_deflection

#: Newton steps of an inversion from a close start (:func:`deflection_near`) before it falls back
#: to the bracketed inversion: from a first-order start 2 (a step, and a round-off step), 3-4 from
#: the last sample's deflections at 1 kHz
NEAR_INVERSE_MAX_ITER = 6
_EPS = 2.220446049250313e-16


@njit(cache=True, inline="always")
def deflection_near(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load, guess):  # pragma: no cover
    """``(f^-1(load), piece)`` by Newton from ``guess``, a deflection near the answer (the last
    evaluation's, moved to first order): exact to round-off like :func:`deflection_piece`, with
    its stopping rule (a step below 4 ulp of the piece's scale; or, since without the bracket a
    Newton step at round-off does not shrink further, a step within 64 ulp that stopped
    shrinking), in 2-4 evaluations of the piece
    instead of a bracketed search of the load table (module docstring). Falls back to
    :func:`deflection_piece` when a step leaves the table or, at convergence, the piece, or after
    ``NEAR_INVERSE_MAX_ITER`` steps. Off the table (the straight continuations) its exact formula."""
    K = n_pieces[e]
    # off the table: the straight continuations, exactly as deflection_piece has them (without a
    # call: a compiled call with the law arrays costs ~80 ns, the formula ~5)
    if load < load_at_knots[e, 0]:
        return knots[e, 0] + (load - load_at_knots[e, 0]) / end_slope_lo(knots, coef, n_pieces, anchor_offset, e), -1
    if load > load_at_knots[e, K]:
        return knots[e, K] + (load - load_at_knots[e, K]) / end_slope_hi(knots, coef, n_pieces, anchor_offset, e), K
    if np.isfinite(guess):
        x = min(max(guess, knots[e, 0]), knots[e, K])  # the load is on the table: so is its deflection
        d_prev = np.inf
        for _ in range(NEAR_INVERSE_MAX_ITER):
            k = piece_of_deflection(knots, n_pieces, e, x)
            if k < 0 or k >= K:  # stepped off the table
                break
            xa = knots[e, k + anchor_offset[e, k]]
            t = x - xa
            f = coef[e, k, 0] + t * (coef[e, k, 1] + t * (coef[e, k, 2] + t * coef[e, k, 3]))
            fp = coef[e, k, 1] + t * (2.0 * coef[e, k, 2] + 3.0 * coef[e, k, 3] * t)
            if not fp > 0.0:
                break
            d = (load - f) / fp
            x = x + d
            scale = abs(xa) + (knots[e, k + 1] - knots[e, k])
            # converged: a step below 4 ulp of the scale, or one at the round-off floor of f (within
            # 64 ulp, no longer shrinking: the load's own round-off over the stiffness)
            if abs(d) <= 4.0 * _EPS * scale or (abs(d) <= 64.0 * _EPS * scale and abs(d) >= 0.25 * d_prev):
                if knots[e, k] <= x <= knots[e, k + 1]:
                    return x, k
                break
            d_prev = abs(d)
    return deflection_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load)

"""Compiled kernels for monotone piecewise-cubic constitutive laws.

Every compliance law (linear, cubic, tabulated) is compiled to one representation: knots
``x_0 < ... < x_K`` in deflection, a cubic per piece in the local variable ``t = a - x_k``

    f(a) = c_k0 + c_k1 t + c_k2 t^2 + c_k3 t^3,          x_k <= a <= x_{k+1}

and straight-line extrapolation with the end stiffness outside ``[x_0, x_K]`` (so the law is
C^1, strictly increasing and invertible on the whole real line, and its complementary energy
is strictly convex everywhere). The packed table of ``m`` laws is six arrays, the arguments of
every function here under these names (and, in this order, the tuple
:meth:`castigliano.laws.LawTable.kernel_args`):

    knots (m, Kmax+1)                   deflection ``x_j`` at each knot [rad | m]
    coef (m, Kmax, 4)                   cubic coefficients ``c_k0..c_k3`` of each piece
    load_at_knots (m, Kmax+1)           load ``f(x_j)`` [N m | N]
    strain_energy_at_knots (m, Kmax+1)  strain energy ``U(x_j)`` [J]
    n_pieces (m,)                       number of pieces ``K`` of each law
    anchor_offset (m, Kmax)             anchor knot of piece ``k`` is ``k + anchor_offset``:
                                        0 = its left knot, 1 = its right knot

Each piece is expanded about its *anchor* knot, ``t = a - x_anchor``: pieces left of the
unloaded deflection ``a0`` (itself a knot) about their right end, the others about their left
end. Energies near ``a0`` are then computed without cancellation against large knot energies,
which keeps the line search of the energy estimator exact down to round-off.

The strain energy ``U(a) = integral_{a0}^{a} f`` is measured from the unloaded deflection
``a0 = f^-1(0)``, so that the complementary energy ``Psi(l) = l a - U(a)`` (the Legendre
transform, ``a = f^-1(l)``) satisfies ``Psi(0) = 0`` and ``dPsi/dl = a``. ``e`` is the index
of a law in the table.

These functions are the single implementation used by the Python law objects and by the
estimators' compiled Newton solver.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = 2.220446049250313e-16


@njit(cache=True, inline="always")
def piece_of_deflection(knots, n_pieces, e, a):  # pragma: no cover - compiled
    """Index of the piece holding deflection ``a``: -1 below the table, n_pieces[e] above it."""
    K = n_pieces[e]
    if a < knots[e, 0]:
        return -1
    if a > knots[e, K]:
        return K
    lo = 0
    hi = K - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if knots[e, mid] <= a:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True, inline="always")
def piece_of_load(load_at_knots, n_pieces, e, load):  # pragma: no cover - compiled
    """Index of the piece holding ``load``: -1 below the table, n_pieces[e] above it."""
    K = n_pieces[e]
    if load < load_at_knots[e, 0]:
        return -1
    if load > load_at_knots[e, K]:
        return K
    lo = 0
    hi = K - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if load_at_knots[e, mid] <= load:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True, inline="always")
def end_slope_hi(knots, coef, n_pieces, anchor_offset, e):  # pragma: no cover - compiled
    K = n_pieces[e]
    h = knots[e, K] - knots[e, K - 1 + anchor_offset[e, K - 1]]
    return coef[e, K - 1, 1] + h * (2.0 * coef[e, K - 1, 2] + 3.0 * coef[e, K - 1, 3] * h)


@njit(cache=True, inline="always")
def end_slope_lo(knots, coef, n_pieces, anchor_offset, e):  # pragma: no cover - compiled
    h = knots[e, 0] - knots[e, anchor_offset[e, 0]]
    return coef[e, 0, 1] + h * (2.0 * coef[e, 0, 2] + 3.0 * coef[e, 0, 3] * h)


@njit(cache=True, inline="always")
def eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, a):  # pragma: no cover - compiled
    """(f(a), f'(a)) on piece ``k`` (-1 / n_pieces[e]: the straight continuations)."""
    K = n_pieces[e]
    if k < 0:
        s = end_slope_lo(knots, coef, n_pieces, anchor_offset, e)
        return load_at_knots[e, 0] + s * (a - knots[e, 0]), s
    if k >= K:
        s = end_slope_hi(knots, coef, n_pieces, anchor_offset, e)
        return load_at_knots[e, K] + s * (a - knots[e, K]), s
    t = a - knots[e, k + anchor_offset[e, k]]
    f = coef[e, k, 0] + t * (coef[e, k, 1] + t * (coef[e, k, 2] + t * coef[e, k, 3]))
    return f, coef[e, k, 1] + t * (2.0 * coef[e, k, 2] + 3.0 * coef[e, k, 3] * t)


@njit(cache=True, inline="always")
def energy_piece(
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, k, a
):  # pragma: no cover - compiled
    """U(a) on piece ``k``."""
    K = n_pieces[e]
    u = strain_energy_at_knots
    if k < 0:
        d = a - knots[e, 0]
        return u[e, 0] + d * (load_at_knots[e, 0] + 0.5 * end_slope_lo(knots, coef, n_pieces, anchor_offset, e) * d)
    if k >= K:
        d = a - knots[e, K]
        return u[e, K] + d * (load_at_knots[e, K] + 0.5 * end_slope_hi(knots, coef, n_pieces, anchor_offset, e) * d)
    j = k + anchor_offset[e, k]
    t = a - knots[e, j]
    c0, c1, c2, c3 = coef[e, k, 0], coef[e, k, 1], coef[e, k, 2], coef[e, k, 3]
    return u[e, j] + t * (c0 + t * (0.5 * c1 + t * (c2 / 3.0 + 0.25 * c3 * t)))


@njit(cache=True)
def law_load(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a):  # pragma: no cover - compiled
    """f(a): load at deflection ``a`` for law ``e``."""
    k = piece_of_deflection(knots, n_pieces, e, a)
    return eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, a)[0]


@njit(cache=True)
def law_stiffness(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a):  # pragma: no cover - compiled
    """f'(a): tangent stiffness at deflection ``a``."""
    k = piece_of_deflection(knots, n_pieces, e, a)
    return eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, a)[1]


@njit(cache=True)
def law_strain_energy(
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, a
):  # pragma: no cover - compiled
    """U(a) = integral of f from the unloaded deflection a0 to ``a``."""
    k = piece_of_deflection(knots, n_pieces, e, a)
    return energy_piece(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, k, a)


@njit(cache=True)
def deflection_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load):  # pragma: no cover - compiled
    """(f^-1(load), piece): the exact inverse, to round-off (safeguarded Newton inside one
    piece)."""
    K = n_pieces[e]
    k = piece_of_load(load_at_knots, n_pieces, e, load)
    if k < 0:
        return knots[e, 0] + (load - load_at_knots[e, 0]) / end_slope_lo(knots, coef, n_pieces, anchor_offset, e), k
    if k >= K:
        return knots[e, K] + (load - load_at_knots[e, K]) / end_slope_hi(knots, coef, n_pieces, anchor_offset, e), k
    xa = knots[e, k + anchor_offset[e, k]]
    lo = knots[e, k] - xa  # bracket in the local variable t = a - x_anchor
    hi = knots[e, k + 1] - xa
    dy = load_at_knots[e, k + 1] - load_at_knots[e, k]
    c0 = coef[e, k, 0]
    c1 = coef[e, k, 1]
    c2 = coef[e, k, 2]
    c3 = coef[e, k, 3]
    t = lo + (hi - lo) * (load - load_at_knots[e, k]) / dy if dy > 0.0 else 0.5 * (lo + hi)
    scale = abs(xa) + (hi - lo)
    for _ in range(100):
        g = c0 + t * (c1 + t * (c2 + t * c3)) - load
        if g > 0.0:
            hi = t
        elif g < 0.0:
            lo = t
        else:
            break
        d = c1 + t * (2.0 * c2 + 3.0 * c3 * t)
        tn = t - g / d if d > 0.0 else 0.5 * (lo + hi)
        if not (lo <= tn <= hi):
            tn = 0.5 * (lo + hi)
        step = abs(tn - t)
        t = tn
        if step <= 4.0 * _EPS * scale:
            break
    return xa + t, k


@njit(cache=True)
def law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load):  # pragma: no cover - compiled
    """f^-1(load): the exact inverse, to round-off."""
    return deflection_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load)[0]


@njit(cache=True)
def law_complementary_energy(
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, load
):  # pragma: no cover - compiled
    """Psi(l) = l a - U(a), a = f^-1(l); returns (Psi, a)."""
    a = law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load)
    u = law_strain_energy(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, a)
    return load * a - u, a


# ---- vectorized entry points used by the Python law objects --------------------------------


@njit(cache=True)
def vec_load(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_load(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a[i])
    return out


@njit(cache=True)
def vec_stiffness(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_stiffness(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a[i])
    return out


@njit(cache=True)
def vec_strain_energy(
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, a
):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_strain_energy(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, a[i])
    return out


@njit(cache=True)
def vec_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load):  # pragma: no cover - compiled
    out = np.empty_like(load)
    for i in range(load.size):
        out[i] = law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load[i])
    return out


@njit(cache=True)
def vec_complementary_energy(
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, load
):  # pragma: no cover - compiled
    out = np.empty_like(load)
    for i in range(load.size):
        out[i] = law_complementary_energy(
            knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, load[i]
        )[0]
    return out

"""Compiled kernels for monotone piecewise-cubic constitutive laws.

Every compliance law (linear, cubic, tabulated) is compiled to one representation: knots
``x_0 < ... < x_K`` in deflection, a cubic per piece in the local variable ``t = a - x_k``

    f(a) = c_k0 + c_k1 t + c_k2 t^2 + c_k3 t^3,          x_k <= a <= x_{k+1}

and straight-line extrapolation with the end stiffness outside ``[x_0, x_K]`` (so the law is
C^1, strictly increasing and invertible on the whole real line, and its complementary energy
is strictly convex everywhere). The packed table of ``m`` laws is six arrays:

    X (m, Kmax+1) knots,  C (m, Kmax, 4) coefficients,  Y (m, Kmax+1) loads at knots,
    UK (m, Kmax+1) strain energy at knots,  NK (m,) number of pieces of each law,
    AS (m, Kmax) anchor of each piece: 0 = its left knot, 1 = its right knot.

Each piece is expanded about its *anchor* knot, ``t = a - x_anchor``: pieces left of the
unloaded deflection ``a0`` (itself a knot) about their right end, the others about their left
end. Energies near ``a0`` are then computed without cancellation against large knot energies,
which keeps the line search of the energy estimator exact down to round-off.

The strain energy ``U(a) = integral_{a0}^{a} f`` is measured from the unloaded deflection
``a0 = f^-1(0)``, so that the complementary energy ``Psi(l) = l a - U(a)`` (the Legendre
transform, ``a = f^-1(l)``) satisfies ``Psi(0) = 0`` and ``dPsi/dl = a``.

These functions are the single implementation used by the Python law objects and by the
estimators' compiled Newton solver.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = 2.220446049250313e-16


@njit(cache=True, inline="always")
def piece_of_deflection(X, NK, e, a):  # pragma: no cover - compiled
    """Index of the piece holding deflection ``a``: -1 below the table, NK[e] above it."""
    K = NK[e]
    if a < X[e, 0]:
        return -1
    if a > X[e, K]:
        return K
    lo = 0
    hi = K - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if X[e, mid] <= a:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True, inline="always")
def piece_of_load(Y, NK, e, load):  # pragma: no cover - compiled
    """Index of the piece holding ``load``: -1 below the table, NK[e] above it."""
    K = NK[e]
    if load < Y[e, 0]:
        return -1
    if load > Y[e, K]:
        return K
    lo = 0
    hi = K - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if Y[e, mid] <= load:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True, inline="always")
def end_slope_hi(X, C, NK, AS, e):  # pragma: no cover - compiled
    K = NK[e]
    h = X[e, K] - X[e, K - 1 + AS[e, K - 1]]
    return C[e, K - 1, 1] + h * (2.0 * C[e, K - 1, 2] + 3.0 * C[e, K - 1, 3] * h)


@njit(cache=True, inline="always")
def end_slope_lo(X, C, NK, AS, e):  # pragma: no cover - compiled
    h = X[e, 0] - X[e, AS[e, 0]]
    return C[e, 0, 1] + h * (2.0 * C[e, 0, 2] + 3.0 * C[e, 0, 3] * h)


@njit(cache=True, inline="always")
def eval_piece(X, C, Y, NK, AS, e, k, a):  # pragma: no cover - compiled
    """(f(a), f'(a)) on piece ``k`` (-1 / NK[e]: the straight continuations)."""
    K = NK[e]
    if k < 0:
        s = end_slope_lo(X, C, NK, AS, e)
        return Y[e, 0] + s * (a - X[e, 0]), s
    if k >= K:
        s = end_slope_hi(X, C, NK, AS, e)
        return Y[e, K] + s * (a - X[e, K]), s
    t = a - X[e, k + AS[e, k]]
    f = C[e, k, 0] + t * (C[e, k, 1] + t * (C[e, k, 2] + t * C[e, k, 3]))
    return f, C[e, k, 1] + t * (2.0 * C[e, k, 2] + 3.0 * C[e, k, 3] * t)


@njit(cache=True, inline="always")
def energy_piece(X, C, Y, UK, NK, AS, e, k, a):  # pragma: no cover - compiled
    """U(a) on piece ``k``."""
    K = NK[e]
    if k < 0:
        d = a - X[e, 0]
        return UK[e, 0] + d * (Y[e, 0] + 0.5 * end_slope_lo(X, C, NK, AS, e) * d)
    if k >= K:
        d = a - X[e, K]
        return UK[e, K] + d * (Y[e, K] + 0.5 * end_slope_hi(X, C, NK, AS, e) * d)
    j = k + AS[e, k]
    t = a - X[e, j]
    return UK[e, j] + t * (C[e, k, 0] + t * (0.5 * C[e, k, 1] + t * (C[e, k, 2] / 3.0 + 0.25 * C[e, k, 3] * t)))


@njit(cache=True)
def law_load(X, C, Y, NK, AS, e, a):  # pragma: no cover - compiled
    """f(a): load at deflection ``a`` for law ``e``."""
    return eval_piece(X, C, Y, NK, AS, e, piece_of_deflection(X, NK, e, a), a)[0]


@njit(cache=True)
def law_stiffness(X, C, Y, NK, AS, e, a):  # pragma: no cover - compiled
    """f'(a): tangent stiffness at deflection ``a``."""
    return eval_piece(X, C, Y, NK, AS, e, piece_of_deflection(X, NK, e, a), a)[1]


@njit(cache=True)
def law_strain_energy(X, C, Y, UK, NK, AS, e, a):  # pragma: no cover - compiled
    """U(a) = integral of f from the unloaded deflection a0 to ``a``."""
    return energy_piece(X, C, Y, UK, NK, AS, e, piece_of_deflection(X, NK, e, a), a)


@njit(cache=True)
def deflection_piece(X, C, Y, NK, AS, e, load):  # pragma: no cover - compiled
    """(f^-1(load), piece): the exact inverse, to round-off (safeguarded Newton inside one
    piece)."""
    K = NK[e]
    k = piece_of_load(Y, NK, e, load)
    if k < 0:
        return X[e, 0] + (load - Y[e, 0]) / end_slope_lo(X, C, NK, AS, e), k
    if k >= K:
        return X[e, K] + (load - Y[e, K]) / end_slope_hi(X, C, NK, AS, e), k
    xa = X[e, k + AS[e, k]]
    lo = X[e, k] - xa  # bracket in the local variable t = a - x_anchor
    hi = X[e, k + 1] - xa
    dy = Y[e, k + 1] - Y[e, k]
    c0 = C[e, k, 0]
    c1 = C[e, k, 1]
    c2 = C[e, k, 2]
    c3 = C[e, k, 3]
    t = lo + (hi - lo) * (load - Y[e, k]) / dy if dy > 0.0 else 0.5 * (lo + hi)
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
def law_deflection(X, C, Y, NK, AS, e, load):  # pragma: no cover - compiled
    """f^-1(load): the exact inverse, to round-off."""
    return deflection_piece(X, C, Y, NK, AS, e, load)[0]


@njit(cache=True)
def law_complementary_energy(X, C, Y, UK, NK, AS, e, load):  # pragma: no cover - compiled
    """Psi(l) = l a - U(a), a = f^-1(l); returns (Psi, a)."""
    a = law_deflection(X, C, Y, NK, AS, e, load)
    return load * a - law_strain_energy(X, C, Y, UK, NK, AS, e, a), a


# ---- vectorized entry points used by the Python law objects --------------------------------


@njit(cache=True)
def vec_load(X, C, Y, NK, AS, e, a):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_load(X, C, Y, NK, AS, e, a[i])
    return out


@njit(cache=True)
def vec_stiffness(X, C, Y, NK, AS, e, a):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_stiffness(X, C, Y, NK, AS, e, a[i])
    return out


@njit(cache=True)
def vec_strain_energy(X, C, Y, UK, NK, AS, e, a):  # pragma: no cover - compiled
    out = np.empty_like(a)
    for i in range(a.size):
        out[i] = law_strain_energy(X, C, Y, UK, NK, AS, e, a[i])
    return out


@njit(cache=True)
def vec_deflection(X, C, Y, NK, AS, e, load):  # pragma: no cover - compiled
    out = np.empty_like(load)
    for i in range(load.size):
        out[i] = law_deflection(X, C, Y, NK, AS, e, load[i])
    return out


@njit(cache=True)
def vec_complementary_energy(X, C, Y, UK, NK, AS, e, load):  # pragma: no cover - compiled
    out = np.empty_like(load)
    for i in range(load.size):
        out[i] = law_complementary_energy(X, C, Y, UK, NK, AS, e, load[i])[0]
    return out

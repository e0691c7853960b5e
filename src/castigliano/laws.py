"""Constitutive laws of compliant elements (SEA springs, structural springs).

A law maps a deflection ``a`` [rad or m] to the load ``l = f(a)`` [N m or N] that the element
transmits. Sign convention (see ``docs/conventions.md``): the load is the generalized force that
the element applies to its joint, positive along the joint axis; for an SEA the deflection is
``a = q_motor - q_link``, for a passive structural spring ``a = -q``.

Three laws are provided, all strictly increasing over their declared range:

* :class:`LinearLaw`     ``f(a) = k0 + k a``
* :class:`CubicLaw`      ``f(a) = k0 + k1 a + k2 a^2 + k3 a^3`` (the seeds' SEA law)
* :class:`TabulatedLaw`  a measured monotone curve, interpolated by a monotone C^1 cubic

Each gives ``load``, its exact inverse ``deflection``, ``stiffness = f'``, the strain energy
``U(a) = integral_{a0}^{a} f`` (``a0`` the unloaded deflection, ``f(a0) = 0``) and the
complementary energy ``Psi(l) = integral_0^l f^-1 = l a - U(a)``; all vectorized over samples.
Outside the declared range a law continues as a straight line with its end stiffness, so every
law is invertible everywhere; estimators flag loads that leave the declared range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from castigliano import _piecewise as pw
from castigliano.errors import LawError, NonMonotoneLawError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LawTable:
    """Packed piecewise-cubic tables of ``m`` laws (the arrays of :mod:`castigliano._piecewise`)."""

    knots: FloatArray  # (m, Kmax+1) deflection at the knots [rad | m]
    coef: FloatArray  # (m, Kmax, 4) cubic coefficients about each piece's anchor knot
    load_at_knots: FloatArray  # (m, Kmax+1) [N m | N]
    strain_energy_at_knots: FloatArray  # (m, Kmax+1) [J]
    n_pieces: NDArray[np.int64]  # (m,)
    anchor_offset: NDArray[np.int64]  # (m, Kmax) anchor knot of piece k: k + anchor_offset (0 left, 1 right)
    range_lo: FloatArray  # (m,) declared deflection range  [rad | m]
    range_hi: FloatArray

    @property
    def size(self) -> int:
        return int(self.n_pieces.shape[0])

    def kernel_args(self) -> tuple[np.ndarray, ...]:
        """``(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset)``: the
        plain tuple the compiled estimator takes as its ``laws`` argument (a tuple costs numba far
        less per call than a namedtuple)."""
        return self.knots, self.coef, self.load_at_knots, self.strain_energy_at_knots, self.n_pieces, self.anchor_offset

    # short names of the table, still read by bench/simulate.py
    X = property(lambda self: self.knots)
    C = property(lambda self: self.coef)
    Y = property(lambda self: self.load_at_knots)
    UK = property(lambda self: self.strain_energy_at_knots)
    NK = property(lambda self: self.n_pieces)
    AS = property(lambda self: self.anchor_offset)

    @staticmethod
    def pack(laws: Sequence[ComplianceLaw]) -> LawTable:
        """Stack the tables of several laws into one, padding to the longest."""
        m = len(laws)
        kmax = max((int(law.table.n_pieces[0]) for law in laws), default=1)
        knots = np.zeros((m, kmax + 1))
        coef = np.zeros((m, kmax, 4))
        load_at_knots = np.zeros((m, kmax + 1))
        energy_at_knots = np.zeros((m, kmax + 1))
        n_pieces = np.zeros(m, dtype=np.int64)
        anchor_offset = np.zeros((m, kmax), dtype=np.int64)
        for i, law in enumerate(laws):
            t = law.table
            k = int(t.n_pieces[0])
            knots[i, : k + 1] = t.knots[0, : k + 1]
            coef[i, :k] = t.coef[0, :k]
            load_at_knots[i, : k + 1] = t.load_at_knots[0, : k + 1]
            energy_at_knots[i, : k + 1] = t.strain_energy_at_knots[0, : k + 1]
            anchor_offset[i, :k] = t.anchor_offset[0, :k]
            n_pieces[i] = k
        lo = np.array([law.deflection_range[0] for law in laws], dtype=float)
        hi = np.array([law.deflection_range[1] for law in laws], dtype=float)
        return LawTable(
            knots=knots,
            coef=coef,
            load_at_knots=load_at_knots,
            strain_energy_at_knots=energy_at_knots,
            n_pieces=n_pieces,
            anchor_offset=anchor_offset,
            range_lo=lo,
            range_hi=hi,
        )


def _shift(c: FloatArray, h: float) -> FloatArray:
    """Coefficients of the same cubic expanded about ``x + h`` instead of ``x``."""
    c0, c1, c2, c3 = c
    return np.array([c0 + h * (c1 + h * (c2 + h * c3)), c1 + h * (2 * c2 + 3 * c3 * h), c2 + 3 * c3 * h, c3])


def _table_from_pieces(knots: FloatArray, coef: FloatArray, rng: tuple[float, float], n_sub: int = 8) -> LawTable:
    """Single-law table from knots and coefficients about each piece's left knot.

    Inserts the unloaded deflection ``a0`` as a knot, splits curved pieces in ``n_sub``, anchors
    the pieces left of ``a0`` on their right knot, and sets the knot energies
    ``U(x_j) = integral_{a0}^{x_j} f``.
    """
    knots = np.asarray(knots, dtype=float)
    coef = np.asarray(coef, dtype=float)

    def provisional(x: FloatArray, c: FloatArray) -> tuple[np.ndarray, ...]:
        K = c.shape[0]
        h = np.diff(x)
        Y = np.concatenate([c[:, 0], [c[-1, 0] + h[-1] * (c[-1, 1] + h[-1] * (c[-1, 2] + h[-1] * c[-1, 3]))]])
        return (
            x.reshape(1, -1),
            c.reshape(1, K, 4),
            Y.reshape(1, -1),
            np.zeros((1, K + 1)),
            np.array([K], dtype=np.int64),
            np.zeros((1, K), dtype=np.int64),
        )

    X, C, Y, _, NK, AS = provisional(knots, coef)
    a0 = pw.law_deflection(X, C, Y, NK, AS, 0, 0.0)
    # split the piece holding a0 so that a0 is a knot
    k = int(np.searchsorted(knots, a0) - 1)
    if 0 <= k < len(knots) - 1:
        span = knots[k + 1] - knots[k]
        s = a0 - knots[k]
        if 1e-9 * span < s < (1 - 1e-9) * span:
            knots = np.insert(knots, k + 1, a0)
            coef = np.insert(coef, k + 1, _shift(coef[k], s), axis=0)
    # subdivide curved pieces: the secant start of the inverse's Newton iteration is then good
    # to a few digits and the inverse converges in 2-3 steps (the law itself is unchanged)
    if n_sub > 1 and np.any(coef[:, 2:] != 0.0):
        sub_knots, sub_coef = [knots[0]], []
        for i in range(coef.shape[0]):
            hk = (knots[i + 1] - knots[i]) / n_sub
            for j in range(n_sub):
                sub_coef.append(_shift(coef[i], j * hk))
                sub_knots.append(knots[i] + (j + 1) * hk if j < n_sub - 1 else knots[i + 1])
        knots, coef = np.array(sub_knots), np.array(sub_coef)
    X, C, Y, _, NK, AS = provisional(knots, coef)
    K = coef.shape[0]
    h = np.diff(knots)
    P = h * (coef[:, 0] + h * (coef[:, 1] / 2 + h * (coef[:, 2] / 3 + h * coef[:, 3] / 4)))
    cum = np.concatenate([[0.0], np.cumsum(P)])  # integral from x_0 to x_j
    j0 = int(np.argmin(np.abs(knots - a0)))
    if abs(knots[j0] - a0) <= 1e-9 * max(1.0, abs(a0)):
        UK = cum - cum[j0]
        UK[j0] = 0.0
    elif a0 < knots[0]:
        d = a0 - knots[0]
        UK = cum - d * (Y[0, 0] + 0.5 * coef[0, 1] * d)
    else:
        s_hi = coef[-1, 1] + h[-1] * (2 * coef[-1, 2] + 3 * coef[-1, 3] * h[-1])
        d = a0 - knots[-1]
        UK = cum - cum[-1] - d * (Y[0, -1] + 0.5 * s_hi * d)
    # anchor pieces left of a0 on their right knot
    anchor = (knots[1:] <= a0 + 1e-12 * max(1.0, abs(a0))).astype(np.int64)
    C2 = coef.copy()
    for i in np.flatnonzero(anchor):
        C2[i] = _shift(coef[i], h[i])
    return LawTable(
        knots=X,
        coef=C2.reshape(1, K, 4),
        load_at_knots=Y,
        strain_energy_at_knots=UK.reshape(1, K + 1),
        n_pieces=NK,
        anchor_offset=anchor.reshape(1, K),
        range_lo=np.array([rng[0]]),
        range_hi=np.array([rng[1]]),
    )


def _check_finite(value: float, parameter: str | None, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LawError(f"{what} must be a number, got {value!r}", parameter=parameter, value=value) from None
    if not math.isfinite(v):
        raise LawError(f"{what} must be finite, got {v}", parameter=parameter, value=v)
    return v


def _check_monotone(knots: FloatArray, coef: FloatArray, parameter: str | None, what: str) -> None:
    """Refuse a piecewise cubic (coefficients about left knots) whose slope is not positive."""
    for k in range(coef.shape[0]):
        c = coef[k]
        h = knots[k + 1] - knots[k]
        cands = [0.0, h]
        if c[3] != 0.0:
            tv = -c[2] / (3.0 * c[3])
            if 0.0 < tv < h:
                cands.append(tv)
        for tt in cands:
            slope = c[1] + tt * (2 * c[2] + 3 * c[3] * tt)
            if not slope > 0.0:
                raise NonMonotoneLawError(
                    f"{what} is not strictly increasing over its declared range",
                    parameter=parameter,
                    deflection=knots[k] + tt,
                    stiffness=slope,
                )


class ComplianceLaw:
    """Base class: a strictly increasing load–deflection law compiled to a piecewise cubic."""

    table: LawTable
    deflection_range: tuple[float, float]  # declared validity range [rad | m]

    # -- evaluation (vectorized over any array shape) ----------------------------------------
    def load(self, deflection: ArrayLike) -> FloatArray:
        """Load ``f(a)`` [N m | N] at deflection ``a`` [rad | m]."""
        return self._apply(pw.vec_load, deflection, energy=False)

    def deflection(self, load: ArrayLike) -> FloatArray:
        """Exact inverse ``a = f^-1(l)`` [rad | m]."""
        return self._apply(pw.vec_deflection, load, energy=False)

    def stiffness(self, deflection: ArrayLike) -> FloatArray:
        """Tangent stiffness ``f'(a)`` [N m/rad | N/m]."""
        return self._apply(pw.vec_stiffness, deflection, energy=False)

    def compliance(self, load: ArrayLike) -> FloatArray:
        """Tangent compliance ``da/dl = 1/f'(f^-1(l))`` [rad/(N m) | m/N]."""
        return 1.0 / self.stiffness(self.deflection(load))

    def strain_energy(self, deflection: ArrayLike) -> FloatArray:
        """``U(a) = integral_{a0}^{a} f`` [J], zero at the unloaded deflection."""
        return self._apply(pw.vec_strain_energy, deflection, energy=True)

    def complementary_energy(self, load: ArrayLike) -> FloatArray:
        """``Psi(l) = integral_0^l f^-1 = l a - U(a)`` [J]; ``dPsi/dl = a``."""
        return self._apply(pw.vec_complementary_energy, load, energy=True)

    @property
    def unloaded_deflection(self) -> float:
        """``a0`` with ``f(a0) = 0`` [rad | m]."""
        return float(self.deflection(0.0))

    def _apply(self, fn, x: ArrayLike, *, energy: bool) -> FloatArray:  # type: ignore[no-untyped-def]
        arr = np.asarray(x, dtype=float)
        flat = np.ascontiguousarray(arr.ravel())
        t = self.table
        if energy:
            out = fn(t.knots, t.coef, t.load_at_knots, t.strain_energy_at_knots, t.n_pieces, t.anchor_offset, 0, flat)
        else:
            out = fn(t.knots, t.coef, t.load_at_knots, t.n_pieces, t.anchor_offset, 0, flat)
        return out.reshape(arr.shape)


class LinearLaw(ComplianceLaw):
    """``f(a) = k0 + k a`` on the whole real line (``k > 0``)."""

    def __init__(self, stiffness: float, preload: float = 0.0, *, parameter: str | None = None):
        self.k = _check_finite(stiffness, parameter, "stiffness")
        self.k0 = _check_finite(preload, parameter, "preload")
        if self.k <= 0:
            raise LawError(f"stiffness must be > 0, got {self.k}", parameter=parameter, value=self.k)
        self.deflection_range = (-math.inf, math.inf)
        a0 = -self.k0 / self.k
        knots = np.array([a0, a0 + 1.0])  # any span: the law is extended linearly both ways
        coef = np.array([[0.0, self.k, 0.0, 0.0]])
        self.table = _table_from_pieces(knots, coef, self.deflection_range)

    def __repr__(self) -> str:
        return f"LinearLaw(stiffness={self.k!r}, preload={self.k0!r})"


class CubicLaw(ComplianceLaw):
    """The SEA law ``tau = k0 + k1 a + k2 a^2 + k3 a^3`` over a declared deflection range.

    The law must be strictly increasing over ``deflection_range``; beyond it, it is continued
    by straight lines with the end stiffness.
    """

    def __init__(
        self,
        k0: float,
        k1: float,
        k2: float,
        k3: float,
        deflection_range: tuple[float, float],
        *,
        parameter: str | None = None,
    ):
        self.k = tuple(_check_finite(v, parameter, f"k{i}") for i, v in enumerate((k0, k1, k2, k3)))
        if len(deflection_range) != 2:
            raise LawError("deflection range must be [min, max]", parameter=parameter, value=deflection_range)
        lo = _check_finite(deflection_range[0], parameter, "deflection range minimum")
        hi = _check_finite(deflection_range[1], parameter, "deflection range maximum")
        if not lo < hi:
            raise LawError(
                f"deflection range must have min < max, got [{lo}, {hi}]", parameter=parameter, value=(lo, hi)
            )
        self.deflection_range = (lo, hi)
        knots = np.array([lo, hi])  # the unloaded deflection is inserted as a knot
        _, k1_, k2_, k3_ = self.k
        x = knots[:-1]
        coef = np.stack(
            [
                self._f(x),
                k1_ + x * (2 * k2_ + 3 * k3_ * x),
                k2_ + 3 * k3_ * x,
                np.full_like(x, k3_),
            ],
            axis=1,
        )
        _check_monotone(knots, coef, parameter, "CubicLaw")
        self.table = _table_from_pieces(knots, coef, self.deflection_range)

    def _f(self, a: FloatArray) -> FloatArray:
        k0, k1, k2, k3 = self.k
        return k0 + a * (k1 + a * (k2 + a * k3))

    def __repr__(self) -> str:
        k0, k1, k2, k3 = self.k
        return f"CubicLaw(k0={k0!r}, k1={k1!r}, k2={k2!r}, k3={k3!r}, deflection_range={self.deflection_range!r})"


class TabulatedLaw(ComplianceLaw):
    """A measured curve ``(a_i, l_i)``, strictly increasing in both, with at least 2 points.

    Interpolated by a monotone C^1 piecewise-cubic Hermite spline (Fritsch–Carlson slopes:
    weighted harmonic means of neighbouring secants, end slopes = end secants).
    """

    def __init__(self, deflection: ArrayLike, load: ArrayLike, *, parameter: str | None = None):
        try:
            a = np.asarray(deflection, dtype=float).ravel()
            y = np.asarray(load, dtype=float).ravel()
        except (TypeError, ValueError):
            raise LawError("table must hold numbers", parameter=parameter) from None
        if a.size != y.size:
            raise LawError(
                f"table has {a.size} deflections but {y.size} loads", parameter=parameter, value=(a.size, y.size)
            )
        if a.size < 2:
            raise LawError("table needs at least 2 points", parameter=parameter, value=a.size)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(y))):
            raise LawError("table holds NaN or inf", parameter=parameter)
        for name, v in (("deflections", a), ("loads", y)):
            bad = np.flatnonzero(np.diff(v) <= 0)
            if bad.size:
                i = int(bad[0])
                raise NonMonotoneLawError(
                    f"table {name} must be strictly increasing (rows {i} and {i + 1})",
                    parameter=parameter,
                    deflection=a[i + 1],
                    stiffness=float((y[i + 1] - y[i]) / (a[i + 1] - a[i])) if a[i + 1] != a[i] else 0.0,
                )
        self.points = (a.copy(), y.copy())
        self.deflection_range = (float(a[0]), float(a[-1]))
        h = np.diff(a)
        delta = np.diff(y) / h
        d = np.empty_like(a)
        d[0], d[-1] = delta[0], delta[-1]
        if a.size > 2:
            w1 = 2 * h[1:] + h[:-1]
            w2 = h[1:] + 2 * h[:-1]
            d[1:-1] = (w1 + w2) / (w1 / delta[:-1] + w2 / delta[1:])
        coef = np.stack(
            [
                y[:-1],
                d[:-1],
                (3 * delta - 2 * d[:-1] - d[1:]) / h,
                (d[:-1] + d[1:] - 2 * delta) / h**2,
            ],
            axis=1,
        )
        _check_monotone(a, coef, parameter, "TabulatedLaw")
        self.table = _table_from_pieces(a, coef, self.deflection_range)

    def __repr__(self) -> str:
        return f"TabulatedLaw(<{self.points[0].size} points over {self.deflection_range}>)"

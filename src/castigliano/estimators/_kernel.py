"""Compiled core shared by the estimators (one sample, or a loop over samples).

Per sample, with the active contact components ``cols`` and the wrench in scaled units
``w_hat = w / wrench_scale`` (forces in N, moments / length_scale):

1. Known rows ``A w = b`` (base rows, and passive joints): Householder QR of ``A_hat^T``
   (SVD when it is rank-deficient); particular solution ``w_p`` of minimum ``|w_hat|`` and
   orthonormal null-space basis ``N``; ``w_hat = w_p + N z``. Rank < rows flags
   BASE_UNBALANCED if a residual remains.
2. Spring loads ``l = l0 - B z`` with ``l0 = tau_c - G_c^T w_p``, ``B = G_c^T N``.
3. ``method == 1`` (energy): minimize ``Psi(z) = sum_e Psi_e(l_e(z))``; stationarity is the
   compatibility ``B^T a = 0`` with ``f_e(a_e) = l_e``. Fast path: Newton on the pair
   ``(z, a)`` (no inversion of the laws inside the loop)::

       [diag f'(a)  B] [da]     [f(a) - l0 + B z]
       [B^T         0] [dz] = - [B^T a          ]

   whose Schur complement is the Hessian ``H = B^T diag(1/f') B`` of ``Psi(z)``. If it does
   not converge (or diverges) the safeguarded path runs: Newton on ``z`` alone with exact
   inverses ``a(l)`` and a backtracking (Armijo) line search on ``Psi``, globally convergent
   since ``Psi`` is strictly convex. Directions that no spring resolves (Hessian eigenvalue
   <= rank_tol * largest) are left at ``z = 0``: among all energy minimizers, the one of
   minimum ``|w_hat|``. ``method == 0`` (pinv): ``z = 0``.
4. Outputs in SI units: wrench, joint torques, spring loads, deflections, complementary
   energies, residuals, then the centres of pressure (:func:`_contact_sample`).

Interface: :func:`solve_batch` takes each array under its own documented name; the laws as the
plain tuple :meth:`castigliano.laws.LawTable.kernel_args`; the int and float parameters as two
arrays from :func:`kernel_parameters` (``IP_*``, ``FP_*`` indices); and writes a float row per
sample laid out by :class:`OutputLayout` plus an int row (``OUT_*`` columns). Plain arrays and
tuples, not namedtuples or jitclasses: numba pays for each argument on every call, and a
namedtuple costs ~1 µs where a tuple of arrays costs ~0.1-0.3 µs (the streaming step makes one
call per sample). The numerical constants below carry their reasons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from castigliano._flags import (
    BAD_INPUT,
    BASE_UNBALANCED,
    CONSTRAINED,
    CONVERGED,
    COP_BEYOND_MARGIN,
    COP_OUTSIDE_SOLE,
    DETERMINATE,
    IMPLAUSIBLE_WRENCH,
    LINE_SEARCH_FAILED,
    MAX_ITER,
    MEASUREMENT_MISMATCH,
    NO_CONTACT,
    OUT_OF_RANGE,
    RANK_DEFICIENT,
    TENSILE_CONTACT,
)
from castigliano._near_inverse import deflection_near
from castigliano._piecewise import (
    deflection_piece,
    end_slope_hi,
    end_slope_lo,
    energy_piece,
    eval_piece,
    law_deflection,
    law_load,
    law_stiffness,
    law_strain_energy,
    piece_of_deflection,
)
from castigliano.estimators._kinematics import contact_displacement, frame_jacobians
from castigliano.measurement import equivalent_one

METHOD_PINV = 0
METHOD_ENERGY = 1
METHOD_FUSED = 2  #: the energy solution, then the measured SEA deflections fused in (docs/design.md §5)

# -- numerical constants of the solve ----------------------------------------------------------
#: primal-dual Newton converged when the relative constitutive residual max|f(a) - l| / max(|l| + |f' a|)
#: is below this too (a few hundred ulp: the laws are met to round-off, not only compatibility)
LAW_RESIDUAL_TOL = 1e-13
#: spring loads below this fraction of the robot's weight are round-off: the relative convergence
#: tests would be noise over noise there (a quadruped whose clamped feet take the weight)
LOAD_FLOOR_REL = 1e-12
#: a contact force above this many body weights is not a physical estimate (a wrong unit, a spike,
#: a singular pose): IMPLAUSIBLE_WRENCH (running peaks are 2-5 body weights, hard landings ~10)
IMPLAUSIBLE_FORCE_REL = 20.0
#: iteration cap of the primal-dual fast path: it converges quadratically in 2-5 iterations from a
#: good start, and the safeguarded path takes over when it does not
PRIMAL_DUAL_MAX_ITER = 12
#: leave the fast path after this many iterations without a lower merit (diverging or cycling)
PRIMAL_DUAL_MAX_STALLS = 3
#: Armijo sufficient-decrease fraction of the line search (the usual choice, Nocedal & Wright 3.1)
ARMIJO_SLOPE = 1e-4
#: accept an energy rise within this fraction of sum |l a| + |U| (round-off of Psi near the minimum)
ARMIJO_ROUNDOFF = 1e-13
#: step halvings before LINE_SEARCH_FAILED (2^-40 ~ 1e-12 of a Newton step: no descent left)
LINE_SEARCH_MAX_HALVINGS = 40
#: BASE_UNBALANCED when rank-deficient base rows leave a residual above rtol |b| + atol [N, N m]:
#: above round-off of the QR/SVD of well-scaled rows, far below any real imbalance
UNBALANCED_RTOL = 1e-9
UNBALANCED_ATOL = 1e-12
#: [m] a centre of pressure this close to a sole edge counts as inside (round-off of the test)
SOLE_EDGE_TOL = 1e-12
#: a centre of pressure farther outside its sole than this fraction of the sole's size (largest
#: distance between two vertices) is COP_BEYOND_MARGIN, an error (docs/design.md §3)
COP_MARGIN_REL = 0.10

# -- contact kinds and inequality constraints (docs/design.md §6) ---------------------------------
KIND_FLAT = 0  #: full wrench
KIND_POINT = 1  #: a force: the moment components are not unknowns (exactly 0)
KIND_LINE = 2  #: spatial: no moment about the line's axis (an exact row); planar lines are points
#: columns of the per-contact model array ``contact_model (k, CM_N)``
CM_KIND = 0
CM_FRICTION = 1
CM_AXIS = 2  #: 2, 3, 4: the line's unit axis in the contact frame
CM_N_HULL = 5  #: vertices of the sole's convex hull (counter-clockwise, ``sole_hull``); < 3: no CoP constraint
CM_N = 6
#: an inequality is violated when its unit row times ``w_hat`` exceeds this fraction of the weight [N]:
#: far above round-off of the solve, far below any physical force
VIOLATION_TOL_REL = 1e-9
#: solves of the active-set loop per sample (each adds or drops one constraint; 1-3 in practice)
CONSTRAINT_MAX_SOLVES = 16
#: internal return bit of solve_sample: the inequality rows are dependent on the exact rows (the base
#: rows force the violation); never in an output status
_ROWS_DEPENDENT = 1 << 40


@njit(cache=True)
def _loads_state(l0, B, z, laws, l, a, c):  # pragma: no cover - compiled
    """Fill loads, deflections and compliances at ``z``; return (Psi, sum |l a| + |U|)."""
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset = laws
    m, n = B.shape
    psi = 0.0
    mag = 0.0
    for e in range(m):
        s = l0[e]
        for j in range(n):
            s -= B[e, j] * z[j]
        l[e] = s
        ae = law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, s)
        a[e] = ae
        c[e] = 1.0 / law_stiffness(knots, coef, load_at_knots, n_pieces, anchor_offset, e, ae)
        u = law_strain_energy(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, ae)
        psi += s * ae - u
        mag += abs(s * ae) + abs(u)
    return psi, mag


@njit(cache=True, inline="always")
def _compat_residual(B, a, g, gap):  # pragma: no cover - compiled
    """g = B^T a - gap; returns max|g_j| / max_j (sum_e |B_ej a_e| + |gap_j|) (0 when nothing is
    loaded). ``gap`` is the closure gap of exact geometry (zeros: linearized compatibility)."""
    m, n = B.shape
    gmax = 0.0
    smax = 0.0
    for j in range(n):
        s = -gap[j]
        sa = abs(gap[j])
        for e in range(m):
            t = B[e, j] * a[e]
            s += t
            sa += abs(t)
        g[j] = s
        gmax = max(gmax, abs(s))
        smax = max(smax, sa)
    if smax == 0.0:
        return 0.0
    return gmax / smax


@njit(cache=True, inline="always")
def _max_abs(x):  # pragma: no cover - compiled
    out = 0.0
    for i in range(x.shape[0]):
        out = max(out, abs(x[i]))
    return out


@njit(cache=True, inline="always")
def _cholesky_solve(H, rhs, out):  # pragma: no cover - compiled
    """Solve H x = rhs (H symmetric positive definite, overwritten). False if not SPD."""
    n = H.shape[0]
    for j in range(n):
        d = H[j, j]
        for k in range(j):
            d -= H[j, k] * H[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        H[j, j] = d
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s -= H[i, k] * H[j, k]
            H[i, j] = s / d
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            s -= H[i, k] * out[k]
        out[i] = s / H[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= H[k, i] * out[k]
        out[i] = s / H[i, i]
    return True


@njit(cache=True, inline="always")
def _cholesky_apply(L, rhs, out):  # pragma: no cover - compiled
    """Solve ``L L^T x = rhs`` with the factor :func:`_cholesky_solve` leaves in its matrix."""
    n = L.shape[0]
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]


@njit(cache=True, inline="always")
def _hessian(B, c, H):  # pragma: no cover - compiled
    m, n = B.shape
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for e in range(m):
                s += B[e, i] * c[e] * B[e, j]
            H[i, j] = s
            H[j, i] = s


@njit(cache=True)
def _householder_nullspace(Ah, b, rank_tol, wp):  # pragma: no cover - compiled
    """QR of ``Ah^T`` (p x n_r, p >= n_r). Fills the minimum-norm ``wp`` of ``Ah w = b`` and
    returns the orthonormal null-space basis (p x (p - n_r)), or an empty (p x 0) array with
    ``ok = False`` when a pivot is below ``rank_tol`` (the caller then uses the SVD)."""
    return _householder_nullspace_pinv(Ah, b, rank_tol, wp, np.empty((wp.shape[0], 0)))


@njit(cache=True)
def _householder_nullspace_pinv(Ah, b, rank_tol, wp, P):  # pragma: no cover - compiled
    """:func:`_householder_nullspace`, and from the same factorization the first ``P.shape[1]``
    columns of ``Ah^+`` into ``P (p, n)`` (the minimum-norm solutions for the right-hand sides
    ``e_i``: the same substitutions as ``wp``'s, so equal to separate solves to the last bit;
    written only when ``ok``)."""
    n_r, p = Ah.shape
    if p < n_r:  # more rows than unknowns: no null space, and the QR below needs p >= n_r
        return False, np.empty((p, 0))
    R = np.ascontiguousarray(Ah.T)  # (p, n_r), reduced in place to R
    Q = np.eye(p)
    v = np.empty(p)
    rmax = 0.0
    for j in range(n_r):
        nrm = 0.0
        for i in range(j, p):
            nrm += R[i, j] * R[i, j]
        nrm = np.sqrt(nrm)
        alpha = -nrm if R[j, j] >= 0.0 else nrm
        vv = 0.0
        for i in range(j, p):
            v[i] = R[i, j]
        v[j] -= alpha
        for i in range(j, p):
            vv += v[i] * v[i]
        if vv > 0.0:
            for c in range(j, n_r):  # R <- H R
                d = 0.0
                for i in range(j, p):
                    d += v[i] * R[i, c]
                d *= 2.0 / vv
                for i in range(j, p):
                    R[i, c] -= d * v[i]
            for r in range(p):  # Q <- Q H
                d = 0.0
                for i in range(j, p):
                    d += Q[r, i] * v[i]
                d *= 2.0 / vv
                for i in range(j, p):
                    Q[r, i] -= d * v[i]
        rmax = max(rmax, abs(R[j, j]))
    for j in range(n_r):
        if not abs(R[j, j]) > rank_tol * rmax:
            return False, np.empty((p, 0))
    # R^T y = b (forward substitution), wp = Q[:, :n_r] y
    y = np.empty(n_r)
    for i in range(n_r):
        s = b[i]
        for k in range(i):
            s -= R[k, i] * y[k]
        y[i] = s / R[i, i]
    for r in range(p):
        s = 0.0
        for i in range(n_r):
            s += Q[r, i] * y[i]
        wp[r] = s
    for c in range(P.shape[1]):  # R^T y = e_c, P[:, c] = Q[:, :n_r] y
        for i in range(n_r):
            s = 1.0 if i == c else 0.0
            for k in range(i):
                s -= R[k, i] * y[k]
            y[i] = s / R[i, i]
        for r in range(p):
            s = 0.0
            for i in range(n_r):
                s += Q[r, i] * y[i]
            P[r, c] = s
    return True, np.ascontiguousarray(Q[:, n_r:])


@njit(cache=True)
def _primal_dual_newton(l0, B, z, a, laws, tol, max_iter, gap, load_floor):  # pragma: no cover - compiled
    """Newton on (z, a); returns (converged, iterations). ``z``, ``a`` updated in place."""
    knots, coef, load_at_knots, _, n_pieces, anchor_offset = laws
    m, n = B.shape
    r1 = np.empty(m)
    cinv = np.empty(m)
    g = np.empty(n)
    rhs = np.empty(n)
    dz = np.empty(n)
    H = np.empty((n, n))
    best = np.inf
    worse = 0
    for it in range(max_iter + 1):
        lload = 0.0
        lmag = 0.0
        rmax = 0.0
        for e in range(m):
            le = l0[e]
            for j in range(n):
                le -= B[e, j] * z[j]
            k = piece_of_deflection(knots, n_pieces, e, a[e])
            fa, fp = eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, a[e])
            r1[e] = fa - le
            cinv[e] = 1.0 / fp
            lmag = max(lmag, abs(le) + abs(fp * a[e]))
            lload = max(lload, abs(le))
            rmax = max(rmax, abs(r1[e]))
        res = _compat_residual(B, a, g, gap)
        cres = rmax / lmag if lmag > 0.0 else 0.0
        if (res <= tol and cres <= LAW_RESIDUAL_TOL) or lload <= load_floor:  # or the springs carry round-off
            return True, it
        if it == max_iter or not np.isfinite(res + cres):
            return False, it
        merit = res + cres
        if merit < best:
            best = merit
            worse = 0
        else:
            worse += 1
            if worse >= PRIMAL_DUAL_MAX_STALLS:
                return False, it
        _hessian(B, cinv, H)
        for j in range(n):
            s = g[j]
            for e in range(m):
                s -= B[e, j] * cinv[e] * r1[e]
            rhs[j] = s
        if not _cholesky_solve(H, rhs, dz):
            return False, it
        for j in range(n):
            z[j] += dz[j]
        for e in range(m):
            s = r1[e]
            for j in range(n):
                s += B[e, j] * dz[j]
            a[e] -= cinv[e] * s
    return False, max_iter


@njit(cache=True)
def _line_search_newton(l0, B, z, laws, tol, max_iter, gap, load_floor):  # pragma: no cover - compiled
    """Safeguarded Newton on z with exact inverses and an Armijo line search on
    ``Psi(z) + z . gap`` (stationary where ``B^T a = gap``). Returns (status, iterations, residual)."""
    m, n_z = B.shape
    status = 0
    g = np.empty(n_z)
    dz = np.empty(n_z)
    zt = np.empty(n_z)
    l = np.empty(m)
    a = np.empty(m)
    c = np.empty(m)
    lt = np.empty(m)
    at = np.empty(m)
    ct = np.empty(m)
    H = np.empty((n_z, n_z))
    iters = 0
    psi, mag = _loads_state(l0, B, z, laws, l, a, c)
    for k in range(n_z):
        psi += z[k] * gap[k]
    residual = _compat_residual(B, a, g, gap)
    while residual > tol and _max_abs(l) > load_floor and iters < max_iter:
        _hessian(B, c, H)
        if not _cholesky_solve(H, g, dz):  # dz = H^-1 B^T a: the Newton step
            status |= LINE_SEARCH_FAILED
            break
        slope = 0.0
        for k in range(n_z):
            slope -= g[k] * dz[k]  # directional derivative of Psi, < 0
        t = 1.0
        accepted = False
        for _ in range(LINE_SEARCH_MAX_HALVINGS):
            for k in range(n_z):
                zt[k] = z[k] + t * dz[k]
            psi_t, mag_t = _loads_state(l0, B, zt, laws, lt, at, ct)
            for k in range(n_z):
                psi_t += zt[k] * gap[k]
            if psi_t <= psi + ARMIJO_SLOPE * t * slope + ARMIJO_ROUNDOFF * (mag + mag_t):
                accepted = True
                break
            t *= 0.5
        iters += 1
        if not accepted:
            status |= LINE_SEARCH_FAILED
            break
        z[:] = zt
        l[:] = lt
        a[:] = at
        c[:] = ct
        psi = psi_t
        mag = mag_t
        residual = _compat_residual(B, a, g, gap)
    return status, iters, residual


# -- the fused solve (docs/design.md §5, (F1)-(F4)) ------------------------------------------------
#: Newton of the fused solve: stop when the step is below this relative to |z| + 1 N
FUSED_STEP_TOL = 1e-12
#: iteration cap of the fused Newton (it converges in 2-4 from the energy solution)
FUSED_MAX_ITER = 30
#: the chi-square threshold of MEASUREMENT_MISMATCH: the 99.9 % quantile (normal z = 3.090)
CHI2_Z = 3.090
#: a wrench component moves with an unresolved null-space direction when its (unit-vector) entry
#: exceeds this: its posterior std is then infinite
UNRESOLVED_COMPONENT_TOL = 1e-9


@njit(cache=True)
def _fused_residuals(
    l0, B, z, laws, measured, weight, prestress_sigma, gap, r, Jr, a, cinv, curv, l_eval, near
):  # pragma: no cover - compiled
    """Weighted residuals ``r`` (m + n_x,) and their Jacobian ``Jr`` (m + n_x, n_x) at ``z`` (n_x,),
    the loads ``l = l0 - B z``: rows ``e`` the measured deflections (F2) with weights ``weight``
    (``1 / sigma_e``), 0 where ``measured[e]`` is NaN; rows ``m + k``, ``k < n_c = gap.shape[0]``,
    the compatibility prior (F3) along the first ``n_c`` columns of ``B`` (the split); rows
    ``m + k``, ``k >= n_c``, the unit prior ``z_k`` of the base-row corrections (F7). Fills ``a``,
    ``cinv = 1 / f'(a)`` and ``curv = -f''(a) / f'(a)^3``: the Hessian of ``a_e(z)`` is
    ``curv_e B_e B_e^T`` (the laws' curvature, for the Newton step), and ``l_eval`` the loads.
    The laws are inverted from a start (:func:`deflection_near`): with ``near`` the last
    evaluation's ``a + cinv (l - l_eval)`` (first order), else ``a`` as given (the start point's
    deflections). Returns the cost ``|r|^2``."""
    knots, coef, load_at_knots, _strain_energy_at_knots, n_pieces, anchor_offset = laws
    m, n_z = B.shape
    n_c = gap.shape[0]
    cost = 0.0
    for e in range(m):
        le = l0[e]
        for k in range(n_z):
            le -= B[e, k] * z[k]
        guess = a[e] + cinv[e] * (le - l_eval[e]) if near else a[e]
        ae, kp = deflection_near(knots, coef, load_at_knots, n_pieces, anchor_offset, e, le, guess)
        a[e] = ae
        l_eval[e] = le
        if kp < 0 or kp >= n_pieces[e]:  # the straight continuations
            fp = end_slope_lo(knots, coef, n_pieces, anchor_offset, e) if kp < 0 else end_slope_hi(
                knots, coef, n_pieces, anchor_offset, e
            )
            fpp = 0.0
        else:
            t = ae - knots[e, kp + anchor_offset[e, kp]]
            fp = coef[e, kp, 1] + t * (2.0 * coef[e, kp, 2] + 3.0 * coef[e, kp, 3] * t)
            fpp = 2.0 * coef[e, kp, 2] + 6.0 * coef[e, kp, 3] * t
        ce = 1.0 / fp
        cinv[e] = ce
        curv[e] = -fpp * ce * ce * ce
        if np.isnan(measured[e]):
            r[e] = 0.0
            for k in range(n_z):
                Jr[e, k] = 0.0
            continue
        w = weight[e]
        r[e] = (ae - measured[e]) * w
        cost += r[e] * r[e]
        for k in range(n_z):
            Jr[e, k] = -ce * B[e, k] * w  # da_e/dz_k = -B_ek / f'(a_e)
    for k in range(n_c):
        s_ = -gap[k]
        for e in range(m):
            s_ += B[e, k] * a[e]
        r[m + k] = s_ / prestress_sigma
        cost += r[m + k] * r[m + k]
        for j in range(n_z):
            h = 0.0
            for e in range(m):
                h -= B[e, k] * cinv[e] * B[e, j]
            Jr[m + k, j] = h / prestress_sigma
    for k in range(n_c, n_z):
        r[m + k] = z[k]
        cost += z[k] * z[k]
        for j in range(n_z):
            Jr[m + k, j] = 1.0 if j == k else 0.0
    return cost


@njit(cache=True, inline="always")
def _carry_matches(carry, l0, B):  # pragma: no cover - compiled
    """Whether ``carry`` holds an evaluation of the same ``l0``, ``B`` (to the bit)."""
    info, l0_c, B_c = carry[0], carry[1], carry[2]
    m, n_x = B.shape
    if info[0] == 0 or info[1] != n_x or l0_c.shape[0] != m or B_c.shape[1] < n_x:
        return False
    for e in range(m):
        if l0_c[e] != l0[e]:
            return False
        for k in range(n_x):
            if B_c[e, k] != B[e, k]:
                return False
    return True


@njit(cache=True, inline="always")
def _carry_store(carry, l0, B, x, r, Jr, a, cinv, curv, l_eval):  # pragma: no cover - compiled
    info, l0_c, B_c, x_c, r_c, Jr_c, a_c, cinv_c, curv_c, l_c = carry[:10]
    m, n_x = B.shape
    if B_c.shape[1] < n_x or l0_c.shape[0] != m:
        info[0] = 0
        return
    for e in range(m):
        l0_c[e] = l0[e]
        a_c[e] = a[e]
        cinv_c[e] = cinv[e]
        curv_c[e] = curv[e]
        l_c[e] = l_eval[e]
        for k in range(n_x):
            B_c[e, k] = B[e, k]
    for k in range(n_x):
        x_c[k] = x[k]
    for q in range(m + n_x):
        r_c[q] = r[q]
        for k in range(n_x):
            Jr_c[q, k] = Jr[q, k]
    info[0] = 1
    info[1] = n_x


@njit(cache=True, inline="always")
def _carry_restart(carry, B, z, measured, prestress_sigma, gap, r, Jr, a, cinv, curv, l_eval):  # pragma: no cover
    """Load the carried evaluation into ``z, r, Jr, a, cinv, curv``, the prior rows (F3) for this
    ``gap``, and return the cost as :func:`_fused_residuals` sums it (the same order: bit for bit
    what it returns at that point)."""
    x_c, r_c, Jr_c, a_c, cinv_c, curv_c, l_c = carry[3], carry[4], carry[5], carry[6], carry[7], carry[8], carry[9]
    m, n_z = B.shape
    n_c = gap.shape[0]
    for k in range(n_z):
        z[k] = x_c[k]
    cost = 0.0
    for e in range(m):
        a[e] = a_c[e]
        cinv[e] = cinv_c[e]
        curv[e] = curv_c[e]
        l_eval[e] = l_c[e]
        r[e] = r_c[e]
        for k in range(n_z):
            Jr[e, k] = Jr_c[e, k]
        if not np.isnan(measured[e]):
            cost += r[e] * r[e]
    for k in range(n_c):
        s_ = -gap[k]
        for e in range(m):
            s_ += B[e, k] * a[e]
        r[m + k] = s_ / prestress_sigma
        cost += r[m + k] * r[m + k]
        for j in range(n_z):
            Jr[m + k, j] = Jr_c[m + k, j]
    for k in range(n_c, n_z):
        r[m + k] = z[k]
        cost += z[k] * z[k]
        for j in range(n_z):
            Jr[m + k, j] = Jr_c[m + k, j]
    return cost


@njit(cache=True, inline="always")
def _normal_matrix(Jr, H):  # pragma: no cover - compiled
    """``H = Jr^T Jr`` (the Gauss-Newton matrix)."""
    n_q, n_x = Jr.shape
    for i in range(n_x):
        for j in range(i + 1):
            h = 0.0
            for q in range(n_q):
                h += Jr[q, i] * Jr[q, j]
            H[i, j] = h
            H[j, i] = h


@njit(cache=True)
def _fused_newton(l0, B, z, laws, measured, weight, prestress_sigma, gap, cov, newton, a, carry):  # pragma: no cover
    """Minimize the fused cost (F4) ``|r(z)|^2`` over ``z`` from its current value (the energy
    solution, or the previous sample's) with step halving on the cost; ``cov (n_z, n_z)``: the
    posterior covariance ``(Jr^T Jr)^-1`` at the result (Laplace, F5) as its lower Cholesky factor
    ``L`` of ``Jr^T Jr`` (``Sigma = L^-T L^-1``; all inf when ``Jr^T Jr`` is singular). Returns (converged,
    iterations, cost). Leaves in ``a (m,)`` the deflections of the last evaluation (at the result,
    or a round-off step before it).

    ``newton``: the step solves the exact Hessian of the cost, ``Jr^T Jr + sum_q r_q grad^2 r_q``
    (quadratic convergence; the second-order term from the laws' curvature: with ``s_e = w_e r_e
    + sum_{k < n_c} B_ek r_{m+k} / sigma_c``, ``sum_e s_e curv_e B_e B_e^T``), falling back to the
    Gauss-Newton matrix ``Jr^T Jr`` where that Hessian is not positive definite (far from the
    minimum). It stops when a step is below ``FUSED_STEP_TOL`` relative to ``|z| + 1``, taking that
    step without evaluating the residuals again (quadratic convergence: what it moves is round-off);
    that test first solves with the last step's factorization (the gradient is new, the Hessian one
    step old: a simplified Newton step, which differs from the exact one by the Hessian's change
    over that step times a round-off step), building and factorizing the new Hessian only when it
    fails;
    warm-started at 1 kHz that is 2 Newton solves and 2 residual evaluations per solve (the closure
    iterations after a sample's first move the gap by more than the tolerance). Without ``newton``: Gauss-Newton throughout,
    stopping after a step below the tolerance (linear convergence, at a rate set by the residuals
    times the curvature: ~5 iterations at 1 kHz; the earlier solver, kept as the tests' reference).

    ``carry = (info, l0, B, x, r, Jr, a, cinv, curv, l_eval, work, work_sample)`` (``info = (valid,
    n_x)``, the arrays sized for the most unknowns, ``work`` one buffer for this function's work
    arrays, ``work_sample`` one for :func:`solve_sample`'s; :func:`solve_batch` allocates it): the last evaluation of the previous call,
    kept for the next (``info[0] = 0``: none).
    When that call solved the same problem up to the gap — the same ``l0`` and ``B`` to the bit
    (the next closure iteration of a sample; the caller clears it between samples) — this solve
    starts where that one last evaluated, from its residuals: only the prior rows (F3) depend on
    the gap, and they are recomputed (no law inversion). The start then differs from the caller's
    ``z`` by the previous solve's last, round-off step."""
    m, n_z = B.shape
    n_c = gap.shape[0]
    # work arrays: views of the carry's buffers (no allocation per call)
    buf = carry[10]
    n_q = m + n_z
    r = buf[:n_q]
    Jr = buf[n_q : n_q + n_q * n_z].reshape((n_q, n_z))
    o = n_q + n_q * n_z
    H = buf[o : o + n_z * n_z].reshape((n_z, n_z))
    o += n_z * n_z
    cinv, curv, l_eval = buf[o : o + m], buf[o + m : o + 2 * m], buf[o + 2 * m : o + 3 * m]
    o += 3 * m
    g, dz, zt = buf[o : o + n_z], buf[o + n_z : o + 2 * n_z], buf[o + 2 * n_z : o + 3 * n_z]
    o += 3 * n_z
    z_eval, zero = buf[o : o + n_z], buf[o + n_z : o + 2 * n_z]
    # ^ z_eval: where the residuals were last evaluated (for the carry)
    # the residuals are evaluated at one place below, the matrices built and factorized at one place
    # (each copy of that code would be read from memory on each sample: docs/design.md §5, *Speed*);
    # ev: the evaluation pending, 0 none, 1 the start z (the laws inverted from the deflections in
    # a, the start point's), 2 the line search's trial zt, 3 z again after a failed line search
    ev = 1
    cost = 0.0
    if _carry_matches(carry, l0, B):
        cost = _carry_restart(carry, B, z, measured, prestress_sigma, gap, r, Jr, a, cinv, curv, l_eval)
        z_eval[:] = z
        ev = 0
    converged = False
    iters = 0
    have_factor = False  # H holds the Cholesky factor of the last step's matrix
    t = 1.0
    halvings = 0
    while True:
        if ev != 0:
            pt = zt if ev == 2 else z
            cost_t = _fused_residuals(
                l0, B, pt, laws, measured, weight, prestress_sigma, gap, r, Jr, a, cinv, curv, l_eval, ev != 1
            )
            z_eval[:] = pt
            if ev == 2:  # the line search
                if not cost_t <= cost * (1.0 + 1e-12) + 1e-300:
                    t *= 0.5
                    halvings += 1
                    if halvings == LINE_SEARCH_MAX_HALVINGS:  # no descent: back to z
                        ev = 3
                    else:
                        for k in range(n_z):
                            zt[k] = z[k] + t * dz[k]
                    continue
                ev = 0
                step = 0.0
                size = 1.0
                for k in range(n_z):
                    step = max(step, abs(zt[k] - z[k]))
                    size = max(size, abs(zt[k]))
                    z[k] = zt[k]
                cost = cost_t
                if step <= FUSED_STEP_TOL * size:
                    converged = True
                    break
            else:
                cost = cost_t
                if ev == 3:
                    break
                ev = 0
        if iters == FUSED_MAX_ITER:
            break
        iters += 1
        for i in range(n_z):
            s_ = 0.0
            for q in range(m + n_z):
                s_ -= Jr[q, i] * r[q]
            g[i] = s_
        if newton and have_factor:  # the convergence test on the last factorization (see the docstring)
            _cholesky_apply(H, g, dz)
            step = 0.0
            size = 1.0
            for k in range(n_z):
                step = max(step, abs(dz[k]))
                size = max(size, abs(z[k] + dz[k]))
            if step <= FUSED_STEP_TOL * size:
                for k in range(n_z):
                    z[k] += dz[k]
                converged = True
                break
        solved = False
        for attempt in range(2):  # newton: the exact Hessian, then (not positive definite) Jr^T Jr
            _normal_matrix(Jr, H)
            if newton and attempt == 0:
                for e in range(m):
                    se = r[e] * weight[e] if not np.isnan(measured[e]) else 0.0
                    for k in range(n_c):
                        se += B[e, k] * r[m + k] / prestress_sigma
                    se *= curv[e]
                    if se != 0.0:
                        for i in range(n_z):
                            for j in range(i + 1):
                                H[i, j] += se * B[e, i] * B[e, j]
                for i in range(n_z):
                    for j in range(i):
                        H[j, i] = H[i, j]
            solved = _cholesky_solve(H, g, dz)
            if solved or not newton:
                break
        if not solved:
            break
        have_factor = True
        step = 0.0
        size = 1.0
        for k in range(n_z):
            step = max(step, abs(dz[k]))
            size = max(size, abs(z[k] + dz[k]))
        if newton and step <= FUSED_STEP_TOL * size:  # converged: this last step is round-off, and
            for k in range(n_z):  # the residuals at z stand for z + dz (the covariance, F5)
                z[k] += dz[k]
            converged = True
            break
        t = 1.0
        halvings = 0
        for k in range(n_z):
            zt[k] = z[k] + dz[k]
        ev = 2
    _carry_store(carry, l0, B, z_eval, r, Jr, a, cinv, curv, l_eval)
    # posterior covariance at z (Jr is current: the last evaluation was at z), as its Cholesky
    # factor L (Sigma = L^-T L^-1): the stds are |L^-1 v| (_fused_outputs), no inverse formed
    _normal_matrix(Jr, H)
    zero[:] = 0.0
    if not _cholesky_solve(H, zero, dz):
        cov[:, :] = np.inf
        return False, iters, cost
    for i in range(n_z):
        for j in range(n_z):
            cov[i, j] = H[i, j] if j <= i else 0.0
    return converged, iters, cost


@njit(cache=True, inline="always")
def _quadratic_forms(V, n, cov, factor, Y, out):  # pragma: no cover - compiled
    """``out[r] = v_r^T Sigma v_r`` for each row ``v_r`` of ``V`` over its first ``n`` entries: with
    ``factor``, ``cov`` holds the Cholesky factor ``L`` of ``Sigma^-1`` and the form is
    ``|L^-1 v_r|^2`` (the forward substitutions of all rows side by side, ``Y`` their work rows; for
    each row the operations of one substitution, in its order); else ``cov`` is ``Sigma``."""
    R = V.shape[0]
    for q in range(R):
        out[q] = 0.0
    if factor:
        for i in range(n):
            d = cov[i, i]
            for q in range(R):
                s_ = V[q, i]
                for k in range(i):
                    s_ -= cov[i, k] * Y[q, k]
                y = s_ / d
                Y[q, i] = y
                out[q] += y * y
    else:
        for q in range(R):
            o = 0.0
            for k in range(n):
                for c in range(n):
                    o += V[q, k] * cov[k, c] * V[q, c]
            out[q] = o


@njit(cache=True)
def _fused_outputs(
    wp, N, B, cov, cols, wrench_scale, measured, chi2_variance, spring_load, deflection,
    wrench_std_out, load_std_out, stats_out, N_unresolved, prior_chi2,
):  # pragma: no cover - compiled
    """Standard deviations of the wrench components (F5) and spring loads from ``cov``, the
    posterior's Cholesky factor (:func:`_fused_newton`; all inf: singular), and the
    chi-square ``stats_out = (chi2, dof)`` of the measurements at the final deflections (each
    normalized by ``chi2_variance``, its variance plus its joint row's dynamics variance in
    deflection units, F6: :func:`_sample_variances`)
    plus the priors' part of the cost ``prior_chi2`` (as many prior rows as unknowns: dof = the
    number of measurements); returns MEASUREMENT_MISMATCH
    when chi2 exceeds its 99.9 % quantile (Wilson-Hilferty) or is not finite. Components that an
    unresolved direction ``N_unresolved (p, n_u)`` moves (RANK_DEFICIENT) get an infinite std."""
    p = cols.shape[0]
    m, n_z = B.shape
    factor = True  # cov holds the factor L of (F4)'s Jr^T Jr: v^T Sigma v = |L^-1 v|^2
    for k in range(n_z):
        if not np.isfinite(cov[k, k]):
            factor = False  # singular: inf, as the quadratic form below has it
    R = max(p, m)
    Y = np.empty((R, n_z))
    forms = np.empty(R)
    for i in range(wrench_std_out.shape[0]):
        wrench_std_out[i] = 0.0
    _quadratic_forms(N, n_z, cov, factor, Y, forms)
    for j in range(p):
        wrench_std_out[cols[j]] = np.sqrt(max(forms[j], 0.0)) * wrench_scale[cols[j]]
        for k in range(N_unresolved.shape[1]):
            if abs(N_unresolved[j, k]) > UNRESOLVED_COMPONENT_TOL:  # no information along it
                wrench_std_out[cols[j]] = np.inf
    _quadratic_forms(B, n_z, cov, factor, Y, forms)
    for e in range(m):
        load_std_out[e] = np.sqrt(max(forms[e], 0.0))
    chi2 = prior_chi2
    dof = 0
    for e in range(m):
        if np.isnan(measured[e]):
            continue
        d = deflection[e] - measured[e]
        chi2 += d * d / chi2_variance[e]
        dof += 1
    stats_out[0] = chi2
    stats_out[1] = dof
    if dof > 0 and not np.isfinite(chi2):
        return MEASUREMENT_MISMATCH
    if dof > 0:
        h = 2.0 / (9.0 * dof)
        if chi2 > dof * (1.0 - h + CHI2_Z * np.sqrt(h)) ** 3:
            return MEASUREMENT_MISMATCH
    return 0


@njit(cache=True)
def _any_finite(x):  # pragma: no cover - compiled
    for v in x:
        if np.isfinite(v):
            return True
    return False


@njit(cache=True)
def _base_row_inverse(Ah, n_base, rank_tol, P):  # pragma: no cover - compiled
    """``P (p, n_base)``: the minimum-norm wrench change (scaled) that moves base row ``i`` of the
    known rows ``Ah w = b`` by one unit and the other known rows not at all (the columns of
    ``Ah^+`` of the base rows). False when the known rows are rank deficient. The solve takes
    them from its own QR (:func:`_householder_nullspace_pinv`); this is the tests' reference."""
    n_r, p = Ah.shape
    e_i = np.zeros(n_r)
    col = np.empty(p)
    for i in range(n_base):
        e_i[:] = 0.0
        e_i[i] = 1.0
        ok, _ = _householder_nullspace(Ah, e_i, rank_tol, col)
        if not ok:
            return False
        for j in range(p):
            P[j, i] = col[j]
    return True


#: rows of the fused estimator's per-sample measurement array ``(S, N_MEAS_ROWS, m)`` (solve_batch)
MEAS_DEFLECTION = 0  #: [rad | m] measured deflection, low-passed like the kinematics (NaN: none)
MEAS_VARIANCE = 1  #: [rad² | m²] its variance on top of the encoders' (damping, friction)
MEAS_DYNAMICS_VARIANCE = 2  #: [N² m² | N²] variance of the joint row's dynamics ``(M q̈ + h)_e`` (F6)
MEAS_FULL_BAND = 3  #: [rad | m] the deflection measured at full bandwidth, whose load ``f(a)`` updates the load (F6; NaN: no update)
MEAS_JOINT_VELOCITY = 4  #: [rad/s | m/s] q̇ of the element's joint, for its friction (read with IP_RAW_MEASUREMENTS)
N_MEAS_ROWS = 5
#: rows of ``measurement_model (MM_N, m)``: the encoders' variance [rad² | m²], the laws' relative load
#: uncertainty [-], then the losses (:func:`castigliano.measurement.loss_table`, transposed)
MM_ENCODER_VARIANCE = 0
MM_LAW_SIGMA = 1
MM_LOSSES = 2
MM_N = 6


@njit(cache=True)
def _fuse_loads(
    laws, deflection_range, element_index, dynamics_variance, measured_load, load_variance,
    spring_load, joint_torque, deflection, energy, load_std, innovation,
):  # pragma: no cover - compiled
    """(F6) The load of each measured element from its two sources, given the split: the equations
    of motion's ``l_e`` (variance ``load_std² + dynamics_variance``: the split's and the dynamics
    terms') and the full-bandwidth measurement (``load_variance``), combined by their precisions;
    deflection, complementary energy and std follow. ``innovation (m,)``: ``l_meas − l_e`` before
    the update (NaN: not measured). Returns OUT_OF_RANGE if a new deflection leaves its law's range."""
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset = laws
    status = 0
    for e in range(spring_load.shape[0]):
        lm = measured_load[e]
        vd = dynamics_variance[e]
        innovation[e] = lm - spring_load[e]  # NaN when not measured
        if not (np.isfinite(lm) and vd > 0.0):
            continue
        prior = load_std[e] * load_std[e] + vd
        gain = prior / (prior + load_variance[e])
        le = spring_load[e] + gain * (lm - spring_load[e])
        ae, k = deflection_near(knots, coef, load_at_knots, n_pieces, anchor_offset, e, le, deflection[e])
        spring_load[e] = le
        joint_torque[element_index[e]] = le
        deflection[e] = ae
        u = energy_piece(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, k, ae)
        energy[e] = le * ae - u
        load_std[e] = np.sqrt((1.0 - gain) * prior)
        if ae < deflection_range[e, 0] or ae > deflection_range[e, 1]:
            status |= OUT_OF_RANGE
    return status


@njit(cache=True)
def solve_sample(
    jacobian,
    tau_dyn,
    n_base,
    passive_index,
    cols,
    wrench_scale,
    element_index,
    laws,
    deflection_range,
    method,
    tol,
    max_iter,
    rank_tol,
    wrench_start,
    deflection_start,
    use_start,
    closure_gap,
    gap_work,
    wrench_out,
    joint_torque_out,
    spring_load_out,
    deflection_out,
    energy_out,
    fusion_in,
    prestress_sigma,
    fused_newton,
    fusion_out,
    load_floor,
    rows,
    n_ineq,
):  # pragma: no cover - compiled
    """Solve one sample (steps 1-4 of the module docstring).

    Args:
        jacobian: ``(m_w, nv)`` stacked contact Jacobians ``J`` (all contacts, active or not).
        tau_dyn: ``(nv,)`` dynamic torque ``M qdd + h``; the first ``n_base`` rows are the base's.
        n_base: number of base rows.
        passive_index: ``(n_p,)`` joints (after the base) with zero torque: known rows too.
        cols: ``(p,)`` rows of ``jacobian`` of the active contact components.
        wrench_scale: ``(m_w,)`` unit of each wrench component in the solve (``w_hat = w / scale``).
        element_index: ``(m,)`` joint (after the base) of each compliant element.
        laws: the plain tuple of :meth:`castigliano.laws.LawTable.kernel_args` (law ``e`` of element ``e``).
        deflection_range: ``(m, 2)`` declared deflection range of each law (OUT_OF_RANGE outside).
        method: METHOD_PINV, METHOD_ENERGY or METHOD_FUSED.
        tol: tolerance on the compatibility residual; max_iter: Newton iteration cap.
        rank_tol: relative threshold of the rank decisions (base rows, energy Hessian).
        wrench_start: ``(m_w,)`` [N, N m], deflection_start: ``(m,)``: start point when ``use_start``.
        closure_gap: ``(m_w,)`` contact closure gap ``c`` of exact geometry (compatibility
            ``J u = c`` instead of ``J u = 0``, docs/design.md); an empty array means no gap.
        gap_work: ``(>= m_w,)`` work space for the gap in null-space coordinates.
        wrench_out ``(m_w,)`` [N, N m], joint_torque_out ``(n_j,)``, spring_load_out ``(m,)``,
            deflection_out ``(m,)``, energy_out ``(m,)`` [J]: outputs in SI units, overwritten.
        fusion_in: ``(measured, variance, law_sigma, dynamics_variance, measured_load,
            load_variance, innovation, base_sigma, base_correction)`` of METHOD_FUSED: the first
            seven ``(m,)``, then ``(n_base,)`` twice (F7: the base rows' prior std, and their
            corrections [N, N m] — read as the warm start, NaN: none, and written; ``innovation``
            is written too): the measured deflections [rad | m]
            (NaN: not measured), their variance (encoders, losses), the laws' relative load
            uncertainty (F2); the joint rows' dynamics variance and
            the full-bandwidth measured loads with their variance (F6); prestress_sigma [m]: the
            compatibility prior's scale (F3); fused_newton: the fused solve's step
            (True: Newton on the exact Hessian; False: Gauss-Newton, :func:`_fused_newton`).
        fusion_out: ``(wrench_std (m_w,), load_std (m,), stats (2,) = (chi2, dof))``, written by
            METHOD_FUSED (NaN otherwise).
        load_floor: [N, N m] spring loads below this are round-off (FP_LOAD_FLOOR): compatibility
            has nothing to decide and the sample converges (the relative residuals would be noise
            over noise, e.g. a quadruped whose clamped feet take the weight).
        rows: ``(n_c, m_w)`` extra exact rows ``rows w_hat = 0`` (line contacts, active
            inequalities; docs/design.md §6), appended to the known rows; ``(0, m_w)``: none.
        n_ineq: how many of them (the last ones) are inequalities: if the rows together are
            rank-deficient the call returns ``_ROWS_DEPENDENT`` at once (the caller drops the last).

    Returns (status, iterations, compatibility residual, equilibrium residual, null-space dim,
    unresolved dim).
    """
    knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset = laws
    n_p = passive_index.shape[0]
    n_c = rows.shape[0]
    n_r = n_base + n_p + n_c
    m = element_index.shape[0]
    n_j = tau_dyn.shape[0] - n_base
    p = cols.shape[0]
    status = 0
    # -- 1. known rows: particular solution and null space -------------------------------
    Ah = np.empty((n_r, p))
    b = np.empty(n_r)
    for i in range(n_r - n_c):
        row = i if i < n_base else n_base + passive_index[i - n_base]
        b[i] = tau_dyn[row]
        for j in range(p):
            Ah[i, j] = jacobian[cols[j], row] * wrench_scale[cols[j]]
    for i in range(n_c):  # extra exact rows, already in scaled units
        b[n_r - n_c + i] = 0.0
        for j in range(p):
            Ah[n_r - n_c + i, j] = rows[i, cols[j]]
    wp = np.zeros(p)
    rank = n_r
    ok = False
    N = np.empty((p, 0))
    # (F7) the base-row columns of the known rows' pseudo-inverse, from the same QR: only for
    # full-rank rows with at least as many unknowns (an overdetermined sample, e.g. one point
    # foot of a spatial robot, has no such columns: its base rows stay as the least squares left them)
    base_sigma = fusion_in[7]
    want_p = (
        method == METHOD_FUSED and base_sigma.shape[0] > 0 and n_base > 0 and p >= n_r and _any_finite(fusion_in[0])
    )
    P = np.empty((p, n_base if want_p else 0))
    if p >= n_r and n_r > 0:
        ok, N = _householder_nullspace_pinv(Ah, b, rank_tol, wp, P)
    if not ok and n_ineq > 0:  # an inequality the exact rows cannot take (they force the violation)
        return _ROWS_DEPENDENT, 0, 0.0, 0.0, 0, 0
    if not ok:
        for j in range(p):
            wp[j] = 0.0
        rank = 0
        if p == 0:
            status |= NO_CONTACT
        else:
            U, s, Vt = np.linalg.svd(Ah, True)
            smax = s[0] if s.size > 0 else 0.0
            for i in range(s.size):
                if s[i] > rank_tol * smax and s[i] > 0.0:
                    rank += 1
            for i in range(rank):
                proj = 0.0
                for r in range(n_r):
                    proj += U[r, i] * b[r]
                proj /= s[i]
                for j in range(p):
                    wp[j] += proj * Vt[i, j]
            N = np.ascontiguousarray(Vt[rank:, :].T)
    n_z = N.shape[1]
    eq_res = 0.0
    for i in range(n_r):
        r_ = -b[i]
        for j in range(p):
            r_ += Ah[i, j] * wp[j]
        eq_res += r_ * r_
    eq_res = np.sqrt(eq_res)
    bnorm = np.sqrt(np.sum(b * b))
    if rank < n_r and eq_res > UNBALANCED_RTOL * bnorm + UNBALANCED_ATOL:
        status |= BASE_UNBALANCED
    # -- 2. spring loads as affine functions of z ---------------------------------------
    l0 = np.empty(m)
    B = np.zeros((m, n_z))
    for e in range(m):
        s_ = tau_dyn[n_base + element_index[e]]
        for j in range(p):
            gje = jacobian[cols[j], n_base + element_index[e]] * wrench_scale[cols[j]]
            s_ -= gje * wp[j]
            for k in range(n_z):
                B[e, k] += gje * N[j, k]
        l0[e] = s_
    z = np.zeros(n_z)
    iters = 0
    residual = 0.0
    n_unres = 0
    have_a = False
    a = np.empty(m)
    gap = gap_work[:n_z]
    gap[:] = 0.0
    N_unresolved = np.empty((p, 0))
    if n_z == 0:
        status |= DETERMINATE
    elif method == METHOD_ENERGY or method == METHOD_FUSED:
        # -- rank of the energy in null-space directions (compliance at the start loads) --
        c0 = np.empty(m)
        for e in range(m):
            if use_start:
                a_e = deflection_start[e]
            else:
                a_e = law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, l0[e])
            c0[e] = 1.0 / law_stiffness(knots, coef, load_at_knots, n_pieces, anchor_offset, e, a_e)
        H = np.empty((n_z, n_z))
        _hessian(B, c0, H)
        hmax = 0.0
        for i in range(n_z):
            hmax = max(hmax, H[i, i])
        Hc = H.copy()
        tmp = np.zeros(n_z)
        full = hmax > 0.0 and _cholesky_solve(Hc, np.zeros(n_z), tmp)
        if full:
            for i in range(n_z):
                if not Hc[i, i] * Hc[i, i] > rank_tol * hmax:
                    full = False
        if not full:
            lam, V = np.linalg.eigh(H)
            lmax = lam[-1] if lam.size > 0 else 0.0
            keep = 0
            for i in range(n_z):
                if lam[i] > rank_tol * lmax and lam[i] > 0.0:
                    keep += 1
            if keep < n_z:
                status |= RANK_DEFICIENT
                n_unres = n_z - keep
                Vr = np.ascontiguousarray(V[:, n_z - keep :])
                N_unresolved = np.ascontiguousarray(N @ np.ascontiguousarray(V[:, : n_z - keep]))
                N = np.ascontiguousarray(N @ Vr)
                B = np.ascontiguousarray(B @ Vr)
                n_z = keep
                z = np.zeros(n_z)
                gap = gap_work[:n_z]
        if closure_gap.shape[0] > 0:  # closure gap in null-space coordinates: N^T (wrench_scale * c)
            for k in range(n_z):
                s_ = 0.0
                for j in range(p):
                    s_ += N[j, k] * wrench_scale[cols[j]] * closure_gap[cols[j]]
                gap[k] = s_
        # -- 3. start point: the previous sample's wrench and deflections, or exact inverses -
        if use_start:
            for k in range(n_z):
                s_ = 0.0
                for j in range(p):
                    s_ += N[j, k] * (wrench_start[cols[j]] / wrench_scale[cols[j]] - wp[j])
                z[k] = s_
            for e in range(m):
                a[e] = deflection_start[e]
        else:
            for e in range(m):
                le = l0[e]
                for k in range(n_z):
                    le -= B[e, k] * z[k]
                a[e] = law_deflection(knots, coef, load_at_knots, n_pieces, anchor_offset, e, le)
        # the fused solve starts from the energy solution, or when warm from the previous fused
        # solution: then the energy solution would go unused, and is not computed
        if not (method == METHOD_FUSED and use_start):
            z_start = z.copy()
            converged, iters = _primal_dual_newton(
                l0, B, z, a, laws, tol, min(max_iter, PRIMAL_DUAL_MAX_ITER), gap, load_floor
            )
            if converged:
                have_a = True
            else:  # safeguarded path from the start point
                z[:] = z_start
                st, it2, residual = _line_search_newton(l0, B, z, laws, tol, max_iter, gap, load_floor)
                status |= st
                iters += it2
                if residual > tol and _max_abs(l0) > load_floor and not st & LINE_SEARCH_FAILED:
                    status |= MAX_ITER
    fused_ok = True
    Nx = N  # the wrench's directions of the fused unknowns: the split, then the base corrections (F7)
    x = z
    Bx = B
    if method == METHOD_FUSED:
        measured, _, _, _, _, _, _, base_sigma, base_correction, weight, _, carry = fusion_in
        # the previous solve's base corrections (the last sample, or this sample's last closure
        # iteration): with the warm start they start this Newton, as its wrench does
        warm_d = use_start
        for i in range(base_correction.shape[0]):
            if not np.isfinite(base_correction[i]):
                warm_d = False
        n_b = n_base if want_p and ok else 0  # P was filled by the QR of step 1
        n_x = n_z + n_b
        # Nx, Bx, x, the posterior factor and d_prev: views of the carry's second buffer (no allocation)
        buf = carry[11]
        Nx_ = buf[: p * n_x].reshape((p, n_x))
        o = p * n_x
        Bx_ = buf[o : o + m * n_x].reshape((m, n_x))
        o += m * n_x
        cov_ = buf[o : o + n_x * n_x].reshape((n_x, n_x))
        o += n_x * n_x
        x_ = buf[o : o + n_x]
        d_prev = buf[o + n_x : o + n_x + base_correction.shape[0]]
        d_prev[:] = base_correction
        base_correction[:] = np.nan
        if n_z > 0 or n_b > 0:  # from the energy solution: fuse the measured deflections
            Nx = Nx_
            Bx = Bx_
            x = x_
            x[:] = 0.0
            for k in range(n_z):
                x[k] = z[k]
                for j in range(p):
                    Nx[j, k] = N[j, k]
                for e in range(m):
                    Bx[e, k] = B[e, k]
            for i in range(n_b):  # a correction d_i of base row i, in units of its prior std
                for j in range(p):
                    Nx[j, n_z + i] = P[j, i] * base_sigma[i]
                for e in range(m):
                    s_ = 0.0
                    for j in range(p):
                        s_ += jacobian[cols[j], n_base + element_index[e]] * wrench_scale[cols[j]] * Nx[j, n_z + i]
                    Bx[e, n_z + i] = s_  # l = l0 - Bx x, as for the split
            if use_start:  # warm start: the previous fused solution, projected on this sample's unknowns
                if warm_d and n_b > 0:
                    for i in range(n_b):
                        x[n_z + i] = d_prev[i] / base_sigma[i]
                for k in range(n_z):  # N orthonormal: z = N^T (w_prev - w_p - P sigma_b d)
                    s_ = 0.0
                    for j in range(p):
                        r_ = wrench_start[cols[j]] / wrench_scale[cols[j]] - wp[j]
                        for i in range(n_b):
                            r_ -= Nx[j, n_z + i] * x[n_z + i]
                        s_ += N[j, k] * r_
                    x[k] = s_
            cov = cov_  # written by _fused_newton
            # weight: 1 / sigma_e of each measured deflection (F2), per sample (solve_batch)
            fused_ok, it3, _ = _fused_newton(
                l0, Bx, x, laws, measured, weight, prestress_sigma, gap, cov, fused_newton, a, carry
            )
            iters += it3
            have_a = fused_newton  # a = a(x) (to a round-off step): the outputs polish it, no inverse
            for i in range(n_b):
                base_correction[i] = x[n_z + i] * base_sigma[i]
        else:
            cov = np.zeros((0, 0))
    else:
        cov = np.zeros((n_z, n_z))
    # -- 4. outputs in SI units ---------------------------------------------------------
    for i in range(wrench_out.shape[0]):
        wrench_out[i] = 0.0
    for j in range(p):
        s_ = wp[j]
        for k in range(x.shape[0]):
            s_ += Nx[j, k] * x[k]
        wrench_out[cols[j]] = s_ * wrench_scale[cols[j]]
    for i in range(n_j):
        s_ = tau_dyn[n_base + i]
        for j in range(p):
            s_ -= jacobian[cols[j], n_base + i] * wrench_out[cols[j]]
        joint_torque_out[i] = s_
    for e in range(m):
        le = joint_torque_out[element_index[e]]
        if have_a:  # one Newton correction of the converged deflection: exact to round-off
            k = piece_of_deflection(knots, n_pieces, e, a[e])
            fa, fp = eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, a[e])
            ae = a[e] + (le - fa) / fp
            k = piece_of_deflection(knots, n_pieces, e, ae)
        else:
            ae, k = deflection_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, le)
        spring_load_out[e] = le
        deflection_out[e] = ae
        u = energy_piece(knots, coef, load_at_knots, strain_energy_at_knots, n_pieces, anchor_offset, e, k, ae)
        energy_out[e] = le * ae - u
        if ae < deflection_range[e, 0] or ae > deflection_range[e, 1]:
            status |= OUT_OF_RANGE
    if method == METHOD_ENERGY and n_z > 0:
        g = np.empty(n_z)
        residual = _compat_residual(B, deflection_out, g, gap)
        if residual <= tol or _max_abs(spring_load_out) <= load_floor:  # round-off loads: nothing to decide
            status |= CONVERGED
        elif not status & (MAX_ITER | LINE_SEARCH_FAILED):
            status |= MAX_ITER
    wrench_std_out, load_std_out, stats_out = fusion_out
    if method == METHOD_FUSED:
        measured, _, _, dynamics_variance, measured_load, load_variance, innovation, _, _, _, chi2_variance, _ = (
            fusion_in
        )
        prior_chi2 = 0.0  # the priors' rows of the fused cost at the solution (F3, F7)
        for k in range(n_z, x.shape[0]):
            prior_chi2 += x[k] * x[k]
        if x.shape[0] > 0:
            for k in range(n_z):
                s_ = -gap[k]
                for e in range(m):
                    s_ += B[e, k] * deflection_out[e]
                prior_chi2 += (s_ / prestress_sigma) ** 2
        status |= _fused_outputs(
            wp, Nx, Bx, cov, cols, wrench_scale, measured, chi2_variance, spring_load_out, deflection_out,
            wrench_std_out, load_std_out, stats_out, N_unresolved, prior_chi2,
        )  # fmt: skip
        if n_z > 0:
            g = np.empty(n_z)
            residual = _compat_residual(B, deflection_out, g, gap)  # what the measurements left of (F3)
            if fused_ok:
                status |= CONVERGED
            elif not status & (MAX_ITER | LINE_SEARCH_FAILED):
                status |= MAX_ITER
        elif x.shape[0] > 0 and not fused_ok:  # the base corrections alone (determinate split)
            status |= MAX_ITER
        status |= _fuse_loads(
            laws, deflection_range, element_index, dynamics_variance, measured_load, load_variance,
            spring_load_out, joint_torque_out, deflection_out, energy_out, load_std_out, innovation,
        )  # fmt: skip
    else:
        wrench_std_out[:] = np.nan
        load_std_out[:] = np.nan
        stats_out[:] = np.nan
    return status, iters, residual, eq_res, n_z + n_unres, n_unres


# -- parameters of solve_batch: two small arrays, built by kernel_parameters() -----------------
IP_N_BASE = 0  #: base rows of the dynamics (3 planar, 6 spatial)
IP_WRENCH_DIM = 1  #: components of one contact wrench
IP_METHOD = 2  #: METHOD_PINV or METHOD_ENERGY
IP_MAX_ITER = 3  #: Newton iteration cap
IP_WARM_START = 4  #: 1: a sample starts from the previous one when the contact set is unchanged
IP_USE_START = 5  #: 1: the first sample starts from ``start`` (streaming)
IP_FZ = 6  #: index of Fz in a contact wrench
IP_MY = 7  #: index of My
IP_MX = 8  #: index of Mx, -1 if the wrench has none (planar)
IP_GEOMETRY_EXACT = 9  #: 1: exact compatibility (closure fixed point, docs/design.md (G1)-(G3)); 0: linearized
IP_GEOMETRY_MAX_ITER = 10  #: cap of the closure fixed-point iterations per sample
GAP_HISTORY = 3  #: closure gaps of past samples kept for the next sample's start (quadratic extrapolation; docs/design.md (G3))
IP_KINEMATICS = 11  #: 1: fill the contact Jacobians and poses from ``configuration`` first (streaming)
IP_CONSTRAINTS = 12  #: 1: enforce the contact inequalities when violated (active set, docs/design.md §6)
IP_SOFT_BASE = 13  #: 1: METHOD_FUSED corrects the base rows within their prior std (F7)
IP_FUSED_NEWTON = 14  #: 1: the fused solve steps on the exact Hessian (Newton); 0: Gauss-Newton (the reference)
IP_FUSED_CARRY = 15  #: 1: a closure iteration's fused solve starts from the last one's evaluation; 0: afresh (the reference)
#: 1: ``MEAS_DEFLECTION`` holds raw deflections, turned into their equivalents with the losses
#: (``MEAS_JOINT_VELOCITY``, ``measurement_model[MM_LOSSES:]``) in place, ``MEAS_VARIANCE`` written
#: (the stream; an inf deflection makes the sample BAD_INPUT); 2: and copied into
#: ``MEAS_FULL_BAND``; 0: the rows are the equivalents already
IP_RAW_MEASUREMENTS = 16
N_INT_PARAMS = 17
FP_TOL = 0  #: tolerance on the compatibility residual
FP_RANK_TOL = 1  #: relative threshold of the rank decisions
FP_MIN_NORMAL_FORCE = 2  #: [N] below this Fz a contact has no centre of pressure
FP_GEOMETRY_TOL = 3  #: [m, rad] the closure fixed point stops when the gap changes by less than this
FP_PRESTRESS_SIGMA = 4  #: [m] scale of the compatibility prior of the fused solve (F3)
FP_LOAD_FLOOR = 5  #: [N, N m] spring loads below this are round-off (LOAD_FLOOR_REL x the weight)
FP_MAX_FORCE = 6  #: [N] a contact force above this is implausible (IMPLAUSIBLE_FORCE_REL x the weight)
FP_DYNAMICS_ALPHA = 7  #: [-] per-sample weight of the running innovation variance of the fused loads (F6)
FP_VIOLATION_TOL = 8  #: [N] a contact inequality is violated beyond this (VIOLATION_TOL_REL x the weight)
FP_BASE_SIGMA_FLOOR = 9  #: [N, N m] floor of the base rows' prior std (F7)
N_FLOAT_PARAMS = 10


def kernel_parameters(
    *,
    n_base: int,
    wrench_dim: int,
    method: int,
    max_iter: int,
    warm_start: bool,
    use_start: bool,
    i_fz: int,
    i_my: int,
    i_mx: int,
    tol: float,
    rank_tol: float,
    min_normal_force: float,
    geometry_exact: bool = False,
    geometry_max_iter: int = 25,
    geometry_tol: float = 1e-9,
    kinematics: bool = False,
    prestress_sigma: float = 1e-3,
    load_floor: float = 0.0,
    max_force: float = np.inf,
    dynamics_alpha: float = 0.005,
    constraints: bool = False,
    violation_tol: float = 0.0,
    soft_base: bool = False,
    base_sigma_floor: float = 0.0,
    fused_newton: bool = True,
    fused_carry: bool = True,
    raw_measurements: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(int_params, float_params)`` of :func:`solve_batch` (the ``IP_*`` and ``FP_*`` entries)."""
    ints = np.zeros(N_INT_PARAMS, dtype=np.int64)
    ints[IP_N_BASE] = n_base
    ints[IP_WRENCH_DIM] = wrench_dim
    ints[IP_METHOD] = method
    ints[IP_MAX_ITER] = max_iter
    ints[IP_WARM_START] = warm_start
    ints[IP_USE_START] = use_start
    ints[IP_FZ] = i_fz
    ints[IP_MY] = i_my
    ints[IP_MX] = i_mx
    ints[IP_GEOMETRY_EXACT] = geometry_exact
    ints[IP_GEOMETRY_MAX_ITER] = geometry_max_iter
    ints[IP_KINEMATICS] = kinematics
    ints[IP_CONSTRAINTS] = constraints
    ints[IP_SOFT_BASE] = soft_base
    ints[IP_FUSED_NEWTON] = fused_newton
    ints[IP_FUSED_CARRY] = fused_carry
    ints[IP_RAW_MEASUREMENTS] = raw_measurements
    floats = np.zeros(N_FLOAT_PARAMS)
    floats[FP_TOL] = tol
    floats[FP_RANK_TOL] = rank_tol
    floats[FP_MIN_NORMAL_FORCE] = min_normal_force
    floats[FP_GEOMETRY_TOL] = geometry_tol
    floats[FP_PRESTRESS_SIGMA] = prestress_sigma
    floats[FP_LOAD_FLOOR] = load_floor
    floats[FP_MAX_FORCE] = max_force
    floats[FP_DYNAMICS_ALPHA] = dynamics_alpha
    floats[FP_VIOLATION_TOL] = violation_tol
    floats[FP_BASE_SIGMA_FLOOR] = base_sigma_floor
    return ints, floats


# -- outputs of solve_batch: a float row and an int row per sample -----------------------------
OUT_STATUS = 0  #: int outputs: Status flags,
OUT_ITERATIONS = 1  #: Newton iterations,
OUT_NULL_DIM = 2  #: statically indeterminate directions,
OUT_UNRESOLVED_DIM = 3  #: of those, the ones no spring resolves,
OUT_GEOMETRY_ITERATIONS = 4  #: closure fixed-point iterations (exact geometry; 0 linearized)
N_INT_OUTPUTS = 5


@dataclass(frozen=True)
class OutputLayout:
    """Where :func:`solve_batch` writes the float outputs of a sample in its row of
    ``values (S, n_values)`` (the int outputs are the ``OUT_*`` columns of ``counts``). Built once
    per estimator; the kernel takes :attr:`offsets`, :meth:`views` names the results."""

    n_wrench: int  #: contact wrench components, all contacts (m_w)
    n_joints: int  #: joints after the base (n_j)
    n_elements: int  #: compliant elements (m)

    @property
    def wrench(self) -> slice:  # [N, N m], (m_w,)
        return slice(0, self.n_wrench)

    @property
    def joint_torque(self) -> slice:  # [N m | N], (n_j,)
        return slice(self.wrench.stop, self.wrench.stop + self.n_joints)

    @property
    def spring_load(self) -> slice:  # [N m | N], (m,)
        return slice(self.joint_torque.stop, self.joint_torque.stop + self.n_elements)

    @property
    def deflection(self) -> slice:  # [rad | m], (m,)
        return slice(self.spring_load.stop, self.spring_load.stop + self.n_elements)

    @property
    def complementary_energy(self) -> slice:  # [J], (m,)
        return slice(self.deflection.stop, self.deflection.stop + self.n_elements)

    @property
    def compatibility_residual(self) -> int:
        return self.complementary_energy.stop

    @property
    def equilibrium_residual(self) -> int:  # [N, N m]
        return self.compatibility_residual + 1

    @property
    def wrench_std(self) -> slice:  # [N, N m], (m_w,): fused only, NaN otherwise
        return slice(self.equilibrium_residual + 1, self.equilibrium_residual + 1 + self.n_wrench)

    @property
    def spring_load_std(self) -> slice:  # [N m | N], (m,)
        return slice(self.wrench_std.stop, self.wrench_std.stop + self.n_elements)

    @property
    def chi2(self) -> int:  # the measurements' chi-square and its degrees of freedom (fused)
        return self.spring_load_std.stop

    @property
    def n_values(self) -> int:
        return self.chi2 + 2

    @property
    def offsets(self) -> tuple[int, int, int, int, int, int, int, int, int, int]:
        """Start columns of (wrench, joint_torque, spring_load, deflection, complementary_energy,
        compatibility_residual, equilibrium_residual, wrench_std, spring_load_std, chi2): the
        ``offsets`` argument of the kernel."""
        return (
            self.wrench.start,
            self.joint_torque.start,
            self.spring_load.start,
            self.deflection.start,
            self.complementary_energy.start,
            self.compatibility_residual,
            self.equilibrium_residual,
            self.wrench_std.start,
            self.spring_load_std.start,
            self.chi2,
        )

    def views(self, values: np.ndarray, counts: np.ndarray) -> dict[str, np.ndarray]:
        """Named views of the outputs, keyed by :class:`~castigliano.results.Estimate` field; for a
        batch ``values (S, n_values)``, ``counts (S, N_INT_OUTPUTS)`` or one sample's rows (then the
        scalars are 0-d views, overwritten by the next solve into the same rows)."""
        return {
            "wrench": values[..., self.wrench],
            "joint_torque": values[..., self.joint_torque],
            "spring_load": values[..., self.spring_load],
            "deflection": values[..., self.deflection],
            "complementary_energy": values[..., self.complementary_energy],
            "compatibility_residual": values[..., self.compatibility_residual],
            "equilibrium_residual": values[..., self.equilibrium_residual],
            "wrench_std": values[..., self.wrench_std],
            "spring_load_std": values[..., self.spring_load_std],
            "chi2": values[..., self.chi2],
            "chi2_dof": values[..., self.chi2 + 1],
            "status": counts[..., OUT_STATUS],
            "iterations": counts[..., OUT_ITERATIONS],
            "null_space_dim": counts[..., OUT_NULL_DIM],
            "unresolved_dim": counts[..., OUT_UNRESOLVED_DIM],
        }


@njit(cache=True)
def active_columns(active, dim):  # pragma: no cover - compiled
    """Wrench components (rows of the stacked contact Jacobian) of the active contacts."""
    n = 0
    for c in range(active.shape[0]):
        if active[c]:
            n += dim
    cols = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(active.shape[0]):
        if active[c]:
            for d in range(dim):
                cols[k] = c * dim + d
                k += 1
    return cols



# -- contact kinds and the active set of contact inequalities (docs/design.md §6) ------------------
@njit(cache=True)
def kept_columns(active, dim, contact_model):  # pragma: no cover - compiled
    """Wrench components (rows of the stacked contact Jacobian) that are unknowns: those of the
    active contacts, without the moments of point contacts (they are exactly 0)."""
    n_force = 2 if dim == 3 else 3
    n = 0
    for c in range(active.shape[0]):
        if active[c]:
            n += n_force if contact_model[c, CM_KIND] == KIND_POINT else dim
    cols = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(active.shape[0]):
        if active[c]:
            nd = n_force if contact_model[c, CM_KIND] == KIND_POINT else dim
            for d in range(nd):
                cols[k] = c * dim + d
                k += 1
    return cols


@njit(cache=True)
def _kind_rows(active, dim, contact_model, rotation_contact_to_world, out):  # pragma: no cover - compiled
    """The exact rows of the contact kinds into ``out`` (scaled units): a spatial line contact's
    moment about its axis ``(R_c axis) . M = 0``. Returns their number."""
    n = 0
    if dim != 6:
        return 0
    for c in range(active.shape[0]):
        if active[c] and contact_model[c, CM_KIND] == KIND_LINE:
            out[n, :] = 0.0
            for i in range(3):
                s_ = 0.0
                for j in range(3):
                    s_ += rotation_contact_to_world[c, i, j] * contact_model[c, CM_AXIS + j]
                out[n, c * dim + 3 + i] = s_
            n += 1
    return n


@njit(cache=True)
def _candidate_rows(
    active, dim, i_fz, i_my, i_mx, contact_model, rotation_contact_to_world, sole_hull, wrench_scale, cand, block
):  # pragma: no cover - compiled
    """The contact inequalities ``g . w_hat <= 0`` of the active contacts, unit rows in scaled
    units, into ``cand``: per contact the unilateral ``-Fz <= 0`` (``block[i] = contact``: when
    active the whole contact is released, all its components 0), the friction pyramid ``+-F_t -
    mu Fz <= 0`` along the world x (and y) axes (``block = -1``), and for a sole the CoP in its
    convex hull, one row per edge ``v1 -> v2`` (counter-clockwise): ``Fz cross(v2 - v1, cop - v1)
    >= 0`` with the CoP offset in the contact frame ``(R^T (-My, Mx))_xy / Fz``, linear in
    ``(Fz, Mx, My)``. Returns their number."""
    n_force = 2 if dim == 3 else 3
    n = 0
    for c in range(active.shape[0]):
        if not active[c]:
            continue
        o = c * dim
        cand[n, :] = 0.0
        cand[n, o + i_fz] = -1.0
        block[n] = c
        n += 1
        mu = contact_model[c, CM_FRICTION]
        nrm = np.sqrt(1.0 + mu * mu)
        for d in range(n_force):
            if d == i_fz:
                continue
            for sgn in (1.0, -1.0):
                cand[n, :] = 0.0
                cand[n, o + d] = sgn / nrm
                cand[n, o + i_fz] = -mu / nrm
                block[n] = -1
                n += 1
        nh = int(contact_model[c, CM_N_HULL])
        if contact_model[c, CM_KIND] == KIND_POINT or nh < 3:
            continue
        R = rotation_contact_to_world[c]
        ls = wrench_scale[o + i_my]
        for e in range(nh):
            x1 = sole_hull[c, e, 0]
            y1 = sole_hull[c, e, 1]
            ex = sole_hull[c, (e + 1) % nh, 0] - x1
            ey = sole_hull[c, (e + 1) % nh, 1] - y1
            g_fz = ex * y1 - ey * x1  # g = -(ex (Ly - y1 Fz) - ey (Lx - x1 Fz)), L = Fz * local CoP offset
            g_my = (ex * R[0, 1] - ey * R[0, 0]) * ls
            g_mx = -(ex * R[1, 1] - ey * R[1, 0]) * ls if i_mx >= 0 else 0.0
            nrm = np.sqrt(g_fz * g_fz + g_my * g_my + g_mx * g_mx)
            if not nrm > 0.0:
                continue
            cand[n, :] = 0.0
            cand[n, o + i_fz] = g_fz / nrm
            cand[n, o + i_my] = g_my / nrm
            if i_mx >= 0:
                cand[n, o + i_mx] = g_mx / nrm
            block[n] = -1
            n += 1
    return n


@njit(cache=True)
def _violation(row, wrench, wrench_scale):  # pragma: no cover - compiled
    s_ = 0.0
    for j in range(row.shape[0]):
        if row[j] != 0.0:
            s_ += row[j] * wrench[j] / wrench_scale[j]
    return s_


@njit(cache=True)
def _assemble_rows(rows_eq, n_eq, cand, block, in_set, n_cand, dim, contact_model, out):  # pragma: no cover
    """Exact rows of a working set into ``out``: the kind rows, then per active inequality its row
    (a released contact: a unit row per unknown component). Returns (rows, inequality rows)."""
    n_force = 2 if dim == 3 else 3
    n = 0
    for r in range(n_eq):
        out[n, :] = rows_eq[r]
        n += 1
    for i in range(n_cand):
        if not in_set[i]:
            continue
        c = block[i]
        if c >= 0:
            nd = n_force if contact_model[c, CM_KIND] == KIND_POINT else dim
            for d in range(nd):
                out[n, :] = 0.0
                out[n, c * dim + d] = 1.0
                n += 1
        else:
            out[n, :] = cand[i]
            n += 1
    return n, n - n_eq


@njit(cache=True)
def _save_outputs(src, dst):  # pragma: no cover - compiled
    for i in range(len(src)):
        dst[i][:] = src[i]


@njit(cache=True)
def _solve_constrained(
    jacobian, tau_dyn, n_base, passive_index, cols, wrench_scale, element_index, laws, deflection_range, method,
    tol, max_iter, rank_tol, wrench_start, deflection_start, use_start, closure_gap, gap_work, wrench_out,
    joint_torque_out, spring_load_out, deflection_out, energy_out, fusion_in, prestress_sigma, fused_newton,
    fusion_out, load_floor, rows_eq, n_eq, cand, block, n_cand, constrain, viol_tol, dim, contact_model, rows_out, in_set,
):  # pragma: no cover - compiled
    """:func:`solve_sample` with the exact rows of the contact kinds, and the contact inequalities
    by a primal active set (docs/design.md §6): solve; while an inequality is violated (by more than
    ``viol_tol`` [N]), make the most violated one an exact row and re-solve;
    after each addition, drop an earlier constraint if the solution without it satisfies it (its
    multiplier has the wrong sign: exact for a convex energy). An inequality the exact rows cannot take
    (they force the violation) is left out (then TENSILE_CONTACT / COP_OUTSIDE_SOLE report it). The
    exact rows of the result are left in ``rows_out``. Returns solve_sample's tuple and the number of
    rows; ``CONSTRAINED`` in the status when an inequality is active."""
    n_rows = n_eq
    for r in range(n_eq):
        rows_out[r, :] = rows_eq[r]
    res = solve_sample(
        jacobian, tau_dyn, n_base, passive_index, cols, wrench_scale, element_index, laws, deflection_range,
        method, tol, max_iter, rank_tol, wrench_start, deflection_start, use_start, closure_gap, gap_work,
        wrench_out, joint_torque_out, spring_load_out, deflection_out, energy_out, fusion_in, prestress_sigma,
        fused_newton, fusion_out, load_floor, rows_out[:n_eq], 0,
    )  # fmt: skip
    if not constrain or n_cand == 0:
        return res, n_rows
    # feasible (the common case): nothing else runs
    worst = -1
    for i in range(n_cand):
        if _violation(cand[i], wrench_out, wrench_scale) > viol_tol:
            worst = i
            break
    if worst < 0:
        return res, n_rows
    wrench_std_out, load_std_out, stats_out = fusion_out
    outs = (wrench_out, joint_torque_out, spring_load_out, deflection_out, energy_out, wrench_std_out,
            load_std_out, stats_out)  # fmt: skip
    saved = (wrench_out.copy(), joint_torque_out.copy(), spring_load_out.copy(), deflection_out.copy(),
             energy_out.copy(), wrench_std_out.copy(), load_std_out.copy(), stats_out.copy())  # fmt: skip
    blocked = np.zeros(n_cand, dtype=np.bool_)
    in_set[:n_cand] = False
    iters = res[1]
    solves = 1
    while solves < CONSTRAINT_MAX_SOLVES:
        best = -1
        best_v = viol_tol
        for i in range(n_cand):
            if in_set[i] or blocked[i]:
                continue
            v = _violation(cand[i], wrench_out, wrench_scale)
            if not v > viol_tol:
                continue
            if v > best_v:  # the most violated row first (a release first missed optima: design.md §6)
                best, best_v = i, v
        if best < 0:
            break
        _save_outputs(outs, saved)
        saved_res = res
        in_set[best] = True
        n_rows, n_in = _assemble_rows(rows_eq, n_eq, cand, block, in_set, n_cand, dim, contact_model, rows_out)
        res = solve_sample(
            jacobian, tau_dyn, n_base, passive_index, cols, wrench_scale, element_index, laws, deflection_range,
            method, tol, max_iter, rank_tol, wrench_start, deflection_start, use_start, closure_gap, gap_work,
            wrench_out, joint_torque_out, spring_load_out, deflection_out, energy_out, fusion_in, prestress_sigma,
            fused_newton, fusion_out, load_floor, rows_out[:n_rows], n_in,
        )  # fmt: skip
        solves += 1
        if res[0] & _ROWS_DEPENDENT:  # the exact rows force this violation: leave it (flagged later)
            in_set[best] = False
            blocked[best] = True
            _save_outputs(saved, outs)
            res = saved_res
            continue
        iters += res[1]
        # drop test: an earlier constraint that the solution without it satisfies has the wrong sign
        for j in range(n_cand):
            if j == best or not in_set[j] or solves >= CONSTRAINT_MAX_SOLVES:
                continue
            _save_outputs(outs, saved)
            saved_res = res
            in_set[j] = False
            n_rows, n_in = _assemble_rows(rows_eq, n_eq, cand, block, in_set, n_cand, dim, contact_model, rows_out)
            res = solve_sample(
                jacobian, tau_dyn, n_base, passive_index, cols, wrench_scale, element_index, laws,
                deflection_range, method, tol, max_iter, rank_tol, wrench_start, deflection_start, use_start,
                closure_gap, gap_work, wrench_out, joint_torque_out, spring_load_out, deflection_out, energy_out,
                fusion_in, prestress_sigma, fused_newton, fusion_out, load_floor, rows_out[:n_rows], n_in,
            )  # fmt: skip
            solves += 1
            if not res[0] & _ROWS_DEPENDENT and not _violation(cand[j], wrench_out, wrench_scale) > viol_tol:
                iters += res[1]
                break  # dropped; the outer loop checks the rest again
            in_set[j] = True
            _save_outputs(saved, outs)
            res = saved_res
    n_rows, n_in = _assemble_rows(rows_eq, n_eq, cand, block, in_set, n_cand, dim, contact_model, rows_out)
    status = res[0]
    if n_in > 0:
        status |= CONSTRAINED
    return (status, iters, res[2], res[3], res[4], res[5]), n_rows


@njit(cache=True)
def _extrapolate_gap(history, out):  # pragma: no cover - compiled
    """The start of a sample's closure from the gaps of the last samples, ``history`` ``(GAP_HISTORY,
    m_w)``, the latest first: the polynomial through the ``n`` leading rows that are wholly finite (a
    row with a NaN ends what is known), ``sum_k (-1)^k C(n, k + 1) c_{t-1-k}`` — quadratic
    ``3 c_{t-1} - 3 c_{t-2} + c_{t-3}`` with three, linear ``2 c_{t-1} - c_{t-2}``, the last gap, or 0."""
    n = 0
    while n < history.shape[0] and _finite_row(history[n]):
        n += 1
    for j in range(out.shape[0]):
        out[j] = 0.0
    binom = 1.0  # C(n, k + 1), from C(n, 1) = n
    for k in range(n):
        binom = n if k == 0 else binom * (n - k) / (k + 1)
        sign = 1.0 if k % 2 == 0 else -1.0
        for j in range(out.shape[0]):
            out[j] += sign * binom * history[k, j]


@njit(cache=True)
def _finite_row(row):  # pragma: no cover - compiled
    """Whether every entry of ``row`` is finite (no temporary array: once or twice a sample)."""
    for j in range(row.shape[0]):
        if not np.isfinite(row[j]):
            return False
    return True


@njit(cache=True)
def _push_gap(history, gap):  # pragma: no cover - compiled
    """``gap`` becomes the latest of ``history`` (the oldest drops out)."""
    for r in range(history.shape[0] - 1, 0, -1):
        history[r, :] = history[r - 1]
    history[0, :] = gap


@njit(cache=True)
def _closure_gap(
    jacobian,
    cols,
    n_base,
    passive_index,
    element_index,
    deflection,
    gap,
    configuration,
    tree,
    contact_frames,
    contact_position,
    rotation_contact_to_world,
    wrench_rows,
    gap_out,
    work,
    rows,
    wrench_scale,
):  # pragma: no cover - compiled
    """The next closure gap of exact geometry, ``c' = J u - r(u)`` (docs/design.md (G3)).

    ``u`` (tangent, ``nv``): the deflections ``a`` on the compliant joints, and on the free
    coordinates (base, passive joints) the least-squares solution of ``J_free d = c - J_c a``
    (exactly solvable after the solve with gap ``c``); ``r(u)`` the displacement of the active
    contact frames at ``q_m = q (+) u`` from their pose at ``q`` (compiled forward kinematics,
    rows ``wrench_rows`` of ``[dp; log3(R_m R^T)]``). Writes ``gap_out`` on the active
    components ``cols`` (0 elsewhere) and returns ``max |c' - c|`` over them.
    ``work = (u (nv,), normal (n_f, n_f), rhs (n_f,), step (n_f,), disp (k, 6), q_work (nq,), oMi)``.

    With extra exact rows ``rows (n_c, m_w)`` (line contacts, active inequalities: §6) the contacts
    are free along what those rows release: ``d`` solves ``P S (J_free d - (c - J_c a)) = 0`` in the
    least-squares sense, ``P`` the projector on the null space of the rows (in scaled units).
    """
    u, normal, rhs, step, disp, q_work, oMi = work
    nv = jacobian.shape[1]
    p = cols.shape[0]
    n_f = n_base + passive_index.shape[0]
    m = element_index.shape[0]
    dim = wrench_rows.shape[0]
    for v in range(nv):
        u[v] = 0.0
    for e in range(m):
        u[n_base + element_index[e]] = deflection[e]
    if rows.shape[0] > 0:
        if not _released_step(jacobian, cols, n_base, passive_index, gap, u, rows, wrench_scale, step):
            return np.inf
        for i in range(n_f):
            u[i if i < n_base else n_base + passive_index[i - n_base]] = step[i]
        return _gap_update(
            tree, configuration, u, contact_frames, contact_position, rotation_contact_to_world, disp, q_work, oMi,
            jacobian, cols, dim, wrench_rows, gap, gap_out,
        )  # fmt: skip
    # normal equations of J_free d = c - J u (J_free: a few well-scaled columns, full rank in contact)
    for i in range(n_f):
        ci = i if i < n_base else n_base + passive_index[i - n_base]
        s_ = 0.0
        for j in range(p):
            r_ = gap[cols[j]]
            for v in range(nv):
                r_ -= jacobian[cols[j], v] * u[v]
            s_ += jacobian[cols[j], ci] * r_
        rhs[i] = s_
        for k in range(i + 1):
            ck = k if k < n_base else n_base + passive_index[k - n_base]
            s_ = 0.0
            for j in range(p):
                s_ += jacobian[cols[j], ci] * jacobian[cols[j], ck]
            normal[i, k] = s_
            normal[k, i] = s_
    if not _cholesky_solve(normal, rhs, step):
        return np.inf  # the free coordinates cannot move the contacts: no closure step
    for i in range(n_f):
        u[i if i < n_base else n_base + passive_index[i - n_base]] = step[i]
    return _gap_update(
        tree, configuration, u, contact_frames, contact_position, rotation_contact_to_world, disp, q_work, oMi,
        jacobian, cols, dim, wrench_rows, gap, gap_out,
    )  # fmt: skip


@njit(cache=True)
def _released_step(jacobian, cols, n_base, passive_index, gap, u, rows, wrench_scale, step):  # pragma: no cover
    """Free displacements ``d`` of :func:`_closure_gap` with released contact directions: the
    least-squares solution of ``P S J_free d = P S (c - J u)`` (``u`` holds the deflections)."""
    p = cols.shape[0]
    n_f = n_base + passive_index.shape[0]
    nv = jacobian.shape[1]
    n_c = rows.shape[0]
    Cp = np.empty((n_c, p))
    for r in range(n_c):
        for j in range(p):
            Cp[r, j] = rows[r, cols[j]]
    P = np.eye(p) - np.linalg.pinv(Cp) @ Cp
    M = np.empty((p, n_f))
    y = np.empty(p)
    for j in range(p):
        sc = wrench_scale[cols[j]]
        r_ = gap[cols[j]]
        for v in range(nv):
            r_ -= jacobian[cols[j], v] * u[v]
        y[j] = sc * r_
        for i in range(n_f):
            ci = i if i < n_base else n_base + passive_index[i - n_base]
            M[j, i] = sc * jacobian[cols[j], ci]
    M = P @ M
    y = P @ y
    sol = np.linalg.lstsq(M, y)[0]
    for i in range(n_f):
        step[i] = sol[i]
    return np.all(np.isfinite(sol))


@njit(cache=True)
def _gap_update(
    tree, configuration, u, contact_frames, contact_position, rotation_contact_to_world, disp, q_work, oMi,
    jacobian, cols, dim, wrench_rows, gap, gap_out,
):  # pragma: no cover - compiled
    """``gap_out = J u - r(u)`` on the active components; returns ``max |gap_out - gap|``."""
    nv = jacobian.shape[1]
    p = cols.shape[0]
    contact_displacement(
        tree, configuration, u, contact_frames, contact_position, rotation_contact_to_world, disp, q_work, oMi
    )
    change = 0.0
    for j in range(gap_out.shape[0]):
        gap_out[j] = 0.0
    for j in range(p):
        c = cols[j] // dim
        d = cols[j] - c * dim
        s_ = -disp[c, wrench_rows[d]]
        for v in range(nv):
            s_ += jacobian[cols[j], v] * u[v]
        gap_out[cols[j]] = s_
        change = max(change, abs(s_ - gap[cols[j]]))
    return change


@njit(cache=True)
def _sample_variances(
    laws, meas, variance_encoder, law_sigma, dynamics_state, variance, load_variance, dynamics_variance, measured_load,
    weight, chi2_variance,
):  # pragma: no cover - compiled
    """Per-sample variances of the fused solve from ``meas (N_MEAS_ROWS, m)``: ``load_variance``
    of each full-bandwidth measured load (F6: encoders and losses through ``f'``, and the law's
    ``sigma_law l``), ``dynamics_variance`` of each joint row's dynamics (given, or the running
    innovation variance ``dynamics_state[1]`` less the measurement's), and ``variance`` of each
    measured deflection for the split (F2: encoders + losses; the dynamics variance is left out of
    the split's weights — docs/design.md (F6) says why);
    ``measured_load`` the loads ``f(a)`` of the full-band deflections (NaN: none). And of each
    measured deflection ``weight = 1 / sigma_e`` of the split (F2: ``variance`` and the law's
    uncertainty turned into a deflection at the measurement, ``sigma_law f(a_m) / f'(a_m)``; fixed during
    the solve) and
    ``chi2_variance``, that variance plus the dynamics variance in deflection units (F6: the
    innovation carries both); 0 and NaN where not measured. One evaluation of the law at the
    measurement serves them all (and the full band's load when it is the same deflection)."""
    knots, coef, load_at_knots, _, n_pieces, anchor_offset = laws
    for e in range(variance.shape[0]):
        own = variance_encoder[e] + meas[MEAS_VARIANCE, e]
        variance[e] = own
        load_variance[e] = 0.0
        dynamics_variance[e] = 0.0
        measured_load[e] = np.nan
        am = meas[MEAS_DEFLECTION, e]
        af = meas[MEAS_FULL_BAND, e]
        if np.isnan(am):
            weight[e] = 0.0
            chi2_variance[e] = np.nan
            continue
        k = piece_of_deflection(knots, n_pieces, e, am)
        fa, fp = eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, k, am)
        if np.isfinite(am) and np.isfinite(af):
            lm = fa if af == am else law_load(knots, coef, load_at_knots, n_pieces, anchor_offset, e, af)  # the batch's
            measured_load[e] = lm
            load_variance[e] = own * fp * fp + (law_sigma[e] * lm) ** 2
            vd = meas[MEAS_DYNAMICS_VARIANCE, e]
            if np.isnan(vd):  # adaptive: what the innovations show beyond the measurement's own variance
                vd = dynamics_state[1, e] - load_variance[e] if np.isfinite(dynamics_state[1, e]) else 0.0
            dynamics_variance[e] = max(vd, 0.0)
        law = law_sigma[e] * fa / fp  # (F2) the law's uncertainty as a deflection, from the same evaluation
        v = own + law * law
        weight[e] = 1.0 / np.sqrt(v)
        if dynamics_variance[e] > 0.0:
            v += dynamics_variance[e] / (fp * fp)
        chi2_variance[e] = v


@njit(cache=True)
def solve_batch(
    jacobian,
    tau_dyn,
    passive_index,
    active,
    wrench_scale,
    element_index,
    laws,
    deflection_range,
    int_params,
    float_params,
    start,
    configuration,
    tree,
    contact_frames,
    wrench_rows,
    gap_state,
    measured_deflection,
    measurement_model,
    dynamics_state,
    base_scale,
    contact_position,
    rotation_contact_to_world,
    sole_vertices,
    n_sole_vertices,
    contact_model,
    sole_hull,
    offsets,
    values,
    counts,
    cop,
    cop_inside_sole,
):  # pragma: no cover - compiled
    """Loop :func:`solve_sample` and :func:`_contact_sample` over ``S`` samples.

    Args:
        jacobian: ``(S, m_w, nv)`` stacked contact Jacobians (world axes, at the contact points).
        tau_dyn: ``(S, nv)`` dynamic torques ``M qdd + h``.
        passive_index: ``(n_p,)`` passive joints (known rows, zero torque), after the base.
        active: ``(S, k)`` contacts in contact.
        wrench_scale: ``(m_w,)`` unit of each wrench component in the solve.
        element_index: ``(m,)`` joint of each compliant element, after the base.
        laws: the plain tuple of :meth:`castigliano.laws.LawTable.kernel_args`.
        deflection_range: ``(m, 2)`` declared deflection range of each law.
        int_params, float_params: from :func:`kernel_parameters`.
        start: ``(m_w + m,)`` ``[wrench, deflection]`` start point of the first sample (with
            ``IP_USE_START``); overwritten with the last sample's solution (streaming).
        configuration: ``(S, nq)`` link-side configurations ``q`` (read with ``IP_GEOMETRY_EXACT``;
            ``(0, nq)`` otherwise).
        tree: :attr:`castigliano.kinematics.KinematicTree.arrays` of the model, its frames the
            contacts ``contact_frames (k,)``; wrench_rows: ``(d,)`` rows of ``[dp; dtheta]`` kept
            per contact (``model.wrench_rows``).
        measured_deflection: ``(S, N_MEAS_ROWS, m)`` of METHOD_FUSED, rows ``MEAS_*``: the
            measured deflections [rad | m] (NaN where an element has no measurement), their
            per-sample variance on top of the encoders' (damping, friction: docs/design.md (F2)),
            the joint rows' dynamics variance and the full-bandwidth deflections (F6), the joints'
            velocities (the losses' input with ``IP_RAW_MEASUREMENTS``: the stream's raw
            deflections, turned into their equivalents in place); ``(0, N_MEAS_ROWS, m)``: none.
            measurement_model: ``(MM_N, m)`` the encoder variance [rad² | m²], the laws' relative
            load uncertainty [-] and the losses (``MM_*`` rows). dynamics_state: the
            running statistics, ``(2, m + n_base)``, overwritten (streaming): columns
            ``< m`` the mean [N m | N] and variance about it of the measured loads' innovations
            (F6; NaN before the first; the variance is used where ``MEAS_DYNAMICS_VARIANCE`` is
            NaN); columns ``m + r`` the last correction of base row ``r`` (the next solve's warm
            start; NaN: none) and its prior variance (F7; fixed: learning it let a biased
            encoder's error pass into the base rows).
            base_scale: ``(S,)`` factor of the base rows' prior std per sample (F7: larger near
            a contact change), ``(0,)``: 1.
        gap_state: ``(2 GAP_HISTORY, m_w)`` closure gaps of the last ``GAP_HISTORY`` samples, the latest
            first (exact geometry; NaN when unknown): a warm-started sample starts its fixed point from
            their polynomial extrapolation (:func:`_extrapolate_gap`); rows ``GAP_HISTORY:`` the same for
            the constrained closures of the last constrained samples (a run of them; NaN after a
            feasible one), whose extrapolation starts the next constrained closure; overwritten
            (streaming).
        contact_position: ``(S, k, 3)`` [m]; rotation_contact_to_world: ``(S, k, 3, 3)``.
        sole_vertices: ``(k, n_max, 2)`` [m] sole polygons in the contact frames, the first
            ``n_sole_vertices (k,)`` of each (fewer than 3: no sole test).
        contact_model: ``(k, CM_N)`` per contact: kind (``KIND_*``), friction coefficient, line
            axis in the contact frame (3), vertices of the sole's convex hull; sole_hull:
            ``(k, n_max, 2)`` [m] that hull, counter-clockwise (the CoP constraint, §6).
        offsets: :attr:`OutputLayout.offsets` of ``values``.
        values: ``(S, n_values)`` float outputs, written as :class:`OutputLayout` says.
        counts: ``(S, N_INT_OUTPUTS)`` int outputs (``OUT_*`` columns).
        cop: ``(S, k, 3)`` [m] centres of pressure; cop_inside_sole: ``(S, k)``.

    Later samples warm-start from the previous one when the active contact set is unchanged and
    ``IP_WARM_START``. A sample whose dynamics terms are not finite gets BAD_INPUT and NaN outputs.

    With ``IP_KINEMATICS`` the kernel first writes ``jacobian[i]``, ``contact_position[i]`` and
    ``rotation_contact_to_world[i]`` from ``configuration[i]`` by the compiled kinematics (the
    streaming step: Pinocchio computes only ``tau_dyn``, and one compiled call does the rest).

    Exact geometry (``IP_GEOMETRY_EXACT``), per sample: solve with the closure gap ``c`` (from the
    previous sample when warm, else 0), then ``c' = J u - r(u)`` (:func:`_closure_gap`), until
    ``max |c' - c| <= FP_GEOMETRY_TOL``; each solve starts from the previous iterate. A sample
    still moving after ``IP_GEOMETRY_MAX_ITER`` is solved once more with the last gap and flagged
    MAX_ITER. Determinate samples have nothing to close.
    """
    n_base = int_params[IP_N_BASE]
    dim = int_params[IP_WRENCH_DIM]
    method = int_params[IP_METHOD]
    max_iter = int_params[IP_MAX_ITER]
    warm = int_params[IP_WARM_START] != 0
    tol = float_params[FP_TOL]
    rank_tol = float_params[FP_RANK_TOL]
    o_wrench, o_torque, o_load, o_deflection, o_energy, o_compat, o_equilibrium, o_wstd, o_lstd, o_chi2 = offsets
    prestress_sigma = float_params[FP_PRESTRESS_SIGMA]
    fused_newton = int_params[IP_FUSED_NEWTON] != 0
    load_floor = float_params[FP_LOAD_FLOOR]
    max_force = float_params[FP_MAX_FORCE]
    has_measurements = measured_deflection.shape[0] > 0
    no_measurement = np.full(element_index.shape[0], np.nan)
    variance_encoder = measurement_model[0]
    law_sigma = measurement_model[1]
    # the sample's own parts (rows of measured_deflection, MEAS_*): F2 variance, F6 loads
    variance_sample = variance_encoder.copy()
    no_dynamics = np.zeros(element_index.shape[0])
    load_variance = np.zeros(element_index.shape[0])
    dynamics_variance = np.zeros(element_index.shape[0])
    measured_load = np.full(element_index.shape[0], np.nan)
    innovation = np.full(element_index.shape[0], np.nan)
    weight = np.zeros(element_index.shape[0])  # of the measured deflections (F2), per sample
    chi2_variance = np.full(element_index.shape[0], np.nan)
    no_weight = np.zeros(element_index.shape[0])
    # the fused solve's last evaluation, carried across the closure iterations of a sample (F4)
    n_x_max = jacobian.shape[1] + n_base
    m_ = element_index.shape[0]
    carry = (
        np.zeros(2, dtype=np.int64), np.empty(m_), np.empty((m_, n_x_max)), np.empty(n_x_max),
        np.empty(m_ + n_x_max), np.empty((m_ + n_x_max, n_x_max)), np.empty(m_), np.empty(m_), np.empty(m_),
        np.empty(m_),
        np.empty(2 * (m_ + n_x_max) * (n_x_max + 1) + n_x_max * n_x_max + 3 * m_ + 6 * n_x_max),  # work arrays
        np.empty((jacobian.shape[1] + m_ + n_x_max + 1) * n_x_max + n_base),  # solve_sample's fused arrays
    )  # fmt: skip
    carry_on = int_params[IP_FUSED_CARRY] != 0
    raw_measurements = int_params[IP_RAW_MEASUREMENTS]
    losses = measurement_model[MM_LOSSES : MM_LOSSES + 4]
    alpha = float_params[FP_DYNAMICS_ALPHA]
    soft_base = int_params[IP_SOFT_BASE] != 0 and has_measurements
    base_floor = float_params[FP_BASE_SIGMA_FLOOR]
    base_sigma = np.zeros(n_base if soft_base else 0)
    no_base = np.zeros(0)
    base_correction = dynamics_state[0, element_index.shape[0] : element_index.shape[0] + n_base]
    # ^ a view: the stream carries the warm start of the base corrections (F7)
    S = jacobian.shape[0]
    mw = jacobian.shape[1]
    nj = tau_dyn.shape[1] - n_base
    m = element_index.shape[0]
    prev_w = start[:mw].copy()
    prev_a = start[mw : mw + m].copy()
    exact = int_params[IP_GEOMETRY_EXACT] != 0 and method != METHOD_PINV
    kinematics = int_params[IP_KINEMATICS] != 0
    geometry_max_iter = int_params[IP_GEOMETRY_MAX_ITER]
    geometry_tol = float_params[FP_GEOMETRY_TOL]
    constrain = int_params[IP_CONSTRAINTS] != 0 and method != METHOD_PINV
    viol_tol = float_params[FP_VIOLATION_TOL]
    k_c = active.shape[1]
    n_cand_max = k_c * (5 + sole_hull.shape[1])
    rows_eq = np.zeros((k_c, mw))
    cand = np.zeros((n_cand_max, mw))
    block = np.full(n_cand_max, -1, dtype=np.int64)
    in_set = np.zeros(n_cand_max, dtype=np.bool_)
    rows_out = np.zeros((k_c + k_c * dim + n_cand_max, mw))
    free_w = np.empty(mw)
    free_a = np.empty(m)
    free_gap = np.empty(mw)
    i_fz = int_params[IP_FZ]
    i_my = int_params[IP_MY]
    i_mx = int_params[IP_MX]
    nogap = np.empty(0)
    gap_work = np.zeros(mw)
    after_bad = False
    free_history = gap_state[:GAP_HISTORY].copy()  # the gaps of the last samples, the latest first
    # the constrained track (docs/design.md §6): the gaps of the last constrained samples, the start of
    # the next one's constrained closure (its free closure keeps the unconstrained track above)
    constrained_history = gap_state[GAP_HISTORY:].copy()
    gap = np.zeros(mw)
    gap_next = np.zeros(mw)
    n_free = n_base + passive_index.shape[0]
    closure_work = (
        np.empty(jacobian.shape[2]),
        np.empty((n_free, n_free)),
        np.empty(n_free),
        np.empty(n_free),
        np.empty((contact_frames.shape[0], 6)),
        np.empty(configuration.shape[1]),
        np.empty((tree[0].shape[0], 3, 4)),
    )
    for i in range(S):
        cols = kept_columns(active[i], dim, contact_model)
        if i == 0:
            use_start = int_params[IP_USE_START] != 0
        else:
            use_start = warm and not after_bad  # a bad row may hide a change of the contact set
            for c in range(active.shape[1]):
                if active[i, c] != active[i - 1, c]:
                    use_start = False
        after_bad = False
        carry[0][0] = 0  # nothing carried into a new sample
        bad_measurement = False
        if has_measurements:
            if raw_measurements:  # the stream's raw deflections: their equivalents with the losses, in place
                meas_i = measured_deflection[i]
                for e in range(m):
                    if np.isinf(meas_i[MEAS_DEFLECTION, e]):  # refused (NaN: not measured)
                        bad_measurement = True
                    meas_i[MEAS_DEFLECTION, e], meas_i[MEAS_VARIANCE, e] = equivalent_one(
                        laws, losses, e, meas_i[MEAS_DEFLECTION, e], np.nan, meas_i[MEAS_JOINT_VELOCITY, e]
                    )
                    if raw_measurements == 2:  # the full band is the same signal
                        meas_i[MEAS_FULL_BAND, e] = meas_i[MEAS_DEFLECTION, e]
            innovation[:] = np.nan
            for r in range(base_sigma.shape[0]):  # the base rows' prior std (F7), floored
                base_sigma[r] = np.sqrt(max(dynamics_state[1, m + r], base_floor * base_floor))
                if base_scale.shape[0] > 0:  # near a contact change: impacts the filtered kinematics smear
                    base_sigma[r] *= base_scale[i]
            _sample_variances(
                laws, measured_deflection[i], variance_encoder, law_sigma, dynamics_state,
                variance_sample, load_variance, dynamics_variance, measured_load, weight, chi2_variance,
            )  # fmt: skip
        if kinematics:
            frame_jacobians(
                tree,
                configuration[i],
                contact_frames,
                wrench_rows,
                jacobian[i],
                contact_position[i],
                rotation_contact_to_world[i],
                closure_work[6],
            )
        row = values[i]
        finite = not bad_measurement
        for r in range(tau_dyn.shape[1]):
            if not np.isfinite(tau_dyn[i, r]):
                finite = False
            for c in range(mw):
                if not np.isfinite(jacobian[i, c, r]):
                    finite = False
        if not finite:  # NaN or inf in the dynamics terms (or an inf raw measurement): flag, never a silent number
            row[:] = np.nan
            cop[i] = np.nan
            cop_inside_sole[i] = False
            counts[i, OUT_STATUS] = BAD_INPUT
            counts[i, OUT_ITERATIONS] = 0
            counts[i, OUT_NULL_DIM] = 0
            counts[i, OUT_UNRESOLVED_DIM] = 0
            counts[i, OUT_GEOMETRY_ITERATIONS] = 0
            free_history[:] = np.nan
            constrained_history[:] = np.nan
            after_bad = True
            continue
        wrench = row[o_wrench : o_wrench + mw]
        deflection = row[o_deflection : o_deflection + m]
        if exact:
            if not use_start:  # a new contact set: the chain closes differently, start from 0
                free_history[:] = np.nan
                constrained_history[:] = np.nan
            # the gap moves smoothly in time: extrapolate the last samples' (docs/design.md, (G3))
            _extrapolate_gap(free_history, gap)
        geometry_iterations = 0
        n_eq = _kind_rows(active[i], dim, contact_model, rotation_contact_to_world[i], rows_eq)
        n_cand = 0
        if constrain:
            n_cand = _candidate_rows(
                active[i], dim, i_fz, i_my, i_mx, contact_model, rotation_contact_to_world[i], sole_hull,
                wrench_scale, cand, block,
            )  # fmt: skip
        n_rows = 0
        sample_gap = gap if exact else nogap
        fusion_in = (
            (
                measured_deflection[i, MEAS_DEFLECTION],
                variance_sample,
                law_sigma,
                dynamics_variance,
                measured_load,
                load_variance,
                innovation,
                base_sigma,
                base_correction,
                weight,
                chi2_variance,
                carry,
            )
            if has_measurements
            else (
                no_measurement, variance_encoder, law_sigma, no_dynamics, no_measurement, load_variance, innovation,
                no_base, base_correction, no_weight, no_measurement, carry,
            )
        )
        fusion_out = (row[o_wstd : o_wstd + mw], row[o_lstd : o_lstd + m], row[o_chi2 : o_chi2 + 2])
        constrained_pass = False
        have_free = False
        free_geometry = 0
        while True:  # pass 1: unconstrained; pass 2 only if it violates a contact inequality
            settled = not exact
            while True:
                if not carry_on:  # each solve evaluates afresh (the reference of the carry)
                    carry[0][0] = 0
                (status, iterations, compat_res, equilibrium_res, n_null, n_unresolved), n_rows = _solve_constrained(
                    jacobian[i],
                    tau_dyn[i],
                    n_base,
                    passive_index,
                    cols,
                    wrench_scale,
                    element_index,
                    laws,
                    deflection_range,
                    method,
                    tol,
                    max_iter,
                    rank_tol,
                    prev_w,
                    prev_a,
                    use_start,
                    sample_gap,
                    gap_work,
                    wrench,
                    row[o_torque : o_torque + nj],
                    row[o_load : o_load + m],
                    deflection,
                    row[o_energy : o_energy + m],
                    fusion_in,
                    prestress_sigma,
                    fused_newton,
                    fusion_out,
                    load_floor,
                    rows_eq,
                    n_eq,
                    cand,
                    block,
                    n_cand,
                    constrained_pass,
                    viol_tol,
                    dim,
                    contact_model,
                    rows_out,
                    in_set,
                )
                if settled:
                    break
                if n_null == 0 or not np.isfinite(deflection).all():  # determinate: nothing to close
                    break
                if geometry_iterations == geometry_max_iter:  # solved once more with the last gap
                    status = (status & ~CONVERGED) | MAX_ITER
                    break
                change = _closure_gap(
                    jacobian[i],
                    cols,
                    n_base,
                    passive_index,
                    element_index,
                    deflection,
                    gap,
                    configuration[i],
                    tree,
                    contact_frames,
                    contact_position[i],
                    rotation_contact_to_world[i],
                    wrench_rows,
                    gap_next,
                    closure_work,
                    rows_out[:n_rows],
                    wrench_scale,
                )
                geometry_iterations += 1
                if not np.isfinite(change):
                    status = (status & ~CONVERGED) | MAX_ITER
                    break
                gap[:] = gap_next
                settled = change <= geometry_tol
                if settled:  # the outputs of this solve close the chain to the tolerance
                    break
                prev_w[:] = wrench  # the next solve starts from this iterate
                prev_a[:] = deflection
                use_start = True
            if constrained_pass or n_cand == 0:
                break
            violated = False
            for r in range(n_cand):
                if _violation(cand[r], wrench, wrench_scale) > viol_tol:
                    violated = True
                    break
            if not violated:
                break
            # the unconstrained track carries the warm start and the gap history: feasible samples
            # after a constrained one are computed exactly as without constraints
            free_w[:] = wrench
            free_a[:] = deflection
            free_gap[:] = gap
            if exact and _finite_row(constrained_history[0]):  # the constrained closure: its own track
                _extrapolate_gap(constrained_history, gap)
            free_geometry = geometry_iterations
            geometry_iterations = 0
            have_free = True
            constrained_pass = True
            prev_w[:] = wrench
            prev_a[:] = deflection
            use_start = True
        counts[i, OUT_GEOMETRY_ITERATIONS] = geometry_iterations + free_geometry
        if have_free and exact and geometry_iterations > 0:  # its constrained gap continues that track
            _push_gap(constrained_history, gap)
        else:  # a feasible (or unclosed) sample ends the run of constrained ones: the next starts afresh
            constrained_history[:] = np.nan
        if have_free:
            gap[:] = free_gap
            geometry_iterations_history = free_geometry
        else:
            geometry_iterations_history = geometry_iterations
        if has_measurements:  # the running innovation variance of the measured loads (F6)
            for e in range(m):
                r = innovation[e]
                if not np.isfinite(r):
                    continue
                if not np.isfinite(dynamics_state[0, e]):  # the first: the mean, no spread yet
                    dynamics_state[0, e] = r
                    dynamics_state[1, e] = 0.0
                else:  # exponentially weighted mean and variance about it: a bias is not noise
                    d = r - dynamics_state[0, e]
                    dynamics_state[0, e] += alpha * d
                    dynamics_state[1, e] = (1.0 - alpha) * (dynamics_state[1, e] + alpha * d * d)
        if exact:
            if geometry_iterations_history > 0:
                _push_gap(free_history, gap)
            else:  # nothing closed (determinate): no history to extrapolate
                free_history[:] = np.nan
        counts[i, OUT_STATUS] = status | _contact_sample(
            wrench,
            contact_position[i],
            rotation_contact_to_world[i],
            active[i],
            dim,
            int_params[IP_FZ],
            int_params[IP_MY],
            int_params[IP_MX],
            sole_vertices,
            n_sole_vertices,
            float_params[FP_MIN_NORMAL_FORCE],
            cop[i],
            cop_inside_sole[i],
        )
        n_force = 2 if dim == 3 else 3  # the force components lead each contact's wrench (planar, spatial)
        for c in range(active.shape[1]):
            f2 = 0.0
            for d in range(n_force):
                f2 += wrench[c * dim + d] ** 2
            if not f2 <= max_force * max_force:  # NaN included
                counts[i, OUT_STATUS] |= IMPLAUSIBLE_WRENCH
        counts[i, OUT_ITERATIONS] = iterations
        counts[i, OUT_NULL_DIM] = n_null
        counts[i, OUT_UNRESOLVED_DIM] = n_unresolved
        row[o_compat] = compat_res
        row[o_equilibrium] = equilibrium_res
        if have_free:
            prev_w[:] = free_w
            prev_a[:] = free_a
        else:
            prev_w[:] = wrench
            prev_a[:] = deflection
    start[:mw] = prev_w  # the start point of the next call (streaming)
    start[mw : mw + m] = prev_a
    gap_state[:GAP_HISTORY] = free_history
    gap_state[GAP_HISTORY:] = constrained_history


@njit(cache=True)
def _inside_polygon(x, y, poly, n):  # pragma: no cover - compiled
    """Point in polygon (crossing number), boundary included."""
    inside = False
    for i in range(n):
        x1 = poly[i, 0]
        y1 = poly[i, 1]
        x2 = poly[(i + 1) % n, 0]
        y2 = poly[(i + 1) % n, 1]
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        if (
            min(x1, x2) - SOLE_EDGE_TOL <= x <= max(x1, x2) + SOLE_EDGE_TOL
            and min(y1, y2) - SOLE_EDGE_TOL <= y <= max(y1, y2) + SOLE_EDGE_TOL
            and abs(cross) <= SOLE_EDGE_TOL * max(1.0, abs(x2 - x1) + abs(y2 - y1))
        ):
            return True
        if (y1 > y) != (y2 > y):
            if x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
    return inside


@njit(cache=True)
def _contact_sample(
    wrench,
    contact_position,
    rotation_contact_to_world,
    active,
    dim,
    i_fz,
    i_my,
    i_mx,
    sole_vertices,
    n_sole_vertices,
    min_normal_force,
    cop,
    cop_inside_sole,
):  # pragma: no cover - compiled
    """Centres of pressure of one sample on the horizontal plane through each contact point,
    ``p_x = c_x - M_y / F_z``, ``p_y = c_y + M_x / F_z``; sole test in the contact frame.
    Returns the COP_OUTSIDE_SOLE and TENSILE_CONTACT flags."""
    flags = 0
    for c in range(active.shape[0]):
        fz = wrench[c * dim + i_fz]
        cop_inside_sole[c] = True
        if active[c] and fz < -min_normal_force:
            flags |= TENSILE_CONTACT
        if not (active[c] and fz > min_normal_force):
            cop[c, 0] = np.nan
            cop[c, 1] = np.nan
            cop[c, 2] = np.nan
            continue
        my = wrench[c * dim + i_my]
        mx = wrench[c * dim + i_mx] if i_mx >= 0 else 0.0
        dx = -my / fz
        dy = mx / fz
        cop[c, 0] = contact_position[c, 0] + dx
        cop[c, 1] = contact_position[c, 1] + dy
        cop[c, 2] = contact_position[c, 2]
        if n_sole_vertices[c] >= 3:
            # offset in the contact frame: R^T (p - c)
            lx = rotation_contact_to_world[c, 0, 0] * dx + rotation_contact_to_world[c, 1, 0] * dy
            ly = rotation_contact_to_world[c, 0, 1] * dx + rotation_contact_to_world[c, 1, 1] * dy
            if not _inside_polygon(lx, ly, sole_vertices[c], n_sole_vertices[c]):
                cop_inside_sole[c] = False
                flags |= COP_OUTSIDE_SOLE
                if _polygon_distance(lx, ly, sole_vertices[c], n_sole_vertices[c]) > COP_MARGIN_REL * _polygon_size(
                    sole_vertices[c], n_sole_vertices[c]
                ):
                    flags |= COP_BEYOND_MARGIN
    return flags


@njit(cache=True)
def _polygon_distance(x, y, poly, n):  # pragma: no cover - compiled
    """Distance from ``(x, y)`` to the boundary of a polygon (to its nearest edge)."""
    best = np.inf
    for i in range(n):
        x1 = poly[i, 0]
        y1 = poly[i, 1]
        ex = poly[(i + 1) % n, 0] - x1
        ey = poly[(i + 1) % n, 1] - y1
        L2 = ex * ex + ey * ey
        u = 0.0 if L2 == 0.0 else min(1.0, max(0.0, ((x - x1) * ex + (y - y1) * ey) / L2))
        d = np.sqrt((x - x1 - u * ex) ** 2 + (y - y1 - u * ey) ** 2)
        best = min(best, d)
    return best


@njit(cache=True)
def _polygon_size(poly, n):  # pragma: no cover - compiled
    """The largest distance between two vertices of a polygon."""
    size = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            size = max(size, np.sqrt((poly[i, 0] - poly[j, 0]) ** 2 + (poly[i, 1] - poly[j, 1]) ** 2))
    return size


@njit(cache=True)
def contact_outputs(
    wrench,
    contact_position,
    rotation_contact_to_world,
    active,
    int_params,
    float_params,
    sole_vertices,
    n_sole_vertices,
    cop,
    cop_inside_sole,
    status,
):  # pragma: no cover - compiled
    """:func:`_contact_sample` over a batch (for estimators that solve elsewhere): fills ``cop``,
    ``cop_inside_sole`` and adds the contact flags to ``status``; arguments as :func:`solve_batch`'s,
    ``wrench (S, m_w)``."""
    for i in range(active.shape[0]):
        status[i] |= _contact_sample(
            wrench[i],
            contact_position[i],
            rotation_contact_to_world[i],
            active[i],
            int_params[IP_WRENCH_DIM],
            int_params[IP_FZ],
            int_params[IP_MY],
            int_params[IP_MX],
            sole_vertices,
            n_sole_vertices,
            float_params[FP_MIN_NORMAL_FORCE],
            cop[i],
            cop_inside_sole[i],
        )


@njit(cache=True, parallel=True)
def solve_chains(
    first,
    jacobian,
    tau_dyn,
    passive_index,
    active,
    wrench_scale,
    element_index,
    laws,
    deflection_range,
    int_params,
    float_params,
    configuration,
    tree,
    contact_frames,
    wrench_rows,
    measured_deflection,
    measurement_model,
    dynamics_state,
    base_scale,
    contact_position,
    rotation_contact_to_world,
    sole_vertices,
    n_sole_vertices,
    contact_model,
    sole_hull,
    offsets,
    values,
    counts,
    cop,
    cop_inside_sole,
):  # pragma: no cover - compiled
    """:func:`solve_batch` in independent chains of rows, on all cores (a batch only: no stream).

    Chain ``c`` is rows ``first[c]:first[c + 1]``, solved as :func:`solve_batch` solves a batch of
    them (each row warm-started from the one before, the first cold); the chains share nothing, so a
    row's result depends on its chain only, never on the threads. ``dynamics_state`` is copied per
    chain (a method with running statistics, the fused one, would restart them at every chain).
    Other arguments as :func:`solve_batch`'s (without ``start`` and ``gap_state``)."""
    mw = jacobian.shape[1]
    for c in prange(first.shape[0] - 1):
        a, b = first[c], first[c + 1]
        ip = int_params.copy()
        ip[IP_USE_START] = 0
        conf = configuration[a:b] if configuration.shape[0] > 0 else configuration
        meas = measured_deflection[a:b] if measured_deflection.shape[0] > 0 else measured_deflection
        scale = base_scale[a:b] if base_scale.shape[0] > 0 else base_scale
        solve_batch(
            jacobian[a:b],
            tau_dyn[a:b],
            passive_index,
            active[a:b],
            wrench_scale,
            element_index,
            laws,
            deflection_range,
            ip,
            float_params,
            np.zeros(mw + element_index.shape[0]),
            conf,
            tree,
            contact_frames,
            wrench_rows,
            np.full((2 * GAP_HISTORY, mw), np.nan),
            meas,
            measurement_model,
            dynamics_state.copy(),
            scale,
            contact_position[a:b],
            rotation_contact_to_world[a:b],
            sole_vertices,
            n_sole_vertices,
            contact_model,
            sole_hull,
            offsets,
            values[a:b],
            counts[a:b],
            cop[a:b],
            cop_inside_sole[a:b],
        )

"""Compiled core shared by the estimators (one sample, or a loop over samples).

Per sample, with the active contact components ``cols`` and the wrench in scaled units
``w_hat = w / wscale`` (forces in N, moments / length_scale):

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
"""

from __future__ import annotations

import numpy as np
from numba import njit

from castigliano._piecewise import (
    deflection_piece,
    energy_piece,
    eval_piece,
    law_deflection,
    law_stiffness,
    law_strain_energy,
    piece_of_deflection,
)

CONVERGED = 1
DETERMINATE = 2
NO_CONTACT = 4
RANK_DEFICIENT = 8
BASE_UNBALANCED = 16
MAX_ITER = 32
LINE_SEARCH_FAILED = 64
OUT_OF_RANGE = 128
COP_OUTSIDE_SOLE = 256
TENSILE_CONTACT = 512
BAD_INPUT = 1024

METHOD_PINV = 0
METHOD_ENERGY = 1


@njit(cache=True)
def _loads_state(l0, B, z, X, C, Y, UK, NK, AS, l, a, c):  # pragma: no cover - compiled
    """Fill loads, deflections and compliances at ``z``; return (Psi, sum |l a| + |U|)."""
    m, n = B.shape
    psi = 0.0
    mag = 0.0
    for e in range(m):
        s = l0[e]
        for j in range(n):
            s -= B[e, j] * z[j]
        l[e] = s
        ae = law_deflection(X, C, Y, NK, AS, e, s)
        a[e] = ae
        c[e] = 1.0 / law_stiffness(X, C, Y, NK, AS, e, ae)
        u = law_strain_energy(X, C, Y, UK, NK, AS, e, ae)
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
    n_r, p = Ah.shape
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
    return True, np.ascontiguousarray(Q[:, n_r:])


@njit(cache=True)
def _primal_dual_newton(l0, B, z, a, X, C, Y, NK, AS, tol, max_iter, gap):  # pragma: no cover - compiled
    """Newton on (z, a); returns (converged, iterations). ``z``, ``a`` updated in place."""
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
        lmag = 0.0
        rmax = 0.0
        for e in range(m):
            le = l0[e]
            for j in range(n):
                le -= B[e, j] * z[j]
            fa, fp = eval_piece(X, C, Y, NK, AS, e, piece_of_deflection(X, NK, e, a[e]), a[e])
            r1[e] = fa - le
            cinv[e] = 1.0 / fp
            lmag = max(lmag, abs(le) + abs(fp * a[e]))
            rmax = max(rmax, abs(r1[e]))
        res = _compat_residual(B, a, g, gap)
        cres = rmax / lmag if lmag > 0.0 else 0.0
        if res <= tol and cres <= 1e-13:
            return True, it
        if it == max_iter or not np.isfinite(res + cres):
            return False, it
        merit = res + cres
        if merit < best:
            best = merit
            worse = 0
        else:
            worse += 1
            if worse >= 3:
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
def _line_search_newton(l0, B, z, X, C, Y, UK, NK, AS, tol, max_iter, gap):  # pragma: no cover - compiled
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
    psi, mag = _loads_state(l0, B, z, X, C, Y, UK, NK, AS, l, a, c)
    for k in range(n_z):
        psi += z[k] * gap[k]
    residual = _compat_residual(B, a, g, gap)
    while residual > tol and iters < max_iter:
        _hessian(B, c, H)
        if not _cholesky_solve(H, g, dz):  # dz = H^-1 B^T a: the Newton step
            status |= LINE_SEARCH_FAILED
            break
        slope = 0.0
        for k in range(n_z):
            slope -= g[k] * dz[k]  # directional derivative of Psi, < 0
        t = 1.0
        accepted = False
        for _ in range(40):
            for k in range(n_z):
                zt[k] = z[k] + t * dz[k]
            psi_t, mag_t = _loads_state(l0, B, zt, X, C, Y, UK, NK, AS, lt, at, ct)
            for k in range(n_z):
                psi_t += zt[k] * gap[k]
            if psi_t <= psi + 1e-4 * t * slope + 1e-13 * (mag + mag_t):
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


@njit(cache=True)
def solve_sample(
    J, tau, nb, pidx, cols, wscale, eidx, X, C, Y, UK, NK, AS, rlo, rhi,
    method, tol, max_iter, rank_tol, w_start, a_start, use_start, gapc, gapbuf,
    w_out, tau_out, l_out, a_out, psi_out,
):  # pragma: no cover - compiled
    """Solve one sample from its contact Jacobian ``J (m_w, nv)`` and dynamic torque
    ``tau (nv,)``; known rows = the ``nb`` base rows and the passive joints ``pidx``.
    ``gapc (m_w,)``: contact closure gap ``c`` of exact geometry (compatibility ``J u = c``
    instead of ``J u = 0``, docs/design.md); an empty array means no gap. ``gapbuf (>= m_w,)``
    is work space for the gap in null-space coordinates.
    Returns (status, iterations, residual, eq_residual, n_null, n_unresolved)."""
    n_p = pidx.shape[0]
    n_r = nb + n_p
    m = eidx.shape[0]
    n_j = tau.shape[0] - nb
    p = cols.shape[0]
    status = 0
    # -- 1. known rows: particular solution and null space -------------------------------
    Ah = np.empty((n_r, p))
    b = np.empty(n_r)
    for i in range(n_r):
        row = i if i < nb else nb + pidx[i - nb]
        b[i] = tau[row]
        for j in range(p):
            Ah[i, j] = J[cols[j], row] * wscale[cols[j]]
    wp = np.zeros(p)
    rank = n_r
    ok = False
    N = np.empty((p, 0))
    if p >= n_r and n_r > 0:
        ok, N = _householder_nullspace(Ah, b, rank_tol, wp)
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
                coef = 0.0
                for r in range(n_r):
                    coef += U[r, i] * b[r]
                coef /= s[i]
                for j in range(p):
                    wp[j] += coef * Vt[i, j]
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
    if rank < n_r and eq_res > 1e-9 * bnorm + 1e-12:
        status |= BASE_UNBALANCED
    # -- 2. spring loads as affine functions of z ---------------------------------------
    l0 = np.empty(m)
    B = np.zeros((m, n_z))
    for e in range(m):
        s_ = tau[nb + eidx[e]]
        for j in range(p):
            gje = J[cols[j], nb + eidx[e]] * wscale[cols[j]]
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
    gap = gapbuf[:n_z]
    gap[:] = 0.0
    if n_z == 0:
        status |= DETERMINATE
    elif method == METHOD_ENERGY:
        # -- rank of the energy in null-space directions (compliance at the start loads) --
        c0 = np.empty(m)
        for e in range(m):
            c0[e] = 1.0 / law_stiffness(
                X, C, Y, NK, AS, e, a_start[e] if use_start else law_deflection(X, C, Y, NK, AS, e, l0[e])
            )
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
                N = np.ascontiguousarray(N @ Vr)
                B = np.ascontiguousarray(B @ Vr)
                n_z = keep
                z = np.zeros(n_z)
                gap = gapbuf[:n_z]
        if gapc.shape[0] > 0:  # closure gap in null-space coordinates: N^T (wscale * c)
            for k in range(n_z):
                s_ = 0.0
                for j in range(p):
                    s_ += N[j, k] * wscale[cols[j]] * gapc[cols[j]]
                gap[k] = s_
        # -- 3. start point: the previous sample's wrench and deflections, or exact inverses -
        if use_start:
            for k in range(n_z):
                s_ = 0.0
                for j in range(p):
                    s_ += N[j, k] * (w_start[cols[j]] / wscale[cols[j]] - wp[j])
                z[k] = s_
            for e in range(m):
                a[e] = a_start[e]
        else:
            for e in range(m):
                le = l0[e]
                for k in range(n_z):
                    le -= B[e, k] * z[k]
                a[e] = law_deflection(X, C, Y, NK, AS, e, le)
        z_start = z.copy()
        converged, iters = _primal_dual_newton(l0, B, z, a, X, C, Y, NK, AS, tol, min(max_iter, 12), gap)
        if converged:
            have_a = True
        else:  # safeguarded path from the start point
            z[:] = z_start
            st, it2, residual = _line_search_newton(l0, B, z, X, C, Y, UK, NK, AS, tol, max_iter, gap)
            status |= st
            iters += it2
            if residual > tol and not st & LINE_SEARCH_FAILED:
                status |= MAX_ITER
    # -- 4. outputs in SI units ---------------------------------------------------------
    for i in range(w_out.shape[0]):
        w_out[i] = 0.0
    for j in range(p):
        s_ = wp[j]
        for k in range(n_z):
            s_ += N[j, k] * z[k]
        w_out[cols[j]] = s_ * wscale[cols[j]]
    for i in range(n_j):
        s_ = tau[nb + i]
        for j in range(p):
            s_ -= J[cols[j], nb + i] * w_out[cols[j]]
        tau_out[i] = s_
    for e in range(m):
        le = tau_out[eidx[e]]
        if have_a:  # one Newton correction of the converged deflection: exact to round-off
            fa, fp = eval_piece(X, C, Y, NK, AS, e, piece_of_deflection(X, NK, e, a[e]), a[e])
            ae = a[e] + (le - fa) / fp
            k = piece_of_deflection(X, NK, e, ae)
        else:
            ae, k = deflection_piece(X, C, Y, NK, AS, e, le)
        l_out[e] = le
        a_out[e] = ae
        psi_out[e] = le * ae - energy_piece(X, C, Y, UK, NK, AS, e, k, ae)
        if ae < rlo[e] or ae > rhi[e]:
            status |= OUT_OF_RANGE
    if method == METHOD_ENERGY and n_z > 0:
        g = np.empty(n_z)
        residual = _compat_residual(B, a_out, g, gap)
        if residual <= tol:
            status |= CONVERGED
        elif not status & (MAX_ITER | LINE_SEARCH_FAILED):
            status |= MAX_ITER
    return status, iters, residual, eq_res, n_z + n_unres, n_unres


@njit(cache=True)
def active_columns(active, dim):  # pragma: no cover - compiled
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


# layout of the packed arguments of solve_batch
IP_NB, IP_DIM, IP_METHOD, IP_MAX_ITER, IP_WARM, IP_USE_START, IP_FZ, IP_MY, IP_MX = range(9)
FP_TOL, FP_RANK_TOL, FP_MIN_FZ = range(3)


@njit(cache=True)
def solve_batch(
    J, TAU_DYN, pidx, active, wscale, eidx, X, C, Y, UK, NK, AS, RNG, IP, FP, START, GAP,
    pos, rot, soles, nsole, OF, OI, COP, INSIDE,
):  # pragma: no cover - compiled
    """Loop :func:`solve_sample` and :func:`_contact_sample` over samples.

    Arguments are packed to keep the call overhead low (numba types every argument):
    ``IP`` int parameters (IP_* indices), ``FP`` float parameters (FP_*), ``RNG (m, 2)`` the
    laws' declared deflection ranges, ``START = [w_start, a_start]`` the start point of the
    first sample; ``GAP (S, m_w)`` closure gaps per sample (exact geometry) or ``(0, m_w)`` for
    none. Outputs: ``OF (S, m_w + n_j + 3 m + 2) = [W, TAU, L, AD, PSI, RES, EQ]``,
    ``OI (S, 4) = [status, iterations, n_null, n_unresolved]``, ``COP``, ``INSIDE``. Later
    samples warm-start from the previous one when the active contact set is unchanged and
    ``IP[IP_WARM]``; ``START`` is overwritten with the last sample's solution. A sample whose
    dynamics terms are not finite gets BAD_INPUT and NaN outputs.
    """
    S = J.shape[0]
    nb = IP[IP_NB]
    dim = IP[IP_DIM]
    warm = IP[IP_WARM] != 0
    mw = J.shape[1]
    nj = TAU_DYN.shape[1] - nb
    m = eidx.shape[0]
    o_tau = mw
    o_l = o_tau + nj
    o_a = o_l + m
    o_psi = o_a + m
    o_res = o_psi + m
    rlo = np.ascontiguousarray(RNG[:, 0])
    rhi = np.ascontiguousarray(RNG[:, 1])
    prev_w = START[:mw].copy()
    prev_a = START[mw : mw + m].copy()
    has_gap = GAP.shape[0] > 0
    nogap = np.empty(0)
    gapbuf = np.zeros(mw)
    for i in range(S):
        cols = active_columns(active[i], dim)
        if i == 0:
            start = IP[IP_USE_START] != 0
        else:
            start = warm
            for c in range(active.shape[1]):
                if active[i, c] != active[i - 1, c]:
                    start = False
        row = OF[i]
        finite = True
        for r in range(TAU_DYN.shape[1]):
            if not np.isfinite(TAU_DYN[i, r]):
                finite = False
            for c in range(mw):
                if not np.isfinite(J[i, c, r]):
                    finite = False
        if not finite:  # NaN or inf in the dynamics terms: flag, never a silent number
            row[:] = np.nan
            COP[i] = np.nan
            INSIDE[i] = False
            OI[i, 0] = BAD_INPUT
            OI[i, 1] = 0
            OI[i, 2] = 0
            OI[i, 3] = 0
            continue
        st, it, res, eq, nz, nu = solve_sample(
            J[i], TAU_DYN[i], nb, pidx, cols, wscale, eidx, X, C, Y, UK, NK, AS, rlo, rhi,
            IP[IP_METHOD], FP[FP_TOL], IP[IP_MAX_ITER], FP[FP_RANK_TOL], prev_w, prev_a, start,
            GAP[i] if has_gap else nogap, gapbuf, row[:mw], row[o_tau:o_l], row[o_l:o_a], row[o_a:o_psi], row[o_psi:o_res],
        )
        OI[i, 0] = st | _contact_sample(
            row[:mw], pos[i], rot[i], active[i], dim, IP[IP_FZ], IP[IP_MY], IP[IP_MX], soles, nsole, FP[FP_MIN_FZ],
            COP[i], INSIDE[i],
        )
        OI[i, 1] = it
        OI[i, 2] = nz
        OI[i, 3] = nu
        row[o_res] = res
        row[o_res + 1] = eq
        prev_w[:] = row[:mw]
        prev_a[:] = row[o_a:o_psi]
    START[:mw] = prev_w  # the start point of the next call (streaming)
    START[mw : mw + m] = prev_a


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
            min(x1, x2) - 1e-12 <= x <= max(x1, x2) + 1e-12
            and min(y1, y2) - 1e-12 <= y <= max(y1, y2) + 1e-12
            and abs(cross) <= 1e-12 * max(1.0, abs(x2 - x1) + abs(y2 - y1))
        ):
            return True
        if (y1 > y) != (y2 > y):
            if x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
    return inside


@njit(cache=True)
def _contact_sample(w, pos, rot, active, dim, i_fz, i_my, i_mx, soles, nsole, min_fz, cop, inside):  # pragma: no cover - compiled
    """Centres of pressure of one sample on the horizontal plane through each contact point,
    ``p_x = c_x - M_y / F_z``, ``p_y = c_y + M_x / F_z``; sole test in the contact frame.
    Returns the COP_OUTSIDE_SOLE and TENSILE_CONTACT flags."""
    flags = 0
    for c in range(active.shape[0]):
        fz = w[c * dim + i_fz]
        inside[c] = True
        if active[c] and fz < -min_fz:
            flags |= TENSILE_CONTACT
        if not (active[c] and fz > min_fz):
            cop[c, 0] = np.nan
            cop[c, 1] = np.nan
            cop[c, 2] = np.nan
            continue
        my = w[c * dim + i_my]
        mx = w[c * dim + i_mx] if i_mx >= 0 else 0.0
        dx = -my / fz
        dy = mx / fz
        cop[c, 0] = pos[c, 0] + dx
        cop[c, 1] = pos[c, 1] + dy
        cop[c, 2] = pos[c, 2]
        if nsole[c] >= 3:
            # offset in the contact frame: R^T (p - c)
            lx = rot[c, 0, 0] * dx + rot[c, 1, 0] * dy
            ly = rot[c, 0, 1] * dx + rot[c, 1, 1] * dy
            if not _inside_polygon(lx, ly, soles[c], nsole[c]):
                inside[c] = False
                flags |= COP_OUTSIDE_SOLE
    return flags


@njit(cache=True)
def contact_outputs(W, pos, rot, active, dim, i_fz, i_my, i_mx, soles, nsole, min_fz, COP, INSIDE, ST):  # pragma: no cover - compiled
    """:func:`_contact_sample` over a batch (for estimators that solve elsewhere)."""
    for i in range(active.shape[0]):
        ST[i] |= _contact_sample(W[i], pos[i], rot[i], active[i], dim, i_fz, i_my, i_mx, soles, nsole, min_fz, COP[i], INSIDE[i])

"""Compiled core shared by the estimators (one sample, or a loop over samples).

Per sample, with the active contact components ``cols`` and the wrench in scaled units
``w_hat = w / wscale`` (forces in N, moments / length_scale):

1. Known rows ``A w = b`` (base rows, and passive joints): SVD of ``A_hat``; particular
   solution ``w_p`` of minimum ``|w_hat|`` and orthonormal null-space basis ``N``;
   ``w_hat = w_p + N z``. Rank < rows flags BASE_UNBALANCED if a residual remains.
2. Spring loads ``l = l0 - B z`` with ``l0 = tau_c - G_c^T w_p``, ``B = G_c^T N``.
3. ``method == 1`` (energy): minimize ``Psi(z) = sum_e Psi_e(l_e(z))`` by Newton with
   backtracking (Armijo) line search: gradient ``-B^T a(l)``, Hessian ``B^T diag(da/dl) B``.
   Directions that no spring resolves (Hessian eigenvalue <= rank_tol * largest) are left at
   ``z = 0`` there: among all energy minimizers, the one of minimum ``|w_hat|``.
   ``method == 0`` (pinv): ``z = 0``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from castigliano._piecewise import law_deflection, law_stiffness, law_strain_energy

CONVERGED = 1
DETERMINATE = 2
NO_CONTACT = 4
RANK_DEFICIENT = 8
BASE_UNBALANCED = 16
MAX_ITER = 32
LINE_SEARCH_FAILED = 64
OUT_OF_RANGE = 128
COP_OUTSIDE_SOLE = 256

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


@njit(cache=True)
def _compat_residual(B, a, g):  # pragma: no cover - compiled
    """g = B^T a; returns max|g_j| / max_j sum_e |B_ej a_e| (0 when nothing is loaded)."""
    m, n = B.shape
    gmax = 0.0
    smax = 0.0
    for j in range(n):
        s = 0.0
        sa = 0.0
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


@njit(cache=True)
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


@njit(cache=True)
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
def solve_sample(
    A, b, G, tau_j, cols, wscale, eidx, X, C, Y, UK, NK, AS, rlo, rhi,
    method, tol, max_iter, rank_tol, w_start, use_start,
    w_out, tau_out, l_out, a_out, psi_out,
):  # pragma: no cover - compiled
    """Solve one sample. Returns (status, iterations, residual, eq_residual, n_null, n_unresolved)."""
    n_r = A.shape[0]
    m = eidx.shape[0]
    n_j = tau_j.shape[0]
    p = cols.shape[0]
    status = 0
    # -- 1. known rows: particular solution and null space -------------------------------
    Ah = np.empty((n_r, p))
    for i in range(n_r):
        for j in range(p):
            Ah[i, j] = A[i, cols[j]] * wscale[cols[j]]
    wp = np.zeros(p)
    n_z = 0
    N = np.empty((p, 0))
    if p == 0:
        status |= NO_CONTACT
        eq_res = np.sqrt(np.sum(b * b))
        rank = 0
    else:
        U, s, Vt = np.linalg.svd(Ah, True)
        rank = 0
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
        n_z = p - rank
        N = np.ascontiguousarray(Vt[rank:, :].T)
        eq = Ah @ wp - b
        eq_res = np.sqrt(np.sum(eq * eq))
    bnorm = np.sqrt(np.sum(b * b))
    if rank < n_r and eq_res > 1e-9 * bnorm + 1e-12:
        status |= BASE_UNBALANCED
    # -- 2. spring loads as affine functions of z ---------------------------------------
    l0 = np.empty(m)
    for e in range(m):
        s_ = tau_j[eidx[e]]
        for j in range(p):
            s_ -= G[cols[j], eidx[e]] * wscale[cols[j]] * wp[j]
        l0[e] = s_
    Gc = np.empty((p, m))
    for j in range(p):
        for e in range(m):
            Gc[j, e] = G[cols[j], eidx[e]] * wscale[cols[j]]
    B = np.ascontiguousarray(Gc.T @ N)  # (m, n_z)
    z = np.zeros(n_z)
    iters = 0
    residual = 0.0
    n_unres = 0
    l = np.empty(m)
    a = np.empty(m)
    c = np.empty(m)
    if n_z == 0:
        status |= DETERMINATE
    elif method == METHOD_ENERGY:
        # -- rank of the energy in null-space directions --------------------------------
        _loads_state(l0, B, z, X, C, Y, UK, NK, AS, l, a, c)
        H = np.empty((n_z, n_z))
        _hessian(B, c, H)
        hmax = 0.0
        for i in range(n_z):
            hmax = max(hmax, H[i, i])
        Hc = H.copy()
        tmp = np.zeros(n_z)
        ok = hmax > 0.0 and _cholesky_solve(Hc, np.zeros(n_z), tmp)
        if ok:
            for i in range(n_z):
                if not Hc[i, i] * Hc[i, i] > rank_tol * hmax:
                    ok = False
        if not ok:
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
        if use_start:
            # warm start: project the previous wrench onto this sample's feasible set
            for k in range(n_z):
                s_ = 0.0
                for j in range(p):
                    s_ += N[j, k] * (w_start[cols[j]] / wscale[cols[j]] - wp[j])
                z[k] = s_
        # -- 3. Newton with line search -----------------------------------------------------
        g = np.empty(n_z)
        dz = np.empty(n_z)
        zt = np.empty(n_z)
        lt = np.empty(m)
        at = np.empty(m)
        ct = np.empty(m)
        H = np.empty((n_z, n_z))
        psi, mag = _loads_state(l0, B, z, X, C, Y, UK, NK, AS, l, a, c)
        residual = _compat_residual(B, a, g)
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
            residual = _compat_residual(B, a, g)
        if residual <= tol:
            status |= CONVERGED
        elif iters >= max_iter:
            status |= MAX_ITER
    # -- 4. outputs in SI units ---------------------------------------------------------
    wh = wp + N @ z
    for i in range(w_out.shape[0]):
        w_out[i] = 0.0
    for j in range(p):
        w_out[cols[j]] = wh[j] * wscale[cols[j]]
    for i in range(n_j):
        s_ = tau_j[i]
        for j in range(p):
            s_ -= G[cols[j], i] * w_out[cols[j]]
        tau_out[i] = s_
    for e in range(m):
        le = tau_out[eidx[e]]
        ae = law_deflection(X, C, Y, NK, AS, e, le)
        l_out[e] = le
        a_out[e] = ae
        psi_out[e] = le * ae - law_strain_energy(X, C, Y, UK, NK, AS, e, ae)
        if ae < rlo[e] or ae > rhi[e]:
            status |= OUT_OF_RANGE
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


@njit(cache=True)
def solve_batch(
    A, b, G, tau_j, active, dim, wscale, eidx, X, C, Y, UK, NK, AS, rlo, rhi,
    method, tol, max_iter, rank_tol, warm, w_start, use_start,
    W, TAU, L, AD, PSI, ST, IT, RES, EQ, NZ, NU,
):  # pragma: no cover - compiled
    """Loop :func:`solve_sample` over samples; warm-starts from the previous sample when the
    active contact set is unchanged (``warm``), or from ``w_start`` for the first sample."""
    S = A.shape[0]
    prev = w_start.copy()
    for i in range(S):
        cols = active_columns(active[i], dim)
        if i == 0:
            start = use_start
        else:
            start = warm
            for c in range(active.shape[1]):
                if active[i, c] != active[i - 1, c]:
                    start = False
        st, it, res, eq, nz, nu = solve_sample(
            A[i], b[i], G[i], tau_j[i], cols, wscale, eidx, X, C, Y, UK, NK, AS, rlo, rhi,
            method, tol, max_iter, rank_tol, prev, start,
            W[i], TAU[i], L[i], AD[i], PSI[i],
        )
        ST[i] = st
        IT[i] = it
        RES[i] = res
        EQ[i] = eq
        NZ[i] = nz
        NU[i] = nu
        prev[:] = W[i]

"""The energy problem handed to a general NLP solver (CasADi + IPOPT): an independent check.

Formulation (the seeds' optimization, in the original variables): with the active contact
wrench ``w`` [N, N m] and the spring deflections ``a`` as unknowns,

    min_{w, a}  sum_e  f_e(a_e) a_e - U_e(a_e)          (complementary energy, Legendre form)
    s.t.        A w = b                                  (base rows, passive joints)
                f_e(a_e) = tau_c,e - (G_c^T w)_e         (joint rows + constitutive laws)

with ``U_e(a) = integral_{a0}^{a} f_e`` written from the polynomial coefficients (``a0`` the real
root of ``f_e``, found with ``numpy.roots``). Nothing here shares code with the Newton kernel.
Linear and cubic laws only; cubic laws are used as the raw polynomial (no extrapolation beyond
the declared range). Needs the ``nlp`` extra (``pip install 'castigliano[nlp]'``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from castigliano._flags import CONVERGED, MAX_ITER
from castigliano.dynamics import DynamicsTerms
from castigliano.errors import InputError, MissingExtraError, SolverError
from castigliano.estimators.base import Estimator
from castigliano.laws import CubicLaw, LinearLaw
from castigliano.model import RobotModel


def _import_casadi() -> Any:
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError("casadi", "nlp") from exc
    return casadi


def _poly(law: object, parameter: str) -> np.ndarray:
    """Coefficients ``k0..k3`` of a linear or cubic law."""
    if isinstance(law, CubicLaw):
        return np.array(law.k, dtype=float)
    if isinstance(law, LinearLaw):
        return np.array([law.k0, law.k, 0.0, 0.0])
    raise InputError(f"the nlp estimator supports linear and cubic laws, not {type(law).__name__}", parameter=parameter)


class NlpEstimator(Estimator):
    """Minimum complementary energy by IPOPT (slow; for cross-checks and benchmarks).

    Args:
        tol: IPOPT's convergence tolerance (default 1e-12).
    """

    method = "nlp"
    _compiled = False

    def __init__(self, model: RobotModel, *, tol: float = 1e-12, max_iter: int = 200, **options: Any):
        super().__init__(model, tol=tol, max_iter=max_iter, **options)
        self._ca = _import_casadi()
        self._k = len(model.contacts)
        self._coef = np.stack([_poly(e.law, f"compliance.{e.joint}") for e in model.elements])
        # unloaded deflections: the real root of each polynomial
        self._a0 = np.array([_real_root(c) for c in self._coef])
        # scale deflections by the linear compliance so that IPOPT sees O(load) unknowns
        self._ascale = 1.0 / self._coef[:, 1]
        self._solvers: dict[tuple[bool, ...], Any] = {}

    def _solver(self, active: tuple[bool, ...], n_r: int) -> Any:
        if active in self._solvers:
            return self._solvers[active]
        ca = self._ca
        p = sum(active) * self._dim
        m = self._coef.shape[0]
        w = ca.SX.sym("w", p)
        at = ca.SX.sym("a", m)  # scaled deflections: a = ascale * at
        A = ca.SX.sym("A", n_r, p)
        b = ca.SX.sym("b", n_r)
        Gc = ca.SX.sym("Gc", p, m)
        tc = ca.SX.sym("tc", m)
        obj = 0
        law_res = []
        loads = tc - ca.mtimes(Gc.T, w)
        for e in range(m):
            k0, k1, k2, k3 = (float(v) for v in self._coef[e])
            a = self._ascale[e] * at[e]
            f = k0 + k1 * a + k2 * a**2 + k3 * a**3
            F = k0 * a + k1 * a**2 / 2 + k2 * a**3 / 3 + k3 * a**4 / 4
            a0 = self._a0[e]
            F0 = k0 * a0 + k1 * a0**2 / 2 + k2 * a0**3 / 3 + k3 * a0**4 / 4
            obj += f * a - (F - F0)
            law_res.append(f - loads[e])
        g = ca.vertcat(ca.mtimes(A, w) - b, *law_res)
        nlp = {"x": ca.vertcat(w, at), "p": ca.vertcat(ca.vec(A), b, ca.vec(Gc), tc), "f": obj, "g": g}
        opts = {
            "ipopt.tol": self.tol,
            "ipopt.constr_viol_tol": self.tol,
            "ipopt.max_iter": self.max_iter,
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
        }
        solver = ca.nlpsol("castigliano_energy", "ipopt", nlp, opts)
        self._solvers[active] = solver
        return solver

    def _solve(self, t: DynamicsTerms, active: np.ndarray, single: bool) -> dict[str, np.ndarray]:
        S = active.shape[0]
        A_all, b_all = self._rows(t)
        eidx = self._eidx
        m = eidx.size
        mw = self._k * self._dim
        n_r = A_all.shape[1]
        W = np.zeros((S, mw))
        ST = np.zeros(S, dtype=np.int64)
        IT = np.zeros(S, dtype=np.int64)
        for i in range(S):
            act = tuple(bool(x) for x in active[i])
            cols = np.array([c * self._dim + d for c in range(self._k) if act[c] for d in range(self._dim)], dtype=int)
            A = A_all[i][:, cols]
            b = b_all[i]
            Gc = t.jac_joints[i][cols][:, eidx]
            tc = t.tau_joints[i][eidx]
            w0 = np.linalg.lstsq(A, b, rcond=None)[0] if cols.size else np.zeros(0)
            at0 = tc - Gc.T @ w0  # scaled deflection ~ load (a ~ load / k1)
            solver = self._solver(act, n_r)
            lbg = np.zeros(n_r + m)
            try:
                sol = solver(
                    x0=np.concatenate([w0, at0]),
                    p=np.concatenate([A.ravel(order="F"), b, Gc.ravel(order="F"), tc]),
                    lbg=lbg,
                    ubg=lbg,
                )
            except RuntimeError as exc:  # CasADi raises RuntimeError for solver crashes
                raise SolverError(f"IPOPT failed at sample {i}: {exc}") from exc
            stats = solver.stats()
            ST[i] = CONVERGED if stats.get("success", False) else MAX_ITER
            IT[i] = int(stats.get("iter_count", 0))
            W[i, cols] = np.asarray(sol["x"]).ravel()[: cols.size]
        TAU = t.tau_joints - np.einsum("sij,si->sj", t.jac_joints, W)
        L = TAU[:, eidx]
        laws = [e.law for e in self.model.elements]
        AD = np.stack([laws[e].deflection(L[:, e]) for e in range(m)], axis=1) if m else np.zeros((S, 0))
        PSI = np.stack([laws[e].complementary_energy(L[:, e]) for e in range(m)], axis=1) if m else np.zeros((S, 0))
        return {
            "wrench": W,
            "joint_torque": TAU,
            "spring_load": L,
            "deflection": AD,
            "complementary_energy": PSI,
            "status": ST,
            "iterations": IT,
            "compatibility_residual": np.full(S, np.nan),
            "equilibrium_residual": np.linalg.norm(np.einsum("sij,sj->si", A_all, W) - b_all, axis=1),
            "null_space_dim": active.sum(axis=1) * self._dim - n_r,
            "unresolved_dim": np.zeros(S, dtype=np.int64),
            "wrench_std": np.full_like(W, np.nan),
            "spring_load_std": np.full_like(L, np.nan),
            "chi2": np.full(S, np.nan),
            "chi2_dof": np.full(S, np.nan),
        }


def _real_root(c: np.ndarray) -> float:
    """The real root of the increasing polynomial ``c0 + c1 a + c2 a^2 + c3 a^3``."""
    coeffs = np.trim_zeros(c[::-1], "f")
    roots = np.roots(coeffs)
    real = roots[np.abs(roots.imag) <= 1e-9 * max(1.0, float(np.max(np.abs(roots))))].real
    if real.size == 0:  # pragma: no cover - an increasing cubic always has one
        raise SolverError(f"no real root for law coefficients {c}")
    return float(real[np.argmin(np.abs(real))])

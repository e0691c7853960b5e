"""Estimators: from dynamics terms to contact wrenches, joint torques and spring states.

All estimators share this front end (input checks, contact sets, centres of pressure, result
assembly); they differ in how they pick the split of the total contact wrench:

* :class:`PinvEstimator` — minimum-norm split (the seeds' baseline; no physical meaning);
* :class:`EnergyEstimator` — minimum complementary energy of the springs (exact Newton);
* :class:`castigliano.estimators.nlp.NlpEstimator` — the same energy problem handed to a general
  NLP solver (CasADi/IPOPT), for cross-checks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import ClassVar

import numpy as np

from castigliano.dynamics import Dynamics, DynamicsTerms, check_state
from castigliano.errors import InputError, UnknownNameError
from castigliano.estimators import _kernel as K
from castigliano.model import RobotModel
from castigliano.results import Estimate

ContactSpec = Sequence[str] | Mapping[str, object] | np.ndarray | None


class Estimator:
    """Base class. Subclasses set :attr:`method` and may override :meth:`_solve`.

    Args:
        model: the robot model.
        tol: relative tolerance on the compatibility residual
            ``max_j |sum_e B_ej a_e| / max_j sum_e |B_ej a_e|`` (energy method).
        max_iter: Newton iteration cap.
        rank_tol: relative threshold on singular values of the base rows and on Hessian
            eigenvalues below which a direction counts as unresolved.
        min_normal_force: [N] below this vertical force a contact has no centre of pressure.
        warm_start: start Newton from the previous sample's solution (streaming, and batches
            in time order) when the contact set is unchanged.
    """

    method: ClassVar[str] = ""
    _code: ClassVar[int] = K.METHOD_PINV

    def __init__(
        self,
        model: RobotModel,
        *,
        tol: float = 1e-10,
        max_iter: int = 50,
        rank_tol: float = 1e-9,
        min_normal_force: float = 1.0,
        warm_start: bool = True,
    ):
        for name, v in (("tol", tol), ("rank_tol", rank_tol)):
            if not (np.isfinite(v) and 0 < v < 1):
                raise InputError(f"must be in (0, 1), got {v}", parameter=name)
        if int(max_iter) < 1:
            raise InputError(f"must be >= 1, got {max_iter}", parameter="max_iter")
        self.model = model
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.rank_tol = float(rank_tol)
        self.min_normal_force = float(min_normal_force)
        self.warm_start = bool(warm_start)
        self.dynamics = Dynamics(model)
        k = len(model.contacts)
        self._k = k
        self._dim = model.wrench_dim
        self._wscale = model.wrench_scale if self._code == K.METHOD_ENERGY else np.ones(k * self._dim)
        self._eidx = model.element_indices
        self._pidx = model.passive_indices
        lt = model.laws
        self._laws = (*lt.arrays, lt.range_lo, lt.range_hi)
        self._prev_w = np.zeros(k * self._dim)
        self._prev_a = np.zeros(self._eidx.size)
        self._prev_active: np.ndarray | None = None
        comps = model.wrench_components
        self._i_fz = comps.index("Fz")
        self._i_my = comps.index("My")
        self._i_mx = comps.index("Mx") if "Mx" in comps else -1
        nmax = max([c.sole.shape[0] for c in model.contacts if c.sole is not None] + [1])
        self._soles = np.zeros((k, nmax, 2))
        self._nsole = np.zeros(k, dtype=np.int64)
        for i, c in enumerate(model.contacts):
            if c.sole is not None:
                self._soles[i, : c.sole.shape[0]] = c.sole
                self._nsole[i] = c.sole.shape[0]

    # -- public API ------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start of the streaming :meth:`estimate`."""
        self._prev_active = None

    def estimate(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, contacts: ContactSpec = None) -> Estimate:
        """Estimate one sample (streaming: warm-starts from the previous call).

        Args:
            q, qd, qdd: state ``(nq,), (nv,), (nv,)`` in Pinocchio's order.
            contacts: names of the contacts in contact (default: all), or a boolean per contact.
        """
        q, qd, qdd = check_state(self.model, q, qd, qdd)
        if q.ndim != 1:
            raise InputError("estimate() takes one sample; use estimate_batch() for arrays", parameter="q")
        terms = self.dynamics(q, qd, qdd, check=False)
        active = self._active(contacts, None)
        return self.solve(terms, active)

    def estimate_batch(
        self,
        Q: np.ndarray,
        QD: np.ndarray,
        QDD: np.ndarray,
        contacts: ContactSpec = None,
        *,
        progress: Callable[[int], None] | None = None,
    ) -> Estimate:
        """Estimate ``S`` samples (arrays ``(S, nq), (S, nv), (S, nv)``).

        ``contacts``: ``None`` (all in contact), a sequence of names (same for all samples), an
        ``(S, k)`` boolean array, or a mapping ``{contact name: (S,) booleans}``.
        """
        Q, QD, QDD = check_state(self.model, Q, QD, QDD)
        if Q.ndim != 2:
            raise InputError("estimate_batch() takes arrays of samples (S, n)", parameter="q")
        active = self._active(contacts, Q.shape[0])
        terms = self.dynamics.batch(Q, QD, QDD, check=False, progress=progress)
        return self.solve(terms, active)

    def solve(self, terms: DynamicsTerms, active: np.ndarray | None = None) -> Estimate:
        """Estimate from precomputed dynamics terms (one sample or a batch)."""
        single = terms.n_samples is None
        S = 1 if single else int(terms.n_samples)  # type: ignore[arg-type]
        if active is None:
            active = np.ones((S, self._k), dtype=bool)
        active = np.asarray(active, dtype=bool).reshape(S, self._k)
        t = terms if not single else DynamicsTerms(*(np.asarray(getattr(terms, f))[None] for f in _TERM_FIELDS))
        out = self._solve(t, active)
        est = self._assemble(t, active, out)
        if single:
            est = est[0]
            self._prev_w = est.wrench.reshape(-1).copy()
            self._prev_a = est.deflection.copy()
            self._prev_active = active[0].copy()
        return est

    # -- internals -------------------------------------------------------------------------
    def _active(self, contacts: ContactSpec, S: int | None) -> np.ndarray:
        k = self._k
        names = self.model.contact_names
        shape = (k,) if S is None else (S, k)
        if contacts is None:
            return np.ones(shape, dtype=bool)
        if isinstance(contacts, Mapping):
            arr = np.zeros(shape, dtype=bool)
            for name, v in contacts.items():
                if name not in names:
                    raise UnknownNameError(str(name), "contact", list(names), parameter="contacts")
                vv = np.asarray(v, dtype=bool)
                if S is not None and vv.shape not in ((), (S,)):
                    raise InputError(
                        f"contact {name!r} flags must have shape ({S},), got {vv.shape}", parameter="contacts"
                    )
                arr[..., names.index(name)] = vv
            return arr
        if isinstance(contacts, np.ndarray) and contacts.dtype == bool:
            if contacts.shape != shape:
                raise InputError(f"contact flags must have shape {shape}, got {contacts.shape}", parameter="contacts")
            return contacts.copy()
        arr = np.zeros(k, dtype=bool)
        for name in contacts:
            if name not in names:
                raise UnknownNameError(str(name), "contact", list(names), parameter="contacts")
            arr[names.index(name)] = True
        return arr if S is None else np.broadcast_to(arr, shape).copy()

    def _rows(self, t: DynamicsTerms) -> tuple[np.ndarray, np.ndarray]:
        """Known rows ``A w = b``: base rows, plus passive joints (zero torque)."""
        A = np.swapaxes(t.jac_base, -1, -2)
        b = t.tau_base
        if self._pidx.size:
            A = np.concatenate([A, np.swapaxes(t.jac_joints[..., self._pidx], -1, -2)], axis=-2)
            b = np.concatenate([b, t.tau_joints[..., self._pidx]], axis=-1)
        return np.ascontiguousarray(A), np.ascontiguousarray(b)

    def _solve(self, t: DynamicsTerms, active: np.ndarray) -> dict[str, np.ndarray]:
        S = active.shape[0]
        A, b = self._rows(t)
        m = self._eidx.size
        mw = self._k * self._dim
        out = {
            "W": np.empty((S, mw)),
            "TAU": np.empty((S, self.model.n_joints)),
            "L": np.empty((S, m)),
            "AD": np.empty((S, m)),
            "PSI": np.empty((S, m)),
            "ST": np.empty(S, dtype=np.int64),
            "IT": np.empty(S, dtype=np.int64),
            "RES": np.empty(S),
            "EQ": np.empty(S),
            "NZ": np.empty(S, dtype=np.int64),
            "NU": np.empty(S, dtype=np.int64),
        }
        use_start = (
            self.warm_start
            and S == 1
            and self._prev_active is not None
            and bool(np.array_equal(self._prev_active, active[0]))
        )
        K.solve_batch(
            A,
            b,
            np.ascontiguousarray(t.jac_joints),
            np.ascontiguousarray(t.tau_joints),
            active,
            self._dim,
            self._wscale,
            self._eidx,
            *self._laws,
            self._code,
            self.tol,
            self.max_iter,
            self.rank_tol,
            self.warm_start,
            self._prev_w,
            self._prev_a,
            use_start,
            out["W"],
            out["TAU"],
            out["L"],
            out["AD"],
            out["PSI"],
            out["ST"],
            out["IT"],
            out["RES"],
            out["EQ"],
            out["NZ"],
            out["NU"],
        )
        return out

    def _assemble(self, t: DynamicsTerms, active: np.ndarray, out: dict[str, np.ndarray]) -> Estimate:
        S, k, d = active.shape[0], self._k, self._dim
        status = out["ST"]
        cop = np.empty((S, k, 3))
        inside = np.empty((S, k), dtype=bool)
        K.contact_outputs(
            out["W"],
            t.contact_position,
            t.contact_rotation,
            active,
            d,
            self._i_fz,
            self._i_my,
            self._i_mx,
            self._soles,
            self._nsole,
            self.min_normal_force,
            cop,
            inside,
            status,
        )
        m = self.model
        return Estimate(
            method=self.method,
            contact_names=m.contact_names,
            wrench_components=m.wrench_components,
            joint_names=m.joint_names,
            element_names=m.element_names,
            wrench=out["W"].reshape(S, k, d),
            contact_point=t.contact_position,
            cop=cop,
            cop_inside_sole=inside,
            active=active,
            joint_torque=out["TAU"],
            spring_load=out["L"],
            deflection=out["AD"],
            complementary_energy=out["PSI"],
            compatibility_residual=out["RES"],
            equilibrium_residual=out["EQ"],
            iterations=out["IT"],
            null_space_dim=out["NZ"],
            unresolved_dim=out["NU"],
            status=status,
        )


_TERM_FIELDS = ("tau_base", "tau_joints", "jac_base", "jac_joints", "contact_position", "contact_rotation")


class PinvEstimator(Estimator):
    """Minimum-norm split ``w = (J_b^T)^+ tau_dyn_b`` in raw SI units (the seeds' baseline).

    Its answer depends on units and on the point where wrenches are expressed.
    """

    method = "pinv"
    _code = K.METHOD_PINV


class EnergyEstimator(Estimator):
    """Minimum complementary energy of the compliant elements (Castigliano / Crotti–Engesser).

    ``z* = argmin sum_e Psi_e(l_e(z))`` over the feasible wrenches ``w = w_p + N z``; the
    stationarity conditions ``B^T a(l) = 0`` are the compatibility equations.
    """

    method = "energy"
    _code = K.METHOD_ENERGY


ESTIMATORS: dict[str, type[Estimator]] = {"pinv": PinvEstimator, "energy": EnergyEstimator}


def make_estimator(method: str, model: RobotModel, **options: object) -> Estimator:
    """An estimator by name: ``"energy"``, ``"pinv"`` or ``"nlp"`` (needs the ``nlp`` extra)."""
    if method == "nlp":
        from castigliano.estimators.nlp import NlpEstimator

        return NlpEstimator(model, **options)  # type: ignore[arg-type]
    if method not in ESTIMATORS:
        raise InputError(f"unknown method {method!r}; use 'energy', 'pinv' or 'nlp'", parameter="method")
    return ESTIMATORS[method](model, **options)  # type: ignore[arg-type]

"""Estimators: from dynamics terms to contact wrenches, joint torques and spring states.

All estimators share this front end (input checks, contact sets, centres of pressure, result
assembly); they differ in how they pick the split of the total contact wrench:

* :class:`PinvEstimator` — minimum-norm split (the seeds' baseline; no physical meaning);
* :class:`EnergyEstimator` — minimum complementary energy of the springs (exact Newton);
* :class:`castigliano.estimators.nlp.NlpEstimator` — the energy problem with linearized
  compatibility (``energy_linear``) handed to a general NLP solver (CasADi/IPOPT), for cross-checks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import pinocchio as pin

from castigliano._flags import BAD_INPUT
from castigliano.dynamics import Dynamics, DynamicsTerms, check_state
from castigliano.errors import InputError, ModelError, UnknownNameError
from castigliano.estimators import _kernel as K
from castigliano.kinematics import KinematicTree
from castigliano.measurement import equivalent_into, has_losses, loss_table
from castigliano.model import RobotModel
from castigliano.results import Estimate, EstimateLabels

ContactSpec = Sequence[str] | Mapping[str, object] | np.ndarray | None

#: (F7) initial prior std of the base rows' dynamics [N, and N m per metre of length scale], x the weight
BASE_SIGMA_REL = 0.01
#: (F7) floor of that std, x the weight
BASE_SIGMA_FLOOR_REL = 1e-4
#: (F7) factor of that std within ``impact_window`` samples of a contact change
IMPACT_SCALE = 10.0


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
        constraints: enforce the contact inequalities — unilateral ``Fz >= 0``, the friction pyramid
            ``|F_t| <= mu Fz``, the CoP inside the sole's convex hull — where the unconstrained
            estimate violates them (an active set, docs/design.md §6; flag ``CONSTRAINED``); samples
            that satisfy them are not changed at all. ``False``: report violations only (the flags
            ``TENSILE_CONTACT``, ``COP_OUTSIDE_SOLE``). The pseudo-inverse never enforces them.
    """

    method: ClassVar[str] = ""
    _code: ClassVar[int] = K.METHOD_PINV
    _compiled: ClassVar[bool] = True  # solved by the compiled kernel (streamable)

    def __init__(
        self,
        model: RobotModel,
        *,
        tol: float = 1e-10,
        max_iter: int = 50,
        rank_tol: float = 1e-9,
        min_normal_force: float = 1.0,
        warm_start: bool = True,
        constraints: bool = True,
    ):
        if not isinstance(constraints, bool | np.bool_):
            raise InputError(f"must be True or False, got {constraints!r}", parameter="constraints")
        for name, v in (("tol", tol), ("rank_tol", rank_tol), ("min_normal_force", min_normal_force)):
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating):
                raise InputError(f"must be a number, got {v!r}", parameter=name)
        for name, v in (("tol", tol), ("rank_tol", rank_tol)):
            if not (np.isfinite(v) and 0 < v < 1):
                raise InputError(f"must be in (0, 1), got {v}", parameter=name)
        if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
            raise InputError(f"must be an integer >= 1, got {max_iter!r}", parameter="max_iter")
        self.model = model
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.rank_tol = float(rank_tol)
        self.min_normal_force = float(min_normal_force)
        self.warm_start = bool(warm_start)
        self.constraints = bool(constraints)
        self.dynamics = Dynamics(model)
        k = len(model.contacts)
        self._k = k
        self._dim = model.wrench_dim
        self._wscale = model.wrench_scale if self._code != K.METHOD_PINV else np.ones(k * self._dim)
        self._eidx = model.element_indices
        self._pidx = model.passive_indices
        lt = model.laws
        self._laws = lt.kernel_args()
        self._deflection_range = np.ascontiguousarray(np.stack([lt.range_lo, lt.range_hi], axis=1))
        self._prev_active: np.ndarray | None = None
        self._stream: Stream | None = None
        self._chains: np.ndarray | None = None  # estimate_batch's chains, during its call
        mw, m = k * self._dim, self._eidx.size
        self._start = np.zeros(mw + m)  # [w, a] of the previous streaming sample
        # exact geometry: compiled forward kinematics of the contact frames, and the last closure gap
        tree = self.dynamics.tree  # None: a joint type the compiled kinematics do not know
        if tree is None and getattr(self, "geometry", "linear") == "exact":
            raise ModelError(
                "exact geometry needs the compiled forward kinematics, which do not support a joint of this "
                "model (see castigliano.kinematics); use EnergyEstimator(model, geometry='linear')",
                parameter="geometry",
                value="exact",
            )
        self._tree = (tree or KinematicTree.empty()).arrays
        self._contact_frames = np.arange(k, dtype=np.int64)
        self._wrench_rows = np.asarray(model.wrench_rows, dtype=np.int64)
        self._gap_state = np.full((2 * K.GAP_HISTORY, mw), np.nan)  # closure gaps of the last samples (exact geometry)
        self._no_configuration = np.empty((0, model.nq))  # linearized compatibility reads no q
        exact = getattr(self, "geometry", "linear") == "exact"
        # the fused solve's measurements: none by default (the FusedEstimator sets them per call)
        self._measured = np.empty((0, K.N_MEAS_ROWS, m))  # the fused solve's measurements (K.MEAS_* rows)
        self._measurement_model = np.empty((K.MM_N, m))  # K.MM_* rows: encoders, laws, losses
        self._measurement_model[K.MM_ENCODER_VARIANCE] = [e.measurement_variance for e in model.elements]
        self._measurement_model[K.MM_LAW_SIGMA] = [e.law_sigma for e in model.elements]
        self._measurement_model[K.MM_LOSSES :] = loss_table(model)
        self._layout = K.OutputLayout(n_wrench=mw, n_joints=model.n_joints, n_elements=m)
        self._labels = EstimateLabels.for_model(model, self.method)
        comps = model.wrench_components
        self._int_params, self._float_params = K.kernel_parameters(
            n_base=model.n_base,
            wrench_dim=self._dim,
            method=self._code,
            max_iter=self.max_iter,
            warm_start=self.warm_start,
            use_start=False,  # set per call
            i_fz=comps.index("Fz"),
            i_my=comps.index("My"),
            i_mx=comps.index("Mx") if "Mx" in comps else -1,
            tol=self.tol,
            rank_tol=self.rank_tol,
            min_normal_force=self.min_normal_force,
            geometry_exact=exact,
            geometry_max_iter=getattr(self, "geometry_max_iter", 25),
            geometry_tol=getattr(self, "geometry_tol", 1e-9),
            prestress_sigma=getattr(self, "prestress_sigma", 1e-3),
            dynamics_alpha=1.0 / getattr(self, "dynamics_window", 200.0),
            soft_base=getattr(self, "soft_base", False),
            base_sigma_floor=BASE_SIGMA_FLOOR_REL * model.weight,
            load_floor=K.LOAD_FLOOR_REL * model.weight,
            max_force=K.IMPLAUSIBLE_FORCE_REL * model.weight,
            constraints=self.constraints and self._code != K.METHOD_PINV,
            violation_tol=K.VIOLATION_TOL_REL * model.weight,
        )
        nmax = max([c.sole.shape[0] for c in model.contacts if c.sole is not None] + [1])
        self._soles = np.zeros((k, nmax, 2))
        self._nsole = np.zeros(k, dtype=np.int64)
        for i, c in enumerate(model.contacts):
            if c.sole is not None:
                self._soles[i, : c.sole.shape[0]] = c.sole
                self._nsole[i] = c.sole.shape[0]
        self._contact_model, self._sole_hull = contact_arrays(model)

    # -- public API ------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start of the streaming :meth:`estimate`."""
        self._prev_active = None
        self._stream = None

    def estimate(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, contacts: ContactSpec = None) -> Estimate:
        """Estimate one sample (streaming: warm-starts from the previous call).

        Args:
            q, qd, qdd: state ``(nq,), (nv,), (nv,)`` in Pinocchio's order.
            contacts: names of the contacts in contact (default: all), or a boolean per contact.

        Returns a fresh :class:`Estimate`; for a real-time loop without allocations use
        :meth:`stream`.
        """
        if not self._compiled:  # estimators that solve elsewhere (nlp)
            q, qd, qdd = check_state(self.model, q, qd, qdd)
            if q.ndim != 1:
                raise InputError("estimate() takes one sample; use estimate_batch() for arrays", parameter="q")
            return self.solve(self.dynamics(q, qd, qdd, check=False), self._active(contacts, None))
        if self._stream is None:
            self._stream = Stream(self)
        return self._stream.step(q, qd, qdd, contacts).copy()

    def _base_scale(self, active: np.ndarray) -> np.ndarray:
        """(F7) The base rows' prior std factor per sample: ``impact_scale`` within
        ``impact_window`` samples (before or after) of a change of the contact set, else 1;
        empty for the other methods."""
        if self._code != K.METHOD_FUSED or not getattr(self, "soft_base", False):
            return np.empty(0)
        S = active.shape[0]
        out = np.ones(S)
        if S > 1:
            change = np.flatnonzero((active[1:] != active[:-1]).any(axis=1)) + 1
            w = int(self.impact_window)
            for k in change:
                out[max(0, k - w) : min(S, k + w + 1)] = self.impact_scale
        return out

    def _initial_dynamics_state(self) -> np.ndarray:
        """The kernel's running statistics before the first sample: NaN for the loads' innovations
        (F6), the prior variance of each base row (F7: ``base_sigma``, moment rows times the
        model's length scale)."""
        m, nb = self._eidx.size, self.model.n_base
        state = np.full((2, m + nb), np.nan)
        sigma = getattr(self, "base_sigma", None)
        if sigma is None:
            sigma = BASE_SIGMA_REL * self.model.weight
        n_force = 2 if self.model.base == "planar" else 3
        scale = np.where(np.arange(nb) < n_force, 1.0, self.model.length_scale)
        # row 0 after the elements: the base rows' last corrections (none yet), row 1 their prior variance
        with np.errstate(over="ignore"):  # an absurd model weight: refused later by the solve
            state[1, m:] = (sigma * scale) ** 2
        return state

    def stream(self) -> Stream:
        """A real-time stepper: one sample per :meth:`Stream.step`, warm-started, preallocated
        buffers (the compiled call allocates only a few small work arrays); each step overwrites
        and returns the same :class:`Estimate`."""
        if not self._compiled:
            raise InputError(f"the {self.method!r} estimator has no real-time stream", parameter="method")
        return Stream(self)

    def estimate_batch(
        self,
        Q: np.ndarray,
        QD: np.ndarray,
        QDD: np.ndarray,
        contacts: ContactSpec = None,
        *,
        progress: Callable[[int], None] | None = None,
        chains: np.ndarray | Sequence[int] | None = None,
    ) -> Estimate:
        """Estimate ``S`` samples (arrays ``(S, nq), (S, nv), (S, nv)``).

        ``contacts``: ``None`` (all in contact), a sequence of names (same for all samples), an
        ``(S, k)`` boolean array, or a mapping ``{contact name: (S,) booleans}``.

        Each sample warm-starts from the one before (``warm_start``), so its answer depends on
        where the batch begins (at the solver's tolerance). ``chains``: the rows (increasing; row 0
        always) where an independent chain of warm starts begins, cold; the chains are solved on
        all cores (numba threads) and a row's answer depends only on its chain (the deflection fixed
        point's passes, ``docs/long-logs.md``). Only where :attr:`supports_chains`.
        ``progress(n)``: called every 1000 samples of the dynamics terms with the number done.
        """
        Q, QD, QDD = check_state(self.model, Q, QD, QDD)
        if Q.ndim != 2:
            raise InputError("estimate_batch() takes arrays of samples (S, n)", parameter="q")
        S = Q.shape[0]
        active = self._active(contacts, S)
        first = None
        if chains is not None:
            if not self.supports_chains:
                raise InputError(f"the {self.method!r} estimator cannot solve in independent chains",
                                 parameter="chains")  # fmt: skip
            given = np.asarray(chains, dtype=np.int64).ravel()
            if given.size and (given[0] < 0 or given[-1] >= max(S, 1) or np.any(np.diff(given) <= 0)):
                raise InputError(f"must be increasing rows in [0, {S}), got {given}", parameter="chains")
            first = np.unique(np.concatenate([[0], given, [S]])).astype(np.int64) if S else np.zeros(1, np.int64)
        terms = self.dynamics.batch(Q, QD, QDD, check=False, progress=progress)
        self._chains = first
        try:
            return self._solve_states(Q, terms, active)
        finally:
            self._chains = None

    @property
    def supports_chains(self) -> bool:
        """Whether :meth:`estimate_batch` takes ``chains``: a compiled solve without running statistics."""
        return self._compiled and self._code != K.METHOD_FUSED

    def _solve_states(self, Q: np.ndarray, terms: DynamicsTerms, active: np.ndarray) -> Estimate:
        """Solve a batch whose configurations ``Q`` are known (hook for methods that need them)."""
        return self.solve(terms, active)

    def solve(self, terms: DynamicsTerms, active: np.ndarray | None = None) -> Estimate:
        """Estimate from precomputed dynamics terms (one sample or a batch).

        A single sample warm-starts from the previous single-sample call (streaming).
        """
        single = terms.n_samples is None
        S = 1 if single else int(terms.n_samples)  # type: ignore[arg-type]
        if active is None:
            active = np.ones((S, self._k), dtype=bool)
        else:
            active = np.asarray(active, dtype=bool).reshape(S, self._k)
        t = terms.as_batch()
        out = self._solve(t, active, single)
        if "cop" not in out:  # estimators that solve elsewhere (nlp): centres of pressure here
            out["cop"] = np.empty((S, self._k, 3))
            out["cop_inside_sole"] = np.empty((S, self._k), dtype=bool)
            K.contact_outputs(
                out["wrench"],
                t.contact_position,
                t.contact_rotation,
                active,
                self._int_params,
                self._float_params,
                self._soles,
                self._nsole,
                out["cop"],
                out["cop_inside_sole"],
                out["status"],
            )
            if single:
                out = {key: v[0] for key, v in out.items()}
        if single:
            self._prev_active = active[0]
            return self._assemble(terms, active[0], out)
        return self._assemble(t, active, out)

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
                vv = _flags(v, f"contacts[{name!r}]")
                if S is not None and vv.shape not in ((), (S,)):
                    raise InputError(
                        f"contact {name!r} flags must have shape ({S},), got {vv.shape}", parameter="contacts"
                    )
                arr[..., names.index(name)] = vv
            return arr
        if isinstance(contacts, str):  # one name, not its letters
            contacts = [contacts]
        if isinstance(contacts, np.ndarray) and contacts.dtype != bool and contacts.dtype.kind in "iuf":
            contacts = _flags(contacts, "contacts")  # 0/1 flags as numbers (what read_log gives)
        if not isinstance(contacts, np.ndarray | list | tuple):
            raise InputError(
                f"contacts must be contact names, a mapping {{name: flags}} or flags of shape {shape}, "
                f"got {type(contacts).__name__}",
                parameter="contacts",
            )
        if isinstance(contacts, np.ndarray) and contacts.dtype == bool:
            if contacts.shape != shape:
                raise InputError(f"contact flags must have shape {shape}, got {contacts.shape}", parameter="contacts")
            return contacts.copy()
        if isinstance(contacts, np.ndarray) or any(not isinstance(c, str) for c in contacts):
            raise InputError(
                "contacts must be contact names, a mapping {name: flags}, or boolean (or 0/1) flags of shape "
                f"{shape}, got {type(contacts).__name__}",
                parameter="contacts",
            )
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

    def _solve(
        self, t: DynamicsTerms, active: np.ndarray, single: bool, configuration: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """The kernel's outputs, keyed by :class:`Estimate` field (all but ``contact_point``,
        ``active``; ``wrench`` flat ``(..., m_w)``); one-sample views without the sample axis."""
        S, k = active.shape
        values = np.empty((S, self._layout.n_values))
        counts = np.empty((S, K.N_INT_OUTPUTS), dtype=np.int64)
        cop = np.empty((S, k, 3))
        cop_inside_sole = np.empty((S, k), dtype=bool)
        prev = self._prev_active
        int_params = self._int_params
        int_params[K.IP_N_BASE] = t.n_base
        use_start = single and self.warm_start and prev is not None and bool((prev == active[0]).all())
        int_params[K.IP_USE_START] = use_start
        rest = (
            self._tree,
            self._contact_frames,
            self._wrench_rows,
        )
        tail = (
            self._measured,
            self._measurement_model,
            self._initial_dynamics_state(),  # a batch starts its running statistics afresh (F6, F7)
            self._base_scale(active),
            t.contact_position,
            t.contact_rotation,
            self._soles,
            self._nsole,
            self._contact_model,
            self._sole_hull,
            self._layout.offsets,
            values,
            counts,
            cop,
            cop_inside_sole,
        )
        head = (t.jacobian, t.tau, self._pidx, active, self._wscale, self._eidx, self._laws, self._deflection_range,
                int_params, self._float_params)  # fmt: skip
        conf = self._no_configuration if configuration is None else configuration
        try:
            if self._chains is not None:  # estimate_batch(chains=): independent chains on all cores
                K.solve_chains(self._chains, *head, conf, *rest, *tail)
            else:
                start = self._start if single else self._start.copy()
                gap_state = self._gap_state if single else self._gap_state.copy()
                K.solve_batch(*head, start, conf, *rest, gap_state, *tail)
        except np.linalg.LinAlgError as exc:  # finite terms that overflow inside the solve (absurd model numbers)
            raise ModelError(
                f"the solve overflowed ({exc}): the model's masses, inertias or stiffnesses are out of any "
                f"physical range (weight {self.model.weight:.6g} N)",
                parameter="model",
            ) from None
        iterations = counts[:, K.OUT_GEOMETRY_ITERATIONS]
        self.geometry_iterations = int(iterations.max()) if S else 0
        if not single:
            self.sample_geometry_iterations = iterations.copy()  # (S,) of this batch
        if single:  # one-sample views, no leading axis
            values, counts, cop, cop_inside_sole = values[0], counts[0], cop[0], cop_inside_sole[0]
        return {**self._layout.views(values, counts), "cop": cop, "cop_inside_sole": cop_inside_sole}

    def _assemble(self, t: DynamicsTerms, active: np.ndarray, out: dict[str, np.ndarray]) -> Estimate:
        return self._estimate(out, t.contact_position, active)

    def _estimate(self, out: dict[str, np.ndarray], contact_point: np.ndarray, active: np.ndarray) -> Estimate:
        """An :class:`Estimate` on the arrays of :meth:`_solve` (not copied)."""
        fields = dict(out)
        fields["wrench"] = out["wrench"].reshape((*active.shape, self._dim))
        fields["wrench_std"] = out["wrench_std"].reshape((*active.shape, self._dim))
        return Estimate(labels=self._labels, contact_point=contact_point, active=active, **fields)


class Stream:
    """One sample per :meth:`step`, for a real-time loop.

    All buffers are allocated once; :meth:`step` overwrites and returns the same
    :class:`Estimate` (take ``.copy()`` to keep one). Each step warm-starts from the previous
    one while the contact set is unchanged. Cost: the dynamics terms (Pinocchio) plus one
    compiled call (see ``make bench``).
    """

    def __init__(self, estimator: Estimator):
        e = self.estimator = estimator
        m = e.model
        k, dim, nv = e._k, e._dim, m.nv
        self._q = np.empty((1, m.nq))  # read by exact geometry
        self._measured = np.full((1 if e._code == K.METHOD_FUSED else 0, K.N_MEAS_ROWS, e._eidx.size), np.nan)
        self._velocity_index = np.ascontiguousarray(e.model.n_base + e.model.element_indices, dtype=np.int64)
        vi = self._velocity_index  # the elements' joints in order (the usual case): a slice, no gather
        contiguous = vi.size > 0 and bool(np.array_equal(vi, np.arange(vi[0], vi[0] + vi.size)))
        self._velocity_key: slice | np.ndarray = slice(int(vi[0]), int(vi[0]) + vi.size) if contiguous else vi
        # step()'s short path for one float array of measurements (what _measurements() makes of it,
        # without its general checks and array traffic, ~9 µs): the constant rows written once here,
        # the raw deflections (and the joints' velocities, for the losses) copied in per step, and
        # the kernel turns them into the rows _measurements() writes (K.IP_RAW_MEASUREMENTS)
        if self._measured.shape[0]:
            self._measured[0, K.MEAS_VARIANCE] = 0.0  # without losses (with: written by the kernel)
            self._measured[0, K.MEAS_DYNAMICS_VARIANCE] = e._dynamics_variance
            self._meas_shape = (e._eidx.size,)
            self._meas_deflection = self._measured[0, K.MEAS_DEFLECTION]
            self._meas_velocity = self._measured[0, K.MEAS_JOINT_VELOCITY]
            self._raw_mode = 2 if e.fuse_loads else 1  # 2: the full band is the same signal
        self._raw = False  # the value of K.IP_RAW_MEASUREMENTS in _int_params (written when it changes)
        self._dynamics_state = e._initial_dynamics_state()  # running statistics (F6, F7)
        self._base_scale1 = np.ones(1 if e._code == K.METHOD_FUSED else 0)  # (F7) near a contact change
        self._since_change = 1 << 30  # samples since the contact set last changed
        self._stepped = False  # a step has run since the stream began or was reset
        self._gap_state = np.full((2 * K.GAP_HISTORY, k * dim), np.nan)
        self._tau = np.empty((1, nv))
        self._jac = np.empty((1, k * dim, nv))
        self._pos = np.empty((1, k, 3))
        self._rot = np.empty((1, k, 3, 3))
        self._active = np.ones((1, k), dtype=bool)
        self._values = np.empty((1, e._layout.n_values))
        self._counts = np.zeros((1, K.N_INT_OUTPUTS), dtype=np.int64)
        self._cop = np.empty((1, k, 3))
        self._cop_inside_sole = np.empty((1, k), dtype=bool)
        self._start = np.zeros(e._start.size)
        self._int_params = e._int_params.copy()
        self._int_params[K.IP_N_BASE] = m.n_base
        self._have_prev = False
        self._eval = e.dynamics._eval_into
        # with the compiled kinematics the kernel fills the Jacobians and poses itself: one
        # Pinocchio call (RNEA) and one compiled call per step
        self._kernel_kinematics = e.dynamics.tree is not None
        self._int_params[K.IP_KINEMATICS] = self._kernel_kinematics
        self._pin_model, self._pin_data = m.pin, e.dynamics.data
        # per-step constants and views (Python attribute and view creation costs ~0.1 us each)
        self._q_shape, self._v_shape, self._spatial = (m.nq,), (m.nv,), m.base == "spatial"
        self._q0, self._tau0 = self._q[0], self._tau[0]
        self._status0 = self._counts[0, K.OUT_STATUS : K.OUT_STATUS + 1]
        self._all_key = np.ones(k, dtype=bool).tobytes()
        self._key = self._active[0].tobytes()  # contact set of the last step (warm start when unchanged)
        self._args = (  # K.solve_batch's arguments after jacobian and tau_dyn, in its order
            e._pidx,
            self._active,
            e._wscale,
            e._eidx,
            e._laws,
            e._deflection_range,
            self._int_params,
            e._float_params,
            self._start,
            self._q,
            e._tree,
            e._contact_frames,
            e._wrench_rows,
            self._gap_state,
            self._measured,
            e._measurement_model,
            self._dynamics_state,
            self._base_scale1,
            self._pos,
            self._rot,
            e._soles,
            e._nsole,
            e._contact_model,
            e._sole_hull,
            e._layout.offsets,
            self._values,
            self._counts,
            self._cop,
            self._cop_inside_sole,
        )
        out = e._layout.views(self._values[0], self._counts[0])
        out.update(cop=self._cop[0], cop_inside_sole=self._cop_inside_sole[0])
        self.result = e._estimate(out, self._pos[0], self._active[0])

    def reset(self) -> None:
        """Forget the warm start (and the fused loads' running innovation variance)."""
        self._have_prev = False
        self._dynamics_state[:] = self.estimator._initial_dynamics_state()
        self._since_change = 1 << 30
        self._base_scale1[:] = 1.0
        self._stepped = False

    @property
    def geometry_iterations(self) -> int:
        """Closure fixed-point iterations of the last step (exact geometry; 0 linearized)."""
        return int(self._counts[0, K.OUT_GEOMETRY_ITERATIONS])

    def step(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        qdd: np.ndarray,
        contacts: ContactSpec = None,
        measured_deflection: np.ndarray | None = None,
        measured_deflection_rate: np.ndarray | None = None,
    ) -> Estimate:
        """Estimate one sample; returns :attr:`result`, overwritten in place.

        ``measured_deflection`` ``(m,)`` (the fused estimator): deflections measured by motor
        encoders in ``model.element_names`` order, NaN where not measured; ``None``: none.
        ``measured_deflection_rate`` ``(m,)``: their rates, for the elements' dampers (``None``:
        ignored; friction uses ``qd``)."""
        e = self.estimator
        if self._measured.shape[0]:
            if measured_deflection is None:
                self._measured[0, K.MEAS_DEFLECTION] = np.nan
                self._measured[0, K.MEAS_FULL_BAND] = np.nan
                if self._raw:
                    self._int_params[K.IP_RAW_MEASUREMENTS] = 0
                    self._raw = False
            elif (
                measured_deflection_rate is None
                and type(measured_deflection) is np.ndarray
                and measured_deflection.shape == self._meas_shape
                and measured_deflection.dtype == np.float64
                and (not e._losses or (type(qd) is np.ndarray and qd.shape == self._v_shape and qd.dtype == np.float64))
            ):  # the short path: the kernel writes the same rows as _measurements() below, to the bit
                # (and refuses an inf deflection as BAD_INPUT: raised below, as _measurements() would)
                self._meas_deflection[:] = measured_deflection
                if e._losses:  # friction (q̇ of each element's joint) and viscous terms; a non-finite
                    self._meas_velocity[:] = qd[self._velocity_key]  # q̇ is named by check_state below
                if not self._raw:
                    self._int_params[K.IP_RAW_MEASUREMENTS] = self._raw_mode
                    self._raw = True
            else:
                vel = np.asarray(qd, dtype=float)[self._velocity_index] if e._losses else None
                self._measured[0] = e._measurements(measured_deflection, measured_deflection_rate, vel, None)[0]
                if self._raw:
                    self._int_params[K.IP_RAW_MEASUREMENTS] = 0
                    self._raw = False
        elif measured_deflection is not None:
            raise InputError(
                f"the {e.method!r} estimator takes no measurements: use method 'fused'", parameter="method"
            )
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        qdd = np.asarray(qdd, dtype=float)
        if (
            q.shape != self._q_shape
            or qd.shape != self._v_shape
            or qdd.shape != self._v_shape
            or (self._spatial and abs(q[3:7] @ q[3:7] - 1.0) > 1e-6)
        ):
            check_state(e.model, q, qd, qdd)  # raises with the details
            raise InputError("step() takes one sample; use estimate_batch() for arrays", parameter="q")
        act = self._active[0]
        if contacts is None:
            key = self._all_key
            if key != self._key:
                act[:] = True
        else:
            act[:] = e._active(contacts, None)
            key = act.tobytes()
        self._q0[:] = q
        if self._kernel_kinematics:
            self._tau0[:] = pin.rnea(self._pin_model, self._pin_data, q, qd, qdd)
        else:
            self._eval(q, qd, qdd, self._tau0, self._jac[0], self._pos[0], self._rot[0])
        self._int_params[K.IP_USE_START] = self._have_prev and key == self._key and e.warm_start
        if self._base_scale1.shape[0]:  # causal: the samples after a change of the contact set
            if self._stepped and key != self._key:
                self._since_change = 0
                self._base_scale1[0] = e.impact_scale
            elif self._since_change <= e.impact_window:  # inside the window: count, and leave it
                self._since_change += 1
                if self._since_change > e.impact_window:
                    self._base_scale1[0] = 1.0
            self._stepped = True
        self._key = key
        K.solve_batch(self._jac, self._tau, *self._args)
        if self._status0[0] & BAD_INPUT:
            self._have_prev = False
            if self._raw:
                _measured_deflection(e.model, measured_deflection, None)  # names an inf measurement
            check_state(e.model, q, qd, qdd)  # names the NaN or inf
            raise InputError("the dynamics terms are not finite at this state", parameter="q")
        self._have_prev = True
        return self.result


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

    Args:
        geometry: ``"exact"`` (default): the motor-side configuration ``q_m = q (+) u`` (SEA joints at
            ``q + a``, passive springs at rest, base and passive joints free) places every
            active contact frame exactly where it is at ``q``; solved by fixed-point iterations
            on the closure gap ``c = J u - r(u)`` inside the compiled kernel (one solve and one
            compiled forward-kinematics pass per iteration, docs/design.md (G1)-(G3)); streams,
            the gap warm-started from the previous samples (``make bench``: ~1.3x the linear
            step). ``"linear"`` (method ``energy_linear``): compatibility linearized at the
            measured pose — the deflections move the feet by ``J u = 0`` to first order; exact
            to ``O(a^2)`` (~2 mm of foot motion at 6° of knee deflection: a vertical-split bias
            of a few N on exo2d, docs/results.md).
        geometry_tol: [m, rad] stop when the closure gap changes by less than this (1 nm). The
            iterations converge linearly with a rate of about the largest deflection [rad]
            (~0.1 on exo2d: 5-9 iterations from zero, 1-3 warm-started at 1 kHz).
        geometry_max_iter: cap of the fixed-point iterations (samples still moving get MAX_ITER).
        **options: see :class:`Estimator`.

    With ``geometry="exact"`` the result's ``compatibility_residual`` is the residual of the
    gapped equations ``B^T a = N^T S c`` of the last solve and ``iterations`` its Newton
    iterations; :attr:`geometry_iterations` is the largest number of fixed-point iterations of
    a sample in the last batch call (``estimate_batch``; ``sample_geometry_iterations`` those of each
    sample, ``(S,)``; a stream's own count of its last step is :attr:`Stream.geometry_iterations`).
    In ``RANK_DEFICIENT`` samples the unresolved directions keep the minimum-norm rule, so the
    closure stays open along them (micrometres on exo2d).
    """

    method = "energy"
    _code = K.METHOD_ENERGY

    def __init__(
        self,
        model: RobotModel,
        *,
        geometry: str = "exact",
        geometry_tol: float = 1e-9,
        geometry_max_iter: int = 25,
        **options: Any,
    ):
        if geometry not in ("linear", "exact"):
            raise InputError(f"must be 'linear' or 'exact', got {geometry!r}", parameter="geometry")
        if not (np.isfinite(geometry_tol) and geometry_tol > 0):
            raise InputError(f"must be > 0, got {geometry_tol}", parameter="geometry_tol")
        if int(geometry_max_iter) < 1:
            raise InputError(f"must be >= 1, got {geometry_max_iter}", parameter="geometry_max_iter")
        # before the base class builds the result labels and the kernel parameters
        self.geometry = geometry
        self.geometry_tol = float(geometry_tol)
        self.geometry_max_iter = int(geometry_max_iter)
        if geometry == "linear":
            self.method = "energy_linear"
        super().__init__(model, **options)
        self.geometry_iterations = 0  # largest fixed-point iterations of a sample in the last batch call
        self.sample_geometry_iterations = np.zeros(0, dtype=np.int64)  # each sample's, in that call

    def linearized(self) -> EnergyEstimator:
        """An :class:`EnergyEstimator` with linearized compatibility (``geometry="linear"``) and this
        one's other energy options (a subclass's own options, e.g. the fused estimator's, are not
        carried); itself if it is a linearized energy estimator already."""
        if self.geometry == "linear" and type(self) is EnergyEstimator:
            return self
        options = {name: getattr(self, name) for name in estimator_option_names("energy_linear")}
        return EnergyEstimator(self.model, geometry="linear", **options)

    def solve(self, terms: DynamicsTerms, active: np.ndarray | None = None) -> Estimate:
        if self.geometry == "exact":  # the closure needs the configurations, not only the terms
            raise InputError(
                "geometry='exact' needs the configurations for its forward kinematics: use estimate_batch(Q, QD, QDD)",
                parameter="geometry",
            )
        return super().solve(terms, active)

    def _solve_states(self, Q: np.ndarray, terms: DynamicsTerms, active: np.ndarray) -> Estimate:
        if self.geometry == "linear":
            return super()._solve_states(Q, terms, active)
        return self._assemble(terms, active, self._solve(terms, active, False, np.ascontiguousarray(Q)))


class FusedEstimator(EnergyEstimator):
    """The energy method fused with measured SEA deflections (motor encoders), with uncertainty.

    Per sample, from the energy solution ``z_E`` (exact geometry by default), Newton on the
    split coordinates ``z`` minimizes (docs/design.md §5)

        sum_{e measured} (a_e(z) - a_meas,e)^2 / sigma_e^2  +  |B^T a(z) - N^T S c|^2 / sigma_c^2     (F4)

    — the measured deflections ``a_meas = motor - q`` with the variance of two encoder counts
    and the law's relative uncertainty, and the compatibility as a prior of scale ``sigma_c``
    (``prestress_sigma`` [m]: the closure error the motor side may impose, pre-stress) —, keeping
    the floating-base rows exact. Returns the posterior standard deviation of every wrench component
    and spring load (``Estimate.wrench_std``, ``spring_load_std``) and the measurements'
    ``chi2`` (flag ``MEASUREMENT_MISMATCH`` above its 99.9 % quantile). Without measurements it is
    the energy method; with every SEA measured and noise-free, the torque-determined split.

    Args:
        prestress_sigma: [m] scale of the compatibility prior (default 1 cm: on the bench the
            controller's weight-transfer feed-forwards open the motor-side chain by ~cm; 1 mm held
            the unloading error at 2.0 % BW, 1 cm and more give 1.07 %).
        **options: see :class:`EnergyEstimator`.
    """

    method = "fused"
    _code = K.METHOD_FUSED

    def __init__(
        self,
        model: RobotModel,
        *,
        prestress_sigma: float = 1e-2,
        fuse_loads: bool = True,
        dynamics_sigma: float | Mapping[str, float] | None = None,
        dynamics_window: float = 200.0,
        soft_base: bool = True,
        base_sigma: float | None = None,
        impact_scale: float = IMPACT_SCALE,
        impact_window: float = 100.0,
        **options: Any,
    ):
        if isinstance(prestress_sigma, bool) or not (
            isinstance(prestress_sigma, int | float) and np.isfinite(prestress_sigma) and prestress_sigma > 0
        ):
            raise InputError(f"must be a length > 0 [m], got {prestress_sigma!r}", parameter="prestress_sigma")
        self.prestress_sigma = float(prestress_sigma)
        if not isinstance(fuse_loads, bool):
            raise InputError(f"must be True or False, got {fuse_loads!r}", parameter="fuse_loads")
        self.fuse_loads = fuse_loads
        if not isinstance(soft_base, bool):
            raise InputError(f"must be True or False, got {soft_base!r}", parameter="soft_base")
        self.soft_base = soft_base
        for name, v in (("impact_scale", impact_scale), ("impact_window", impact_window)):
            if isinstance(v, bool) or not (isinstance(v, int | float) and np.isfinite(v) and v >= 1):
                raise InputError(f"must be a number >= 1, got {v!r}", parameter=name)
        self.impact_scale, self.impact_window = float(impact_scale), float(impact_window)
        if base_sigma is not None:
            self.base_sigma = _std(base_sigma, "base_sigma")
            if not self.base_sigma > 0:
                raise InputError("must be > 0 [N]", parameter="base_sigma")
        if isinstance(dynamics_window, bool) or not (
            isinstance(dynamics_window, int | float) and np.isfinite(dynamics_window) and dynamics_window >= 1
        ):
            raise InputError(f"must be a number of samples >= 1, got {dynamics_window!r}", parameter="dynamics_window")
        self.dynamics_window = float(dynamics_window)
        self._dynamics_variance = _dynamics_variance(model, dynamics_sigma)
        bad = [e.joint for e in model.elements if not (e.measurement_variance > 0 and e.law_sigma >= 0)]
        if bad:
            raise InputError(
                f"the encoder resolutions must be > 0 and the law sigma >= 0 (elements {', '.join(bad)})",
                parameter="model",
            )
        super().__init__(model, **options)
        self.method = "fused"
        self._losses = has_losses(model)  # dampers or friction declared: correct the measurements
        self._losses_table = loss_table(model)
        self._no_rows = np.empty((0, len(model.elements)))
        self._labels = EstimateLabels.for_model(model, "fused")

    def estimate(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        qdd: np.ndarray,
        contacts: ContactSpec = None,
        measured_deflection: np.ndarray | None = None,
        measured_deflection_rate: np.ndarray | None = None,
    ) -> Estimate:
        if self._stream is None:
            self._stream = Stream(self)
        return self._stream.step(q, qd, qdd, contacts, measured_deflection, measured_deflection_rate).copy()

    def estimate_batch(
        self,
        Q: np.ndarray,
        QD: np.ndarray,
        QDD: np.ndarray,
        contacts: ContactSpec = None,
        *,
        measured_deflection: np.ndarray | None = None,
        measured_deflection_rate: np.ndarray | None = None,
        full_band_deflection: np.ndarray | None = None,
        full_band_deflection_rate: np.ndarray | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> Estimate:
        """:meth:`Estimator.estimate_batch` with ``measured_deflection (S, m)`` [rad | m] in
        ``model.element_names`` order, NaN where an element is not measured (``None``: none), and
        their rates ``measured_deflection_rate (S, m)`` [rad/s | m/s] for the elements' dampers
        (``None``: ignored). Friction takes the joint velocities from ``QD``.
        ``full_band_deflection (S, m)``: the same deflections unfiltered, whose loads update the
        joint loads (F6; ``None``: ``measured_deflection``) — a log's pipeline low-passes the
        deflections for the split, in the kinematics' bandwidth, and keeps the raw ones for this;
        ``full_band_deflection_rate (S, m)`` their rates for the dampers (``None``:
        ``measured_deflection_rate``)."""
        n = np.asarray(Q).shape[0] if np.ndim(Q) == 2 else None
        if measured_deflection is not None:
            velocity = None
            if self._losses and n is not None:
                velocity = np.asarray(QD, dtype=float)[:, self.model.n_base + self.model.element_indices]
            self._measured = self._measurements(
                measured_deflection,
                measured_deflection_rate,
                velocity,
                n,
                full_band=full_band_deflection,
                full_band_rate=full_band_deflection_rate,
            )
        try:
            return super().estimate_batch(Q, QD, QDD, contacts, progress=progress)
        finally:
            self._measured = np.empty((0, K.N_MEAS_ROWS, self._eidx.size))

    def solve(
        self,
        terms: DynamicsTerms,
        active: np.ndarray | None = None,
        *,
        measured_deflection: np.ndarray | None = None,
        measured_deflection_rate: np.ndarray | None = None,
        joint_velocity: np.ndarray | None = None,
    ) -> Estimate:
        """:meth:`Estimator.solve` with the measurements of :meth:`estimate_batch`;
        ``joint_velocity (S, m)`` [rad/s | m/s]: ``q̇`` of each element's joint, for friction."""
        if measured_deflection is not None:
            self._measured = self._measurements(
                measured_deflection, measured_deflection_rate, joint_velocity, terms.n_samples or 1
            )
        try:
            return super().solve(terms, active)
        finally:
            self._measured = np.empty((0, K.N_MEAS_ROWS, self._eidx.size))

    def _measurements(
        self,
        deflection: object,
        rate: object | None,
        velocity: np.ndarray | None,
        n: int | None,
        *,
        full_band: object | None = None,
        full_band_rate: object | None = None,
    ) -> np.ndarray:
        """The kernel's ``(S, N_MEAS_ROWS, m)`` measurements (``K.MEAS_*`` rows): equivalent
        deflections and their extra variance (:func:`castigliano.measurement.equivalent_deflection`),
        the dynamics variance (NaN: the running estimate) and the full-band equivalent deflections."""

        def rows(x: object | None, name: str = "measured_deflection") -> np.ndarray | None:
            if x is None:
                return None
            arr = _measured_deflection(self.model, x, n, name)
            return arr if arr.ndim == 2 else arr[None]

        a, r = rows(deflection), rows(rate, "measured_deflection_rate")
        assert a is not None
        S, m = a.shape
        out = np.empty((S, K.N_MEAS_ROWS, m))
        none = self._no_rows
        v = rows(velocity, "joint_velocity")  # checked: equivalent_into indexes it per element
        vel = none if v is None else v
        work = np.empty((S, m))
        equivalent_into(self._laws, self._losses_table, a, none if r is None else r, vel, work, out[:, K.MEAS_VARIANCE])
        out[:, K.MEAS_DEFLECTION] = work
        out[:, K.MEAS_DYNAMICS_VARIANCE] = self._dynamics_variance
        out[:, K.MEAS_JOINT_VELOCITY] = np.nan if v is None else v  # the losses' (informative: not raw)
        if not self.fuse_loads:
            out[:, K.MEAS_FULL_BAND] = np.nan
        elif full_band is None:
            out[:, K.MEAS_FULL_BAND] = out[:, K.MEAS_DEFLECTION]
        else:
            fb = rows(full_band, "full_band_deflection")
            assert fb is not None
            fr = rows(full_band_rate, "full_band_deflection_rate")
            rr = r if fr is None else fr
            equivalent_into(self._laws, self._losses_table, fb, none if rr is None else rr, vel, work, np.empty((S, m)))
            out[:, K.MEAS_FULL_BAND] = work
        return out


def _dynamics_variance(model: RobotModel, sigma: float | Mapping[str, float] | None) -> np.ndarray:
    """``(m,)`` variance [N² m² | N²] of each element's joint-row dynamics for the fused loads (F6)
    from ``dynamics_sigma``: ``None`` → NaN (the running innovation estimate), one std for all, or
    ``{joint: std}`` (the others running)."""
    m = len(model.elements)
    out = np.full(m, np.nan)
    if sigma is None:
        return out
    if isinstance(sigma, Mapping):
        for j, v in sigma.items():
            if j not in model.element_names:
                raise UnknownNameError(str(j), "compliant joint", list(model.element_names), parameter="dynamics_sigma")
            out[model.element_names.index(j)] = _std(v, f"dynamics_sigma.{j}")
        return out**2
    return np.full(m, _std(sigma, "dynamics_sigma")) ** 2


def _std(v: object, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not (np.isfinite(v) and v >= 0):
        raise InputError(f"must be a standard deviation >= 0 [N m | N], got {v!r}", parameter=name)
    return float(v)


def contact_arrays(model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's per-contact arrays: ``contact_model (k, K.CM_N)`` (kind code, friction, line axis,
    hull size) and ``sole_hull (k, n_max, 2)``, each sole's convex hull counter-clockwise (the CCW
    hull of a convex sole is the sole). A planar line contact is a point (``My = 0``)."""
    k = len(model.contacts)
    hulls = [_convex_hull(c.sole) if c.sole is not None else np.zeros((0, 2)) for c in model.contacts]
    hull = np.zeros((k, max([h.shape[0] for h in hulls] + [1]), 2))
    cm = np.zeros((k, K.CM_N))
    for i, (c, h) in enumerate(zip(model.contacts, hulls, strict=True)):
        kind = {"flat": K.KIND_FLAT, "point": K.KIND_POINT, "line": K.KIND_LINE}[c.kind]
        if kind == K.KIND_LINE and model.base == "planar":
            kind = K.KIND_POINT
        cm[i, K.CM_KIND] = kind
        cm[i, K.CM_FRICTION] = c.friction
        cm[i, K.CM_AXIS : K.CM_AXIS + 3] = c.axis
        cm[i, K.CM_N_HULL] = h.shape[0]
        hull[i, : h.shape[0]] = h
    return cm, hull


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2D points (Andrew's monotone chain), collinear points dropped."""
    pts = sorted({(float(x), float(y)) for x, y in np.asarray(points, dtype=float)})
    if len(pts) < 3:
        return np.zeros((0, 2))

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for pt in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], pt) <= 0:
            lower.pop()
        lower.append(pt)
    for pt in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], pt) <= 0:
            upper.pop()
        upper.append(pt)
    hull = np.array(lower[:-1] + upper[:-1])
    return hull if hull.shape[0] >= 3 else np.zeros((0, 2))


def _flags(x: object, name: str) -> np.ndarray:
    """Contact flags as booleans: bools, or the numbers 0 and 1 (NaN and anything else refused)."""
    arr = np.asarray(x)
    if arr.dtype == bool:
        return arr
    try:
        num = arr.astype(float)
    except (TypeError, ValueError):
        raise InputError(f"contact flags must be booleans or 0/1, got {arr.dtype}", parameter=name) from None
    ok = np.isin(num, (0.0, 1.0))
    if not np.all(ok):
        raise InputError(f"contact flags must be booleans or 0/1, got {num[~ok].ravel()[0]!r}", parameter=name)
    return num.astype(bool)


def _measured_deflection(
    model: RobotModel, x: object, n: int | None, parameter: str = "measured_deflection"
) -> np.ndarray:
    """Measured deflections as ``(n, m)`` float (``(m,)`` when ``n`` is None); NaN allowed (not
    measured), inf refused; an :class:`InputError` naming the parameter otherwise."""
    m = len(model.elements)
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        got = type(x).__name__
        raise InputError(f"must be an array of numbers, got {got}", parameter=parameter) from None
    want = (m,) if n is None else (n, m)
    if n is not None and arr.shape == (m,):
        arr = np.broadcast_to(arr, want)
    if arr.shape != want:
        raise InputError(
            f"must have shape {want} in model.element_names order (NaN: not measured), got {arr.shape}",
            parameter=parameter,
        )
    if np.isinf(arr).any():
        idx = np.argwhere(np.isinf(arr))[0]
        raise InputError("inf value", parameter=parameter, sample=int(idx[0]) if n is not None else None)
    return np.ascontiguousarray(arr)


ESTIMATORS: dict[str, type[Estimator]] = {"pinv": PinvEstimator, "energy": EnergyEstimator, "fused": FusedEstimator}
#: every name :func:`make_estimator` takes
METHOD_NAMES = ("energy", "energy_linear", "energy_exact", "fused", "pinv", "nlp")


def estimator_option_names(method: str) -> frozenset[str]:
    """The keyword options the estimator of ``method`` takes (its constructors' parameters)."""
    import inspect

    if method == "nlp":
        from castigliano.estimators.nlp import NlpEstimator

        classes: tuple[type, ...] = NlpEstimator.__mro__
    elif method in ("energy_exact", "energy_linear"):
        classes = EnergyEstimator.__mro__
    elif method in ESTIMATORS:
        classes = ESTIMATORS[method].__mro__
    else:
        raise InputError(f"unknown method {method!r}; use {', '.join(METHOD_NAMES)}", parameter="method")
    names: set[str] = set()
    for cls in classes:
        init = cls.__dict__.get("__init__")
        if init is None:
            continue
        for p in inspect.signature(init).parameters.values():
            if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.name not in ("self", "model"):
                names.add(p.name)
    if method in ("energy_exact", "energy_linear"):
        names.discard("geometry")
    return frozenset(names)


def make_estimator(method: str, model: RobotModel, **options: object) -> Estimator:
    """An estimator by name: ``"energy"`` (exact geometry, the default), ``"energy_linear"``
    (linearized compatibility), ``"energy_exact"`` (exact geometry under that name, for scripts
    that asked for it before it became the default), ``"pinv"`` or ``"nlp"`` (needs the ``nlp``
    extra)."""
    known = estimator_option_names(method)
    for name in options:
        if name not in known and not (name == "geometry" and method in ("energy_exact", "energy_linear")):
            raise InputError(
                f"unknown option {name!r} for method {method!r}; it takes {', '.join(sorted(known))}", parameter=name
            )
    if method == "nlp":
        from castigliano.estimators.nlp import NlpEstimator

        return NlpEstimator(model, **options)  # type: ignore[arg-type]
    if method in ("energy_exact", "energy_linear"):
        if "geometry" in options:
            raise InputError(f"{method!r} sets the geometry; do not pass geometry", parameter="geometry")
        est = EnergyEstimator(model, geometry=method.removeprefix("energy_"), **options)  # type: ignore[arg-type]
        if method == "energy_exact":  # results (and table columns) under the name asked for
            est.method = method
            est._labels = EstimateLabels.for_model(model, method)
        return est
    if method not in ESTIMATORS:
        raise InputError(f"unknown method {method!r}; use {', '.join(METHOD_NAMES)}", parameter="method")
    return ESTIMATORS[method](model, **options)  # type: ignore[arg-type]

"""SEA self-calibration: encoder zero offsets and stiffness scales from single stance.

Model (docs/calibration.md). For an SEA ``e`` with a motor encoder, the true load is

    tau_e = s_e * f_e(a_meas,e - delta_e)                                              (C1)

with ``f_e`` the model file's law, ``a_meas = motor - q`` the measured deflection, ``delta_e``
the encoder zero offset [rad | m] and ``s_e`` the stiffness scale [-]. In a determinate sample
(single stance: one contact, whose wrench the base rows fix; or flight) every joint load
``tau_dyn,e = (M qdd + h)_e - J_e^T w`` follows from the equations of motion alone, independent
of the laws, so (C1) is a regression for ``(delta_e, s_e)``:

    r_e,t = s_e f_e(a_t - delta_e) - tau_dyn,e,t
    dr/d delta = -s_e f_e'(a_t - delta_e),     dr/ds = f_e(a_t - delta_e)                 (C2)

In double stance the split of the wrenches is not determined by the dynamics: a pre-stress of
the legs and an encoder offset are indistinguishable there, so those samples are not used
(frozen). Optionally a mass error ``dm`` of the base body (a payload at its centre of mass)
enters as ``tau_true = tau_dyn + dm * u`` with ``u`` the loads a 1 kg point mass there would
add (swing legs: ``u = 0``), which is what separates it from the stiffness scales.

Two uses:

* offline, :func:`calibrate`: robust nonlinear least squares over the determinate samples of a
  log (``castigliano calibrate``), then :func:`corrected_law` / :func:`write_model_file`;
* online, :class:`SelfCalibration`: a random-walk extended Kalman filter on ``(delta_e, s_e)``
  per SEA, updating on determinate samples only, for a 1 kHz loop (:meth:`SelfCalibration.step`)
  or over a log (:meth:`SelfCalibration.run`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from castigliano import _piecewise as pw
from castigliano.errors import InputError, ModelError
from castigliano.laws import ComplianceLaw, CubicLaw, LinearLaw, TabulatedLaw
from castigliano.measurement import has_losses, loss_load
from castigliano.model import RobotModel
from castigliano.results import Status

FloatArray = NDArray[np.float64]

#: [s] samples this close to a change of the contact set are not used (touchdown and lift-off
#: transients: impacts, the filters' ringing, contact flags a few ms off)
GUARD_S = 0.05
#: residuals beyond this many robust standard deviations are outliers (excluded and counted)
OUTLIER_SIGMAS = 5.0
#: default prior standard deviation of an encoder zero offset: rotational [rad], translational [m]
OFFSET_SIGMA = {"rotational": 0.05, "translational": 0.005}
#: default random walk of the online filter: within ``DRIFT_TIME_S`` an offset may drift by
#: ``OFFSET_DRIFT`` (by joint kind: [rad], [m]) and a scale by ``SCALE_DRIFT`` [-], one std (thermal
#: changes of a spring, a creeping encoder mount; a slipped coupling is a jump, seen as a mismatch)
DRIFT_TIME_S = 3600.0
OFFSET_DRIFT = {"rotational": 1e-3, "translational": 1e-4}
SCALE_DRIFT = 0.005


# -- corrected laws ---------------------------------------------------------------------------


def corrected_law(law: ComplianceLaw, offset: float, scale: float) -> ComplianceLaw:
    """The law ``g(a) = scale * f(a - offset)``, exactly, in the same family.

    linear ``k0 + k a``  ->  ``s (k0 - k d) + s k a``;
    cubic ``sum k_i a^i`` ->  coefficients of ``s p(a - d)`` (binomial expansion), range shifted by ``d``;
    tabulated ``(a_i, l_i)`` -> ``(a_i + d, s l_i)`` (the monotone Hermite interpolant commutes with
    both: its slopes are homogeneous of degree 1 in the loads and shift with the abscissae).
    """
    d, s = float(offset), float(scale)
    if not (math.isfinite(d) and math.isfinite(s) and s > 0):
        raise InputError(f"offset must be finite and scale > 0, got {d!r}, {s!r}", parameter="scale")
    if isinstance(law, LinearLaw):
        return LinearLaw(s * law.k, s * (law.k0 - law.k * d))
    if isinstance(law, CubicLaw):
        k0, k1, k2, k3 = law.k
        lo, hi = law.deflection_range
        return CubicLaw(
            s * (k0 - d * (k1 - d * (k2 - d * k3))),
            s * (k1 - d * (2.0 * k2 - 3.0 * k3 * d)),
            s * (k2 - 3.0 * k3 * d),
            s * k3,
            deflection_range=(lo + d, hi + d),
        )
    if isinstance(law, TabulatedLaw):
        a, y = law.points
        return TabulatedLaw(a + d, s * y)
    raise ModelError(f"cannot correct a law of type {type(law).__name__}", parameter="law", value=repr(law))


def law_spec(law: ComplianceLaw) -> dict[str, Any]:
    """The model-file keys of a law (docs/model-file.md)."""
    if isinstance(law, LinearLaw):
        return {"law": "linear", "stiffness": law.k, "preload": law.k0}
    if isinstance(law, CubicLaw):
        return {"law": "cubic", "k": list(law.k), "deflection_range": list(law.deflection_range)}
    if isinstance(law, TabulatedLaw):
        return {"law": "tabulated", "deflection": law.points[0].tolist(), "load": law.points[1].tolist()}
    raise ModelError(f"cannot write a law of type {type(law).__name__}", parameter="law", value=repr(law))


# -- the data of a log ------------------------------------------------------------------------


@dataclass
class CalibrationData:
    """Per-sample regression data of a log (``S`` rows, ``m`` SEAs with a motor encoder).

    Attributes:
        joints: the calibrated SEAs (elements with a measured deflection), in model order.
        element_index: their indices in ``model.elements``.
        time: ``(S,)`` [s].
        load: ``(S, m)`` ``tau_dyn`` [N m | N] from the equations of motion (the ``energy``
            estimator's joint loads, less the losses the model declares — damping, friction:
            docs/design.md (F2) — so that they are the springs'; meaningful in determinate rows only).
        deflection: ``(S, m)`` measured deflections ``motor - q`` [rad | m] (low-passed, NaN: none).
        determinate: ``(S,)`` the estimator solved the row without a split (``DETERMINATE`` or
            ``NO_CONTACT``), ok, and the row is scored (not the bench's settle phase, not a filter edge).
        contacts: ``(S, k)`` the contact set used.
        usable: ``(S, m)`` determinate, finite and at least ``guard`` s from a contact change.
        mass_sensitivity: ``(S, m)`` ``u``: the loads of a 1 kg point mass at the base body's
            centre of mass [N m/kg | N/kg] (determinate rows; NaN elsewhere), or ``None``.
        rate: sample rate [Hz]; cutoff_hz: the low-pass of the measured deflections [Hz].
        notes: what was excluded and why.
    """

    joints: tuple[str, ...]
    element_index: NDArray[np.int64]
    time: FloatArray
    load: FloatArray
    deflection: FloatArray
    determinate: NDArray[np.bool_]
    contacts: NDArray[np.bool_]
    usable: NDArray[np.bool_]
    mass_sensitivity: FloatArray | None
    rate: float
    cutoff_hz: float | None
    guard: float = GUARD_S
    notes: list[str] = field(default_factory=list)

    def subset(self, rows: NDArray[np.bool_] | slice) -> CalibrationData:
        """The same data on some rows (the guard is not recomputed)."""
        ms = None if self.mass_sensitivity is None else self.mass_sensitivity[rows]
        return CalibrationData(
            self.joints, self.element_index, self.time[rows], self.load[rows], self.deflection[rows],
            self.determinate[rows], self.contacts[rows], self.usable[rows], ms, self.rate, self.cutoff_hz,
            self.guard, list(self.notes),
        )  # fmt: skip


def guard_mask(time: FloatArray, contacts: NDArray[np.bool_], guard: float) -> NDArray[np.bool_]:
    """Rows at least ``guard`` [s] from every change of the contact set (True: kept)."""
    c = np.asarray(contacts, dtype=bool).reshape(time.size, -1)
    change = np.flatnonzero(np.any(c[1:] != c[:-1], axis=1)) + 1  # first row of a new set
    keep = np.ones(time.size, dtype=bool)
    if change.size and guard > 0:
        tc = time[change] - 0.5 * (time[change] - time[change - 1])  # the change lies between two rows
        i = np.searchsorted(tc, time)
        near = np.zeros(time.size, dtype=bool)
        for j in (i - 1, i):
            ok = (j >= 0) & (j < tc.size)
            near[ok] |= np.abs(time[ok] - tc[j[ok]]) < guard
        keep &= ~near
    return keep


def base_mass_sensitivity(model: RobotModel, Q: FloatArray, QD: FloatArray, QDD: FloatArray,
                          contacts: NDArray[np.bool_]) -> FloatArray:  # fmt: skip
    """``u (S, m)``: the change of every compliant element's load per kg added to the base body
    (a point mass at the base body's centre of mass), in determinate rows (NaN otherwise).

    RNEA is linear in the inertial parameters, so ``tau_dyn(m_b + dm) = tau_dyn + dm tau_u`` with
    ``tau_u`` the RNEA of that unit point mass alone; the contact wrench follows from the known rows
    (base rows, passive joints) ``A w_u = b_u`` and the loads ``u = tau_u,j - J_j^T w_u``.
    """
    import pinocchio as pin

    from castigliano.dynamics import Dynamics

    pin_u = model.pin.copy()
    lever = np.array(model.pin.inertias[1].lever)
    for i in range(pin_u.njoints):
        pin_u.inertias[i] = pin.Inertia.Zero()
    pin_u.inertias[1] = pin.Inertia(1.0, lever, np.zeros((3, 3)))
    data_u = pin_u.createData()
    terms = Dynamics(model).batch(Q, QD, QDD, check=False)
    S, nb = Q.shape[0], model.n_base
    dim = model.wrench_dim
    eidx, pidx = model.element_indices, model.passive_indices
    out = np.full((S, eidx.size), np.nan)
    for t in range(S):
        act = np.asarray(contacts[t], dtype=bool)
        tau_u = pin.rnea(pin_u, data_u, Q[t], QD[t], QDD[t])
        cols = np.flatnonzero(np.repeat(act, dim))
        Jt = terms.jacobian[t][cols]  # (m_w active, nv)
        A = np.concatenate([Jt[:, :nb].T, Jt[:, nb + pidx].T], axis=0)
        b = np.concatenate([tau_u[:nb], tau_u[nb + pidx]])
        if cols.size:
            w, *_ = np.linalg.lstsq(A, b, rcond=None)
            if cols.size > np.linalg.matrix_rank(A):  # indeterminate: no single answer
                continue
            out[t] = tau_u[nb + eidx] - Jt[:, nb + eidx].T @ w
        else:
            out[t] = tau_u[nb + eidx]
    return out


def calibration_data(
    log: pd.DataFrame,
    model: RobotModel,
    *,
    guard: float = GUARD_S,
    mass: bool = True,
    options: Any = None,
    estimator_options: Mapping[str, Any] | None = None,
    run: Any = None,
) -> CalibrationData:
    """The regression data of a log: ``tau_dyn`` from the ``energy`` estimator in determinate rows
    (the pipeline of ``castigliano estimate``, with its odometry) and the measured deflections.

    ``run``: an :class:`~castigliano.pipeline.EstimateRun` of this log holding an ``energy`` method
    (skips the estimation). ``mass``: also compute the base-mass sensitivity ``u``."""
    from castigliano.pipeline import estimable_rows, estimate_log, scored_rows
    from castigliano.signals import SignalOptions

    if not (isinstance(guard, int | float) and math.isfinite(guard) and guard >= 0):
        raise InputError(f"must be a time >= 0 [s], got {guard!r}", parameter="guard")
    opts = options or SignalOptions()
    if run is None or "energy" not in run.methods:
        # the log's contact flags as given: the contact check weighs the SEA loads through the very
        # laws being calibrated (a wrong law makes every single-stance row a contact mismatch)
        run = estimate_log(log, model, ("energy",), options=opts, estimator_options=estimator_options, contacts="trust")
    sig, tab = run.signals, run.table
    if sig.measured_deflection is None:
        raise InputError(
            "the log has no motor.<joint> columns: nothing to calibrate (docs/log-format.md)", parameter="log"
        )
    A_all = sig.measured_deflection
    measured = np.flatnonzero(np.isfinite(A_all).any(axis=0))
    if measured.size == 0:
        raise InputError("every motor.<joint> column is empty: nothing to calibrate", parameter="log")
    joints = tuple(model.elements[i].joint for i in measured)
    status = tab["energy.status"].to_numpy().astype(np.int64)
    det_bits = int(Status.DETERMINATE) | int(Status.NO_CONTACT)
    det = ((status & det_bits) != 0) & tab["energy.ok"].to_numpy(dtype=bool)
    det &= estimable_rows(sig) & scored_rows(tab)
    load = np.column_stack([tab[f"energy.tau.{j}"].to_numpy(dtype=float) for j in joints])
    if has_losses(model):  # the laws are the springs': take the declared losses off the joint loads
        velocity = sig.QD[:, model.n_base + model.element_indices]
        load = load - loss_load(model, sig.measured_deflection_rate, velocity)[:, measured]
    A = A_all[:, measured]
    keep = guard_mask(sig.time, sig.contacts, guard)
    usable = (det & keep)[:, None] & np.isfinite(A) & np.isfinite(load)
    notes = [
        f"{int(det.sum())} determinate rows of {det.size}; {int((det & ~keep).sum())} of them within "
        f"{guard * 1e3:.0f} ms of a contact change (not used)"
    ]
    missing = [e.joint for i, e in enumerate(model.elements) if i not in set(measured) and e.encoder]
    if missing:
        notes.append(f"no motor column for {', '.join(missing)}: not calibrated")
    u = None
    if mass:
        u = np.full(load.shape, np.nan)
        rows = np.flatnonzero(usable.any(axis=1))
        if rows.size:
            uu = base_mass_sensitivity(model, sig.Q[rows], sig.QD[rows], sig.QDD[rows], sig.contacts[rows])
            u[rows] = uu[:, measured]
    return CalibrationData(
        joints=joints,
        element_index=measured.astype(np.int64),
        time=sig.time.copy(),
        load=load,
        deflection=np.ascontiguousarray(A),
        determinate=det,
        contacts=np.asarray(sig.contacts, dtype=bool),
        usable=usable,
        mass_sensitivity=u,
        rate=float(sig.rate),
        cutoff_hz=getattr(opts, "cutoff_hz", None),
        guard=float(guard),
        notes=notes,
    )


# -- offline: robust least squares ----------------------------------------------------------


@dataclass(frozen=True)
class SeaCalibration:
    """Offline calibration of one SEA (``tau = scale * f(a_meas - offset)``).

    ``offset_std``, ``scale_std``: standard deviations from the Gauss–Newton covariance, with the
    residual variance of the fit and inflated by the residuals' integrated autocorrelation time
    ``correlation_samples`` (samples at 1 kHz low-passed at a few Hz are far from independent);
    ``correlation``: of the offset and scale estimates; ``samples``: rows used; ``outliers``: rows
    dropped beyond ``OUTLIER_SIGMAS``; ``residual_rms`` [N m | N]; ``load_range`` [N m | N] the spread
    of the loads used (a small spread leaves offset and scale hard to tell apart)."""

    joint: str
    offset: float
    offset_std: float
    scale: float
    scale_std: float
    correlation: float
    samples: int
    outliers: int
    residual_rms: float
    correlation_samples: float
    load_range: tuple[float, float]

    @property
    def observable(self) -> bool:
        """Enough samples and a scale known to better than 5 %."""
        return self.samples >= 100 and math.isfinite(self.scale_std) and self.scale_std < 0.05


@dataclass(frozen=True)
class CalibrationResult:
    """Offline calibration of every SEA of a log, and what it says about the model's mass.

    ``common_scale``: the weighted geometric mean of the scales — a uniform stiffness scale on all
    SEAs is indistinguishable from a uniform error of every mass (``1 / common_scale - 1`` of the
    total mass): reported as "mass or stiffness". ``mass_error`` [kg]: the base-body mass error
    estimated jointly with the per-SEA parameters (``fit_mass``; NaN when not fitted),
    ``mass_flagged`` when it exceeds 3 std."""

    elements: tuple[SeaCalibration, ...]
    common_scale: float
    common_scale_std: float
    mass_error: float = math.nan
    mass_error_std: float = math.nan
    mass_fitted_jointly: bool = False
    notes: tuple[str, ...] = ()

    @property
    def mass_flagged(self) -> bool:
        return bool(math.isfinite(self.mass_error_std) and abs(self.mass_error) > 3.0 * self.mass_error_std)

    def __getitem__(self, joint: str) -> SeaCalibration:
        for e in self.elements:
            if e.joint == joint:
                return e
        raise KeyError(joint)

    def corrected_laws(self, model: RobotModel) -> dict[str, ComplianceLaw]:
        """``{joint: scale * f(a - offset)}`` for every observable SEA."""
        laws = {e.joint: e.law for e in model.elements}
        return {c.joint: corrected_law(laws[c.joint], c.offset, c.scale) for c in self.elements if c.observable}

    def corrected_model(self, model: RobotModel) -> RobotModel:
        return model.with_laws(self.corrected_laws(model))

    def table(self, model: RobotModel | None = None) -> str:
        """A text table per SEA (offset in mrad or mm)."""
        kinds = {e.joint: e.kind for e in model.elements} if model is not None else {}
        lines = [
            f"{'joint':<16}{'offset':>10}{'± std':>9}{'unit':>6}{'scale':>9}{'± std':>8}{'corr':>7}"
            f"{'samples':>9}{'outl.':>7}{'rms':>8}{'load range':>18}  ok"
        ]
        for c in self.elements:
            k = 1e3
            unit = "mm" if kinds.get(c.joint) == "translational" else "mrad"
            lines.append(
                f"{c.joint:<16}{c.offset * k:>+10.2f}{c.offset_std * k:>9.2f}{unit:>6}{c.scale:>9.4f}"
                f"{c.scale_std:>8.4f}{c.correlation:>+7.2f}{c.samples:>9d}{c.outliers:>7d}{c.residual_rms:>8.3f}"
                f"{c.load_range[0]:>9.1f}..{c.load_range[1]:<7.1f}  {'yes' if c.observable else 'WEAK'}"
            )
        lines.append(
            f"common scale (mass or stiffness: a uniform stiffness scale = a uniform mass error of "
            f"{(1 / self.common_scale - 1) * 100:+.2f} %): {self.common_scale:.4f} ± {self.common_scale_std:.4f}"
        )
        if self.mass_fitted_jointly or math.isfinite(self.mass_error):
            flag = "FLAGGED" if self.mass_flagged else "not significant"
            lines.append(f"base-body mass error: {self.mass_error:+.3f} ± {self.mass_error_std:.3f} kg ({flag})")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _law_eval(model: RobotModel, e: int, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    t = model.laws
    x = np.ascontiguousarray(u, dtype=float)
    f = pw.vec_load(t.knots, t.coef, t.load_at_knots, t.n_pieces, t.anchor_offset, int(e), x)
    fp = pw.vec_stiffness(t.knots, t.coef, t.load_at_knots, t.n_pieces, t.anchor_offset, int(e), x)
    return f, fp


def residual_and_jacobian(
    model: RobotModel, element: int, params: FloatArray, deflection: FloatArray, load: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(C2): ``r = s f(a - d) - tau`` and its Jacobian ``[-s f'(a - d), f(a - d)]`` for ``params = (d, s)``."""
    d, s = float(params[0]), float(params[1])
    f, fp = _law_eval(model, element, deflection - d)
    return s * f - load, np.column_stack([-s * fp, f])


def _correlation_samples(r: FloatArray, max_lag: int) -> float:
    """Integrated autocorrelation time ``1 + 2 sum_k rho_k`` of a residual series [samples], summed
    up to the first non-positive ``rho_k`` (Sokal's window, simplified)."""
    r = r - r.mean()
    n = r.size
    if n < 4 or not np.any(r):
        return 1.0
    L = min(max_lag, n - 1)
    nfft = 1 << math.ceil(math.log2(2 * n))
    spec = np.fft.rfft(r, nfft)
    acf = np.fft.irfft(spec * np.conj(spec), nfft)[: L + 1]
    acf /= acf[0]
    stop = np.flatnonzero(acf[1:] <= 0.0)
    k = int(stop[0]) + 1 if stop.size else L + 1
    return float(max(1.0, 1.0 + 2.0 * acf[1:k].sum()))


def _fit_one(model: RobotModel, element: int, a: FloatArray, tau: FloatArray) -> tuple[FloatArray, np.ndarray, float]:
    """Robust fit of ``(d, s)``: Gauss–Newton, then outliers beyond ``OUTLIER_SIGMAS`` robust std
    dropped and Huber-weighted refits (IRLS). Returns params, the inlier mask, the robust sigma."""
    from scipy.optimize import least_squares

    p = np.array([0.0, 1.0])
    inl = np.ones(a.size, dtype=bool)
    sigma = math.inf
    for it in range(4):
        ai, ti = a[inl], tau[inl]

        def fun(x: FloatArray, ai: FloatArray = ai, ti: FloatArray = ti) -> FloatArray:
            return residual_and_jacobian(model, element, x, ai, ti)[0]

        def jac(x: FloatArray, ai: FloatArray = ai, ti: FloatArray = ti) -> FloatArray:
            return residual_and_jacobian(model, element, x, ai, ti)[1]

        scale = sigma if math.isfinite(sigma) and sigma > 0 else 1.0
        sol = least_squares(fun, p, jac=jac, loss="linear" if it == 0 else "huber", f_scale=scale,
                            x_scale=np.array([1e-2, 1e-1]), method="trf")  # fmt: skip
        p = sol.x
        r_all = residual_and_jacobian(model, element, p, a, tau)[0]
        med = float(np.median(r_all[inl]))
        sigma = 1.4826 * float(np.median(np.abs(r_all[inl] - med)))
        if not sigma > 0:
            break
        new = np.abs(r_all - med) <= OUTLIER_SIGMAS * sigma
        if np.array_equal(new, inl):
            break
        inl = new
    return p, inl, sigma


def calibrate(
    data: CalibrationData | pd.DataFrame,
    model: RobotModel,
    *,
    fit_mass: bool = False,
    guard: float = GUARD_S,
    min_samples: int = 100,
) -> CalibrationResult:
    """Offline calibration (docs/calibration.md): per SEA, robust least squares of (C2) over the
    usable determinate samples; the common scale; the base-body mass error.

    ``data``: a :class:`CalibrationData` or a log table (then :func:`calibration_data` runs first).
    ``fit_mass``: fit ``(d_e, s_e)`` jointly with the base-body mass error ``dm`` (13 unknowns for 6
    SEAs; the per-SEA results are then the stiffness-only scales) instead of reporting ``dm`` from a
    second fit beside the per-SEA fits. Either way the model file's masses are not changed.
    """
    if isinstance(data, pd.DataFrame):
        data = calibration_data(data, model, guard=guard)
    if not isinstance(data, CalibrationData):
        raise InputError("data must be a CalibrationData or a log table", parameter="data")
    max_lag = int(2 * data.rate)  # 2 s
    results: list[SeaCalibration] = []
    fits: dict[int, tuple[FloatArray, np.ndarray, float, float]] = {}
    notes: list[str] = list(data.notes)
    for j, (joint, e) in enumerate(zip(data.joints, data.element_index)):
        rows = np.flatnonzero(data.usable[:, j])
        a, tau = data.deflection[rows, j], data.load[rows, j]
        if rows.size < max(min_samples, 3):
            results.append(SeaCalibration(joint, 0.0, math.inf, 1.0, math.inf, math.nan, int(rows.size), 0,
                                          math.nan, math.nan, (math.nan, math.nan)))  # fmt: skip
            notes.append(f"{joint}: {rows.size} usable samples (< {min_samples}): not calibrated")
            continue
        p, inl, _ = _fit_one(model, int(e), a, tau)
        r, J = residual_and_jacobian(model, int(e), p, a[inl], tau[inl])
        n_corr = _correlation_samples(r, max_lag)
        var = float(r @ r) / max(r.size - 2, 1)
        try:
            cov = np.linalg.inv(J.T @ J) * var * n_corr
        except np.linalg.LinAlgError:
            cov = np.full((2, 2), math.inf)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
        corr = float(cov[0, 1] / (sd[0] * sd[1])) if np.all(sd > 0) and np.all(np.isfinite(sd)) else math.nan
        fits[j] = (p, rows[inl], var, n_corr)
        results.append(
            SeaCalibration(
                joint=joint, offset=float(p[0]), offset_std=float(sd[0]), scale=float(p[1]), scale_std=float(sd[1]),
                correlation=corr, samples=int(inl.sum()), outliers=int((~inl).sum()),
                residual_rms=math.sqrt(var), correlation_samples=n_corr,
                load_range=(float(tau[inl].min()), float(tau[inl].max())),
            )
        )  # fmt: skip
    ok = [c for c in results if c.observable]
    if ok:
        w = np.array([1.0 / max(c.scale_std, 1e-12) ** 2 for c in ok])
        logs = np.array([math.log(c.scale) for c in ok])
        rel = np.array([c.scale_std / c.scale for c in ok])
        common = float(math.exp((w @ logs) / w.sum()))
        common_std = float(common * math.sqrt(1.0 / (1.0 / rel**2).sum()))
        chi2 = float((((logs - math.log(common)) / rel) ** 2).sum())
        if len(ok) > 1 and chi2 > 9.0 * (len(ok) - 1):
            notes.append(
                f"the scales differ between SEAs (chi2 {chi2:.3g} for {len(ok) - 1} dof): per-SEA stiffness errors, "
                "or a mass error on part of the robot (see the base-body mass error); the common scale is no "
                "mass-or-stiffness figure here"
            )
    else:
        common, common_std = math.nan, math.nan
    mass, mass_std = math.nan, math.nan
    if data.mass_sensitivity is not None and fits:
        joint_fit = _fit_with_mass(model, data, fits, max_lag)
        if joint_fit is not None:
            params, cov_m = joint_fit
            mass, mass_std = float(params[-1]), float(math.sqrt(max(cov_m[-1, -1], 0.0)))
            if fit_mass:
                sd = np.sqrt(np.maximum(np.diag(cov_m), 0.0))
                new = []
                for j, c in enumerate(results):
                    if j in fits:
                        i = sorted(fits).index(j)
                        cc = cov_m[2 * i, 2 * i + 1] / (sd[2 * i] * sd[2 * i + 1]) if sd[2 * i] * sd[2 * i + 1] else 0
                        c = SeaCalibration(
                            c.joint, float(params[2 * i]), float(sd[2 * i]), float(params[2 * i + 1]),
                            float(sd[2 * i + 1]), float(cc), c.samples, c.outliers, c.residual_rms,
                            c.correlation_samples, c.load_range,
                        )  # fmt: skip
                    new.append(c)
                results = new
        else:
            notes.append("base-body mass error: not observable from these samples (no SEA sees it apart)")
    return CalibrationResult(
        elements=tuple(results),
        common_scale=common,
        common_scale_std=common_std,
        mass_error=mass,
        mass_error_std=mass_std,
        mass_fitted_jointly=bool(fit_mass),
        notes=tuple(notes),
    )


def _fit_with_mass(
    model: RobotModel, data: CalibrationData, fits: Mapping[int, tuple[FloatArray, np.ndarray, float, float]],
    max_lag: int,
) -> tuple[FloatArray, FloatArray] | None:  # fmt: skip
    """Joint Gauss–Newton on ``(d_1, s_1, ..., d_m, s_m, dm)``: ``r_e,t = s_e f_e(a - d_e) - tau_e,t -
    dm u_e,t``, each SEA's residuals weighted by ``1 / (sigma_e sqrt(n_corr,e))`` (its own fit's
    residual variance and correlation time), over each SEA's inliers. Returns the parameters and
    their covariance, or ``None`` when ``dm`` is not observable (singular normal matrix)."""
    js = sorted(fits)
    assert data.mass_sensitivity is not None
    x = np.concatenate([np.concatenate([fits[j][0] for j in js]), [0.0]])
    n = x.size
    for _ in range(20):
        JtJ = np.zeros((n, n))
        Jtr = np.zeros(n)
        for i, j in enumerate(js):
            _, rows, var, n_corr = fits[j]
            e = int(data.element_index[j])
            u = data.mass_sensitivity[rows, j]
            r, J2 = residual_and_jacobian(model, e, x[2 * i : 2 * i + 2], data.deflection[rows, j], data.load[rows, j])
            good = np.isfinite(u)
            r, J2, u = r[good] - x[-1] * u[good], J2[good], u[good]
            wgt = 1.0 / (var * n_corr)
            Jf = np.column_stack([J2, -u])
            idx = [2 * i, 2 * i + 1, n - 1]
            JtJ[np.ix_(idx, idx)] += wgt * (Jf.T @ Jf)
            Jtr[idx] += wgt * (Jf.T @ r)
        try:
            cond = np.linalg.cond(JtJ)
            if not np.isfinite(cond) or cond > 1e14:
                return None
            dx = -np.linalg.solve(JtJ, Jtr)
        except np.linalg.LinAlgError:
            return None
        x = x + dx
        if np.max(np.abs(dx)) < 1e-12 * max(1.0, np.max(np.abs(x))):
            break
    return x, np.linalg.inv(JtJ)


# -- model files ----------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t") + '"'
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ModelError(f"cannot write {type(v).__name__} to TOML", parameter="model", value=repr(v))


def _toml_table(spec: Mapping[str, Any], prefix: str, out: list[str]) -> None:
    scalars = {k: v for k, v in spec.items() if not isinstance(v, Mapping) and not _is_table_array(v)}
    for k, v in scalars.items():
        out.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in spec.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, Mapping):
            out += ["", f"[{name}]"]
            _toml_table(v, name, out)
        elif _is_table_array(v):
            for item in v:
                out += ["", f"[[{name}]]"]
                _toml_table(item, name, out)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else _toml_value(k)


def to_toml(spec: Mapping[str, Any], header: str = "") -> str:
    """A parsed model file back to TOML text (``tomllib`` reads it back to the same values)."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    body: list[str] = []
    _toml_table(spec, "", body)
    while body and body[0] == "":
        body.pop(0)
    return "\n".join(out + ([""] if out else []) + body) + "\n"


def corrected_spec(model: RobotModel, laws: Mapping[str, ComplianceLaw], *, output_dir: Path | None = None,
                   sources: Mapping[str, str] | None = None) -> dict[str, Any]:  # fmt: skip
    """The model file of ``model`` with the laws of ``laws`` replaced (other keys kept), its URDF
    path rewritten relative to ``output_dir`` (absolute when no relative path exists)."""
    import copy

    if not model.spec:
        raise ModelError("the model was not loaded from a model file: nothing to rewrite", parameter="model")
    spec = copy.deepcopy(dict(model.spec))
    law_keys = {"law", "stiffness", "preload", "k", "deflection_range", "deflection", "load"}
    for c in spec.get("compliance", []):
        j = c.get("joint")
        if j in laws:
            for k in law_keys:
                c.pop(k, None)
            new = law_spec(laws[j])
            items = list(c.items())
            c.clear()
            c["joint"] = j
            c.update(new)
            c.update({k: v for k, v in items if k != "joint"})
            if sources and j in sources:
                c["source"] = sources[j]
    mb = spec.get("multibody", {})
    if "urdf" in mb and model.source is not None:
        urdf = Path(mb["urdf"])
        if not urdf.is_absolute():
            urdf = (Path(model.source).parent / urdf).resolve()
        if output_dir is not None:
            try:
                mb["urdf"] = os.path.relpath(urdf, Path(output_dir).resolve())
            except ValueError:  # another drive (Windows)
                mb["urdf"] = str(urdf)
        else:
            mb["urdf"] = str(urdf)
    return spec


def write_model_file(model: RobotModel, laws: Mapping[str, ComplianceLaw], path: str | Path, *, header: str = "",
                     sources: Mapping[str, str] | None = None) -> Path:  # fmt: skip
    """Write ``model``'s model file with ``laws`` replaced to ``path``; checks that it loads."""
    from castigliano.modelfile import load_model

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = to_toml(corrected_spec(model, laws, output_dir=p.parent, sources=sources), header)
    p.write_text(text, encoding="utf-8")
    load_model(p)  # a ModelError here is a bug of this writer: say so rather than leave a bad file
    return p


# -- online: random-walk EKF ----------------------------------------------------------------


@dataclass
class CalibrationTrace:
    """:meth:`SelfCalibration.run` over a log: the filter's state after each row."""

    joints: tuple[str, ...]
    time: FloatArray
    offset: FloatArray  # (S, m)
    scale: FloatArray
    offset_std: FloatArray
    scale_std: FloatArray
    updates: NDArray[np.int64]  # (S, m) updates done so far

    def final(self) -> dict[str, tuple[float, float, float, float]]:
        """``{joint: (offset, offset_std, scale, scale_std)}`` at the end of the log."""
        return {
            j: (float(self.offset[-1, i]), float(self.offset_std[-1, i]), float(self.scale[-1, i]),
                float(self.scale_std[-1, i]))
            for i, j in enumerate(self.joints)
        }  # fmt: skip

    def settling_time(self, joint: str, offset: float, scale: float, offset_tol: float, scale_tol: float) -> float:
        """[s] the time after which the estimate stays within the tolerances of the given values
        (NaN if it never does; measured from the log's start)."""
        i = self.joints.index(joint)
        bad = (np.abs(self.offset[:, i] - offset) > offset_tol) | (np.abs(self.scale[:, i] - scale) > scale_tol)
        if bad[-1]:
            return math.nan
        last = np.flatnonzero(bad)
        return float(self.time[last[-1] + 1] - self.time[0]) if last.size else 0.0


class SelfCalibration:
    """Online calibration of ``x_e = (delta_e, s_e)`` per SEA (docs/calibration.md): the random-walk
    model's MAP estimate, re-linearized at every new block of determinate samples (an iterated EKF in
    its batch form over the samples seen so far).

    Samples: a sample is used when it is determinate (single stance, flight) and at least ``guard`` s
    from any contact change; a delay line of ``guard`` s makes this causal (a sample is used ``guard``
    s after it arrives). Used samples are averaged in blocks of ``n_corr = rate / (2 cutoff)`` (the
    samples per independent sample of signals low-passed at ``cutoff``), ``(a_b, tau_b)``. At each new
    block, 2–3 Gauss–Newton steps on

        sum_b w_b (s f(a_b - d) - tau_b)^2 / sigma_b^2  +  |x - x0|^2_{P0^-1}

    with ``sigma_b^2 = sigma_tau^2 + (s f' )^2 sigma_a^2 / n`` (``sigma_a^2`` the encoders'
    quantization, ``sigma_tau`` the dynamics' noise: ``torque_sigma`` or, by default, the robust
    (MAD) spread of the block residuals, learnt as the fit goes), the prior ``x0 = (0, 1)``,
    ``P0 = diag(offset_sigma^2, scale_sigma^2)`` and the random walk as a forgetting of old blocks,
    ``w_b = 1 / (1 + age_b q / P_post)``, approximated by ``w_b = exp(-age_b / drift_time)``. The
    posterior covariance is the inverse of the Gauss–Newton normal matrix. Between blocks (double
    stance, transitions) the state is frozen. Cost: one small Gauss–Newton per block per SEA
    (~12 Hz at 1 kHz / 6 Hz), a few numpy operations per step otherwise.

    Args:
        model: the robot model (its laws are the ``f_e``); joints: the SEAs to calibrate
            (default: every element with ``encoder``).
        rate: [Hz] the step rate. cutoff_hz: the signals' low-pass [Hz] (``n_corr``).
        offset_sigma: prior std of the offsets (default ``OFFSET_SIGMA`` by joint kind).
        scale_sigma: prior std of the scales (default: each law's ``sigma`` of the model file, at
            least 0.2: the prior then regularizes rather than decides).
        drift_time: [s] memory of the random walk (old blocks forgotten with this time constant).
        torque_sigma: [N m | N] the dynamics' noise per sample (default: learnt).
        min_blocks: blocks needed before the first estimate (the noise needs a few).
        max_blocks: blocks kept per SEA (the oldest dropped).
    """

    def __init__(
        self,
        model: RobotModel,
        *,
        rate: float,
        joints: Sequence[str] | None = None,
        guard: float = GUARD_S,
        cutoff_hz: float | None = 6.0,
        offset_sigma: float | None = None,
        scale_sigma: float | None = None,
        drift_time: float = DRIFT_TIME_S,
        torque_sigma: float | None = None,
        min_blocks: int = 10,
        max_blocks: int = 5000,
    ):
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise InputError(f"must be > 0 [Hz], got {rate!r}", parameter="rate")
        names = [e.joint for e in model.elements]
        if joints is None:
            joints = [e.joint for e in model.elements if e.encoder]
        for j in joints:
            if j not in names:
                from castigliano.errors import UnknownNameError

                raise UnknownNameError(j, "compliant joint", names, parameter="joints")
        self.model = model
        self.joints = tuple(joints)
        self.element_index = np.array([names.index(j) for j in self.joints], dtype=np.int64)
        els = [model.elements[i] for i in self.element_index]
        self.rate = float(rate)
        self.n_corr = max(1, round(self.rate / (2.0 * cutoff_hz))) if cutoff_hz else 1
        sd_d = np.array([offset_sigma if offset_sigma is not None else OFFSET_SIGMA[e.kind] for e in els], float)
        sd_s = np.array([scale_sigma if scale_sigma is not None else max(e.law_sigma, 0.2) for e in els], float)
        self.prior_info = np.zeros((len(els), 2, 2))
        self.prior_info[:, 0, 0], self.prior_info[:, 1, 1] = 1.0 / sd_d**2, 1.0 / sd_s**2
        self.var_a = np.array([e.measurement_variance for e in els])
        self.torque_var = None if torque_sigma is None else float(torque_sigma) ** 2
        self.drift_time = float(drift_time)
        self.min_blocks = int(min_blocks)
        self.max_blocks = int(max_blocks)
        self.n_delay = round(guard * self.rate)
        self.reset()

    def reset(self) -> None:
        m = self.element_index.size
        self.x = np.zeros((m, 2))
        self.x[:, 1] = 1.0
        self.P = np.linalg.inv(self.prior_info)
        self.updates = np.zeros(m, dtype=np.int64)  # blocks fitted
        self.sigma_tau = np.full(m, math.nan)
        self._blocks: list[list[tuple[float, float, float]]] = [[] for _ in range(m)]  # (time, a, tau)
        self._acc = np.zeros((m, 3))  # running block sums: n, a, tau
        nd = max(self.n_delay, 0)
        self._buf_load = np.zeros((nd + 1, m))
        self._buf_a = np.zeros((nd + 1, m))
        self._buf_ok = np.zeros((nd + 1, m), dtype=bool)
        self._head = 0
        self._count = 0
        self._since_change = 0
        self._time = 0.0
        self._last_contacts: bytes | None = None

    @property
    def offset(self) -> FloatArray:
        return self.x[:, 0]

    @property
    def scale(self) -> FloatArray:
        return self.x[:, 1]

    @property
    def offset_std(self) -> FloatArray:
        return np.sqrt(self.P[:, 0, 0])

    @property
    def scale_std(self) -> FloatArray:
        return np.sqrt(self.P[:, 1, 1])

    def step(self, estimate: Any, measured_deflection: FloatArray) -> None:
        """One sample from a stream: ``estimate`` an :class:`~castigliano.Estimate` of one sample of
        an ``energy``/``fused`` estimator (its ``status``, ``active`` and ``spring_load``), and the
        measured deflections ``(len(model.elements),)`` [rad | m] in element order (NaN: none)."""
        st = int(estimate.status)
        det = bool(st & (int(Status.DETERMINATE) | int(Status.NO_CONTACT))) and not (st & int(Status.failures()))
        load = np.asarray(estimate.spring_load, dtype=float)[self.element_index]
        a = np.asarray(measured_deflection, dtype=float)[self.element_index]
        self.push(load, a, det, np.asarray(estimate.active, dtype=bool))

    def push(self, load: FloatArray, deflection: FloatArray, determinate: bool, contacts: NDArray[np.bool_]) -> None:
        """One sample: SEA loads ``tau_dyn (m,)`` and measured deflections ``(m,)`` of the calibrated
        joints, whether the sample is determinate, and its contact set (for the guard)."""
        key = np.asarray(contacts, dtype=bool).tobytes()
        if self._last_contacts is not None and key != self._last_contacts:
            self._since_change = 0
            self._buf_ok[:] = False  # the samples within the guard before the change
            self._acc[:] = 0.0  # a block does not straddle a change
        self._last_contacts = key
        self._since_change += 1
        self._time += 1.0 / self.rate
        ok = determinate and self._since_change > self.n_delay
        h = self._head
        self._buf_load[h], self._buf_a[h] = load, deflection
        self._buf_ok[h] = ok & np.isfinite(load) & np.isfinite(deflection)
        nb = self._buf_ok.shape[0]
        self._head = (h + 1) % nb
        self._count += 1
        if self._count < nb:
            return
        old = self._head  # the oldest sample, guard s ago
        use = self._buf_ok[old]
        acc = self._acc
        if not use.any():
            acc[:] = 0.0  # blocks are runs of consecutive usable samples
            return
        acc[~use] = 0.0
        acc[use, 0] += 1.0
        acc[use, 1] += self._buf_a[old, use]
        acc[use, 2] += self._buf_load[old, use]
        for i in np.flatnonzero(acc[:, 0] >= self.n_corr):
            n = acc[i, 0]
            blocks = self._blocks[i]
            blocks.append((self._time, acc[i, 1] / n, acc[i, 2] / n))
            if len(blocks) > self.max_blocks:
                del blocks[0]
            acc[i] = 0.0
            if len(blocks) >= self.min_blocks:
                self._fit(i)

    def _fit(self, i: int, iterations: int = 3) -> None:
        """Gauss–Newton on the blocks of SEA ``i`` from the current state, with the prior."""
        b = np.asarray(self._blocks[i])
        t, a, tau = b[:, 0], b[:, 1], b[:, 2]
        w = np.exp(-(self._time - t) / self.drift_time)
        e = int(self.element_index[i])
        x = self.x[i].copy()
        x0 = np.array([0.0, 1.0])
        info = self.prior_info[i]
        for _ in range(iterations):
            r, J = residual_and_jacobian(self.model, e, x, a, tau)
            if self.torque_var is None:
                med = float(np.median(r))
                var_tau = (1.4826 * float(np.median(np.abs(r - med)))) ** 2
            else:
                var_tau = self.torque_var
            var = var_tau + J[:, 0] ** 2 * self.var_a[i] / self.n_corr
            var = np.maximum(var, 1e-300)
            wr = w / var
            N = J.T @ (J * wr[:, None]) + info
            g = J.T @ (wr * r) + info @ (x - x0)
            try:
                dx = -np.linalg.solve(N, g)
            except np.linalg.LinAlgError:
                return
            x = x + dx
            if x[1] <= 0:  # a scale must stay positive: keep the last good state
                return
        self.x[i] = x
        self.P[i] = np.linalg.inv(N)
        self.sigma_tau[i] = math.sqrt(var_tau)
        self.updates[i] += 1

    def run(self, data: CalibrationData) -> CalibrationTrace:
        """The filter over a log's :class:`CalibrationData`, row by row (causal, as in a loop)."""
        if tuple(data.joints) != self.joints:
            idx = [data.joints.index(j) for j in self.joints]
        else:
            idx = list(range(len(self.joints)))
        S, m = data.time.size, len(self.joints)
        out = {k: np.empty((S, m)) for k in ("offset", "scale", "offset_std", "scale_std")}
        upd = np.empty((S, m), dtype=np.int64)
        for t in range(S):
            self.push(data.load[t, idx], data.deflection[t, idx], bool(data.determinate[t]), data.contacts[t])
            out["offset"][t], out["scale"][t] = self.x[:, 0], self.x[:, 1]
            out["offset_std"][t], out["scale_std"][t] = self.offset_std, self.scale_std
            upd[t] = self.updates
        return CalibrationTrace(self.joints, data.time.copy(), updates=upd, **out)

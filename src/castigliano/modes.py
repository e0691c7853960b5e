"""Contact modes from evidence: which contacts carry load, sample by sample (docs/contact-modes.md).

A *mode* is a subset of the model's contacts (none, left, right, both, ...). Per sample the
equations of motion give observations that are linear in the active contacts' wrenches ``w``:

    y = [ (M q̈ + h)_base ;  (M q̈ + h)_passive ;  (M q̈ + h)_e − τ_meas,e ]  =  H_m w + ε

(``τ_meas,e = law_e(motor_e − q_e)`` for every SEA with a motor encoder), with ``H_m`` the rows of
``Jᵀ`` of the mode's contacts, ``w ~ N(0, P)`` a broad prior scaled by the body weight and
``ε ~ N(0, R)`` the noise of the differentiated kinematics through ``M`` and of the measured
loads. The closed-form evidence of a mode is

    p(y | m) = N(y; 0, H_m P_m H_mᵀ + R)                                                   (E1)

— an extra contact fits at least as well but pays for its unknowns with a wider predictive
density (the Occam factor). Kinematics add per-contact likelihoods of the sole height and speed
(a foot in contact is on the ground and still), and a hidden Markov model over the modes smooths
both in time: :func:`forward_backward` offline, :class:`ModeFilter` streaming.

By default (``ModeOptions.wrench_state``, E4) the wrenches are a state of the chain: a switching
linear-Gaussian model whose modes each carry a Gaussian of their contacts' wrenches (a smooth
Gauss–Markov process per component), mixed through the transitions (an interacting-multiple-model
filter, :func:`switching_forward`) and smoothed backward with the row-dependent transitions: the
Occam price of a contact's unknowns is paid once per contact phase, and a contact lifts off with the
probability that its normal force crosses zero (:func:`_survival`).

Public API: :class:`ModeOptions`, :func:`enumerate_modes`, :func:`dynamic_log_evidence`,
:func:`kinematic_log_likelihood`, :func:`transition_matrix`, :func:`forward_backward`,
:class:`ModeFilter`, :class:`SwitchingModel`, :func:`switching_forward`, :func:`contact_modes` (all
of it on a state batch) → :class:`ContactModes`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pinocchio as pin
from numba import njit

from castigliano.dynamics import Dynamics, DynamicsTerms
from castigliano.errors import InputError
from castigliano.model import CompliantElement, RobotModel

FloatArray = np.ndarray
_LOG_2PI = math.log(2.0 * math.pi)
#: variance given to an observation row that is missing in a sample (a NaN measured deflection):
#: large enough to carry no information, small enough to keep the Cholesky well conditioned
_UNOBSERVED_VARIANCE = 1e12


@dataclass(frozen=True)
class ModeOptions:
    """Noise models, priors and the Markov chain of the contact modes (defaults and their reasons in
    docs/contact-modes.md).

    Attributes:
        force_sigma_bw: prior std of every contact force component, in body weights (moments:
            times ``model.length_scale``) — broad: the data decide, the prior only prices unknowns.
        accel_sigma_linear: [m/s²] std of the error of a translational acceleration (base
            position, prismatic joints) of the differentiated, low-passed kinematics.
        accel_sigma_angular: [rad/s²] the same for rotational coordinates (base orientation,
            revolute joints).
        torque_sigma_floor: [N m | N] std added to every measured SEA load (unmodelled damping and
            friction of the drive), beside the encoder counts and the law's relative sigma.
        height_sigma: [m] std of a contact's height about the ground while in contact.
        swing_height: [m] scale of the height of a contact off the ground (its likelihood is a
            Gaussian of std ``hypot(height_sigma, swing_height)``: nearly flat near the ground).
        speed_sigma: [m/s] std of each velocity component of a contact point in contact.
        swing_speed: [m/s] scale of the speed of a contact in swing.
        ground_height: [m] world height of the ground; ``None``: the median over the samples of
            the lowest contact's height (right whenever a contact is down most of the time).
        switch_rate_hz: [1/s] rate at which one contact changes state (the Markov chain's
            transition probability per sample is ``1 − exp(−rate / fs)`` per contact).
        max_modes: cap of the enumerated modes (``2^k`` up to it; beyond, modes with at most
            ``n`` active contacts, ``n`` the largest that fits, plus the mode with all contacts).
        mismatch_threshold: a row's flagged mode contradicts the evidence when its smoothed
            posterior probability is below this (``CONTACT_MISMATCH`` in the ``check`` policy).
        deflection_cutoff_hz: [Hz] zero-phase low-pass of the measured deflections ``motor − q`` read by
            :func:`log_deflections` for the evidence (``None``: raw). Not the kinematics' 6 Hz: a
            load onset smeared over ±40 ms would move every contact change by tens of ms.
        kinematics_cutoff_hz: [Hz] bandwidth of the signal stage's states (its zero-lag low-pass,
            ``SignalOptions.cutoff_hz``). With ``deflection_cutoff_hz`` it sets how many samples of
            each likelihood are independent: a low-passed signal sampled at ``fs`` carries
            ``2 f_c / fs`` independent values per sample, and the chain weighs the kinematic and
            the dynamic log-likelihoods by those fractions (E3; ``None``: the full band, weight 1).
        cone_prior: the contacts' tangential forces and moments scale with their normal force,
            which is unilateral (E1', :func:`wrench_cone`); ``False``: every component has the
            fixed broad prior (E1). Used by the per-sample evidence (``wrench_state=False``).
        wrench_state: the contact wrenches are a state of the chain (E4, :class:`SwitchingModel`):
            each mode's wrenches are predicted from the past, so a contact pays the price of its
            unknowns once per contact phase, and a contact lifts off when its normal force
            crosses zero; ``False``: the per-sample evidence (E1') of independent wrenches.
        load_acceleration_bw: [BW/s^1.5] (E4) density of the white noise that drives the second
            derivative of a normal force (tangential forces and moments: times their cone ratios):
            the wrench's smoothness prior; its std over a time ``τ`` grows as ``q^½ τ^{3/2} / √3``.
        onset_load_bw, onset_rate_bw: [BW], [BW/s] (E4) std of a contact's normal force and of its
            rate at the sample it starts (a contact starts unloaded).
        use_kinematics, use_dynamics: switch either likelihood off (diagnostics, tests).
    """

    force_sigma_bw: float = 1.0
    accel_sigma_linear: float = 0.5
    accel_sigma_angular: float = 2.0
    torque_sigma_floor: float = 0.5
    height_sigma: float = 0.005
    swing_height: float = 0.05
    speed_sigma: float = 0.05
    swing_speed: float = 0.5
    ground_height: float | None = None
    switch_rate_hz: float = 2.0
    max_modes: int = 256
    mismatch_threshold: float = 1e-3
    deflection_cutoff_hz: float | None = 50.0
    kinematics_cutoff_hz: float | None = 6.0
    cone_prior: bool = True
    wrench_state: bool = True
    load_acceleration_bw: float = 5.0
    onset_load_bw: float = 0.01
    onset_rate_bw: float = 0.3
    use_kinematics: bool = True
    use_dynamics: bool = True

    def __post_init__(self) -> None:
        for name in (
            "force_sigma_bw",
            "accel_sigma_linear",
            "accel_sigma_angular",
            "height_sigma",
            "swing_height",
            "speed_sigma",
            "swing_speed",
            "switch_rate_hz",
            "load_acceleration_bw",
            "onset_load_bw",
            "onset_rate_bw",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise InputError(f"must be a finite number > 0, got {v!r}", parameter=name)
        v = self.torque_sigma_floor
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
            raise InputError(f"must be a finite number >= 0, got {v!r}", parameter="torque_sigma_floor")
        if self.ground_height is not None and not (
            isinstance(self.ground_height, int | float) and math.isfinite(self.ground_height)
        ):
            raise InputError(
                f"must be a finite height [m] or None, got {self.ground_height!r}", parameter="ground_height"
            )
        for name in ("deflection_cutoff_hz", "kinematics_cutoff_hz"):
            fc = getattr(self, name)
            if fc is not None and (
                isinstance(fc, bool) or not isinstance(fc, int | float) or not (math.isfinite(fc) and fc > 0)
            ):
                raise InputError(f"must be a frequency > 0 [Hz] or None, got {fc!r}", parameter=name)
        if isinstance(self.max_modes, bool) or not isinstance(self.max_modes, int) or self.max_modes < 2:
            raise InputError(f"must be an integer >= 2, got {self.max_modes!r}", parameter="max_modes")
        t = self.mismatch_threshold
        if isinstance(t, bool) or not isinstance(t, int | float) or not (0 < t < 1):
            raise InputError(f"must be in (0, 1), got {t!r}", parameter="mismatch_threshold")


# -- modes -----------------------------------------------------------------------------------


def enumerate_modes(k: int, max_modes: int = 256) -> np.ndarray:
    """``(M, k)`` bool: the modes, ordered by the number of active contacts then lexicographically.

    All ``2^k`` subsets when they fit in ``max_modes``; else every subset of at most ``n`` active
    contacts (``n`` the largest with ``Σ_{i<=n} C(k, i) < max_modes``) plus the mode with every
    contact (a robot standing on all its feet)."""
    if k < 1:
        raise InputError(f"need at least one contact, got {k}", parameter="k")
    if 2**k <= max_modes:
        n_max = k
    else:
        n_max, total = 0, 1
        while n_max < k and total + math.comb(k, n_max + 1) < max_modes:
            n_max += 1
            total += math.comb(k, n_max)
    rows = [np.zeros(k, dtype=bool)]
    for n in range(1, n_max + 1):
        for sub in itertools.combinations(range(k), n):
            r = np.zeros(k, dtype=bool)
            r[list(sub)] = True
            rows.append(r)
    if n_max < k:
        rows.append(np.ones(k, dtype=bool))
    return np.array(rows)


#: contacts up to which a contact set is coded as the bits of one int64 (:func:`_set_codes`)
_MAX_CODED_CONTACTS = 62


def _set_codes(active: np.ndarray) -> np.ndarray:
    """``(S,)`` int64: each row of ``active (S, k)`` as the bits ``Σ_c 2^c`` of its set (``k`` up to
    :data:`_MAX_CODED_CONTACTS`)."""
    a = np.asarray(active, dtype=bool)
    return a.astype(np.int64) @ (np.int64(1) << np.arange(a.shape[1], dtype=np.int64))


def _join_label(names: tuple[str, ...] | list[str], row: np.ndarray) -> str:
    return "+".join(n for n, a in zip(names, row, strict=True) if a) or "none"


def mode_labels(model: RobotModel, modes: np.ndarray) -> list[str]:
    """``"none"`` or the active contacts' names joined by ``+`` (``"left+right"``), per row of
    ``modes (S, k)``. Each distinct set is joined once and the rows look theirs up by its code."""
    names = list(model.contact_names)
    m = np.asarray(modes, dtype=bool)
    if m.ndim != 2 or m.shape[1] != len(names):
        raise InputError(f"must have shape (rows, {len(names)}), got {m.shape}", parameter="modes")
    if m.shape[0] == 0:
        return []
    if m.shape[1] > _MAX_CODED_CONTACTS:
        uniq, inv = np.unique(m, axis=0, return_inverse=True)
    else:
        codes, inv = np.unique(_set_codes(m), return_inverse=True)
        uniq = ((codes[:, None] >> np.arange(m.shape[1], dtype=np.int64)[None, :]) & 1).astype(bool)
    table = np.array([_join_label(names, u) for u in uniq], dtype=object)
    return table[np.asarray(inv).reshape(-1)].tolist()


def mode_index(modes: np.ndarray, active: np.ndarray) -> np.ndarray:
    """``(S,)`` index in ``modes`` of each row of ``active (S, k)``; −1 where not enumerated."""
    k = modes.shape[1]
    w = 1 << np.arange(k, dtype=np.int64)
    code = modes.astype(np.int64) @ w
    lookup = {int(c): i for i, c in enumerate(code)}
    ac = np.asarray(active, dtype=bool).astype(np.int64) @ w
    return np.array([lookup.get(int(c), -1) for c in ac], dtype=np.int64)


# -- the dynamics' evidence (E1) ---------------------------------------------------------------


def _dof_is_translational(model: RobotModel) -> np.ndarray:
    """``(nv,)`` bool: velocity coordinates that are translations (m/s) rather than rotations."""
    out = np.zeros(model.nv, dtype=bool)
    if model.base == "planar":
        out[:2] = True  # x, z, pitch
    else:
        out[:3] = True  # free flyer: linear, angular
    for jid in range(2, model.pin.njoints):
        jm = model.pin.joints[jid]
        name = jm.shortname()
        out[jm.idx_v] = name.startswith("JointModelP") and not name.startswith("JointModelPlanar")
    return out


def _mass_matrices(model: RobotModel, Q: FloatArray) -> FloatArray:
    """``(S, nv, nv)`` joint-space inertia matrices (Pinocchio's CRBA, symmetrized): compiled
    (:meth:`castigliano.kinematics.KinematicTree.mass_matrices`, ~2x Pinocchio's per-row calls) where
    the compiled kinematics know every joint of the model, else ``pin.crba`` row by row."""
    from castigliano.kinematics import body_inertias

    tree = model.contact_tree
    if tree is not None:
        return tree.mass_matrices(Q, body_inertias(model.pin), np.asarray(model.pin.armature))
    data = model.pin.createData()
    S, nv = Q.shape[0], model.nv
    out = np.empty((S, nv, nv))
    for i in range(S):
        out[i] = pin.crba(model.pin, data, Q[i])  # the upper triangle
    lo_r, lo_c = np.tril_indices(nv, -1)
    out[:, lo_r, lo_c] = out[:, lo_c, lo_r]  # symmetrized (the lower triangle from the upper)
    return out


@dataclass(frozen=True)
class Observations:
    """The linear-Gaussian observation model of one batch (E1): ``y = H w + ε``, ``ε ~ N(0, R)``.

    Attributes:
        y: ``(S, n_y)`` observations [N | N m].
        H: ``(S, n_y, k d)`` their sensitivity to the stacked wrenches of all contacts.
        R: ``(S, n_y, n_y)`` noise covariance.
        prior_var: ``(k d,)`` prior variances of the wrench components.
        rows: names of the observation rows (``base.<i>``, ``passive.<joint>``, ``sea.<joint>``).
        finite: ``(S,)`` rows whose terms are finite (the others carry no evidence).
        normal_column: ``(k d,)`` int, for each wrench column the column of its contact's normal
            force ``Fz``, −1 for the normal forces themselves; ``None``: every component has the
            fixed prior ``prior_var`` (the plain Gaussian marginal, E1).
        cone_ratio: ``(k d,)`` the prior std of each tangential force and moment per newton of its
            contact's normal force (friction ``μ``, the sole's reach; 0: not an unknown, a point
            contact's moments), 0 for the normal forces (E1', docs/contact-modes.md).
    """

    y: FloatArray
    H: FloatArray
    R: FloatArray
    prior_var: FloatArray
    rows: tuple[str, ...]
    finite: np.ndarray
    normal_column: np.ndarray | None = None
    cone_ratio: FloatArray | None = None


def observations(
    model: RobotModel,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    measured_deflection: FloatArray | None = None,
    options: ModeOptions | None = None,
    *,
    terms: DynamicsTerms | None = None,
    measured_deflection_rate: FloatArray | None = None,
) -> Observations:
    """The observations of (E1) for a batch of states (arrays ``(S, nq)``, ``(S, nv)``, ``(S, nv)``).

    ``measured_deflection (S, m)``: SEA deflections ``motor − q`` in ``model.element_names`` order,
    NaN where not measured (``None``: no motor encoders: the base and passive rows only). Noise:
    ``R = (M Σ_q̈ M)_{obs}`` (``Σ_q̈ = diag(σ_acc²)`` per coordinate kind) plus, on each SEA row,
    ``k(a)² σ_a² + (σ_law τ_meas)² + σ_floor²`` (``σ_a²`` the two encoders' counts,
    ``CompliantElement.measurement_variance``; ``k = law'``, ``σ_law`` = ``law_sigma``). The measured
    load is the joint load of docs/design.md (F2), ``τ_meas = law(a) + c ȧ − F tanh(q̇ / v) − b q̇``,
    its losses' variance added (:func:`loss_terms`; ``q̇`` from ``QD``, ``ȧ`` from
    ``measured_deflection_rate``, ``None``: no damper term)."""
    opts = options or ModeOptions()
    Q, QD, QDD = (np.ascontiguousarray(np.asarray(x, dtype=float)) for x in (Q, QD, QDD))
    S = Q.shape[0]
    nb, k = model.n_base, len(model.contacts)
    finite = np.isfinite(Q).all(axis=1) & np.isfinite(QD).all(axis=1) & np.isfinite(QDD).all(axis=1)
    Qs, QDs, QDDs = Q.copy(), QD.copy(), QDD.copy()
    Qs[~finite] = model.neutral()  # placeholders: these rows get no evidence
    QDs[~finite] = 0.0
    QDDs[~finite] = 0.0
    if terms is None:
        terms = Dynamics(model).batch(Qs, QDs, QDDs, check=False)
    JT = np.swapaxes(terms.jacobian, 1, 2)  # (S, nv, k d)
    obs_v = list(range(nb)) + [nb + int(i) for i in model.passive_indices]
    names = [f"base.{i}" for i in range(nb)] + [f"passive.{p}" for p in model.passive]
    sea: list[tuple[int, int]] = []  # (element, velocity index)
    if measured_deflection is not None:
        A = np.asarray(measured_deflection, dtype=float)
        if A.shape != (S, len(model.elements)):
            raise InputError(
                f"must have shape ({S}, {len(model.elements)}) in model.element_names order, got {A.shape}",
                parameter="measured_deflection",
            )
        for e, el in enumerate(model.elements):
            if np.isfinite(A[:, e]).any():
                sea.append((e, nb + int(model.element_indices[e])))
                names.append(f"sea.{el.joint}")
    obs_v += [v for _, v in sea]
    y = np.ascontiguousarray(terms.tau[:, obs_v])
    H = np.ascontiguousarray(JT[:, obs_v, :])
    # noise of the differentiated kinematics through M: Cov(M δq̈) = M Σ M
    sig = np.where(_dof_is_translational(model), opts.accel_sigma_linear, opts.accel_sigma_angular)
    Mm = _mass_matrices(model, Qs)[:, obs_v, :]  # (S, n_y, nv)
    R = np.einsum("sik,k,sjk->sij", Mm, sig**2, Mm)
    n0 = nb + len(model.passive)
    for r, (e, v_e) in enumerate(sea):
        el = model.elements[e]
        a = A[:, e]
        ok = np.isfinite(a)
        a0 = np.where(ok, a, 0.0)
        tau = np.asarray(el.law.load(a0), dtype=float)
        stiff = np.asarray(el.law.stiffness(a0), dtype=float)
        var = stiff**2 * el.measurement_variance + (el.law_sigma * tau) ** 2 + opts.torque_sigma_floor**2
        rate_e = None if measured_deflection_rate is None else np.asarray(measured_deflection_rate, dtype=float)[:, e]
        loss, loss_var = loss_terms(el, rate_e, QDs[:, v_e])
        tau = tau + loss
        var = var + loss_var
        ok = ok & np.isfinite(tau) & np.isfinite(var)  # a load the model cannot bound: no information
        y[:, n0 + r] -= np.where(ok, tau, 0.0)
        R[:, n0 + r, n0 + r] += np.where(ok, var, _UNOBSERVED_VARIANCE)
        y[~ok, n0 + r] = 0.0
    fs = opts.force_sigma_bw * model.weight
    comp_var = np.array(
        [fs**2 if c.startswith("F") else (fs * model.length_scale) ** 2 for c in model.wrench_components]
    )
    prior_var = np.tile(comp_var, k)
    y[~finite] = 0.0
    normal, ratio = wrench_cone(model) if opts.cone_prior else (None, None)
    return Observations(y, H, R, prior_var, tuple(names), finite, normal, ratio)


def loss_terms(element: CompliantElement, deflection_rate: FloatArray | None,
               joint_velocity: FloatArray) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """The losses' part of an SEA's measured joint load and its variance, per sample (docs/design.md (F2),
    :mod:`castigliano.measurement`): ``c ȧ − F tanh(q̇ / v) − b q̇`` [N m | N] with the variance
    ``(σ_d c ȧ)² + (σ_d b q̇)² + (1 − s) F²/3 + s (σ_F F)²``, ``s = tanh²(q̇ / v)`` (at rest the bearing
    holds anything in ``[−F, F]``; sliding, ``±F`` known to ``σ_F``). ``deflection_rate`` ``None`` or NaN:
    the damper is left out; a NaN joint velocity: the friction terms are."""
    from castigliano.measurement import DAMPING_SIGMA, FRICTION_SIGMA

    v = np.asarray(joint_velocity, dtype=float)
    load = np.zeros(v.shape)
    var = np.zeros(v.shape)
    c, b, fc = (np.float64(x) for x in (element.damping, element.viscous, element.friction))
    with np.errstate(over="ignore", invalid="ignore"):  # absurd coefficients give inf: the row is left out
        if c > 0 and deflection_rate is not None:
            d = c * np.nan_to_num(np.asarray(deflection_rate, dtype=float))
            load += d
            var += (DAMPING_SIGMA * d) ** 2
        vf = np.nan_to_num(v)
        if b > 0:
            load -= b * vf
            var += (DAMPING_SIGMA * b * vf) ** 2
        if fc > 0:
            th = np.tanh(vf / np.float64(element.friction_velocity))
            load -= fc * th
            sq = th * th
            var += (1.0 - sq) * fc**2 / 3.0 + sq * (FRICTION_SIGMA * fc) ** 2
    return load, var


def wrench_cone(model: RobotModel) -> tuple[np.ndarray, FloatArray]:
    """``(normal_column, cone_ratio)`` of :class:`Observations` for the model's contacts (E1').

    A contact's tangential forces and moments scale with its normal force: ``|F_t| <= μ F_z``
    (``Contact.friction``) and the centre of pressure inside the sole, ``|M| <= r F_z`` with ``r``
    the sole's reach from the contact point (planar: the largest ``|x|`` of its corners; spatial:
    the largest corner radius for ``Mx, My``, ``μ r`` for the torsion ``Mz``; no sole:
    ``model.length_scale``). The prior std of each such component is its bound, ``μ F_z`` or
    ``r F_z``: a Gaussian surrogate of the friction pyramid and the sole polygon, broad enough to
    cover them. Point contacts carry no moment (ratio 0), nor planar line contacts (``My = 0``)."""
    comps = model.wrench_components
    d, k = len(comps), len(model.contacts)
    iz = comps.index("Fz")
    normal = np.full(k * d, -1, dtype=np.int64)
    ratio = np.zeros(k * d)
    planar = model.base == "planar"
    for c, ct in enumerate(model.contacts):
        if ct.sole is not None and len(ct.sole):
            sole = np.asarray(ct.sole, dtype=float)
            reach = float(np.abs(sole[:, 0]).max()) if planar else float(np.hypot(sole[:, 0], sole[:, 1]).max())
        else:
            reach = float(model.length_scale)
        no_moment = ct.kind == "point" or (planar and ct.kind == "line")
        for j, name in enumerate(comps):
            col = c * d + j
            if j == iz:
                continue
            normal[col] = c * d + iz
            if name.startswith("F"):
                ratio[col] = ct.friction
            elif no_moment:
                ratio[col] = 0.0
            else:
                ratio[col] = ct.friction * reach if name == "Mz" else reach
    return normal, ratio


def _gaussian_evidence(
    y: FloatArray, R: FloatArray, Hm: FloatArray, pv: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``log N(y; 0, Hm diag(pv) Hmᵀ + R)`` per sample and the Gaussian posterior mean and variance
    of each unknown, ``pv ⊙ Hmᵀ C⁻¹ y`` and ``pv − pv² diag(Hmᵀ C⁻¹ Hm)``; ``pv`` ``(c,)`` or ``(S, c)``.
    One compiled Cholesky per sample (:func:`_evidence_rows`)."""
    S = y.shape[0]
    pv = np.ascontiguousarray(np.broadcast_to(pv, (S, Hm.shape[2])), dtype=float)
    ev, mean, var = np.empty(S), np.empty((S, Hm.shape[2])), np.empty((S, Hm.shape[2]))
    _evidence_rows(np.ascontiguousarray(y), np.ascontiguousarray(R), np.ascontiguousarray(Hm), pv, ev, mean, var)
    return ev, mean, var


@njit(cache=True)
def _evidence_rows(y, R, Hm, pv, ev, mean, var):  # pragma: no cover - numba
    """Per sample ``s``: ``C = R + Hm diag(pv) Hmᵀ = L Lᵀ``, ``z = L⁻¹ y``, ``G = L⁻¹ Hm``;
    ``ev = −(|z|² + log det C + n log 2π) / 2``, ``mean = pv ⊙ Gᵀ z``, ``var = max(pv − pv² Σ G², 0)``.
    A ``C`` that is not positive definite gives ``ev = −inf`` (the mode cannot explain the row)."""
    S, n, c = Hm.shape
    C = np.empty((n, n))
    z = np.empty(n)
    G = np.empty((n, c))
    for s in range(S):
        for i in range(n):
            for j in range(i + 1):
                acc = R[s, i, j]
                for k in range(c):
                    acc += Hm[s, i, k] * pv[s, k] * Hm[s, j, k]
                C[i, j] = acc
        ok = True
        logdet = 0.0
        for j in range(n):  # Cholesky, lower triangle in place
            d = C[j, j]
            for k in range(j):
                d -= C[j, k] * C[j, k]
            if not (d > 0.0):
                ok = False
                break
            d = math.sqrt(d)
            C[j, j] = d
            logdet += 2.0 * math.log(d)
            for i in range(j + 1, n):
                acc = C[i, j]
                for k in range(j):
                    acc -= C[i, k] * C[j, k]
                C[i, j] = acc / d
        if not ok:
            ev[s] = -np.inf
            for k in range(c):
                mean[s, k] = 0.0
                var[s, k] = pv[s, k]
            continue
        zz = 0.0
        for i in range(n):  # forward substitution of y and of the columns of Hm
            acc = y[s, i]
            for k in range(i):
                acc -= C[i, k] * z[k]
            z[i] = acc / C[i, i]
            zz += z[i] * z[i]
            for col in range(c):
                acc = Hm[s, i, col]
                for k in range(i):
                    acc -= C[i, k] * G[k, col]
                G[i, col] = acc / C[i, i]
        ev[s] = -0.5 * (zz + logdet + n * _LOG_2PI)
        for col in range(c):
            gz = 0.0
            gg = 0.0
            for i in range(n):
                gz += G[i, col] * z[i]
                gg += G[i, col] * G[i, col]
            mean[s, col] = pv[s, col] * gz
            v = pv[s, col] - pv[s, col] ** 2 * gg
            var[s, col] = v if v > 0.0 else 0.0


#: passes of (E1'): the normal forces' posterior under the previous pass's priors sets the cone's scale
_CONE_PASSES = 2


def dynamic_log_evidence(obs: Observations, modes: np.ndarray) -> FloatArray:
    """``(S, M)`` log evidence of the dynamics per sample and mode, by batched Choleskys; rows whose
    terms are not finite get 0 for every mode (no information).

    Without ``obs.cone_ratio``: the Gaussian marginal ``log N(y; 0, H_m P_m H_mᵀ + R)`` (E1). With
    it (E1'): the tangential forces and moments get the prior std ``ratio · F_z`` of their contact's
    normal force, at its posterior second moment ``E[F_z²]`` under the previous pass (the first pass:
    the broad prior ``P``), and each normal force is unilateral: a half-normal prior of scale
    ``sqrt(P)``, whose evidence is the Gaussian one times ``2 Φ(μ_z / σ_z)`` (the posterior
    probability that ``F_z >= 0``; the contacts' factors multiplied, their correlation ignored)."""
    from scipy.special import log_ndtr

    S = obs.H.shape[0]
    M, k = modes.shape
    d = obs.H.shape[2] // k
    out = np.empty((S, M))
    for i, m in enumerate(modes):
        cols = np.flatnonzero(np.repeat(m, d))
        Hm = obs.H[:, :, cols]
        ev, mean, var = _gaussian_evidence(obs.y, obs.R, Hm, obs.prior_var[cols])
        if obs.cone_ratio is not None and obs.normal_column is not None and len(cols):
            pos = {int(c): j for j, c in enumerate(cols)}
            nrm = obs.normal_column[cols]
            is_n = nrm < 0
            src = np.array([pos[int(n)] if n >= 0 else j for j, n in enumerate(nrm)])
            for _ in range(_CONE_PASSES):
                second = mean[:, src] ** 2 + var[:, src]  # E[F_z²] of each column's contact
                pv = np.where(is_n, obs.prior_var[cols], obs.cone_ratio[cols] ** 2 * second)
                ev, mean, var = _gaussian_evidence(obs.y, obs.R, Hm, pv)
            sz = np.sqrt(np.maximum(var[:, is_n], 1e-300))
            ev = ev + (math.log(2.0) + log_ndtr(mean[:, is_n] / sz)).sum(axis=1)
        out[:, i] = ev
    out[~obs.finite] = 0.0
    return out


# -- kinematic likelihoods ------------------------------------------------------------------------


def _log_normal(x: FloatArray, var: float) -> FloatArray:
    return -0.5 * (x**2 / var + math.log(var) + _LOG_2PI)


def contact_kinematics(model: RobotModel, terms: DynamicsTerms, QD: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Heights ``(S, k)`` [m] (world z of each contact point) and linear velocities ``(S, k, n_lin)``
    [m/s] (world axes, ``J_c q̇`` of the translational wrench rows) of the contact points."""
    k, d = len(model.contacts), model.wrench_dim
    comps = model.wrench_components
    lin = [j for j, c in enumerate(comps) if c.startswith("F")]
    V = np.einsum("srv,sv->sr", terms.jacobian, QD).reshape(-1, k, d)[:, :, lin]
    return terms.contact_position[:, :, 2].copy(), V


def kinematic_log_likelihood(
    height: FloatArray,
    velocity: FloatArray,
    modes: np.ndarray,
    options: ModeOptions | None = None,
    ground_height: float = 0.0,
) -> FloatArray:
    """``(S, M)``: ``Σ_c log p(h_c, v_c | c in contact or not)``. In contact ``h − g ~ N(0, σ_h²)``,
    each velocity component ``~ N(0, σ_v²)``; off the ground the same with the variances
    ``σ_h² + s_h²`` and ``σ_v² + s_v²`` (broad: a foot just lifted is still low and slow, the
    dynamics decide there). Non-finite rows give 0."""
    o = options or ModeOptions()
    dh = height - ground_height
    vh, vs = o.height_sigma**2, o.speed_sigma**2
    on = _log_normal(dh, vh) + _log_normal(velocity, vs).sum(axis=2)
    off = _log_normal(dh, vh + o.swing_height**2) + _log_normal(velocity, vs + o.swing_speed**2).sum(axis=2)
    bad = ~(np.isfinite(on) & np.isfinite(off))
    on[bad] = 0.0
    off[bad] = 0.0
    m = modes.astype(float)
    return on @ m.T + off @ (1.0 - m).T  # (S, k) x (k, M)


# -- the hidden Markov model ---------------------------------------------------------------------


def transition_matrix(modes: np.ndarray, switch_probability: float) -> FloatArray:
    """``(M, M)`` row-stochastic: each contact changes state independently with probability ``p``
    per sample, ``T[i, j] ∝ p^{d_ij} (1 − p)^{k − d_ij}`` (``d_ij`` contacts differ; renormalized
    over the enumerated modes)."""
    if not (0.0 < switch_probability < 1.0):
        raise InputError(f"must be in (0, 1), got {switch_probability!r}", parameter="switch_probability")
    k = modes.shape[1]
    dist = (modes[:, None, :] != modes[None, :, :]).sum(axis=2)
    T = switch_probability**dist * (1.0 - switch_probability) ** (k - dist)
    return T / T.sum(axis=1, keepdims=True)


def independent_fraction(cutoff_hz: float | None, sample_rate: float) -> float:
    """Independent values per sample of a signal low-passed at ``cutoff_hz`` and sampled at
    ``sample_rate``: ``min(1, 2 f_c / fs)`` (its Nyquist rate over the sample rate; ``None``: 1).
    The weight of its log-likelihood in the chain: samples of a low-passed signal are correlated,
    and multiplying their likelihoods as if independent counts the same information ``fs / 2 f_c``
    times over."""
    if cutoff_hz is None:
        return 1.0
    return min(1.0, 2.0 * float(cutoff_hz) / float(sample_rate))


def switch_probability(rate_hz: float, sample_rate: float) -> float:
    """Per-sample probability that a contact changes state: ``1 − exp(−rate / fs)``."""
    return -math.expm1(-rate_hz / sample_rate)


def _forward_backward(loglik: np.ndarray, T: np.ndarray, prior: np.ndarray) -> tuple:
    """The whole log as one block of :func:`_forward_block` and :func:`_backward_block`."""
    lik = _likelihoods(loglik)
    M = lik.shape[1]
    alpha = _forward_block(lik, T, prior, True)
    beta = _backward_block(lik, T, np.ones(M), np.ones(M), True)
    return alpha, posterior(alpha, beta)


@njit(cache=True)
def _likelihoods(loglik: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    """``exp(loglik - row max)`` (1 for a row without a finite value), as in :func:`_forward_backward`."""
    S, M = loglik.shape
    lik = np.empty((S, M))
    for t in range(S):
        mx = -np.inf
        for j in range(M):
            if loglik[t, j] > mx:
                mx = loglik[t, j]
        for j in range(M):
            lik[t, j] = math.exp(loglik[t, j] - mx) if np.isfinite(mx) else 1.0
    return lik


@njit(cache=True)
def _forward_block(lik: np.ndarray, T: np.ndarray, prev: np.ndarray, first: bool) -> np.ndarray:  # pragma: no cover
    """The forward recursion of :func:`_forward_backward` over one block of rows, continuing from the
    previous block's last ``alpha`` (``first``: ``prev`` is the prior of the log's first row)."""
    S, M = lik.shape
    alpha = np.empty((S, M))
    pred = prev.copy()
    last = prev
    for t in range(S):
        if t > 0 or not first:
            src = alpha[t - 1] if t > 0 else last
            for j in range(M):
                s = 0.0
                for i in range(M):
                    s += src[i] * T[i, j]
                pred[j] = s
        tot = 0.0
        for j in range(M):
            alpha[t, j] = pred[j] * lik[t, j]
            tot += alpha[t, j]
        if not (tot > 0.0):
            tot = 0.0
            for j in range(M):
                alpha[t, j] = pred[j]
                tot += pred[j]
        for j in range(M):
            alpha[t, j] /= tot
    return alpha


@njit(cache=True, inline="always")
def _backward_step(T, ln, bn, out):  # pragma: no cover - numba
    """One row of the backward recursion: ``out ∝ T (ℓ_{t+1} ⊙ β_{t+1})``, normalized (uniform when
    nothing is left)."""
    M = out.shape[0]
    tot = 0.0
    for i in range(M):
        s = 0.0
        for j in range(M):
            s += T[i, j] * ln[j] * bn[j]
        out[i] = s
        tot += s
    if not (tot > 0.0):
        for i in range(M):
            out[i] = 1.0
        tot = M
    for i in range(M):
        out[i] /= tot


@njit(cache=True)
def _backward_block(lik: np.ndarray, T: np.ndarray, lik_next: np.ndarray, beta_next: np.ndarray,
                    last: bool) -> np.ndarray:  # pragma: no cover - numba  # fmt: skip
    """The backward recursion of :func:`_forward_backward` over one block, from the next block's
    first row (``lik_next``, ``beta_next``; ``last``: this block ends the log)."""
    S, M = lik.shape
    beta = np.empty((S, M))
    for t in range(S - 1, -1, -1):
        if t == S - 1 and last:
            for j in range(M):
                beta[t, j] = 1.0
            continue
        ln = lik[t + 1] if t < S - 1 else lik_next
        bn = beta[t + 1] if t < S - 1 else beta_next
        _backward_step(T, ln, bn, beta[t])
    return beta


@njit(cache=True)
def posterior(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    """The smoothed probabilities ``∝ α ⊙ β`` (rows without mass keep ``α``), as in :func:`forward_backward`."""
    S, M = alpha.shape
    post = alpha * beta
    for t in range(S):
        tot = 0.0
        for j in range(M):
            tot += post[t, j]
        if tot > 0.0:
            for j in range(M):
                post[t, j] /= tot
        else:
            for j in range(M):
                post[t, j] = alpha[t, j]
    return post


def forward_backward(
    loglik: FloatArray, T: FloatArray, prior: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Filtered ``p(m_t | y_1..t)`` and smoothed ``p(m_t | y_1..S)`` mode probabilities ``(S, M)``.

    ``loglik (S, M)``: per-sample log-likelihoods of each mode (any common offset per row cancels);
    ``T (M, M)`` the transition matrix; ``prior (M,)`` of the first sample (default uniform).
    Scaled forward–backward (Rabiner): ``α_t ∝ (α_{t−1} T) ⊙ ℓ_t``, ``β_t ∝ T (ℓ_{t+1} ⊙ β_{t+1})``,
    posterior ``∝ α_t ⊙ β_t``. A row where every mode has likelihood 0 keeps the prediction."""
    L = np.ascontiguousarray(np.asarray(loglik, dtype=float))
    if L.ndim != 2 or L.shape[0] == 0:
        raise InputError(f"must have shape (samples, modes), got {L.shape}", parameter="loglik")
    M = L.shape[1]
    T = np.ascontiguousarray(np.asarray(T, dtype=float))
    if T.shape != (M, M):
        raise InputError(f"must have shape ({M}, {M}), got {T.shape}", parameter="T")
    p0 = np.full(M, 1.0 / M) if prior is None else np.asarray(prior, dtype=float) / np.sum(prior)
    L = np.where(np.isnan(L), 0.0, L)
    return _forward_backward(L, T, np.ascontiguousarray(p0))


class ModeFilter:
    """Streaming forward filter: :meth:`step` takes one sample's per-mode log-likelihoods and returns
    the filtered mode probabilities ``p(m_t | y_1..t)`` (the same recursion as :func:`forward_backward`)."""

    def __init__(self, T: FloatArray, prior: FloatArray | None = None):
        self.T = np.asarray(T, dtype=float)
        M = self.T.shape[0]
        self._prior = np.full(M, 1.0 / M) if prior is None else np.asarray(prior, dtype=float) / np.sum(prior)
        self.probability = self._prior.copy()
        self._started = False

    def reset(self) -> None:
        self.probability = self._prior.copy()
        self._started = False

    def step(self, loglik: FloatArray) -> FloatArray:
        ll = np.where(np.isnan(loglik), 0.0, np.asarray(loglik, dtype=float))
        pred = self.probability @ self.T if self._started else self.probability
        mx = ll.max()
        a = pred * (np.exp(ll - mx) if np.isfinite(mx) else 1.0)
        tot = a.sum()
        self.probability = a / tot if tot > 0 else pred
        self._started = True
        return self.probability


# -- the switching model: the contact wrenches as a state (E4) ---------------------------------------


def information_rows(obs: Observations) -> FloatArray:
    """``(S, 1 + D + D(D+1)/2)`` the per-row sufficient statistics of ``y = H w + ε`` for any mode:
    ``[yᵀR⁻¹y, Hᵀ R⁻¹ y, the upper triangle of Hᵀ R⁻¹ H (row by row)]`` (``D = k d`` stacked
    wrench components), so that ``log N(y; H w, R) = −(yᵀR⁻¹y − 2 wᵀHᵀR⁻¹y + wᵀHᵀR⁻¹H w)/2 +``
    a constant of the row. Zeros on the rows whose terms are not finite (no information)."""
    S, D = obs.H.shape[0], obs.H.shape[2]
    out = np.zeros((S, 1 + D + D * (D + 1) // 2))
    _information_into(np.ascontiguousarray(obs.y), np.ascontiguousarray(obs.R), np.ascontiguousarray(obs.H), out)
    out[~obs.finite] = 0.0
    return out


@njit(cache=True)
def _information_into(y, R, H, out):  # pragma: no cover - numba
    """Per row: ``R = L Lᵀ``, ``u = L⁻¹ y``, ``G = L⁻¹ H``; ``[uᵀu, Gᵀu, upper(GᵀG)]``; a row whose ``R``
    is not positive definite keeps zeros."""
    S, n, D = H.shape
    L = np.empty((n, n))
    u = np.empty(n)
    G = np.empty((n, D))
    for s in range(S):
        ok = True
        for j in range(n):
            for i in range(j, n):
                acc = R[s, i, j]
                for k in range(j):
                    acc -= L[i, k] * L[j, k]
                if i == j:
                    if not (acc > 0.0):
                        ok = False
                        break
                    L[j, j] = math.sqrt(acc)
                else:
                    L[i, j] = acc / L[j, j]
            if not ok:
                break
        if not ok:
            continue
        for i in range(n):
            acc = y[s, i]
            for k in range(i):
                acc -= L[i, k] * u[k]
            u[i] = acc / L[i, i]
            for c in range(D):
                acc = H[s, i, c]
                for k in range(i):
                    acc -= L[i, k] * G[k, c]
                G[i, c] = acc / L[i, i]
        acc = 0.0
        for i in range(n):
            acc += u[i] * u[i]
        out[s, 0] = acc
        for c in range(D):
            acc = 0.0
            for i in range(n):
                acc += G[i, c] * u[i]
            out[s, 1 + c] = acc
        p = 1 + D
        for a in range(D):
            for b in range(a, D):
                acc = 0.0
                for i in range(n):
                    acc += G[i, a] * G[i, b]
                out[s, p] = acc
                p += 1


@dataclass(frozen=True)
class SwitchingModel:
    """The switching linear-Gaussian model of (E4) for one robot, option set and sample rate.

    Every wrench component ``d`` of an active contact is a second-order Gauss–Markov process
    (``ẍ = −ω² x − 2ω ẋ + white noise of density q_d``, critically damped), sampled at ``1/fs``:
    state ``(x, ẋ)``, transition ``transition[d]`` and noise ``noise[d]`` (2×2 each, exact
    discretization); ``stationary[d]`` its stationary ``(Var x, Var ẋ)``; a contact that starts
    gets ``onset[d]`` (variances of ``x`` and ``ẋ`` about 0).

    Attributes:
        on: ``(M, k)`` bool, the contacts of each mode; active: ``(M, D)`` the wrench components
            that are unknowns of each mode (a point contact's moments are not).
        normal: ``(k,)`` the column of each contact's normal force.
        switch_probability: ``p`` per sample and contact (the background rate of :func:`transition_matrix`).
        weight: the evidence's independent fraction ``w_d`` (its information is multiplied by it).
    """

    on: np.ndarray
    active: np.ndarray
    normal: np.ndarray
    transition: FloatArray
    noise: FloatArray
    stationary: FloatArray
    onset: FloatArray
    switch_probability: float
    weight: float


def _gauss_markov(omega: float, q: float, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact discretization over ``dt`` of ``d(x, ẋ) = A (x, ẋ) dt + (0, 1) dW``, ``A = [[0, 1], [−ω², −2ω]]``,
    ``E dW² = q dt``: ``(F, Q)`` with ``F = e^{A dt}`` and ``Q = ∫₀^dt e^{As} (0,1)(0,1)ᵀ q e^{Aᵀs} ds`` (Van Loan)."""
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0], [-(omega**2), -2.0 * omega]])
    Gq = np.array([[0.0, 0.0], [0.0, q]])
    big = np.zeros((4, 4))
    big[:2, :2] = -A
    big[:2, 2:] = Gq
    big[2:, 2:] = A.T
    E = expm(big * dt)
    F = E[2:, 2:].T
    Q = F @ E[:2, 2:]
    return F, 0.5 * (Q + Q.T)


def switching_model(model: RobotModel, modes: np.ndarray, options: ModeOptions, rate: float) -> SwitchingModel:
    """The :class:`SwitchingModel` of a robot: the normal forces' acceleration noise density ``q =
    (load_acceleration_bw W)²`` [N²/s³], their stationary std ``force_sigma_bw W`` (which sets ``ω =
    (q / 4σ²)^{1/3}``), the onset stds ``onset_load_bw W`` and ``onset_rate_bw W``; tangential forces
    and moments scaled by their cone ratios (:func:`wrench_cone`: ``μ``, the sole's reach; 0: not
    an unknown)."""
    o = options
    comps = model.wrench_components
    k, d = len(model.contacts), len(comps)
    normal_col, ratio = wrench_cone(model)
    scale = np.where(normal_col < 0, 1.0, ratio)  # per stacked component
    W = np.float64(model.weight)
    with np.errstate(over="ignore", invalid="ignore"):
        q = (o.load_acceleration_bw * W) ** 2
        sig = o.force_sigma_bw * W
        omega = (q / (4.0 * sig**2)) ** (1.0 / 3.0)
    if not (np.isfinite(q) and np.isfinite(omega) and q > 0 and omega > 0):
        raise InputError(f"the contact loads' model needs a finite body weight, got {float(W):g} N", parameter="model")
    F, Q = _gauss_markov(float(omega), float(q), 1.0 / float(rate))
    D = k * d
    trans = np.tile(F, (D, 1, 1))
    with np.errstate(over="ignore", invalid="ignore"):
        noise = scale[:, None, None] ** 2 * Q[None]
        stationary = scale[:, None] ** 2 * np.array([sig**2, q / (4.0 * omega)])[None]
        onset = scale[:, None] ** 2 * np.array([(o.onset_load_bw * W) ** 2, (o.onset_rate_bw * W) ** 2])[None]
    active = np.repeat(modes, d, axis=1) & (scale > 0)[None, :]
    normal = np.array([c * d + comps.index("Fz") for c in range(k)], dtype=np.int64)
    for arr in (trans, noise, stationary, onset):
        bad = ~np.isfinite(arr.reshape(D, -1)).all(axis=1)
        if bad.any():
            c = int(np.flatnonzero(bad)[0]) // d
            raise InputError(
                f"the wrench-state model of contact {model.contacts[c].name!r} is not finite (body weight "
                f"{W:g} N, cone ratios {ratio[c * d : (c + 1) * d].tolist()}): check its sole, friction and the masses",
                parameter=f"contacts.{model.contacts[c].name}",
            )
    return SwitchingModel(
        on=np.ascontiguousarray(modes, dtype=np.bool_),
        active=np.ascontiguousarray(active),
        normal=normal,
        transition=np.ascontiguousarray(trans),
        noise=np.ascontiguousarray(noise),
        stationary=np.ascontiguousarray(stationary),
        onset=np.ascontiguousarray(onset),
        switch_probability=switch_probability(o.switch_rate_hz, float(rate)),
        weight=independent_fraction(o.deflection_cutoff_hz, float(rate)),
    )


@dataclass
class SwitchingState:
    """What :func:`switching_forward` carries from one block of rows to the next: the filtered mode
    probabilities ``alpha (M,)`` and, per mode, the mean ``(M, 2D)`` and covariance ``(M, 2D, 2D)`` of
    the wrench state (components, then their rates); ``first``: no row seen yet."""

    alpha: FloatArray
    mean: FloatArray
    cov: FloatArray
    first: bool = True

    @classmethod
    def initial(cls, sm: SwitchingModel) -> SwitchingState:
        """The uniform mode prior; every mode's active components at their stationary prior."""
        M, D = sm.active.shape
        mean = np.zeros((M, 2 * D))
        cov = np.zeros((M, 2 * D, 2 * D))
        for j in range(M):
            for c in np.flatnonzero(sm.active[j]):
                cov[j, c, c] = sm.stationary[c, 0]
                cov[j, D + c, D + c] = sm.stationary[c, 1]
        return cls(np.full(M, 1.0 / M), mean, cov, True)

    def copy(self) -> SwitchingState:
        return SwitchingState(self.alpha.copy(), self.mean.copy(), self.cov.copy(), self.first)


#: Gauss–Legendre nodes and weights on [−1, 1] of the lift-off hazard's integral
_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)


def switching_forward(sm: SwitchingModel, information: FloatArray, kinematic: FloatArray,
                      state: SwitchingState) -> tuple[FloatArray, FloatArray, FloatArray, SwitchingState]:  # fmt: skip
    """The forward pass of (E4) over a block of rows, continuing from ``state`` (an interacting-
    multiple-model filter: per mode a Gaussian of the wrench state, mixed through the transitions).

    ``information (S, n_info)``: :func:`information_rows`; ``kinematic (S, M)``: the weighted
    kinematic log-likelihoods. Returns the per-row dynamic log-likelihood of each mode (the
    predictive density of the row under that mode, its wrench predicted from the past), the
    filtered mode probabilities, the contacts' survival probabilities ``(S, M, k)`` (of each
    source mode, the transitions' factor, :func:`transition_rows`) and the state after the block."""
    st = state.copy()
    S = information.shape[0]
    M, k = sm.on.shape
    ll = np.zeros((S, M))
    alpha = np.zeros((S, M))
    surv = np.ones((S, M, k))
    first = _switching_block(
        np.ascontiguousarray(information, dtype=float),
        np.ascontiguousarray(np.where(np.isnan(kinematic), 0.0, kinematic), dtype=float),
        sm.on, sm.active, sm.normal, sm.transition, sm.noise, sm.onset,
        float(sm.switch_probability), float(sm.weight), _GL_X, _GL_W,
        st.alpha, st.mean, st.cov, bool(st.first), ll, alpha, surv,
    )  # fmt: skip
    st.first = bool(first)
    return ll, alpha, surv, st


@njit(cache=True, inline="always")
def _log_ndtr(x):  # pragma: no cover - numba
    """``log Φ(x)``, accurate in the far left tail (asymptotic series below −8)."""
    if x > -8.0:
        return math.log(0.5 * math.erfc(-x / math.sqrt(2.0)))
    x2 = x * x
    return -0.5 * x2 - math.log(-x) - 0.5 * math.log(2.0 * math.pi) + math.log(1.0 - 1.0 / x2 + 3.0 / (x2 * x2))


@njit(cache=True)
def _survival(m, P, z, r, F, Q, gx, gw):  # pragma: no cover - numba
    """``P(x_t >= 0 | x_{t−1} >= 0)`` of a normal force with posterior ``(m, P)`` at ``t − 1`` (the
    Gaussian read as restricted to ``x >= 0``) through one step of its 2×2 ``F`` and ``Q``: one minus
    ``∫_0^∞ p(x) P(x + Δ < 0 | x) dx / P(x >= 0)`` (``Δ | x`` Gaussian), by Gauss–Legendre quadrature
    over the part of ``x`` where the integrand is not negligible."""
    mz = m[z]
    vz = P[z, z]
    if not (vz > 0.0):
        return 1.0 if mz > 0.0 else 0.0
    sz = math.sqrt(vz)
    mass = 0.5 * math.erfc(-mz / (sz * math.sqrt(2.0)))  # P(x >= 0)
    if mass < 1e-300:
        return 0.0
    a0 = F[0, 0] - 1.0
    a1 = F[0, 1]
    mu_d = a0 * mz + a1 * m[r]
    cov_dx = a0 * vz + a1 * P[z, r]
    var_d = a0 * a0 * vz + 2.0 * a0 * a1 * P[z, r] + a1 * a1 * P[r, r] + Q[0, 0]
    g = cov_dx / vz
    v = var_d - g * cov_dx
    if not (v > 0.0):
        v = Q[0, 0]
    sv = math.sqrt(v)
    lo = max(0.0, mz - 8.0 * sz)
    hi = mz + 8.0 * sz
    if 1.0 + g > 1e-6:
        hi = min(hi, (8.0 * sv - mu_d + g * mz) / (1.0 + g))
    if not (hi > lo):
        return 1.0
    half = 0.5 * (hi - lo)
    mid = 0.5 * (hi + lo)
    acc = 0.0
    for i in range(gx.shape[0]):
        x = mid + half * gx[i]
        u = (x - mz) / sz
        dens = math.exp(-0.5 * u * u) / (sz * math.sqrt(2.0 * math.pi))
        acc += gw[i] * dens * 0.5 * math.erfc((x + mu_d + g * (x - mz)) / (sv * math.sqrt(2.0)))
    out = 1.0 - half * acc / mass
    return min(1.0, max(0.0, out))


@njit(cache=True)
def _cholesky_into(A, L):  # pragma: no cover - numba
    """``A = L Lᵀ`` into ``L`` (lower); ``False`` when ``A`` is not (finite and) positive definite."""
    n = A.shape[0]
    for j in range(n):
        for i in range(j, n):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not (acc > 0.0 and acc < np.inf):
                    return False
                L[j, j] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
                if not np.isfinite(L[i, j]):
                    return False
    return True


@njit(cache=True)
def _transition_at(surv, on, p, T):  # pragma: no cover - numba
    """``T[i, j] ∝ Π_c f_c``: a contact on in ``i`` and ``j`` stays with ``(1 − p) s_ic``, lifts off
    with ``p + (1 − p)(1 − s_ic)``; off in ``i``: on with ``p``, off with ``1 − p`` (rows renormalized
    over the enumerated modes)."""
    M, k = on.shape
    for i in range(M):
        tot = 0.0
        for j in range(M):
            f = 1.0
            for c in range(k):
                if on[i, c]:
                    s = surv[i, c]
                    f *= (1.0 - p) * s if on[j, c] else p + (1.0 - p) * (1.0 - s)
                else:
                    f *= p if on[j, c] else 1.0 - p
            T[i, j] = f
            tot += f
        for j in range(M):
            T[i, j] = T[i, j] / tot if tot > 0.0 else 1.0 / M


#: (E4) a source mode's share of a target's mixed covariance that is left out: all its terms below this
#: times the smallest mixed variance (together < M times it: below the summation's own rounding)
_MIX_NEGLIGIBLE = 1e-17


@njit(cache=True)
def _switching_block(info, kin, on, active, normal, trans, noise, onset, p, w, gx, gw,
                     alpha0, mean, cov, first, ll_out, alpha_out, surv_out):  # pragma: no cover - numba  # fmt: skip
    """The compiled core of :func:`switching_forward`; ``alpha0``, ``mean``, ``cov`` are updated in place
    (the state carried to the next block); returns whether no row has been seen yet.

    Each mode's state is held compact (its ``n`` active components, then their rates: ``2n`` values)
    in preallocated buffers. The row's information touches the components only, so with ``P = L Lᵀ``
    (lower, components first) ``I + Lᵀ Λ L = blockdiag(B, I)``, ``B = I + L₁₁ᵀ Λ L₁₁`` (``n × n``,
    ``L₁₁`` the components' block): the update is ``B = U Uᵀ``, ``z = U⁻¹ L₁₁ᵀ r``, ``Y = L[:, :n] U⁻ᵀ``,
    posterior covariance ``Y Yᵀ + L[:, n:] L[:, n:]ᵀ`` and mean ``m + Y z`` — the ``2n × 2n`` update
    of docs/contact-modes.md (E4) without its ``n`` trivial dimensions."""
    S = info.shape[0]
    M, D = active.shape
    k = on.shape[1]
    X = 2 * D
    # each mode's compact layout: index a < n its components, n + a their rates
    nc = np.zeros(M, dtype=np.int64)
    gidx = np.zeros((M, X), dtype=np.int64)  # the global index of compact index a
    pos = np.full((M, X), -1, dtype=np.int64)  # the compact index of global index g (−1: not a state)
    for j in range(M):
        n = 0
        for c in range(D):
            if active[j, c]:
                n += 1
        nc[j] = n
        h = 0
        for c in range(D):
            if active[j, c]:
                gidx[j, h] = c
                gidx[j, n + h] = D + c
                pos[j, c] = h
                pos[j, D + c] = n + h
                h += 1
    cm = np.zeros((2, M, X))
    cc = np.zeros((2, M, X, X))
    for j in range(M):
        for a in range(2 * nc[j]):
            cm[0, j, a] = mean[j, gidx[j, a]]
            for b in range(2 * nc[j]):
                cc[0, j, a, b] = cov[j, gidx[j, a], gidx[j, b]]
    cur = 0
    Fz = np.empty((k, 2, 2))
    Qz = np.empty((k, 2, 2))
    for c in range(k):
        for a in range(2):
            for b in range(2):
                Fz[c, a, b] = trans[normal[c], a, b]
                Qz[c, a, b] = noise[normal[c], a, b]
    surv = np.ones((M, k))
    T = np.empty((M, M))
    pred = np.empty(M)
    mus = np.empty(M)
    lam = np.zeros((D, D))
    eta = np.zeros(D)
    m = np.empty(X)
    Pa = np.empty((X, X))
    dvm = np.empty((M, X))
    spm = np.empty((M, X), dtype=np.int64)
    dg = np.empty(X)
    size = np.empty(M)
    Lc = np.empty((X, X))
    Lm = np.empty((D, D))
    T1 = np.empty((D, D))
    B = np.empty((D, D))
    U = np.empty((D, D))
    r = np.empty(D)
    zv = np.empty(D)
    Y = np.empty((X, D))
    for t in range(S):
        nxt = 1 - cur
        # the row's information
        s0 = w * info[t, 0]
        q = 1 + D
        for a in range(D):
            eta[a] = w * info[t, 1 + a]
            for b in range(a, D):
                lam[a, b] = w * info[t, q]
                lam[b, a] = lam[a, b]
                q += 1
        # the transitions: each source mode's contacts survive with their lift-off hazard
        if first:
            for i in range(M):
                pred[i] = alpha0[i]
                for c in range(k):
                    surv[i, c] = 1.0
        else:
            for i in range(M):
                for c in range(k):
                    surv[i, c] = 1.0
                    if on[i, c]:
                        z = normal[c]
                        surv[i, c] = _survival(cm[cur, i], cc[cur, i], pos[i, z], pos[i, D + z], Fz[c], Qz[c], gx, gw)
            _transition_at(surv, on, p, T)
            for j in range(M):
                acc = 0.0
                for i in range(M):
                    acc += alpha0[i] * T[i, j]
                pred[j] = acc
        for c in range(k):
            for i in range(M):
                surv_out[t, i, c] = surv[i, c]
        # per target mode: mix, predict, update
        for j in range(M):
            n = nc[j]
            nn = 2 * n
            if n == 0:
                ll_out[t, j] = -0.5 * s0
                continue
            if first:
                for a in range(nn):
                    m[a] = cm[cur, j, a]
                    for b in range(nn):
                        Pa[a, b] = cc[cur, j, a, b]
            else:
                for i in range(M):
                    mus[i] = alpha0[i] * T[i, j] / pred[j] if pred[j] > 0.0 else 1.0 / M
                for a in range(nn):
                    m[a] = 0.0
                    for b in range(nn):
                        Pa[a, b] = 0.0
                for i in range(M):
                    if mus[i] == 0.0:
                        continue
                    for a in range(nn):
                        s = pos[i, gidx[j, a]]
                        if s >= 0:
                            m[a] += mus[i] * cm[cur, i, s]
                # the covariance Σ_i μ_i (P_i + d_i d_iᵀ), d_i = x_i − m (a new contact: its onset variances), on the
                # lower triangle (every stored covariance is exactly symmetric); a source whose every term is below
                # _MIX_NEGLIGIBLE times the smallest mixed variance is left out (docs/contact-modes.md § Cost)
                for a in range(nn):
                    dg[a] = 0.0
                for i in range(M):
                    mu = mus[i]
                    size[i] = -1.0
                    if mu == 0.0:
                        continue
                    dmax = 0.0
                    pmax = 0.0
                    for a in range(nn):
                        s = pos[i, gidx[j, a]]
                        spm[i, a] = s
                        d = (cm[cur, i, s] if s >= 0 else 0.0) - m[a]
                        dvm[i, a] = d
                        if s >= 0:
                            pd = cc[cur, i, s, s]
                        else:
                            pd = onset[gidx[j, a], 0] if a < n else onset[gidx[j, a - n], 1]
                        dg[a] += mu * (pd + d * d)
                        dmax = max(dmax, d * d)
                        pmax = max(pmax, pd)
                    size[i] = mu * (pmax + dmax)
                floor = np.inf
                for a in range(nn):
                    floor = min(floor, dg[a])
                floor *= _MIX_NEGLIGIBLE
                for i in range(M):
                    mu = mus[i]
                    if mu == 0.0 or size[i] < floor:
                        continue
                    for a in range(nn):
                        sa = spm[i, a]
                        mda = mu * dvm[i, a]
                        if sa >= 0:  # a state of the source: its covariance with the source's other states
                            for b in range(a + 1):
                                sb = spm[i, b]
                                if sb >= 0:
                                    Pa[a, b] += mu * cc[cur, i, sa, sb] + mda * dvm[i, b]
                                else:
                                    Pa[a, b] += mda * dvm[i, b]
                        else:  # a contact that starts: its onset variance, uncorrelated
                            for b in range(a):
                                Pa[a, b] += mda * dvm[i, b]
                            ons = onset[gidx[j, a], 0] if a < n else onset[gidx[j, a - n], 1]
                            Pa[a, a] += mu * ons + mda * dvm[i, a]
                for a in range(nn):
                    for b in range(a):
                        Pa[b, a] = Pa[a, b]
                # predict: each component's (x, ẋ) through its 2×2 transition
                for a in range(n):
                    c = gidx[j, a]
                    x0, x1 = m[a], m[n + a]
                    m[a] = trans[c, 0, 0] * x0 + trans[c, 0, 1] * x1
                    m[n + a] = trans[c, 1, 0] * x0 + trans[c, 1, 1] * x1
                for a in range(n):  # rows: P <- F P
                    c = gidx[j, a]
                    for b in range(nn):
                        r0, r1 = Pa[a, b], Pa[n + a, b]
                        Pa[a, b] = trans[c, 0, 0] * r0 + trans[c, 0, 1] * r1
                        Pa[n + a, b] = trans[c, 1, 0] * r0 + trans[c, 1, 1] * r1
                for a in range(n):  # columns: P <- P Fᵀ
                    c = gidx[j, a]
                    for b in range(nn):
                        c0, c1 = Pa[b, a], Pa[b, n + a]
                        Pa[b, a] = trans[c, 0, 0] * c0 + trans[c, 0, 1] * c1
                        Pa[b, n + a] = trans[c, 1, 0] * c0 + trans[c, 1, 1] * c1
                for a in range(n):
                    c = gidx[j, a]
                    Pa[a, a] += noise[c, 0, 0]
                    Pa[a, n + a] += noise[c, 0, 1]
                    Pa[n + a, a] += noise[c, 1, 0]
                    Pa[n + a, n + a] += noise[c, 1, 1]
            # update with the row's information (on the components; their rates follow)
            quad = s0
            for a in range(n):
                ga = gidx[j, a]
                acc = 0.0
                for b in range(n):
                    Lm[a, b] = lam[ga, gidx[j, b]]
                    acc += Lm[a, b] * m[b]
                r[a] = eta[ga] - acc
                quad += m[a] * acc - 2.0 * (m[a] * eta[ga])
            ok = _cholesky_into(Pa[:nn, :nn], Lc[:nn, :nn])
            if ok:
                for b in range(n):  # T1 = Λ L₁₁
                    for c in range(n):
                        acc = 0.0
                        for e in range(c, n):
                            acc += Lm[b, e] * Lc[e, c]
                        T1[b, c] = acc
                for a in range(n):  # B = I + L₁₁ᵀ T1 (lower triangle)
                    for c in range(a + 1):
                        acc = 1.0 if a == c else 0.0
                        for b in range(a, n):
                            acc += Lc[b, a] * T1[b, c]
                        B[a, c] = acc
                ok = _cholesky_into(B[:n, :n], U[:n, :n])
            if not ok:  # not positive definite (absurd inputs): the mode cannot explain the row
                ll_out[t, j] = -np.inf
                for a in range(nn):
                    cm[nxt, j, a] = m[a]
                    for b in range(a + 1):  # its lower triangle, the one the Cholesky read
                        cc[nxt, j, a, b] = Pa[a, b]
                        cc[nxt, j, b, a] = Pa[a, b]
                continue
            zz = 0.0
            logdet = 0.0
            for a in range(n):  # z = U⁻¹ L₁₁ᵀ r
                acc = 0.0
                for b in range(a, n):
                    acc += Lc[b, a] * r[b]
                for b in range(a):
                    acc -= U[a, b] * zv[b]
                zv[a] = acc / U[a, a]
                zz += zv[a] * zv[a]
                logdet += 2.0 * math.log(U[a, a])
            val = -0.5 * (quad - zz + logdet)
            for g in range(nn):  # Y = L[:, :n] U⁻ᵀ, row by row
                for a in range(n):
                    acc = Lc[g, a] if a <= g else 0.0
                    for b in range(a):
                        acc -= U[a, b] * Y[g, b]
                    Y[g, a] = acc / U[a, a]
            for g in range(nn):  # the posterior: mean m + Y z, covariance Y Yᵀ + L[:, n:] L[:, n:]ᵀ
                acc = m[g]
                for a in range(n):
                    acc += Y[g, a] * zv[a]
                cm[nxt, j, g] = acc
                for h in range(g + 1):
                    acc = 0.0
                    for a in range(n):
                        acc += Y[g, a] * Y[h, a]
                    for a in range(n, h + 1):
                        acc += Lc[g, a] * Lc[h, a]
                    cc[nxt, j, g, h] = acc
                    cc[nxt, j, h, g] = acc
            # the normal forces are unilateral: the part of the posterior with x >= 0 against the prediction's
            for c in range(k):
                if on[j, c]:
                    a = pos[j, normal[c]]
                    sp_ = math.sqrt(max(Pa[a, a], 1e-300))
                    sq = math.sqrt(max(cc[nxt, j, a, a], 1e-300))
                    val += _log_ndtr(cm[nxt, j, a] / sq) - _log_ndtr(m[a] / sp_)
            ll_out[t, j] = val
        # the modes: alpha_t ∝ (alpha_{t−1} T_t) ⊙ exp(ll + kin)
        mx = -np.inf
        for j in range(M):
            v = ll_out[t, j] + kin[t, j]
            if v > mx:
                mx = v
        tot = 0.0
        for j in range(M):
            a_ = pred[j] * (math.exp(ll_out[t, j] + kin[t, j] - mx) if np.isfinite(mx) else 1.0)
            alpha0[j] = a_
            tot += a_
        if not (tot > 0.0):
            tot = 0.0
            for j in range(M):
                alpha0[j] = pred[j]
                tot += pred[j]
        for j in range(M):
            alpha0[j] /= tot
            alpha_out[t, j] = alpha0[j]
        cur = nxt
        first = False
    if S > 0:  # the state after the block, in the full layout (zeros off each mode's states)
        for j in range(M):
            for a in range(X):
                mean[j, a] = 0.0
                for b in range(X):
                    cov[j, a, b] = 0.0
            for a in range(2 * nc[j]):
                mean[j, gidx[j, a]] = cm[cur, j, a]
                for b in range(2 * nc[j]):
                    cov[j, gidx[j, a], gidx[j, b]] = cc[cur, j, a, b]
    return first


def transition_rows(sm: SwitchingModel, survival: FloatArray) -> FloatArray:
    """``(S, M, M)`` the transition matrices ``T_t`` of (E4) from the survivals of :func:`switching_forward`."""
    S = survival.shape[0]
    M = sm.on.shape[0]
    out = np.empty((S, M, M))
    for t in range(S):
        _transition_at(survival[t], sm.on, float(sm.switch_probability), out[t])
    return out


@njit(cache=True)
def _backward_block_tv(lik, surv, on, p, lik_next, surv_next, beta_next, last):  # pragma: no cover - numba
    """:func:`_backward_block` with the row-dependent transitions of (E4): ``β_t ∝ T_{t+1} (ℓ_{t+1} ⊙
    β_{t+1})``, ``T_{t+1}`` from the survivals of row ``t + 1`` (the next block's first row: ``lik_next``,
    ``surv_next``, ``beta_next``; ``last``: this block ends the log)."""
    S, M = lik.shape
    beta = np.empty((S, M))
    T = np.empty((M, M))
    for t in range(S - 1, -1, -1):
        if t == S - 1 and last:
            for j in range(M):
                beta[t, j] = 1.0
            continue
        if t < S - 1:
            _transition_at(surv[t + 1], on, p, T)
            ln = lik[t + 1]
            bn = beta[t + 1]
        else:
            _transition_at(surv_next, on, p, T)
            ln = lik_next
            bn = beta_next
        _backward_step(T, ln, bn, beta[t])
    return beta


# -- from a log -------------------------------------------------------------------------------------


def log_deflections(
    df: pd.DataFrame, model: RobotModel, rate: float, cutoff_hz: float | None = 50.0
) -> FloatArray | None:
    """``(S, m)`` measured SEA deflections ``motor.<j> − q.<j>`` of a log, NaN-bridged by linear
    interpolation in time and low-passed (zero phase) at ``cutoff_hz`` (skipped at or above
    Nyquist), in ``model.element_names`` order, NaN for elements without a motor column; ``None``
    when the log has no motor column."""
    from castigliano.signals import lowpass

    cols = [
        e for e, el in enumerate(model.elements) if f"motor.{el.joint}" in df.columns and f"q.{el.joint}" in df.columns
    ]
    if not cols:
        return None
    S = len(df)
    t = np.arange(S, dtype=float)
    out = np.full((S, len(model.elements)), np.nan)
    for e in cols:
        j = model.elements[e].joint
        x = df[f"motor.{j}"].to_numpy(dtype=float) - df[f"q.{j}"].to_numpy(dtype=float)
        ok = np.isfinite(x)
        if ok.sum() < 2:
            continue
        out[:, e] = x if ok.all() else np.interp(t, t[ok], x[ok])
    use = [e for e in cols if np.isfinite(out[:, e]).all()]
    if cutoff_hz is not None and use and cutoff_hz < rate / 2 and S > 12:
        out[:, use] = lowpass(out[:, use], rate, cutoff_hz)
    return out


def contact_flag_check(cm: ContactModes, flags: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows whose contact flags ``(S, k)`` contradict the evidence, and the probability the
    evidence leaves for them.

    The flags are consistent with the smoothed posterior mass on the modes they allow: the flagged
    mode and its subsets (a flagged contact that carries no detectable load is not a contradiction:
    an unloaded foot resting on the ground looks like an absent one to the dynamics). They are
    contradicted (``True``) when that mass is below ``threshold`` — a flagged-off contact carries
    load, or the flagged set cannot balance the base — or when a flagged contact is off the ground
    by its own kinematics (its smoothed kinematic probability of contact below ``threshold``)."""
    return flag_contradictions(cm.modes, cm.posterior, cm.kinematic_contact_probability, flags, threshold)


def flag_contradictions(modes: np.ndarray, posterior: FloatArray, kinematic_probability: FloatArray,
                        flags: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """:func:`contact_flag_check` on its arrays (row by row: ``posterior (S, M)``,
    ``kinematic_probability (S, k)``, ``flags (S, k)``)."""
    flags = np.asarray(flags, dtype=bool)
    modes = np.asarray(modes, dtype=bool)
    if modes.shape[1] <= _MAX_CODED_CONTACTS:  # mode ⊆ flags: no bit of the mode outside the flags' bits
        allowed = (_set_codes(modes)[None, :] & ~_set_codes(flags)[:, None]) == 0  # (S, M)
    else:
        allowed = ~(modes[None, :, :] & ~flags[:, None, :]).any(axis=2)
    mass = (posterior * allowed).sum(axis=1)
    off_ground = (flags & (kinematic_probability < threshold)).any(axis=1)
    return (mass < threshold) | off_ground, mass


# -- all of it --------------------------------------------------------------------------------------


@dataclass
class ContactModes:
    """Mode probabilities of a batch (:func:`contact_modes`).

    Attributes:
        modes: ``(M, k)`` bool, the enumerated modes; ``labels`` their names.
        log_evidence: ``(S, M)`` dynamics' log evidence per row: with ``wrench_state`` the
            predictive density of the row under each mode, its wrench predicted from the past rows
            (E4, weighted), else the per-sample evidence (E1', unweighted) (zeros when switched off).
        log_kinematic: ``(S, M)`` kinematic log-likelihood.
        filtered, posterior: ``(S, M)`` forward-filtered and smoothed mode probabilities.
        contact_probability: ``(S, k)`` smoothed probability that each contact is in contact.
        map_mode: ``(S,)`` index of the most probable mode (smoothed); ``active`` its ``(S, k)`` flags.
        ground_height: [m] the ground height used.
        observation_rows: names of the rows of (E1).
        kinematic_contact_probability: ``(S, k)`` per contact, smoothed by a two-state chain on its
            kinematic likelihood alone, unweighted (used by :func:`contact_flag_check`).
        weights: the chain's weights of the evidence and of ``log_kinematic`` (their independent
            fractions, :func:`independent_fraction`); the chain runs on their weighted sum (E4: the
            evidence's weight multiplies the rows' information, inside ``log_evidence``).
    """

    modes: np.ndarray
    labels: list[str]
    log_evidence: FloatArray
    log_kinematic: FloatArray
    filtered: FloatArray
    posterior: FloatArray
    contact_probability: FloatArray
    map_mode: np.ndarray
    active: np.ndarray
    ground_height: float
    observation_rows: tuple[str, ...] = field(default=())
    kinematic_contact_probability: FloatArray | None = field(default=None, repr=False)
    weights: tuple[float, float] = (1.0, 1.0)

    def probability_of(self, active: np.ndarray) -> FloatArray:
        """``(S,)`` smoothed posterior probability of the given per-row contact sets ``(S, k)`` (0 for
        a set that is not enumerated)."""
        idx = mode_index(self.modes, active)
        S = self.posterior.shape[0]
        out = np.zeros(S)
        ok = idx >= 0
        out[ok] = self.posterior[np.flatnonzero(ok), idx[ok]]
        return out


def contact_modes(
    model: RobotModel,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    rate: float,
    measured_deflection: FloatArray | None = None,
    options: ModeOptions | None = None,
    measured_deflection_rate: FloatArray | None = None,
) -> ContactModes:
    """Per-sample contact-mode probabilities of a time series of states sampled at ``rate`` [Hz]:
    dynamics' evidence × kinematic likelihoods through the switching model (E4; or the per-sample
    evidence E1' in a hidden Markov model). ``measured_deflection_rate``: the deflections' rates for
    the SEA dampers (``None``: :func:`deflection_rates` of ``measured_deflection`` when a damper is
    declared)."""
    opts = options or ModeOptions()
    if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
        raise InputError(f"must be a sample rate > 0 [Hz], got {rate!r}", parameter="rate")
    Q, QD, QDD = (np.asarray(x, dtype=float) for x in (Q, QD, QDD))
    if Q.ndim != 2 or Q.shape[1] != model.nq or QD.shape != (Q.shape[0], model.nv) or QDD.shape != QD.shape:
        raise InputError(
            f"need Q (S, {model.nq}), QD and QDD (S, {model.nv}); got {Q.shape}, {QD.shape}, {QDD.shape}",
            parameter="Q",
        )
    if measured_deflection_rate is None and measured_deflection is not None:
        measured_deflection_rate = deflection_rates(model, measured_deflection, float(rate))
    mt = mode_terms(model, Q, QD, QDD, measured_deflection, opts, measured_deflection_rate=measured_deflection_rate)
    return modes_from_terms(model, mt, rate, opts)


def deflection_rates(model: RobotModel, measured_deflection: FloatArray, rate: float) -> FloatArray | None:
    """``(S, m)`` central-difference rates [rad/s | m/s] of the measured deflections, for the SEA
    dampers of the evidence's joint loads (:func:`loss_terms`); ``None`` when no element declares one."""
    if not any(e.damping > 0 for e in model.elements):
        return None
    A = np.asarray(measured_deflection, dtype=float)
    if A.shape[0] < 2:
        return np.zeros_like(A)
    return np.gradient(A, axis=0) * float(rate)


#: rows per batch of :func:`mode_terms` (its observation arrays take ~5 kB per row)
TERMS_BATCH_ROWS = 8192


@dataclass(frozen=True)
class ModeTerms:
    """The per-row ingredients of :func:`contact_modes` (each row's depend on that row only).

    Attributes:
        modes: ``(M, k)`` the enumerated modes.
        log_evidence: ``(S, M)`` dynamics' per-sample log evidence (E1') (zeros when switched off,
            not finite, or with ``wrench_state``: the switching model needs ``information``).
        height: ``(S, k)`` [m] contact heights (NaN where the state is not finite).
        velocity: ``(S, k, n_lin)`` [m/s] contact point velocities.
        rows: names of the observation rows.
        information: ``(S, n_info)`` the rows' sufficient statistics for (E4)
            (:func:`information_rows`; ``None`` without ``wrench_state`` or dynamics).
    """

    modes: np.ndarray
    log_evidence: FloatArray
    height: FloatArray
    velocity: FloatArray
    rows: tuple[str, ...]
    information: FloatArray | None = None


def mode_terms(
    model: RobotModel,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    measured_deflection: FloatArray | None = None,
    options: ModeOptions | None = None,
    *,
    measured_deflection_rate: FloatArray | None = None,
) -> ModeTerms:
    """The evidence (or, with ``wrench_state``, the information) and contact kinematics of each
    row, in batches of :data:`TERMS_BATCH_ROWS` rows (bounded memory; the result does not depend on
    the batching). ``measured_deflection_rate``: for the SEA dampers (``None``: left out)."""
    opts = options or ModeOptions()
    modes = enumerate_modes(len(model.contacts), opts.max_modes)
    S, M = Q.shape[0], modes.shape[0]
    ev = np.zeros((S, M))
    switching = opts.wrench_state and opts.use_dynamics
    info: FloatArray | None = None
    h = np.full((S, len(model.contacts)), np.nan)
    V: FloatArray | None = None
    rows: tuple[str, ...] = ()
    dyn = Dynamics(model)
    for a in range(0, max(S, 1), TERMS_BATCH_ROWS):
        b = min(a + TERMS_BATCH_ROWS, S)
        q, qd, qdd = Q[a:b], QD[a:b], QDD[a:b]
        finite = np.isfinite(q).all(axis=1) & np.isfinite(qd).all(axis=1) & np.isfinite(qdd).all(axis=1)
        Qs, QDs, QDDs = q.copy(), qd.copy(), qdd.copy()
        Qs[~finite], QDs[~finite], QDDs[~finite] = model.neutral(), 0.0, 0.0
        terms = dyn.batch(np.ascontiguousarray(Qs), np.ascontiguousarray(QDs), np.ascontiguousarray(QDDs), check=False)
        if opts.use_dynamics:
            defl = None if measured_deflection is None else measured_deflection[a:b]
            rdefl = None if measured_deflection_rate is None else measured_deflection_rate[a:b]
            obs = observations(model, Qs, QDs, QDDs, defl, opts, terms=terms, measured_deflection_rate=rdefl)
            if switching:
                ib = information_rows(obs)
                if info is None:
                    info = np.zeros((S, ib.shape[1]))
                info[a:b] = ib
            else:
                e = dynamic_log_evidence(obs, modes)
                e[~finite] = 0.0
                ev[a:b] = e
            rows = obs.rows
        hb, Vb = contact_kinematics(model, terms, QDs)
        hb[~finite] = np.nan
        h[a:b] = hb
        if V is None:
            V = np.empty((S, *Vb.shape[1:]))
        V[a:b] = Vb
    if V is None:
        V = np.empty((S, len(model.contacts), 0))
    return ModeTerms(modes, ev, h, V, rows, info)


def lowest_heights(height: FloatArray) -> FloatArray:
    """The lowest finite contact height [m] of each row ``(S, k)`` that has one, in row order."""
    fin = np.isfinite(height).any(axis=1)
    low = np.nanmin(height[fin], axis=1) if fin.any() else np.empty(0)
    return low[np.isfinite(low)]


def ground_height(height: FloatArray) -> float:
    """The ground's height [m] when not given (``ModeOptions.ground_height``): the median over the
    rows of the lowest contact point (:func:`lowest_heights`; 0 without any)."""
    low = lowest_heights(height)
    return float(np.median(low)) if low.size else 0.0


def modes_from_terms(model: RobotModel, mt: ModeTerms, rate: float, options: ModeOptions | None = None,
                     ground: float | None = None) -> ContactModes:  # fmt: skip
    """The hidden Markov model over :func:`mode_terms` (the part of :func:`contact_modes` that
    couples the rows): kinematic likelihoods, forward–backward, contact probabilities."""
    opts = options or ModeOptions()
    modes, ev, h, V = mt.modes, mt.log_evidence, mt.height, mt.velocity
    S = ev.shape[0]
    g = opts.ground_height if opts.ground_height is not None else (ground_height(h) if ground is None else ground)
    kin = kinematic_log_likelihood(h, V, modes, opts, g) if opts.use_kinematics else np.zeros_like(ev)
    p_switch = switch_probability(opts.switch_rate_hz, float(rate))
    T = transition_matrix(modes, p_switch)
    w_dyn = independent_fraction(opts.deflection_cutoff_hz, float(rate))
    w_kin = independent_fraction(opts.kinematics_cutoff_hz, float(rate))
    if mt.information is not None:  # the switching model (E4)
        sm = switching_model(model, modes, opts, float(rate))
        ev, filt, surv, _ = switching_forward(sm, mt.information, w_kin * kin, SwitchingState.initial(sm))
        lik = _likelihoods(ev + w_kin * kin)
        M = modes.shape[0]
        beta = _backward_block_tv(lik, surv, sm.on, float(sm.switch_probability), np.ones(M),
                                  np.ones((M, modes.shape[1])), np.ones(M), True)  # fmt: skip
        post = posterior(filt, beta)
    else:
        filt, post = forward_backward(w_dyn * ev + w_kin * kin, T)
    k = len(model.contacts)
    kin_p = np.full((S, k), 0.5)
    if opts.use_kinematics:
        two = np.array([[False], [True]])
        T2 = transition_matrix(two, p_switch)
        for c in range(k):
            ll = kinematic_log_likelihood(h[:, c : c + 1], V[:, c : c + 1], two, opts, g)
            kin_p[:, c] = forward_backward(ll, T2)[1][:, 1]
    cp = post @ modes.astype(float)
    best = np.argmax(post, axis=1)
    return ContactModes(
        modes=modes,
        labels=mode_labels(model, modes),
        log_evidence=ev,
        log_kinematic=kin,
        filtered=filt,
        posterior=post,
        contact_probability=cp,
        map_mode=best,
        active=modes[best],
        ground_height=float(g),
        observation_rows=mt.rows,
        kinematic_contact_probability=kin_p,
        weights=(w_dyn, w_kin),
    )


__all__ = [
    "ContactModes",
    "ModeFilter",
    "ModeOptions",
    "ModeTerms",
    "Observations",
    "SwitchingModel",
    "SwitchingState",
    "contact_flag_check",
    "contact_kinematics",
    "contact_modes",
    "deflection_rates",
    "dynamic_log_evidence",
    "enumerate_modes",
    "forward_backward",
    "independent_fraction",
    "information_rows",
    "kinematic_log_likelihood",
    "log_deflections",
    "loss_terms",
    "mode_index",
    "mode_labels",
    "mode_terms",
    "modes_from_terms",
    "observations",
    "switch_probability",
    "switching_forward",
    "switching_model",
    "transition_matrix",
    "transition_rows",
    "wrench_cone",
]

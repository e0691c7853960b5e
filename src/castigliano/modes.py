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

Public API: :class:`ModeOptions`, :func:`enumerate_modes`, :func:`dynamic_log_evidence`,
:func:`kinematic_log_likelihood`, :func:`transition_matrix`, :func:`forward_backward`,
:class:`ModeFilter`, :func:`contact_modes` (all of it on a state batch) → :class:`ContactModes`.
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
from castigliano.model import RobotModel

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
            fixed broad prior (E1).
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


def mode_labels(model: RobotModel, modes: np.ndarray) -> list[str]:
    """``"none"`` or the active contacts' names joined by ``+`` (``"left+right"``)."""
    names = model.contact_names
    return ["+".join(n for n, a in zip(names, m, strict=True) if a) or "none" for m in modes]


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
    """``(S, nv, nv)`` joint-space inertia matrices (Pinocchio's CRBA, symmetrized)."""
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
) -> Observations:
    """The observations of (E1) for a batch of states (arrays ``(S, nq)``, ``(S, nv)``, ``(S, nv)``).

    ``measured_deflection (S, m)``: SEA deflections ``motor − q`` in ``model.element_names`` order,
    NaN where not measured (``None``: no motor encoders: the base and passive rows only). Noise:
    ``R = (M Σ_q̈ M)_{obs}`` (``Σ_q̈ = diag(σ_acc²)`` per coordinate kind) plus, on each SEA row,
    ``k(a)² σ_a² + (σ_law τ_meas)² + σ_floor²`` (``σ_a²`` the two encoders' counts,
    ``CompliantElement.measurement_variance``; ``k = law'``, ``σ_law`` = ``law_sigma``)."""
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
    for r, (e, _) in enumerate(sea):
        el = model.elements[e]
        a = A[:, e]
        ok = np.isfinite(a)
        a0 = np.where(ok, a, 0.0)
        tau = np.asarray(el.law.load(a0), dtype=float)
        stiff = np.asarray(el.law.stiffness(a0), dtype=float)
        var = stiff**2 * el.measurement_variance + (el.law_sigma * tau) ** 2 + opts.torque_sigma_floor**2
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
        tot = 0.0
        for i in range(M):
            s = 0.0
            for j in range(M):
                s += T[i, j] * ln[j] * bn[j]
            beta[t, i] = s
            tot += s
        if not (tot > 0.0):
            for i in range(M):
                beta[t, i] = 1.0
            tot = M
        for i in range(M):
            beta[t, i] /= tot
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
    allowed = ~(modes[None, :, :] & ~flags[:, None, :]).any(axis=2)  # (S, M): mode ⊆ flags
    mass = (posterior * allowed).sum(axis=1)
    off_ground = (flags & (kinematic_probability < threshold)).any(axis=1)
    return (mass < threshold) | off_ground, mass


# -- all of it --------------------------------------------------------------------------------------


@dataclass
class ContactModes:
    """Mode probabilities of a batch (:func:`contact_modes`).

    Attributes:
        modes: ``(M, k)`` bool, the enumerated modes; ``labels`` their names.
        log_evidence: ``(S, M)`` dynamics' log evidence (E1) (zeros when switched off).
        log_kinematic: ``(S, M)`` kinematic log-likelihood.
        filtered, posterior: ``(S, M)`` forward-filtered and smoothed mode probabilities.
        contact_probability: ``(S, k)`` smoothed probability that each contact is in contact.
        map_mode: ``(S,)`` index of the most probable mode (smoothed); ``active`` its ``(S, k)`` flags.
        ground_height: [m] the ground height used.
        observation_rows: names of the rows of (E1).
        kinematic_contact_probability: ``(S, k)`` per contact, smoothed by a two-state chain on its
            kinematic likelihood alone, unweighted (used by :func:`contact_flag_check`).
        weights: the chain's weights of ``log_evidence`` and ``log_kinematic`` (their independent
            fractions, :func:`independent_fraction`); the chain runs on their weighted sum.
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
) -> ContactModes:
    """Per-sample contact-mode probabilities of a time series of states sampled at ``rate`` [Hz]:
    dynamics' evidence (E1) × kinematic likelihoods, smoothed by the hidden Markov model."""
    opts = options or ModeOptions()
    if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
        raise InputError(f"must be a sample rate > 0 [Hz], got {rate!r}", parameter="rate")
    Q, QD, QDD = (np.asarray(x, dtype=float) for x in (Q, QD, QDD))
    if Q.ndim != 2 or Q.shape[1] != model.nq or QD.shape != (Q.shape[0], model.nv) or QDD.shape != QD.shape:
        raise InputError(
            f"need Q (S, {model.nq}), QD and QDD (S, {model.nv}); got {Q.shape}, {QD.shape}, {QDD.shape}",
            parameter="Q",
        )
    return modes_from_terms(model, mode_terms(model, Q, QD, QDD, measured_deflection, opts), rate, opts)


#: rows per batch of :func:`mode_terms` (its observation arrays take ~5 kB per row)
TERMS_BATCH_ROWS = 8192


@dataclass(frozen=True)
class ModeTerms:
    """The per-row ingredients of :func:`contact_modes` (each row's depend on that row only).

    Attributes:
        modes: ``(M, k)`` the enumerated modes.
        log_evidence: ``(S, M)`` dynamics' log evidence (E1) (zeros when switched off or not finite).
        height: ``(S, k)`` [m] contact heights (NaN where the state is not finite).
        velocity: ``(S, k, n_lin)`` [m/s] contact point velocities.
        rows: names of the observation rows.
    """

    modes: np.ndarray
    log_evidence: FloatArray
    height: FloatArray
    velocity: FloatArray
    rows: tuple[str, ...]


def mode_terms(
    model: RobotModel,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    measured_deflection: FloatArray | None = None,
    options: ModeOptions | None = None,
) -> ModeTerms:
    """The evidence and contact kinematics of each row, in batches of :data:`TERMS_BATCH_ROWS`
    rows (bounded memory; the result does not depend on the batching)."""
    opts = options or ModeOptions()
    modes = enumerate_modes(len(model.contacts), opts.max_modes)
    S, M = Q.shape[0], modes.shape[0]
    ev = np.zeros((S, M))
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
            obs = observations(model, Qs, QDs, QDDs, defl, opts, terms=terms)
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
    return ModeTerms(modes, ev, h, V, rows)


def ground_height(height: FloatArray) -> float:
    """The ground's height [m] when not given (``ModeOptions.ground_height``): the median over the
    rows of the lowest contact point."""
    fin = np.isfinite(height).any(axis=1)
    if not fin.any():
        return 0.0
    low = np.nanmin(height[fin], axis=1)
    return float(np.nanmedian(low)) if np.isfinite(low).any() else 0.0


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
    "contact_flag_check",
    "contact_kinematics",
    "contact_modes",
    "dynamic_log_evidence",
    "enumerate_modes",
    "forward_backward",
    "independent_fraction",
    "kinematic_log_likelihood",
    "log_deflections",
    "mode_index",
    "mode_labels",
    "mode_terms",
    "modes_from_terms",
    "observations",
    "switch_probability",
    "transition_matrix",
    "wrench_cone",
]

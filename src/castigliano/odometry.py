"""Odometry: the planar base pose from the stance feet (``docs/signals.md`` §4).

A foot in contact is the *anchor*: its contact frame is held fixed in the world, and the base
pose follows from the kinematics of the leg:

    theta_base(t) = Theta_a - phi_a(q(t))                                           (O1)
    p_base(t)     = P_a - R_y(theta_base(t)) r_a(q(t))                              (O2)

with ``r_a``, ``phi_a`` the anchor's contact point ``(x, z)`` and pitch in the base frame (forward
kinematics with the base at the origin), ``P_a``, ``Theta_a`` its world position and pitch,
constant while it anchors, carried over at every handover so that the base stays continuous.

**Pitch.** (O1) gives the base pitch from the link encoders, ~10x less noisy than an IMU (17-bit
encoders: ~1.4e-5 rad per joint; the bench's IMU: 2e-4 rad), but it drifts at handovers and where
the foot rolls. The IMU has no drift. They are fused by a complementary split at
``pitch_crossover_hz``: below it the IMU, above it the kinematics,

    theta = theta_kin + lowpass(theta_imu - theta_kin, f_c)                         (O3)

(zero-lag Butterworth, so a constant offset of ``theta_kin`` passes to the IMU exactly). The
accelerations, differentiated twice, see only the kinematic noise above ``f_c``.

**Deflections.** Compliant joints without an encoder (the exo2d pelvis slides) sit in the chain
from the base to the feet; the kinematics took them at zero. Their position follows from the
estimated load: ``q_e = q_rest,e - a_e`` (``a = -q`` for a passive spring, ``q_rest = 0``), so the
base, its derivatives and the estimate form a fixed point

    q_e^(k) -> signals (base, derivatives) -> estimate -> a^(k) -> q_e^(k+1) = -a^(k)     (O4)

:func:`deflection_consistent_signals` iterates (O4) from ``q_e = 0`` until the largest change of
``q_e`` is below ``tol``; it is a contraction (the deflections change the loads only through the
small geometric and inertial terms they move): 2-4 passes on exo2d. :class:`StanceOdometry` is the
causal, one-sample-at-a-time form for a real-time loop, fed with the previous sample's deflections.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from numba import njit

from castigliano.errors import InputError, LogError
from castigliano.model import RobotModel

if TYPE_CHECKING:
    import pandas as pd

    from castigliano.estimators import Estimator
    from castigliano.io import LogInfo
    from castigliano.results import Estimate
    from castigliano.signals import SignalOptions, Signals

FloatArray = np.ndarray

#: the fixed point's convergence test: this percentile of the rows' changes (robust to a few
#: transient rows; the largest change is reported too)
CHANGE_PERCENTILE = 99.9

#: rows per period of the signals' cutoff solved in the fixed point's first pass (:func:`first_pass_rows`)
FIRST_PASS_ROWS_PER_PERIOD = 40

#: the largest rho (per-pass ratio of the steps) that the fixed point's Aitken step extrapolates (:func:`aitken_gain`)
AITKEN_RHO_MAX = 0.9


# -- kinematics of the feet in the base frame --------------------------------------------------------


@dataclass(frozen=True)
class FeetInBase:
    """Contact frames relative to the base (base at the origin, zero pitch), per sample.

    Attributes:
        position: ``(S, k, 2)`` contact points ``(x, z)`` in the base frame [m].
        pitch: ``(S, k)`` contact frame pitch relative to the base [rad].
    """

    position: FloatArray
    pitch: FloatArray

    def in_world_axes(self, base_pitch: FloatArray) -> FloatArray:
        """``(S, k, 2)`` base-to-contact vectors in world axes, ``R_y(theta) r`` (rotation about +y:
        ``x' = cos x + sin z``, ``z' = -sin x + cos z``)."""
        c = np.cos(base_pitch)[:, None]
        s = np.sin(base_pitch)[:, None]
        x, z = self.position[..., 0], self.position[..., 1]
        return np.stack([c * x + s * z, -s * x + c * z], axis=-1)


def feet_in_base(model: RobotModel, joints: FloatArray) -> FeetInBase:
    """Forward kinematics of the contact frames with the base at the origin (planar model): one
    compiled call over the samples (:class:`~castigliano.kinematics.KinematicTree`), Pinocchio per
    sample for a tree it does not support."""
    from castigliano.signals import configurations

    S = joints.shape[0]
    Q = configurations(model, np.zeros((S, 3)), joints)
    tree = model.contact_tree
    if tree is not None:
        P, R = tree.frame_placements_batch(Q)
        return FeetInBase(P[..., [0, 2]].copy(), np.arctan2(R[..., 0, 2], R[..., 0, 0]))
    m, d = model.pin, model.pin.createData()
    fids = [c.frame_id for c in model.contacts]
    pos = np.empty((S, len(fids), 2))
    pitch = np.empty((S, len(fids)))
    for i in range(S):
        pin.forwardKinematics(m, d, Q[i])
        for c, fid in enumerate(fids):
            M = pin.updateFramePlacement(m, d, fid)
            t, R = M.translation, M.rotation
            pos[i, c, 0] = t[0]
            pos[i, c, 1] = t[2]
            pitch[i, c] = math.atan2(R[0, 2], R[0, 0])
    return FeetInBase(pos, pitch)


# -- anchors -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Anchors:
    """Which foot anchors the base in each row, and where it changes.

    Attributes:
        anchor: ``(S,)`` anchor contact index per row.
        handover_rows: ``(H,)`` rows ``t`` where the anchor changes from ``anchor[t-1]``.
        reference_rows: ``(H,)`` the row whose kinematics carry the pose over: ``t-1`` if the new
            anchor stood there, else ``t`` (it touches down as the old one lifts).
        position: ``(S, 2)`` [m] the anchor's world ``(x, z)`` per row, as :func:`base_and_anchors`
            put it (``None`` before); what a window of a longer log carries over.
    """

    anchor: np.ndarray
    handover_rows: np.ndarray
    reference_rows: np.ndarray
    position: np.ndarray | None = None

    def window(self, a: int, b: int) -> Anchors:
        """The anchors of rows ``a:b`` (handovers strictly inside, rows relative to ``a``)."""
        inside = (self.handover_rows > a) & (self.handover_rows < b)
        pos = None if self.position is None else self.position[a:b].copy()
        return Anchors(self.anchor[a:b].copy(), self.handover_rows[inside] - a, self.reference_rows[inside] - a, pos)

    def segment_sum(self, delta: FloatArray) -> FloatArray:
        """``(S, ...)`` running sum over the handovers up to each row of ``delta (H, ...)``."""
        acc = np.concatenate([np.zeros((1, *delta.shape[1:])), np.cumsum(delta, axis=0)])
        seg = np.searchsorted(self.handover_rows, np.arange(self.anchor.size), side="right")
        return acc[seg]


def choose_anchors(
    contacts: np.ndarray, heights: FloatArray, handover_m: float, *, known: np.ndarray | None = None
) -> Anchors:
    """The anchor rule of :func:`base_from_stance` (contacts ``(S, k)`` bool, contact heights
    ``(S, k)`` relative to the base [m]). See there.

    ``known``: the anchors of the first ``p >= 1`` rows, already chosen (a window of a longer log
    continuing the rule from row ``p``, with ``known[-1]`` as the current anchor); the handovers
    returned are those from row ``p`` on."""
    S = contacts.shape[0]
    C = np.ascontiguousarray(contacts, dtype=np.bool_)
    H = np.ascontiguousarray(heights, dtype=float)
    anchor = np.empty(S, dtype=np.int64)
    if known is not None and len(known):
        p = min(len(known), S)
        anchor[:p] = np.asarray(known[:p], dtype=np.int64)
        start, a0 = p, int(anchor[p - 1])
    else:
        any_contact = C.any(axis=1)
        if not any_contact.any():
            raise LogError("no contact in any row: no foot can anchor the base", column="contact.*")
        t0 = int(np.flatnonzero(any_contact)[0])
        a0 = _lowest(np.flatnonzero(C[t0]), H[t0], float(handover_m))
        anchor[: t0 + 1] = a0
        start = t0 + 1
    rows = np.empty(S, dtype=np.int64)
    refs = np.empty(S, dtype=np.int64)
    n = _anchor_rule(C, H, float(handover_m), start, a0, anchor, rows, refs)
    return Anchors(anchor, rows[:n].copy(), refs[:n].copy())


@njit(cache=True)
def _lowest(cands, heights, tol):  # pragma: no cover - compiled
    """The lowest candidate of ``cands`` (contact indices); ties within ``tol`` go to the first."""
    lo = np.inf
    for c in cands:
        lo = min(lo, heights[c])
    for c in cands:
        if heights[c] <= lo + tol:
            return c
    return cands[0]


@njit(cache=True)
def _anchor_rule(C, H, tol, start, a, anchor, rows, refs):  # pragma: no cover - compiled
    """The rule of :func:`choose_anchors` from row ``start`` with current anchor ``a``; fills
    ``anchor[start:]`` and the handovers, returns their number."""
    S, k = C.shape
    n_h = 0
    stay = np.empty(k, dtype=np.int64)
    now = np.empty(k, dtype=np.int64)
    for t in range(start, S):
        n = a
        n_now = 0
        n_stay = 0
        for c in range(k):
            if C[t, c]:
                now[n_now] = c
                n_now += 1
                if C[t - 1, c]:
                    stay[n_stay] = c
                    n_stay += 1
        if n_now:
            if not C[t, a]:
                n = _lowest(stay[:n_stay], H[t], tol) if n_stay else _lowest(now[:n_now], H[t], tol)
            elif n_stay > 1:
                low = _lowest(stay[:n_stay], H[t], 0.0)
                if H[t, low] < H[t, a] - tol:
                    n = low
        if n != a:
            rows[n_h] = t
            refs[n_h] = t - 1 if C[t - 1, n] else t
            n_h += 1
            a = n
        anchor[t] = a
    return n_h


# -- the base pose -------------------------------------------------------------------------------------


def base_and_anchors(
    model: RobotModel,
    joints: FloatArray,
    pitch: FloatArray,
    contacts: np.ndarray,
    *,
    origin: Sequence[float] = (0.0, 0.0),
    handover_m: float = 1e-3,
    rate: float | None = None,
    pitch_crossover_hz: float | None = None,
    filter_order: int = 2,
    anchors: Anchors | None = None,
    anchor_position: tuple[int, FloatArray] | None = None,
    known_anchors: np.ndarray | None = None,
) -> tuple[FloatArray, Anchors]:
    """Planar base trajectory ``(S, 3)`` = ``(x, z, pitch)`` from the stance-foot kinematics (O1-O3).

    One foot in contact is the *anchor*: its contact frame is held fixed in the world and the
    base follows from the kinematics, ``base = sole_world - R(pitch) sole_in_base``. The first
    anchor is the lowest foot in contact in the first row with a contact (ties within
    ``handover_m``: the first in model order); its sole is put at ``origin`` (world ``(x, z)``,
    default on the ground at ``x = 0``). The anchor passes to another foot in contact

    * when the anchor leaves contact (to the lowest foot in contact in this row and the
      previous one, else to the lowest in contact now), or
    * when another foot in contact is lower than the anchor by more than ``handover_m``
      (the anchor is lifting off before its contact flag drops, e.g. with detected contacts).

    A handover takes the new anchor's world pose from the previous row's kinematics if it
    was in contact there, else (it touches down in the row where the anchor lifts) from this
    row's kinematics with the old anchor held one more row; either way the base stays
    continuous, and it is exact whenever the flags are true and some foot is in contact in
    both rows of every handover. With no contact (flight, or rows before the first contact) the
    current (first) anchor is kept: the base follows that foot's kinematics.

    Args:
        joints: ``(S, n_joints)`` joint positions in ``model.joint_names`` order (joints
            without encoder at their estimated positions, see :func:`unencoded_positions`, or 0).
        pitch: ``(S,)`` base pitch from the IMU [rad].
        contacts: ``(S, k)`` bool contact flags in the model's contact order.
        origin: world ``(x, z)`` [m] of the first anchor sole.
        handover_m: height difference [m] that makes a lower foot in contact the anchor.
        rate: sample rate [Hz] (needed with ``pitch_crossover_hz``).
        pitch_crossover_hz: fuse the IMU pitch (below) with the stance-kinematics pitch (above)
            at this frequency [Hz] (O3); ``None``: the IMU pitch as given.
        filter_order: order of the zero-lag Butterworth of the fusion.
        anchors: the anchor sequence to use (from :func:`choose_anchors`), instead of choosing
            it from these kinematics (the fixed point (O4) keeps the first pass's anchors, so
            that moving the unencoded joints never moves a handover).
        anchor_position: ``(row, (x, z))``: the anchor's world position in that row, instead of
            ``origin`` for the first anchor (a window of a longer log carrying the odometry over;
            the handovers move it from there on, and back before that row).
        known_anchors: the anchors of the first rows, already chosen (:func:`choose_anchors`'s
            ``known``), when ``anchors`` is not given.

    Returns the base trajectory and the anchors used.

    Raises:
        LogError: a spatial model (its log must carry the base pose), or no contact at all.
    """
    from castigliano.signals import _as_float, _check_contacts, _check_joints, lowpass

    if model.base != "planar":
        from castigliano.io import SPATIAL_POSE

        raise LogError(
            "a spatial model's log needs the base pose columns " + ", ".join(SPATIAL_POSE) + "; "
            "reconstruction of the base from the stance kinematics is implemented for planar bases only",
            column="base.x",
        )
    pitch = _as_float(pitch, "pitch")
    if pitch.ndim != 1:
        raise InputError(f"must have shape (samples,), got {pitch.shape}", parameter="pitch")
    S = pitch.size
    J = _check_joints(model, joints, S)
    C = _check_contacts(model, contacts, S)
    o = np.asarray(origin, dtype=float)
    if o.shape != (2,) or not np.all(np.isfinite(o)):
        raise InputError(f"must be a finite (x, z) pair, got {origin!r}", parameter="origin")
    if not (isinstance(handover_m, int | float) and math.isfinite(handover_m) and handover_m >= 0):
        raise InputError(f"must be a finite number >= 0, got {handover_m!r}", parameter="handover_m")
    if pitch_crossover_hz is not None and rate is None:
        raise InputError("pitch_crossover_hz needs the sample rate", parameter="rate")
    if not C.any():
        raise LogError(
            "no contact in any row: the base position cannot be reconstructed from the stance kinematics; "
            "add base.x and base.z or contact flags to the log",
            column="contact." + model.contact_names[0],
        )
    feet = feet_in_base(model, J)
    r_imu = feet.in_world_axes(pitch)
    if anchors is None:
        anchors = choose_anchors(C, r_imu[..., 1], handover_m, known=known_anchors)
    elif anchors.anchor.shape != (S,):
        raise InputError(f"anchors are for {anchors.anchor.size} rows, not {S}", parameter="anchors")
    rows = np.arange(S)
    a, h, ref = anchors.anchor, anchors.handover_rows, anchors.reference_rows
    old = a[h - 1] if h.size else h
    if pitch_crossover_hz is not None:  # (O1), then (O3)
        phi = feet.pitch
        theta0 = pitch[0] + phi[0, a[0]]  # the first anchor's world pitch, from the IMU
        theta_foot = theta0 + anchors.segment_sum(phi[ref, a[h]] - phi[ref, old])
        kin = theta_foot - phi[rows, a]
        pitch = kin + lowpass(pitch - kin, rate, pitch_crossover_hz, filter_order)  # type: ignore[arg-type]
        r = feet.in_world_axes(pitch)
    else:
        r = r_imu
    P = o + anchors.segment_sum(r[ref, a[h]] - r[ref, old])  # (O2): the anchor's world position
    if anchor_position is not None:
        row, pos = anchor_position
        P += np.asarray(pos, dtype=float) - P[int(row)]
    out = np.empty((S, 3))
    out[:, :2] = P - r[rows, a]
    out[:, 2] = pitch
    return out, replace(anchors, position=P)


def base_from_stance(
    model: RobotModel,
    joints: FloatArray,
    pitch: FloatArray,
    contacts: np.ndarray,
    **options: Any,
) -> FloatArray:
    """Planar base trajectory ``(S, 3)`` = ``(x, z, pitch)`` from the stance-foot kinematics:
    :func:`base_and_anchors` without the anchors (same arguments and options)."""
    return base_and_anchors(model, joints, pitch, contacts, **options)[0]


# -- deflection-consistent odometry ----------------------------------------------------------------------


def unencoded_joints(model: RobotModel) -> tuple[str, ...]:
    """Compliant joints without an encoder, in element order (their positions come from (O4))."""
    return tuple(e.joint for e in model.elements if not e.encoder)


def unencoded_positions(model: RobotModel, deflection: FloatArray, rest: FloatArray | None = None) -> FloatArray:
    """``(..., n_u)`` positions ``q_e = q_rest,e - a_e`` of the compliant joints without encoder
    from the deflections ``(..., m)`` of every element (``rest``: their rest positions, default 0:
    passive springs, ``a = -q``; docs/conventions.md)."""
    idx = [i for i, e in enumerate(model.elements) if not e.encoder]
    q = -np.asarray(deflection)[..., idx]
    return q if rest is None else q + rest


@dataclass(frozen=True)
class OdometryReport:
    """How :func:`deflection_consistent_signals` converged.

    Attributes:
        passes: estimates made (1: no unencoded compliance, nothing to iterate).
        change: per pass, the change of the unencoded joint positions [m | rad] that all but
            0.1 % of the rows stay below (outside the filters' edge zones): the convergence test.
        converged: the last change is below the tolerance.
        method: the estimator whose deflections drive the fixed point.
        largest_change: per pass, the largest change of any row (the few rows of a transient,
            e.g. a robot settling at the start of a log, converge more slowly).
    """

    passes: int
    change: tuple[float, ...]
    converged: bool
    method: str
    largest_change: tuple[float, ...] = ()

    def __str__(self) -> str:
        steps = ", ".join(f"{c:.2e}" for c in self.change)
        state = "converged" if self.converged else "NOT converged"
        worst = f"; largest {self.largest_change[-1]:.1e}" if self.largest_change else ""
        return (
            f"odometry fixed point ({self.method}): {state} in {self.passes} passes "
            f"(change per pass, {CHANGE_PERCENTILE:g} % of rows: {steps}{worst})"
        )


def odometry_applies(model: RobotModel, info: LogInfo) -> bool:
    """Whether (O4) has anything to iterate for this log: a planar base rebuilt from the stance feet
    (no ``base.x``/``base.z``) and compliant joints without encoder that the log does not measure."""
    return (
        model.base == "planar"
        and bool(unencoded_joints(model))
        and not info.has_base_position
        and "unmeasured_positions" not in info.used
    )


def aitken_gain(dot_step_prev: float, dot_prev_prev: float) -> float:
    """Step factor ``1 / (1 - rho)`` of a linearly converging fixed point whose steps change by
    ``rho = <s_k, s_k-1> / <s_k-1, s_k-1>`` per pass (Aitken's delta-squared along the dominant mode),
    from the two inner products (sums over windows in the chunked pipeline).

    ``0 < rho < 0.9``: a mode that creeps, extrapolated (gain 1-10); otherwise (or ``dot_prev_prev = 0``)
    1, a plain step. A mode that overshoots (``rho < 0``) is not damped: tried, docs/signals.md."""
    rho = dot_step_prev / dot_prev_prev if dot_prev_prev > 0 else 0.0
    return 1.0 / (1.0 - rho) if 0.0 < rho < AITKEN_RHO_MAX else 1.0


def _aitken_gain(step: np.ndarray, prev_step: np.ndarray | None) -> float:
    """:func:`aitken_gain` of the steps ``s_k`` and ``s_k-1`` (1 without a previous step)."""
    if prev_step is None:
        return 1.0
    return aitken_gain(float(np.vdot(step, prev_step)), float(np.vdot(prev_step, prev_step)))


def solve_pass(
    estimator: Estimator,
    sig: Signals,
    rows: np.ndarray,
    first_row: int = 0,
    progress: Callable[[int], Any] | None = None,
) -> Estimate:
    """One pass of (O4): the estimate of ``rows`` of ``sig`` (a window whose first row is the log's row
    ``first_row``), in the warm-started chains of :func:`castigliano.pipeline.chain_starts` on all
    cores (``Estimator.estimate_batch(chains=)``; one chain for an estimator that
    cannot): a row's answer depends on its chain only, the same in any window of the log."""
    from castigliano.pipeline import chain_starts

    state = (sig.Q[rows], sig.QD[rows], sig.QDD[rows])
    if not getattr(estimator, "supports_chains", False):
        return estimator.estimate_batch(*state, contacts=sig.contacts[rows], progress=progress)
    return estimator.estimate_batch(*state, contacts=sig.contacts[rows], progress=progress,
                                    chains=chain_starts(rows, sig.rate, first_row))  # fmt: skip


def start_only_pass(k: int, max_passes: int) -> bool:
    """Whether pass ``k`` (0-based) of (O4) is only the next pass's start, hence cheap
    (:func:`first_pass_rows`, :func:`first_pass_estimator`): the first one, unless it is the only one."""
    return k == 0 and max_passes > 1


def first_pass_rows(rows: np.ndarray, rate: float, options: SignalOptions, first_row: int = 0) -> np.ndarray:
    """The rows of ``rows`` (of a window starting at the log's row ``first_row``) that the first pass of
    (O4) solves: the log's rows at multiples of ``stride = floor(rate / (FIRST_PASS_ROWS_PER_PERIOD f_c))``
    (``f_c``: the signals' cutoff, :func:`castigliano.signals.effective_cutoff`; every row without one).

    The first pass starts from ``q_e = 0``, the whole deflection away (~1-2 mm on exo2d); the passes
    after it contract that error by a few per cent each. Its answer is only the next pass's start, so it
    need not be finer than the contraction leaves it: the signals it reads are low-passed at ``f_c``,
    and interpolated in time from a row every ``1 / (40 f_c)`` (4 ms at 6 Hz, stride 4 at 1 kHz; 1 at
    100 Hz) a sinusoid at ``f_c`` errs by ``(2 pi / 40)^2 / 8`` = 0.3 % of its amplitude. The rows are
    chosen by the log's row number: a window and the whole log solve the same ones."""
    from castigliano.signals import effective_cutoff

    fc = effective_cutoff(rate, options)
    if fc is None or not (np.isfinite(rate) and rate > 0):
        return rows
    stride = math.floor(rate / (FIRST_PASS_ROWS_PER_PERIOD * fc) + 1e-9)  # 1e-9: a rate a hair below a multiple
    return rows[(rows + first_row) % stride == 0] if stride > 1 else rows


def first_pass_estimator(estimator: Estimator) -> Estimator:
    """The estimator of the first pass of (O4): an exact-geometry energy estimator linearized
    (:meth:`castigliano.estimators.EnergyEstimator.linearized`, ~half the solve). Its answer is the
    next pass's start only (see :func:`first_pass_rows`): the exact geometry moves the deflections at
    second order in them, far less than the error the start from zero leaves after one pass; the
    passes after it are solved by ``estimator`` itself, so the fixed point is unchanged."""
    linearized = getattr(estimator, "linearized", None)
    return linearized() if callable(linearized) else estimator


def deflection_consistent_signals(
    log: pd.DataFrame,
    model: RobotModel,
    estimator: Estimator,
    options: SignalOptions | None = None,
    info: LogInfo | None = None,
    *,
    tol: float = 1e-6,
    max_passes: int = 5,
    progress: Callable[[int, int], Any] | None = None,
) -> tuple[Signals, OdometryReport, Estimate | None]:
    """Signals whose base and unencoded joints agree with the estimated deflections (O4).

    Iterates: signals with the unencoded joints at ``q_e`` -> the estimate of the estimable rows
    (:func:`solve_pass`: in chains of :data:`castigliano.pipeline.CHAIN_S` on all cores) ->
    ``q_e = -a_e`` (rows not estimated, failed or with a tensile contact: interpolated in time)
    until the change of ``q_e`` is below ``tol`` [m | rad] (1 um: a tenth of what one link-encoder
    count moves a foot) in 99.9 % of the rows outside the filters'
    edge zones or after ``max_passes`` estimates. Steps are extrapolated along their dominant mode
    (Aitken, :func:`aitken_gain`): extrapolated when it creeps (the exo2d pelvis five times softer
    contracts by ~0.7 per plain pass); a pass whose change grows halves the steps instead
    (under-relaxation, down to 1/4). The anchors of the first pass are kept.
    Without unencoded compliances, or when the log measures the base position (``base.x``,
    ``base.z``) or the unencoded joints (``q.<joint>``), one pass (nothing to iterate).

    ``progress(pass, rows_done)`` is called every 1000 rows of each pass.

    Returns the final signals, the report, and the last estimate (on ``estimable_rows``; made
    on the final signals only when the report says converged) or ``None`` (no estimable row, or the
    loop ended on the first pass, whose cheap estimate is not the driver's: :func:`first_pass_rows`).
    """
    from castigliano.io import validate_log
    from castigliano.pipeline import estimable_rows
    from castigliano.results import Status
    from castigliano.signals import SEA_FIELDS, RowFlag, SignalOptions, prepare

    opts = options if options is not None else SignalOptions()
    if info is None:
        info = validate_log(log, model, max_nan_gap=opts.max_nan_gap)
    if isinstance(max_passes, bool) or not isinstance(max_passes, int) or max_passes < 1:
        raise InputError(f"must be an integer >= 1, got {max_passes!r}", parameter="max_passes")
    names = unencoded_joints(model)
    iterate = odometry_applies(model, info)
    sig = prepare(log, model, opts, info=info)
    if not iterate:  # nothing to iterate: the signals as they are, no estimate spent
        return sig, OdometryReport(1, (), True, estimator.method), None
    anchors = sig.anchors  # kept for every pass: moving the unencoded joints never moves a handover
    changes: list[float] = []
    largest: list[float] = []
    relax = 1.0
    prev_step: np.ndarray | None = None
    est: Estimate | None = None
    q_u = np.zeros((sig.n_samples, len(names)))
    for k in range(max_passes):
        idx = np.flatnonzero(estimable_rows(sig))
        start_only = start_only_pass(k, max_passes)
        if start_only:
            idx = first_pass_rows(idx, sig.rate, opts)
        est = None
        if idx.size:
            cb = None if progress is None else (lambda n, k=k: progress(k + 1, n))  # type: ignore[misc]
            est = solve_pass(first_pass_estimator(estimator) if start_only else estimator, sig, idx, progress=cb)
        if est is None:
            break
        new = unencoded_positions(model, est.deflection)
        # rows whose loads can be trusted; the others (tensile contacts, failures) are bridged in time
        good = np.isfinite(new).all(axis=1) & np.asarray(est.ok) & ((est.status & int(Status.TENSILE_CONTACT)) == 0)
        if not good.any():
            break
        t_good = sig.time[idx[good]]
        q_new = np.stack([np.interp(sig.time, t_good, new[good, j]) for j in range(len(names))], axis=1)
        step = q_new - q_u
        # convergence away from the filters' edge zones, where differentiation amplifies any change
        inner = (np.asarray(sig.flags).astype(np.int64) & int(RowFlag.EDGE)) == 0
        moved = np.abs(step[inner if inner.any() else slice(None)]).max(axis=1)
        changes.append(float(np.percentile(moved, CHANGE_PERCENTILE)))
        largest.append(float(moved.max()))
        if changes[-1] <= tol:
            break
        if len(changes) > 1 and changes[-1] > changes[-2]:
            relax = max(0.25, 0.5 * relax)  # diverging: under-relax
            gain = 1.0
        else:
            gain = _aitken_gain(step, prev_step)
        prev_step = step
        q_u = q_u + relax * gain * step
        # the SEA measurements (motor - link encoders) do not depend on q_e: taken over from the first signals
        nxt = prepare(log, model, opts, info=info, unencoded_positions=q_u, anchors=anchors, measurements=False)
        sig = replace(nxt, **{f: getattr(sig, f) for f in SEA_FIELDS})
    if start_only:  # the loop ended on the cheap first pass: its estimate is not the driver's (solved again)
        est = None
    converged = bool(changes) and changes[-1] <= tol
    report = OdometryReport(len(changes), tuple(changes), converged, estimator.method, tuple(largest))
    return sig, report, est


# -- streaming ----------------------------------------------------------------------------------------------


class StanceOdometry:
    """The causal, one-sample form of :func:`base_from_stance` for a real-time loop.

    >>> odo = StanceOdometry(model, rate=1000.0)
    >>> for joints, imu_pitch, contacts in samples:            # joints incl. unencoded ones:
    ...     base = odo.update(joints, imu_pitch, contacts)     # at -a of the previous estimate
    ...     est = stream.step(model.configuration(base, ...), qd, qdd, contacts)
    ...     joints[unencoded] = unencoded_positions(model, est.deflection)

    The anchor rules are those of :func:`base_from_stance`. The pitch fusion (O3) runs causally:
    a first-order low-pass of ``theta_imu - theta_kin`` at ``pitch_crossover_hz`` (``None``: the
    IMU pitch as given). Without a low-pass on the inputs its output differs from the zero-lag
    batch form by the filter's phase; with the same inputs and ``pitch_crossover_hz=None`` it
    equals :func:`base_from_stance` to round-off from the first row with a contact on (tested;
    before it, the stream cannot know its future anchor and returns the base at ``origin``).
    """

    def __init__(
        self,
        model: RobotModel,
        *,
        rate: float = 1000.0,
        pitch_crossover_hz: float | None = None,
        origin: Sequence[float] = (0.0, 0.0),
        handover_m: float = 1e-3,
    ):
        if model.base != "planar":
            raise InputError("stance odometry is implemented for planar bases only", parameter="model")
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise InputError(f"must be a positive sample rate [Hz], got {rate!r}", parameter="rate")
        if pitch_crossover_hz is not None and not (0 < pitch_crossover_hz < rate / 2):
            raise InputError(
                f"must be in (0, {rate / 2:g}) Hz, got {pitch_crossover_hz!r}", parameter="pitch_crossover_hz"
            )
        o = np.asarray(origin, dtype=float)
        if o.shape != (2,) or not np.all(np.isfinite(o)):
            raise InputError(f"must be a finite (x, z) pair, got {origin!r}", parameter="origin")
        if not (isinstance(handover_m, int | float) and math.isfinite(handover_m) and handover_m >= 0):
            raise InputError(f"must be a finite number >= 0, got {handover_m!r}", parameter="handover_m")
        self.model = model
        self.origin = o
        self.handover_m = float(handover_m)
        self._alpha = None if pitch_crossover_hz is None else 1.0 - math.exp(-2.0 * math.pi * pitch_crossover_hz / rate)
        self._data = model.pin.createData()
        self._fids = [c.frame_id for c in model.contacts]
        self.reset()

    def reset(self) -> None:
        """Forget the anchor and the filter state (the next contact row starts again at ``origin``)."""
        self._anchor: int | None = None
        self._P = self.origin.copy()
        self._theta_foot = 0.0
        self._offset: float | None = None
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None

    def _feet(self, joints: FloatArray) -> tuple[np.ndarray, np.ndarray]:
        from castigliano.signals import configurations

        q = configurations(self.model, np.zeros((1, 3)), np.asarray(joints, dtype=float)[None])[0]
        m, d = self.model.pin, self._data
        pin.forwardKinematics(m, d, q)
        pos = np.empty((len(self._fids), 2))
        phi = np.empty(len(self._fids))
        for c, fid in enumerate(self._fids):
            M = pin.updateFramePlacement(m, d, fid)
            pos[c] = M.translation[[0, 2]]
            phi[c] = math.atan2(M.rotation[0, 2], M.rotation[0, 0])
        return pos, phi

    @staticmethod
    def _world(pos: np.ndarray, theta: float) -> np.ndarray:
        c, s = math.cos(theta), math.sin(theta)
        return np.stack([c * pos[:, 0] + s * pos[:, 1], -s * pos[:, 0] + c * pos[:, 1]], axis=-1)

    def update(self, joints: FloatArray, pitch: float, contacts: Sequence[bool] | np.ndarray) -> np.ndarray:
        """Base pose ``(x, z, pitch)`` of this sample from its joints (``model.joint_names``
        order), IMU pitch [rad] and contact flags."""
        C = np.asarray(contacts, dtype=bool)
        if C.shape != (len(self._fids),):
            raise InputError(f"must have shape ({len(self._fids)},), got {C.shape}", parameter="contacts")
        try:
            pitch = float(pitch)
            joints = np.asarray(joints, dtype=float)
        except (TypeError, ValueError):
            raise InputError("pitch and joints must be numbers", parameter="joints") from None
        if joints.shape != (len(self.model.joint_names),):
            raise InputError(
                f"must have shape ({len(self.model.joint_names)},) in model.joint_names order, got {joints.shape}",
                parameter="joints",
            )
        if not math.isfinite(pitch):  # before any state changes: one bad sample must not poison the filter
            raise InputError(f"NaN or inf value {pitch}", parameter="pitch")
        if not np.isfinite(joints).all():
            raise InputError("NaN or inf value", parameter="joints", index=int(np.flatnonzero(~np.isfinite(joints))[0]))
        pos, phi = self._feet(joints)
        r_imu = self._world(pos, float(pitch))
        hz = r_imu[:, 1]
        a = self._anchor
        if a is None:
            if not C.any():  # before the first contact there is no anchor: the base stays at the origin
                return np.array([*self.origin, float(pitch)])
            a = _lowest(np.flatnonzero(C), hz, self.handover_m)
            self._theta_foot = float(pitch) + phi[a]
            self._P = self.origin.copy()
            self._anchor = a
        elif C.any() and self._prev is not None:
            Cp, pos_p, phi_p, theta_p = self._prev
            stay = np.flatnonzero(C & Cp)
            n = a
            if not C[a]:
                n = _lowest(stay if stay.size else np.flatnonzero(C), hz, self.handover_m)
            elif stay.size > 1:
                low = _lowest(stay, hz, 0.0)
                if hz[low] < hz[a] - self.handover_m:
                    n = low
            if n != a:
                if Cp[n]:  # the new anchor stood in the previous sample: carry the pose from there
                    rp = self._world(pos_p, theta_p)
                    self._P = self._P - rp[a] + rp[n]
                    self._theta_foot += phi_p[n] - phi_p[a]
                else:  # it touches down as the anchor lifts: hold the old anchor one more sample
                    self._P, self._theta_foot = self._handover_now(a, n, pos, phi, float(pitch))
                a = self._anchor = n
        theta = float(pitch)
        if self._alpha is not None:
            kin = self._theta_foot - phi[a]
            d = theta - kin
            self._offset = d if self._offset is None else self._offset + self._alpha * (d - self._offset)
            theta = kin + self._offset
        r = self._world(pos, theta)
        self._prev = (C.copy(), pos, phi, theta)
        return np.array([*(self._P - r[a]), theta])

    def _handover_now(self, a: int, n: int, pos: np.ndarray, phi: np.ndarray, pitch: float) -> tuple[np.ndarray, float]:
        theta = pitch
        if self._alpha is not None:
            theta = self._theta_foot - phi[a] + (self._offset or 0.0)
        r = self._world(pos, theta)
        return self._P - r[a] + r[n], self._theta_foot - phi[a] + phi[n]


__all__ = [
    "Anchors",
    "FeetInBase",
    "OdometryReport",
    "StanceOdometry",
    "base_and_anchors",
    "base_from_stance",
    "choose_anchors",
    "deflection_consistent_signals",
    "feet_in_base",
    "odometry_applies",
    "solve_pass",
    "unencoded_joints",
    "unencoded_positions",
]

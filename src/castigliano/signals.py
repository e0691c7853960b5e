"""From a log table to the states ``(q, qd, qdd)`` and contact sets the estimators need.

>>> sig = prepare(read_log("walk.csv"), model)        # SignalOptions() defaults
>>> est = EnergyEstimator(model).estimate_batch(sig.Q[sig.valid], sig.QD[sig.valid], sig.QDD[sig.valid])

Offline processing (zero-lag, non-causal): a 2nd-order Butterworth low-pass applied forward and
backward (``sosfiltfilt``), Savitzky–Golay differentiation, the planar base position from the
stance-foot kinematics when the log has none, and contacts from the sole heights when the log
has no flags. The math and the limits are in ``docs/signals.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntFlag

import numpy as np
import pandas as pd
import pinocchio as pin
from scipy.signal import butter, savgol_filter, sosfiltfilt

from castigliano.errors import InputError, LogError
from castigliano.io import SPATIAL_POSE, LogInfo, column, validate_log
from castigliano.model import RobotModel
from castigliano.odometry import base_from_stance

FloatArray = np.ndarray


@dataclass(frozen=True)
class SignalOptions:
    """How :func:`prepare` turns log columns into states (defaults: see ``docs/signals.md``).

    Attributes:
        cutoff_hz: low-pass cutoff [Hz] of the zero-lag Butterworth filter applied to every
            measured position (and to what is differentiated); ``None`` disables it. 6 Hz: the
            gait-analysis standard for kinematics (Winter); accelerations amplify noise by
            ``(2 pi f)^2``, and on the bench 20 Hz made the wrench error 6x larger (docs/signals.md).
        filter_order: order of the Butterworth filter before doubling by the forward-backward
            pass (2: a 4th-order zero-phase response, -6 dB at the cutoff).
        sg_window_s: Savitzky–Golay window [s]; rounded to an odd number of samples, at least
            ``sg_polyorder + 2``.
        sg_polyorder: Savitzky–Golay polynomial order (4: exact on quartics; the 2nd derivative
            of order 2-3 fits is much more biased).
        filter_measured: also low-pass ``qd.*`` / ``qdd.*`` columns given in the log (by default
            they are used as given).
        max_nan_gap: longest run of consecutive NaN samples bridged by linear interpolation in a
            used column; those rows are kept but flagged and not estimated. 0 refuses any NaN.
        contact_threshold_m: a sole is in contact when it is within this height [m] of the
            lowest sole (contact detection without flags).
        contact_hysteresis_m: it stays in contact until it is this much [m] higher still.
        contact_min_duration_s: contact or swing phases shorter than this [s] are removed.
        pitch_crossover_hz: when the base is rebuilt from the stance feet, fuse the IMU pitch
            (below this frequency [Hz]) with the pitch of the stance-foot kinematics (above it),
            ``castigliano.odometry`` (O3); ``None``: the IMU pitch alone.
    """

    cutoff_hz: float | None = 6.0
    filter_order: int = 2
    sg_window_s: float = 0.04
    sg_polyorder: int = 4
    filter_measured: bool = False
    max_nan_gap: int = 3
    contact_threshold_m: float = 0.01
    contact_hysteresis_m: float = 0.005
    contact_min_duration_s: float = 0.03
    pitch_crossover_hz: float | None = None

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> InputError:
            v = getattr(self, name)
            shown = float(v) if isinstance(v, np.floating | np.integer) else v
            return InputError(f"{why}, got {shown!r}", parameter=f"options.{name}")

        def is_int(v: object) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def positive(v: object) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0

        if self.cutoff_hz is not None and not positive(self.cutoff_hz):
            raise bad("cutoff_hz", "must be a positive frequency [Hz] or None")
        if not is_int(self.filter_order) or not 1 <= self.filter_order <= 8:
            raise bad("filter_order", "must be an integer in 1..8")
        if not positive(self.sg_window_s):
            raise bad("sg_window_s", "must be a positive duration [s]")
        if not is_int(self.sg_polyorder) or not 2 <= self.sg_polyorder <= 6:
            raise bad("sg_polyorder", "must be an integer in 2..6 (accelerations need >= 2)")
        if not is_int(self.max_nan_gap) or self.max_nan_gap < 0:
            raise bad("max_nan_gap", "must be an integer >= 0")
        if self.pitch_crossover_hz is not None and not positive(self.pitch_crossover_hz):
            raise bad("pitch_crossover_hz", "must be a positive frequency [Hz] or None")
        for name in ("contact_threshold_m", "contact_hysteresis_m", "contact_min_duration_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise bad(name, "must be a finite number >= 0")


class RowFlag(IntFlag):
    """Per-row notes of :class:`Signals` (combine with ``|``)."""

    FILLED = 1  #: a used column had a (short) NaN gap here, bridged by interpolation: not estimated
    NO_CONTACT = 2  #: no contact: nothing to estimate
    EDGE = 4  #: within 1/cutoff s (or half a Savitzky–Golay window) of the log's ends: edge effects


@dataclass
class Signals:
    """States ready for the estimators, one row per log row.

    Attributes:
        time: ``(S,)`` [s].
        Q: ``(S, nq)`` configurations (planar root ``x, z, pitch`` first, then the joints in
            Pinocchio order; joints without encoder and not in the log at zero).
        QD: ``(S, nv)`` velocities.
        QDD: ``(S, nv)`` accelerations.
        contacts: ``(S, k)`` bool, contact flags in the model's contact order.
        valid: ``(S,)`` bool, rows that can be estimated (no bridged NaN, at least one contact).
        flags: ``(S,)`` uint8 :class:`RowFlag` bits.
        rate: sample rate [Hz] (from the median time step).
        sources: where each quantity came from: ``velocities`` / ``accelerations``
            (``"measured"`` or ``"differentiated"``), ``base`` (``"log"`` or ``"stance"``),
            ``contacts`` (``"flags"`` or ``"detected"``).
        notes: warnings of the validation and of the processing.
        info: the :class:`~castigliano.io.LogInfo` of the log.
    """

    time: FloatArray
    Q: FloatArray
    QD: FloatArray
    QDD: FloatArray
    contacts: np.ndarray
    valid: np.ndarray
    flags: np.ndarray
    rate: float
    sources: dict[str, str]
    notes: list[str] = field(default_factory=list)
    info: LogInfo | None = field(default=None, repr=False)

    @property
    def n_samples(self) -> int:
        return int(self.time.size)


# -- filters ---------------------------------------------------------------------------------


def _as_float(x: object, name: str) -> FloatArray:
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"must be an array of numbers, got {type(x).__name__}", parameter=name) from None
    if arr.ndim not in (1, 2) or arr.shape[0] == 0:
        raise InputError(f"must have shape (samples,) or (samples, n), got {arr.shape}", parameter=name)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = np.argwhere(bad)[0]
        raise InputError(f"NaN or inf value {arr[tuple(idx)]}", parameter=name, sample=int(idx[0]))
    return arr


def _check_rate(rate: float) -> float:
    if (
        isinstance(rate, bool)
        or not isinstance(rate, int | float | np.floating)
        or not (math.isfinite(rate) and rate > 0)
    ):
        raise InputError(f"must be a positive sample rate [Hz], got {rate!r}", parameter="rate")
    return float(rate)


def lowpass(x: FloatArray, rate: float, cutoff_hz: float | None, order: int = 2) -> FloatArray:
    """Zero-lag Butterworth low-pass of ``x`` (``(S,)`` or ``(S, n)``, filtered along axis 0).

    The ``order``-th order filter runs forward and backward (``scipy.signal.sosfiltfilt``, odd
    padding over ``3 rate / cutoff_hz`` samples at the ends): no phase lag, magnitude squared
    (-6 dB at ``cutoff_hz``), non-causal.
    ``cutoff_hz=None`` returns a copy of ``x``.
    """
    arr = _as_float(x, "x")
    rate = _check_rate(rate)
    if cutoff_hz is None:
        return arr.copy()
    if not (isinstance(cutoff_hz, int | float) and math.isfinite(cutoff_hz) and 0 < cutoff_hz < rate / 2):
        raise InputError(
            f"cutoff must be in (0, {rate / 2:.6g}) Hz (below Nyquist at {rate:.6g} Hz), got {cutoff_hz!r}",
            parameter="cutoff_hz",
        )
    if isinstance(order, bool) or not isinstance(order, int) or order < 1:
        raise InputError(f"must be an integer >= 1, got {order!r}", parameter="order")
    sos = butter(order, cutoff_hz, btype="low", fs=rate, output="sos")
    n = arr.shape[0]
    if n < 2:
        return arr.copy()
    # odd extension over ~3 periods of the cutoff: a smaller edge transient than scipy's default
    padlen = min(max(3 * (2 * len(sos) + 1), math.ceil(3.0 * rate / cutoff_hz)), n - 1)
    return sosfiltfilt(sos, arr, axis=0, padlen=padlen)


def sg_window(rate: float, window_s: float, polyorder: int, n: int | None = None) -> int:
    """The Savitzky–Golay window in samples: ``window_s * rate`` rounded to an odd number, at
    least ``polyorder + 2`` (odd), at most ``n`` (odd)."""
    w = round(float(window_s) * float(rate)) | 1
    w = max(w, (polyorder + 2) | 1)
    if n is not None and w > n:
        w = n if n % 2 else n - 1
    return w


def differentiate(
    x: FloatArray,
    rate: float,
    order: int = 1,
    window_s: float = 0.04,
    polyorder: int = 4,
) -> FloatArray:
    """Savitzky–Golay derivative of ``x`` (``(S,)`` or ``(S, n)``) along axis 0, ``order`` 1 or 2
    (0 smooths). Local least-squares polynomial fits of degree ``polyorder`` over a centred
    window of ``window_s`` seconds (see :func:`sg_window`); at the ends the fit of the first or
    last window is evaluated (``mode="interp"``). Exact on polynomials of degree <= polyorder.
    """
    arr = _as_float(x, "x")
    rate = _check_rate(rate)
    if isinstance(order, bool) or order not in (0, 1, 2):
        raise InputError(f"must be 0, 1 or 2, got {order!r}", parameter="order")
    if isinstance(polyorder, bool) or not isinstance(polyorder, int) or not order <= polyorder <= 10:
        raise InputError(f"must be an integer in {order}..10, got {polyorder!r}", parameter="polyorder")
    if not (isinstance(window_s, int | float) and math.isfinite(window_s) and window_s > 0):
        raise InputError(f"must be a positive duration [s], got {window_s!r}", parameter="window_s")
    n = arr.shape[0]
    if n < polyorder + 2:
        raise InputError(
            f"{n} samples are too few for a degree-{polyorder} Savitzky–Golay fit (need {polyorder + 2})",
            parameter="x",
        )
    w = sg_window(rate, window_s, polyorder, n)
    return savgol_filter(arr, w, polyorder, deriv=order, delta=1.0 / rate, axis=0, mode="interp")


# -- kinematics helpers ----------------------------------------------------------------------


def configurations(model: RobotModel, base: FloatArray, joints: FloatArray) -> FloatArray:
    """``(S, nq)`` configurations from base poses ``(S, nq_root)`` and joint positions
    ``(S, n_joints)`` in ``model.joint_names`` order (vectorized :meth:`RobotModel.configuration`)."""
    base = np.atleast_2d(np.asarray(base, dtype=float))
    joints = np.atleast_2d(np.asarray(joints, dtype=float))
    nq_root = model.pin.joints[1].nq
    nj = len(model.joint_names)
    if base.shape[1] != nq_root or joints.shape[1] != nj or base.shape[0] != joints.shape[0]:
        raise InputError(
            f"need base (S, {nq_root}) and joints (S, {nj}) with equal S, got {base.shape} and {joints.shape}",
            parameter="joints",
        )
    Q = np.zeros((base.shape[0], model.nq))
    Q[:, :nq_root] = base
    for i in range(nj):
        jm = model.pin.joints[i + 2]
        if jm.nq == 2:
            Q[:, jm.idx_q] = np.cos(joints[:, i])
            Q[:, jm.idx_q + 1] = np.sin(joints[:, i])
        else:
            Q[:, jm.idx_q] = joints[:, i]
    return Q


def sole_positions(model: RobotModel, Q: FloatArray) -> FloatArray:
    """``(S, k, 3)`` world positions of the contact frames for configurations ``Q (S, nq)``."""
    m = model.pin
    d = m.createData()
    fids = [c.frame_id for c in model.contacts]
    out = np.empty((Q.shape[0], len(fids), 3))
    for i in range(Q.shape[0]):
        pin.forwardKinematics(m, d, Q[i])
        for c, fid in enumerate(fids):
            out[i, c] = pin.updateFramePlacement(m, d, fid).translation
    return out


def _check_joints(model: RobotModel, joints: object, n: int | None = None) -> FloatArray:
    arr = _as_float(joints, "joints")
    nj = len(model.joint_names)
    if arr.ndim != 2 or arr.shape[1] != nj or (n is not None and arr.shape[0] != n):
        raise InputError(
            f"must have shape (samples, {nj}) in model.joint_names order, got {arr.shape}", parameter="joints"
        )
    return arr


def _check_contacts(model: RobotModel, contacts: object, n: int) -> np.ndarray:
    arr = np.asarray(contacts)
    k = len(model.contacts)
    if arr.shape != (n, k):
        raise InputError(f"must have shape ({n}, {k}), got {arr.shape}", parameter="contacts")
    return arr.astype(bool)


def _drop_short_runs(x: np.ndarray, n_min: int) -> np.ndarray:
    """Flip interior runs (of either value) shorter than ``n_min`` samples to their neighbours'."""
    x = x.copy()
    if n_min <= 1 or x.size < 3:
        return x
    changed = True
    while changed:
        changed = False
        edges = np.flatnonzero(np.diff(x.astype(np.int8))) + 1
        bounds = np.concatenate(([0], edges, [x.size]))
        lengths = np.diff(bounds)
        if lengths.size < 3:
            break
        interior = np.arange(1, lengths.size - 1)
        short = interior[lengths[interior] < n_min]
        if short.size:
            i = int(short[np.argmin(lengths[short])])  # shortest first, then re-evaluate
            x[bounds[i] : bounds[i + 1]] = x[bounds[i] - 1]
            changed = True
    return x


def detect_contacts(
    model: RobotModel,
    Q: FloatArray,
    rate: float,
    threshold_m: float = 0.01,
    *,
    hysteresis_m: float = 0.005,
    min_duration_s: float = 0.03,
) -> np.ndarray:
    """A kinematic guess of the contact flags ``(S, k)`` from the sole heights.

    The lowest contact frame is always in contact (so flight is never detected); another one
    enters contact when its height is within ``threshold_m`` of the lowest and leaves when it
    is more than ``threshold_m + hysteresis_m`` above it; contact and swing phases shorter than
    ``min_duration_s`` are removed (except that the lowest sole stays in contact). Only
    relative heights matter, so ``Q`` needs the base orientation (pitch) and the joints, not
    the base position. Assumes level ground and contact at the contact frame origins.
    """
    Q = _as_float(Q, "Q")
    if Q.ndim != 2 or Q.shape[1] != model.nq:
        raise InputError(f"must have shape (samples, {model.nq}), got {Q.shape}", parameter="Q")
    rate = _check_rate(rate)
    for name, v in (("threshold_m", threshold_m), ("hysteresis_m", hysteresis_m), ("min_duration_s", min_duration_s)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise InputError(f"must be a finite number >= 0, got {v!r}", parameter=name)
    h = sole_positions(model, Q)[:, :, 2]
    d = h - h.min(axis=1, keepdims=True)
    S, k = d.shape
    out = np.empty((S, k), dtype=bool)
    state = d[0] <= threshold_m
    off = threshold_m + hysteresis_m
    for t in range(S):
        state = np.where(state, d[t] <= off, d[t] <= threshold_m)
        out[t] = state
    n_min = round(float(min_duration_s) * rate)
    for c in range(k):
        out[:, c] = _drop_short_runs(out[:, c], n_min)
    out[np.arange(S), np.argmin(h, axis=1)] = True
    return out


# -- spatial base ------------------------------------------------------------------------------


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of ``(..., 4)`` quaternions stored ``(x, y, z, w)``."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _quat_rotate_inv(q: FloatArray, v: FloatArray) -> FloatArray:
    """``R(q)^T v`` for ``(S, 4)`` unit quaternions ``(x, y, z, w)`` and ``(S, 3)`` vectors."""
    conj = q * np.array([-1.0, -1.0, -1.0, 1.0])
    vq = np.concatenate([v, np.zeros((v.shape[0], 1))], axis=1)
    return _quat_mul(_quat_mul(conj, vq), q)[:, :3]


def _spatial_base(
    pos: FloatArray, quat: FloatArray, opts: SignalOptions, rate: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Free-flyer ``q (S, 7)``, ``v (S, 6)``, ``a (S, 6)`` in Pinocchio's convention (velocity and
    acceleration in the base frame: ``v = (R^T p', w_body)``, ``a = d v / dt``)."""
    quat = quat.copy()
    flip = np.cumsum(np.concatenate(([False], np.einsum("ij,ij->i", quat[1:], quat[:-1]) < 0))) % 2 == 1
    quat[flip] *= -1.0  # sign continuity (q and -q are the same rotation)
    pos = _smooth(pos, rate, opts)
    quat = _smooth(quat, rate, opts)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    dp = differentiate(pos, rate, 1, opts.sg_window_s, opts.sg_polyorder)
    dq = differentiate(quat, rate, 1, opts.sg_window_s, opts.sg_polyorder)
    v_lin = _quat_rotate_inv(quat, dp)
    conj = quat * np.array([-1.0, -1.0, -1.0, 1.0])
    omega = 2.0 * _quat_mul(conj, dq)[:, :3]
    v = np.concatenate([v_lin, omega], axis=1)
    a = differentiate(v, rate, 1, opts.sg_window_s, opts.sg_polyorder)
    return np.concatenate([pos, quat], axis=1), v, a


# -- prepare -------------------------------------------------------------------------------------


def _smooth(x: FloatArray, rate: float, opts: SignalOptions) -> FloatArray:
    if opts.cutoff_hz is None or opts.cutoff_hz >= rate / 2:
        return x
    return lowpass(x, rate, opts.cutoff_hz, opts.filter_order)


def _filled(df: pd.DataFrame, name: str, t: FloatArray, *, nearest: bool = False) -> FloatArray:
    """Column ``name`` with its (validated, short) NaN gaps bridged: linear interpolation in
    time, or the nearest sample (contact flags); constant beyond the ends."""
    x = column(df, name).copy()
    nan = np.isnan(x)
    if nan.any():
        good = np.flatnonzero(~nan)
        if nearest:
            idx = np.searchsorted(t[good], t[nan])
            lo = good[np.clip(idx - 1, 0, good.size - 1)]
            hi = good[np.clip(idx, 0, good.size - 1)]
            pick = np.where(np.abs(t[nan] - t[lo]) <= np.abs(t[hi] - t[nan]), lo, hi)
            x[nan] = x[pick]
        else:
            x[nan] = np.interp(t[nan], t[good], x[good])
    return x


def prepare(
    df: pd.DataFrame,
    model: RobotModel,
    options: SignalOptions | None = None,
    info: LogInfo | None = None,
    *,
    unencoded_positions: FloatArray | None = None,
) -> Signals:
    """States, contacts and row validity for every row of a log (``docs/signals.md``).

    Args:
        df: the log table (:func:`castigliano.io.read_log`).
        model: its robot model.
        options: processing options (default :class:`SignalOptions`).
        info: the result of :func:`castigliano.io.validate_log` if already computed (it must
            come from the same table; its ``max_nan_gap`` then rules).
        unencoded_positions: ``(S, n_u)`` positions [m | rad] of the compliant joints without
            encoder (:func:`castigliano.odometry.unencoded_joints` order), e.g. from the estimated
            deflections (:func:`castigliano.odometry.deflection_consistent_signals`); filtered and
            differentiated like measured joints. Default: the log's ``q.<joint>`` if present, else 0.

    Raises:
        LogError: the log does not follow the schema (from :func:`validate_log`), is too short
            to differentiate, or needs a base reconstruction that is impossible (spatial model
            without base pose, no contact anywhere).
    """
    opts = options if options is not None else SignalOptions()
    if not isinstance(opts, SignalOptions):
        raise InputError(f"must be a SignalOptions, got {type(opts).__name__}", parameter="options")
    if info is None:
        info = validate_log(df, model, max_nan_gap=opts.max_nan_gap)
    elif info.n_rows != len(df) or info.schema.base != model.base:
        raise InputError("info does not describe this log and model (call validate_log on it)", parameter="info")
    schema = info.schema
    S = info.n_rows
    need = opts.sg_polyorder + 2
    if S < need:
        raise LogError(
            f"the log has {S} rows; differentiation with sg_polyorder={opts.sg_polyorder} needs at least {need}",
            row=S - 1,
        )
    t = column(df, "time")
    rate = info.rate
    notes = list(info.warnings)
    if opts.cutoff_hz is not None and opts.cutoff_hz >= rate / 2:
        notes.append(
            f"cutoff {opts.cutoff_hz:g} Hz is not below the Nyquist frequency {rate / 2:g} Hz: low-pass disabled"
        )
    flags = np.zeros(S, dtype=np.uint8)
    flags[info.gap_rows] |= np.uint8(RowFlag.FILLED)
    sources: dict[str, str] = {}
    diff = {"rate": rate, "window_s": opts.sg_window_s, "polyorder": opts.sg_polyorder}

    # joints
    nj = len(schema.joints)
    logged = set(schema.encoder_joints)
    if "unmeasured_positions" in info.used:
        logged |= set(schema.unmeasured_joints)
    measured = [j for j in schema.joints if j in logged]
    Jraw = np.zeros((S, nj))
    for i, j in enumerate(schema.joints):
        if j in measured:
            x = _filled(df, f"q.{j}", t)
            if model.pin.joints[i + 2].nq == 2:
                x = np.unwrap(x)
            Jraw[:, i] = x
    if unencoded_positions is not None:
        qu = _as_float(unencoded_positions, "unencoded_positions")
        if qu.shape != (S, len(schema.unmeasured_joints)):
            raise InputError(
                f"must have shape ({S}, {len(schema.unmeasured_joints)}) for {', '.join(schema.unmeasured_joints)}, "
                f"got {qu.shape}",
                parameter="unencoded_positions",
            )
        for k, j in enumerate(schema.unmeasured_joints):
            Jraw[:, schema.joints.index(j)] = qu[:, k]
        measured = [j for j in schema.joints if j in logged or j in schema.unmeasured_joints]
    cols = [i for i, j in enumerate(schema.joints) if j in measured]
    J = Jraw.copy()
    J[:, cols] = _smooth(Jraw[:, cols], rate, opts)
    JD = np.zeros((S, nj))
    JDD = np.zeros((S, nj))
    if info.has_velocities:
        sources["velocities"] = "measured"
        vel = np.stack([_filled(df, f"qd.{j}", t) for j in schema.encoder_joints], axis=1)
        enc = [schema.joints.index(j) for j in schema.encoder_joints]
        JD[:, enc] = _smooth(vel, rate, opts) if opts.filter_measured else vel
        if not info.has_accelerations:
            JDD[:, enc] = differentiate(_smooth(vel, rate, opts), order=1, **diff)
        rest = [i for i in cols if i not in enc]
    else:
        sources["velocities"] = "differentiated"
        rest = cols
    if rest:
        JD[:, rest] = differentiate(J[:, rest], order=1, **diff)
        JDD[:, rest] = differentiate(J[:, rest], order=2, **diff)
    if info.has_accelerations:
        sources["accelerations"] = "measured"
        acc = np.stack([_filled(df, f"qdd.{j}", t) for j in schema.encoder_joints], axis=1)
        enc = [schema.joints.index(j) for j in schema.encoder_joints]
        JDD[:, enc] = _smooth(acc, rate, opts) if opts.filter_measured else acc
    else:
        sources["accelerations"] = "differentiated"

    # contacts (need the base orientation only)
    if model.base == "planar":
        pitch = _smooth(_filled(df, "base.pitch", t), rate, opts)
        base_pose = np.zeros((S, 3))
        base_pose[:, 2] = pitch
    else:
        pos = np.stack([_filled(df, c, t) for c in SPATIAL_POSE[:3]], axis=1)
        quat = np.stack([_filled(df, c, t) for c in SPATIAL_POSE[3:]], axis=1)
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        base_pose, base_v, base_a = _spatial_base(pos, quat, opts, rate)
        sources["base"] = "log"
    if info.has_contact_flags:
        sources["contacts"] = "flags"
        C = np.stack([_filled(df, f"contact.{c}", t, nearest=True) for c in schema.contacts], axis=1) > 0.5
    else:
        sources["contacts"] = "detected"
        C = detect_contacts(
            model,
            configurations(model, base_pose, J),
            rate,
            opts.contact_threshold_m,
            hysteresis_m=opts.contact_hysteresis_m,
            min_duration_s=opts.contact_min_duration_s,
        )

    # planar base position
    if model.base == "planar":
        if info.has_base_position:
            sources["base"] = "log"
            xz = np.stack([_filled(df, "base.x", t), _filled(df, "base.z", t)], axis=1)
            base_pose[:, :2] = _smooth(xz, rate, opts)
        else:
            sources["base"] = "stance"
            fuse = opts.pitch_crossover_hz if opts.pitch_crossover_hz is None or opts.pitch_crossover_hz < rate / 2 else None
            base_pose = base_from_stance(
                model, J, pitch, C, rate=rate, pitch_crossover_hz=fuse, filter_order=opts.filter_order
            )
            if fuse is not None:
                sources["pitch"] = f"imu below {fuse:g} Hz, stance kinematics above"
        base_v = differentiate(base_pose, order=1, **diff)
        base_a = differentiate(base_pose, order=2, **diff)

    Q = configurations(model, base_pose, J)
    nb = model.n_base
    QD = np.empty((S, model.nv))
    QDD = np.empty((S, model.nv))
    QD[:, :nb], QDD[:, :nb] = base_v, base_a
    for i in range(nj):
        iv = model.pin.joints[i + 2].idx_v
        QD[:, iv], QDD[:, iv] = JD[:, i], JDD[:, i]

    no_contact = ~C.any(axis=1)
    flags[no_contact] |= np.uint8(RowFlag.NO_CONTACT)
    half = sg_window(rate, opts.sg_window_s, opts.sg_polyorder, S) // 2
    if opts.cutoff_hz is not None and opts.cutoff_hz < rate / 2:
        half = max(half, math.ceil(rate / opts.cutoff_hz))  # the filter's edge transient: ~1/cutoff s
    half = min(half, S)
    if half:
        flags[:half] |= np.uint8(RowFlag.EDGE)
        flags[-half:] |= np.uint8(RowFlag.EDGE)
    if no_contact.any():
        notes.append(f"{int(no_contact.sum())} row(s) without contact (first: row {int(np.argmax(no_contact))})")
    valid = (flags & np.uint8(RowFlag.FILLED | RowFlag.NO_CONTACT)) == 0
    return Signals(t.copy(), Q, QD, QDD, C, valid, flags, rate, sources, notes, info)


__all__ = [
    "RowFlag",
    "SignalOptions",
    "Signals",
    "base_from_stance",
    "configurations",
    "detect_contacts",
    "differentiate",
    "lowpass",
    "prepare",
    "sg_window",
    "sole_positions",
]

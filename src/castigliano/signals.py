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
from dataclasses import dataclass, field, replace
from enum import IntFlag

import numpy as np
import pandas as pd
import pinocchio as pin
from numba import njit
from scipy.signal import butter, savgol_filter, sosfiltfilt

from castigliano.errors import InputError, LogError
from castigliano.io import SPATIAL_POSE, LogInfo, column, validate_log
from castigliano.model import RobotModel
from castigliano.odometry import Anchors, base_and_anchors, base_from_stance

FloatArray = np.ndarray

#: the choices of :attr:`SignalOptions.derivative`
DERIVATIVES = ("savgol", "spline", "kalman")


#: [s] window of the full-bandwidth deflection rate of the SEA dampers (a quadratic Savitzky-Golay fit)
FULL_BAND_RATE_WINDOW_S = 0.011

#: the :class:`Signals` fields of the SEA measurements (motor encoders)
SEA_FIELDS = ("measured_deflection", "measured_deflection_rate", "full_band_deflection", "full_band_deflection_rate")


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
        derivative: how positions become velocities and accelerations (``docs/signals.md``,
            "Choosing the derivative filter", for the measurement behind the default):

            * ``"savgol"``: the Butterworth low-pass at ``cutoff_hz`` (``filter_order``), then
              Savitzky–Golay derivatives (``sg_window_s``, ``sg_polyorder``) of the filtered
              positions;
            * ``"spline"``: a cubic smoothing spline per column (``scipy.interpolate.
              make_smoothing_spline``), positions and derivatives from the spline; its
              smoothing ``spline_lambda``, or by default the cutoff-equivalent
              ``lambda = rate / (2 pi cutoff_hz)^4`` [s^3] (gain 1/2 at ``cutoff_hz``, the
              frequency response of the default Butterworth pass);
            * ``"kalman"``: a Rauch–Tung–Striebel smoother per column with a white-jerk model
              (state position, velocity, acceleration); measurement noise ``kalman_noise``,
              jerk spectral density ``kalman_jerk_psd``, or by default the cutoff rule
              ``q = kalman_noise^2 / rate * (2 pi cutoff_hz)^6`` (gain 1/2 at ``cutoff_hz``).

            With ``"spline"`` and ``"kalman"`` the Butterworth filter and the Savitzky–Golay
            options are not used (``cutoff_hz`` only sets the smoothing).
            Default ``"savgol"``: on the four bench logs (``python -m castigliano.bench.filters``)
            the three give the same Fz within 0.04 % body weight at equal cutoff with the
            true base, and savgol is best or tied on the ``step`` log and with the base rebuilt
            from the stance legs (the others smooth after that reconstruction).
        spline_lambda: smoothing parameter of ``"spline"`` [s^3] (``None``: from ``cutoff_hz``).
        kalman_noise: measurement noise standard deviation of ``"kalman"`` [rad or m]; the
            default, 2.4e-5, is the bench encoder (2e-5 white noise and 17-bit quantisation,
            4.8e-5 / sqrt(12)). With the cutoff rule only the ratio q / noise^2 matters: the
            smoothed values do not depend on it.
        kalman_jerk_psd: white-jerk spectral density ``q`` [rad^2/s^5 or m^2/s^5] of
            ``"kalman"`` (``None``: from ``cutoff_hz``).
        max_nan_gap: longest run of consecutive NaN samples bridged by linear interpolation in a
            used column; those rows are kept but flagged and not estimated. 0 refuses any NaN.
        contact_threshold_m: a sole is in contact when it is within this height [m] of the
            lowest sole (contact detection without flags).
        contact_hysteresis_m: it stays in contact until it is this much [m] higher still.
        contact_min_duration_s: contact or swing phases shorter than this [s] are removed.
        pitch_crossover_hz: when the base is rebuilt from the stance feet and every contact has
            a sole (a flat foot holds its orientation), fuse the IMU pitch (below this frequency
            [Hz]) with the pitch of the stance-foot kinematics (above it), ``castigliano.odometry``
            (O3); ``None``: the IMU pitch alone. 1 Hz: the IMU's white noise, differentiated
            twice, was the largest error of the rebuilt base on the bench (docs/signals.md §4).
        use_imu: when the log has every IMU column of its base kind (``imu.acc_*``, ``imu.gyro_*``),
            take the base's angular rate and acceleration from the gyro (low-passed, one
            derivative) and its linear acceleration from the accelerometer (docs/signals.md § IMU)
            instead of differentiating the base pose twice. Off by default, measured on the bench
            (docs/signals.md § IMU biases): with the biases removed (``imu_bias``) it matches an
            ideal IMU and beats the kinematics in double stance (config2 in band 0.143 -> 0.112 %
            BW) and single stance, but in walking it is worse in double stance and within 50 ms
            of contact changes, as an ideal IMU is. Use it for standing and stepping logs, flights
            and impacts.
        imu_bias: with ``use_imu``, estimate the accelerometer and gyro biases (IMU axes) from the
            log against the base's kinematic acceleration and rate (a robust random-walk smoother,
            :func:`castigliano.imu.fit_bias`) and remove them; reported in
            ``Signals.sources["imu_bias"]``. ``False``: the readings as calibrated.
        imu_bias_time_s: the biases' random-walk time constant [s] (they may drift over minutes);
            ``None``: one constant per segment between holes in time.
    """

    cutoff_hz: float | None = 6.0
    filter_order: int = 2
    sg_window_s: float = 0.04
    sg_polyorder: int = 4
    filter_measured: bool = False
    derivative: str = "savgol"
    spline_lambda: float | None = None
    kalman_noise: float = 2.4e-5
    kalman_jerk_psd: float | None = None
    max_nan_gap: int = 3
    contact_threshold_m: float = 0.01
    contact_hysteresis_m: float = 0.005
    contact_min_duration_s: float = 0.03
    pitch_crossover_hz: float | None = 1.0
    use_imu: bool = False
    imu_bias: bool = True
    imu_bias_time_s: float | None = 60.0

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
        if self.derivative not in DERIVATIVES:
            raise bad("derivative", "must be one of " + ", ".join(repr(d) for d in DERIVATIVES))
        if self.spline_lambda is not None and not positive(self.spline_lambda):
            raise bad("spline_lambda", "must be a positive smoothing parameter [s^3] or None")
        if not positive(self.kalman_noise):
            raise bad("kalman_noise", "must be a positive standard deviation")
        if self.kalman_jerk_psd is not None and not positive(self.kalman_jerk_psd):
            raise bad("kalman_jerk_psd", "must be a positive spectral density or None")
        if self.derivative == "spline" and self.cutoff_hz is None and self.spline_lambda is None:
            raise bad("cutoff_hz", 'derivative="spline" needs cutoff_hz or spline_lambda')
        if self.derivative == "kalman" and self.cutoff_hz is None and self.kalman_jerk_psd is None:
            raise bad("cutoff_hz", 'derivative="kalman" needs cutoff_hz or kalman_jerk_psd')
        if not is_int(self.max_nan_gap) or self.max_nan_gap < 0:
            raise bad("max_nan_gap", "must be an integer >= 0")
        if self.pitch_crossover_hz is not None and not positive(self.pitch_crossover_hz):
            raise bad("pitch_crossover_hz", "must be a positive frequency [Hz] or None")
        if not isinstance(self.use_imu, bool):
            raise bad("use_imu", "must be True or False")
        if not isinstance(self.imu_bias, bool):
            raise bad("imu_bias", "must be True or False")
        if self.imu_bias_time_s is not None and not positive(self.imu_bias_time_s):
            raise bad("imu_bias_time_s", "must be a positive duration [s] or None")
        for name in ("contact_threshold_m", "contact_hysteresis_m", "contact_min_duration_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise bad(name, "must be a finite number >= 0")


class RowFlag(IntFlag):
    """Per-row notes of :class:`Signals` (combine with ``|``)."""

    FILLED = 1  #: a used column had a (short) NaN gap here, bridged by interpolation: not estimated
    NO_CONTACT = 2  #: no contact: nothing to estimate
    EDGE = 4  #: within 1/cutoff s (or half a Savitzky–Golay window) of the log's or a segment's ends: edge effects
    SPIKE = 8  #: an isolated outlier in a used column, bridged like a NaN gap (FILLED too): not estimated
    SHORT_SEGMENT = 16  #: in a segment between holes in time too short to differentiate: not estimated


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
            ``base_acceleration`` (``"imu"``: base angular rate and accelerations from the IMU
            columns, or ``"differentiated"``), ``contacts`` (``"flags"`` or ``"detected"``).
        notes: warnings of the validation and of the processing.
        info: the :class:`~castigliano.io.LogInfo` of the log.
        anchors: the stance anchors of a base rebuilt from the feet (``None`` otherwise).
        measured_deflection: ``(S, m)`` SEA deflections ``a = motor − q`` [rad | m] from the
            ``motor.<joint>`` columns, low-passed like the positions, in ``model.element_names``
            order, NaN for elements without a motor column (``None``: the log has none); the
            log pipeline's fused estimator reads the unfiltered ones (``full_band_deflection``).
        measured_deflection_rate: ``(S, m)`` their rates ``ȧ`` [rad/s | m/s] by the derivative
            filter of the positions (the SEA dampers' load, docs/design.md (F2)).
        full_band_deflection: ``(S, m)`` the deflections ``motor − q`` unfiltered (gaps bridged):
            the fused estimator's measured joint loads (docs/design.md (F6)); and their rates
            ``full_band_deflection_rate`` by a short derivative (``FULL_BAND_RATE_WINDOW_S``).
        quasi_static: ``(S,)`` bool, rows whose motion, differentiated from the positions alone
            (not the ``qd``/``qdd``/IMU columns), is slow: every velocity below
            :data:`QUASI_STATIC_SPEED` and acceleration below :data:`QUASI_STATIC_ACCELERATION`
            (the pipeline's weight check, ``Status.WEIGHT_MISMATCH``).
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
    anchors: Anchors | None = field(default=None, repr=False)
    measured_deflection: FloatArray | None = field(default=None, repr=False)
    measured_deflection_rate: FloatArray | None = field(default=None, repr=False)
    full_band_deflection: FloatArray | None = field(default=None, repr=False)
    full_band_deflection_rate: FloatArray | None = field(default=None, repr=False)
    quasi_static: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_samples(self) -> int:
        return int(self.time.size)


@dataclass(frozen=True)
class OdometryCarry:
    """The odometry state a window of a longer log takes over from the rows before it (the chunked
    pipeline, :mod:`castigliano.chunked`): with the base rebuilt from the stance feet, where the
    anchor foot stands and which feet anchored the window's first rows.

    Attributes:
        row: a row of the window (relative to its start) already done by the previous window.
        position: ``(2,)`` [m] the anchor's world ``(x, z)`` in that row.
        known: the anchors of the window's rows ``0..row`` (:func:`~castigliano.odometry.choose_anchors`
            continues the rule from there).
    """

    row: int
    position: FloatArray
    known: np.ndarray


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
    *,
    method: str = "savgol",
    options: SignalOptions | None = None,
) -> FloatArray:
    """Savitzky–Golay derivative of ``x`` (``(S,)`` or ``(S, n)``) along axis 0, ``order`` 1 or 2
    (0 smooths). Local least-squares polynomial fits of degree ``polyorder`` over a centred
    window of ``window_s`` seconds (see :func:`sg_window`); at the ends the fit of the first or
    last window is evaluated (``mode="interp"``). Exact on polynomials of degree <= polyorder.

    ``method="spline"`` or ``"kalman"``: the ``order``-th output of :func:`derivatives` with
    ``options`` (their smoothing; ``window_s`` and ``polyorder`` are not used), computed on
    ``x`` itself (no low-pass before).
    """
    arr = _as_float(x, "x")
    rate = _check_rate(rate)
    if isinstance(order, bool) or order not in (0, 1, 2):
        raise InputError(f"must be 0, 1 or 2, got {order!r}", parameter="order")
    if method not in DERIVATIVES:
        raise InputError(f"must be one of {', '.join(DERIVATIVES)}, got {method!r}", parameter="method")
    if method != "savgol":
        opts = options if options is not None else SignalOptions(derivative=method)
        if not isinstance(opts, SignalOptions):
            raise InputError(f"must be a SignalOptions, got {type(opts).__name__}", parameter="options")
        if opts.derivative != method:
            opts = replace(opts, derivative=method)
        return derivatives(arr, rate, opts)[order]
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


def _check_cutoff(cutoff_hz: object, name: str = "cutoff_hz") -> float:
    if isinstance(cutoff_hz, bool) or not (
        isinstance(cutoff_hz, int | float | np.floating) and math.isfinite(cutoff_hz) and cutoff_hz > 0
    ):
        raise InputError(f"must be a positive frequency [Hz], got {cutoff_hz!r}", parameter=name)
    return float(cutoff_hz)


def _check_positive(v: object, name: str) -> float:
    if isinstance(v, bool) or not (isinstance(v, int | float | np.floating) and math.isfinite(v) and v > 0):
        raise InputError(f"must be a positive number, got {v!r}", parameter=name)
    return float(v)


def spline_lambda(rate: float, cutoff_hz: float) -> float:
    """The cutoff-equivalent smoothing parameter [s^3] of a cubic smoothing spline on samples at
    ``rate``: ``lambda = rate / (2 pi cutoff_hz)^4``.

    On uniform samples (step ``h``) far from the ends, the spline minimising
    ``sum (y_i - g(t_i))^2 + lambda int g''(t)^2 dt`` is the linear filter
    ``H(f) = 1 / (1 + lambda h (2 pi f)^4)``: with this ``lambda``,
    ``H(f) = 1 / (1 + (f / cutoff_hz)^4)``, the magnitude of a 2nd-order Butterworth filter run
    forward and backward (gain 1/2 at the cutoff)."""
    return _check_rate(rate) / (2.0 * math.pi * _check_cutoff(cutoff_hz)) ** 4


def spline_derivatives(
    x: FloatArray, rate: float, cutoff_hz: float | None = 6.0, lam: float | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Cubic smoothing spline of ``x`` (``(S,)`` or ``(S, n)``, along axis 0) on the uniform
    grid ``t = i / rate``: ``(g, g', g'')`` at the samples.

    The smoothing is ``lam`` [s^3] if given, else :func:`spline_lambda` of ``cutoff_hz``.
    ``scipy.interpolate.make_smoothing_spline`` (natural spline, one banded solve for all
    columns; O(S)). Exact on straight lines everywhere and on cubics away from the ends (the
    natural end conditions ``g'' = 0`` bend the fit within ~``1 / (2 pi cutoff)`` s of them).
    """
    from scipy.interpolate import make_smoothing_spline

    arr = _as_float(x, "x")
    rate = _check_rate(rate)
    if lam is None:
        if cutoff_hz is None:
            raise InputError("needs cutoff_hz or lam", parameter="cutoff_hz")
        lam = spline_lambda(rate, cutoff_hz)
    lam = _check_positive(lam, "lam")
    n = arr.shape[0]
    if n < 5:
        raise InputError(f"{n} samples are too few for a smoothing spline (need 5)", parameter="x")
    u = np.arange(n, dtype=float)  # time in samples: better conditioned; lambda in samples = lam rate^3
    spl = make_smoothing_spline(u, arr, lam=lam * rate**3, axis=0)
    return spl(u), spl.derivative(1)(u) * rate, spl.derivative(2)(u) * rate**2


def kalman_jerk_psd(rate: float, cutoff_hz: float, noise: float) -> float:
    """The cutoff-equivalent white-jerk spectral density ``q = noise^2 h (2 pi cutoff_hz)^6``
    (``h = 1 / rate``) of :func:`kalman_derivatives`.

    Far from the ends the steady-state smoother of a triple integrator driven by white noise
    of density ``q``, measured with white noise of variance ``noise^2`` every ``h`` s, is the
    Wiener filter ``H(f) = 1 / (1 + (noise^2 h / q) (2 pi f)^6)``: with this ``q``,
    ``H(f) = 1 / (1 + (f / cutoff_hz)^6)`` (gain 1/2 at the cutoff, steeper than the spline)."""
    rate = _check_rate(rate)
    return _check_positive(noise, "noise") ** 2 / rate * (2.0 * math.pi * _check_cutoff(cutoff_hz)) ** 6


@njit(cache=True)
def _rts_gains(rho: float, n_max: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # pragma: no cover - numba
    """Data-independent gains of the white-jerk Kalman filter and RTS smoother, in the scaled
    state ``s = (p, h v, h^2 a)`` with unit measurement noise and ``Q = rho M``; computed until
    they stop changing (then steady) or for ``n_max`` steps. The filter starts at sample 2 with
    the quadratic through samples 0, 1, 2 (exact initialisation, no prior)."""
    F = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    Q = rho * np.array([[1 / 20, 1 / 8, 1 / 6], [1 / 8, 1 / 3, 1 / 2], [1 / 6, 1 / 2, 1.0]])
    A = np.array([[0.0, 0.0, 1.0], [0.5, -2.0, 1.5], [1.0, -2.0, 1.0]])  # (y0, y1, y2) -> s_2
    P = A @ A.T
    K = np.zeros((n_max, 3))  # filter gain at step k (sample k + 3)
    C = np.zeros((n_max, 3, 3))  # smoother gain between samples k + 2 and k + 3
    n = n_max
    for k in range(n_max):
        Pp = F @ P @ F.T + Q
        Pp = 0.5 * (Pp + Pp.T)
        C[k] = P @ F.T @ np.linalg.inv(Pp)
        g = Pp[:, 0] / (Pp[0, 0] + 1.0)
        K[k] = g
        IKH = np.eye(3)
        IKH[:, 0] -= g
        P = IKH @ Pp @ IKH.T + np.outer(g, g)  # Joseph form
        if k > 10 and np.max(np.abs(K[k] - K[k - 1])) <= 1e-15 * np.max(np.abs(K[k])) + 1e-300:
            n = k + 1
            break
    return K, C, F, n


@njit(cache=True)
def _rts_run(y: np.ndarray, K: np.ndarray, C: np.ndarray, F: np.ndarray, n_gain: int) -> np.ndarray:  # pragma: no cover
    """Filter and smooth every column of ``y (S, m)``: the smoothed scaled states ``(S, 3, m)``."""
    S, m = y.shape
    xf = np.empty((S, 3, m))
    xs = np.empty((S, 3, m))
    for j in range(m):
        xf[2, 0, j] = y[2, j]
        xf[2, 1, j] = 0.5 * y[0, j] - 2.0 * y[1, j] + 1.5 * y[2, j]
        xf[2, 2, j] = y[0, j] - 2.0 * y[1, j] + y[2, j]
    for t in range(3, S):
        k = min(t - 3, n_gain - 1)
        for j in range(m):
            p = xf[t - 1, 0, j] + xf[t - 1, 1, j] + 0.5 * xf[t - 1, 2, j]
            v = xf[t - 1, 1, j] + xf[t - 1, 2, j]
            a = xf[t - 1, 2, j]
            e = y[t, j] - p
            xf[t, 0, j] = p + K[k, 0] * e
            xf[t, 1, j] = v + K[k, 1] * e
            xf[t, 2, j] = a + K[k, 2] * e
    xs[S - 1] = xf[S - 1]
    for t in range(S - 2, 1, -1):
        k = min(t - 2, n_gain - 1)
        for j in range(m):
            pp = xf[t, 0, j] + xf[t, 1, j] + 0.5 * xf[t, 2, j]
            vp = xf[t, 1, j] + xf[t, 2, j]
            ap = xf[t, 2, j]
            d0 = xs[t + 1, 0, j] - pp
            d1 = xs[t + 1, 1, j] - vp
            d2 = xs[t + 1, 2, j] - ap
            for i in range(3):
                xs[t, i, j] = xf[t, i, j] + C[k, i, 0] * d0 + C[k, i, 1] * d1 + C[k, i, 2] * d2
    # samples 0 and 1: the smoothed state of sample 2 run back through the model (no noise)
    Fi = np.linalg.inv(F)
    for t in range(1, -1, -1):
        for j in range(m):
            for i in range(3):
                xs[t, i, j] = Fi[i, 0] * xs[t + 1, 0, j] + Fi[i, 1] * xs[t + 1, 1, j] + Fi[i, 2] * xs[t + 1, 2, j]
    return xs


def kalman_derivatives(
    x: FloatArray,
    rate: float,
    cutoff_hz: float | None = 6.0,
    noise: float = 2.4e-5,
    jerk_psd: float | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rauch–Tung–Striebel smoother of ``x`` (``(S,)`` or ``(S, n)``, each column alone) with a
    white-jerk model: ``(position, velocity, acceleration)`` at the samples.

    State ``(p, v, a)``, ``da/dt = w`` with ``w`` white of density ``jerk_psd`` (exact
    discretisation at ``h = 1 / rate``), measurement ``y = p + e``, ``e`` white of standard
    deviation ``noise``. ``jerk_psd=None``: :func:`kalman_jerk_psd` of ``cutoff_hz`` (then the
    result does not depend on ``noise``). No prior: the filter starts from the quadratic
    through the first three samples, so the smoother is exact on quadratics everywhere and on
    quintics away from the ends (it is the discrete quintic smoothing spline); the gains are
    the same for every column, computed once until steady. Cost O(S n) (numba).
    """
    arr = _as_float(x, "x")
    rate = _check_rate(rate)
    noise = _check_positive(noise, "noise")
    if jerk_psd is None:
        if cutoff_hz is None:
            raise InputError("needs cutoff_hz or jerk_psd", parameter="cutoff_hz")
        jerk_psd = kalman_jerk_psd(rate, cutoff_hz, noise)
    q = _check_positive(jerk_psd, "jerk_psd")
    S = arr.shape[0]
    if S < 4:
        raise InputError(f"{S} samples are too few for the Kalman smoother (need 4)", parameter="x")
    h = 1.0 / rate
    rho = q * h**5 / noise**2
    K, C, F, n_gain = _rts_gains(rho, max(S - 3, 1))
    y2 = arr.reshape(S, -1)
    offset = y2[0].copy()  # the model is translation invariant: a smaller dynamic range
    xs = _rts_run(np.ascontiguousarray(y2 - offset), K, C, F, n_gain)
    shape = arr.shape
    p = (xs[:, 0, :] + offset).reshape(shape)
    v = (xs[:, 1, :] * rate).reshape(shape)
    a = (xs[:, 2, :] * rate**2).reshape(shape)
    return p, v, a


def derivatives(
    x: FloatArray, rate: float, options: SignalOptions | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Smoothed positions, velocities and accelerations of ``x`` (``(S,)`` or ``(S, n)``) by the
    method of ``options.derivative`` (default :class:`SignalOptions`): ``"savgol"`` low-passes
    (:func:`lowpass`) and differentiates the filtered signal (:func:`differentiate`),
    ``"spline"`` is :func:`spline_derivatives`, ``"kalman"`` :func:`kalman_derivatives`."""
    opts = options if options is not None else SignalOptions()
    if not isinstance(opts, SignalOptions):
        raise InputError(f"must be a SignalOptions, got {type(opts).__name__}", parameter="options")
    rate = _check_rate(rate)
    if opts.derivative == "spline":
        return spline_derivatives(x, rate, opts.cutoff_hz, opts.spline_lambda)
    if opts.derivative == "kalman":
        return kalman_derivatives(x, rate, opts.cutoff_hz, opts.kalman_noise, opts.kalman_jerk_psd)
    arr = _as_float(x, "x")
    xs = _smooth(arr, rate, opts)
    d = {"rate": rate, "window_s": opts.sg_window_s, "polyorder": opts.sg_polyorder}
    return xs, differentiate(xs, order=1, **d), differentiate(xs, order=2, **d)


def effective_cutoff(rate: float, options: SignalOptions) -> float | None:
    """The frequency [Hz] where the smoothing of ``options`` halves the gain (``cutoff_hz`` or
    the one equivalent to ``spline_lambda`` / ``kalman_jerk_psd``); ``None`` without smoothing."""
    if options.derivative == "spline" and options.spline_lambda is not None:
        return (rate / options.spline_lambda) ** 0.25 / (2 * math.pi)
    if options.derivative == "kalman" and options.kalman_jerk_psd is not None:
        return (options.kalman_jerk_psd * rate / options.kalman_noise**2) ** (1 / 6) / (2 * math.pi)
    if options.derivative == "savgol" and options.cutoff_hz is not None and options.cutoff_hz >= rate / 2:
        return None
    return options.cutoff_hz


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
    if opts.derivative != "savgol":
        return _spatial_base_smoother(pos, quat, opts, rate)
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


def _spatial_base_smoother(
    pos: FloatArray, quat: FloatArray, opts: SignalOptions, rate: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`_spatial_base` with the spline / Kalman smoother: positions, quaternion components
    and their first two derivatives from one smoothing pass each, then analytically (with
    ``s = |q|`` of the smoothed, not quite unit quaternion ``q``): ``w = 2 Im(q* q') / s^2``,
    ``w' = 2 Im(q* q'') / s^2 - 2 w (q . q') / s^2``, ``v = (R^T p', w)``,
    ``a = (R^T p'' - w x R^T p', w')``."""
    p, dp, ddp = derivatives(pos, rate, opts)
    q, dq, ddq = derivatives(quat, rate, opts)
    s2 = np.einsum("ij,ij->i", q, q)[:, None]
    conj = q * np.array([-1.0, -1.0, -1.0, 1.0])
    omega = 2.0 * _quat_mul(conj, dq)[:, :3] / s2
    domega = 2.0 * _quat_mul(conj, ddq)[:, :3] / s2 - 2.0 * omega * np.einsum("ij,ij->i", q, dq)[:, None] / s2
    unit = q / np.sqrt(s2)
    v_lin = _quat_rotate_inv(unit, dp)
    a_lin = _quat_rotate_inv(unit, ddp) - np.cross(omega, v_lin)
    return (
        np.concatenate([p, unit], axis=1),
        np.concatenate([v_lin, omega], axis=1),
        np.concatenate([a_lin, domega], axis=1),
    )


# -- IMU ----------------------------------------------------------------------------------------


def _imu_base(
    df: pd.DataFrame,
    model: RobotModel,
    t: FloatArray,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    opts: SignalOptions,
    rate: float,
    fit_rows: np.ndarray | None = None,
) -> str | None:
    """Overwrite the base rows of ``QD`` (angular only) and ``QDD`` (all) from the IMU columns
    (``docs/signals.md`` § IMU; the kinematics in :mod:`castigliano.imu`).

    ``w_b`` (I2, from the raw gyro and the filtered joints) is smoothed with its first
    derivative by the configured filter: the angular rate and acceleration rows. ``a_P`` (I1,
    the filtered orientation) is smoothed, and ``a_O = a_P - (a_P - a_O)`` (I3 / I3'). The base
    linear velocity stays the derivative of the base position (integrating the accelerometer
    would drift with its bias; the position is the reference of ``q``).

    With ``opts.imu_bias`` the gyro and accelerometer biases are first estimated against the
    base's kinematic rate and acceleration (the rows of ``QD``, ``QDD`` on entry, differentiated
    from the base pose) over ``fit_rows`` away from the filters' edge zones, and removed (I5, I6).
    Returns the estimated biases as text (``None``: not estimated).

    Raises:
        LogError: the accelerometer's specific force points down in the world (sign flipped:
            at rest it reads ``+g`` along the up axis), or the gyro disagrees with the
            derivative of the base orientation by a factor > 10 (deg/s) or in sign.
    """
    from castigliano.imu import (
        IMU_COLUMNS,
        base_angular_rate,
        base_linear_rows,
        base_origin_acceleration,
        base_rate_rows,
        base_rate_world,
        bias_summary,
        fit_bias,
        imu_mount,
        imu_vectors,
        imu_world,
        relative_acceleration,
    )

    base = model.base
    S = Q.shape[0]
    mount = imu_mount(model)
    cols = {c: _filled(df, c, t) for c in IMU_COLUMNS[base]}
    f, w = imu_vectors(base, cols)
    ang = slice(2, 3) if base == "planar" else slice(3, 6)
    lin = slice(0, 2) if base == "planar" else slice(0, 3)

    R_wi = imu_world(mount, model, Q)
    a_raw = np.einsum("sij,sj->si", R_wi, f) + np.array([0.0, 0.0, -model.gravity])  # (I1)
    up = a_raw[:, 2] + model.gravity  # (R_wi f)_z: +g on average for an accelerometer the right way up
    if np.median(up) < 0:
        axis = int(np.argmax(np.median(np.abs(f), axis=0)))
        raise LogError(
            f"the accelerometer's specific force points down in the world (median {np.median(up):.4g} m/s^2 along "
            f"+z): sign flipped? An accelerometer at rest reads +{model.gravity:g} m/s^2 along its up axis",
            column=f"imu.acc_{'xyz'[axis]}",
        )

    def smooth0(x: FloatArray) -> FloatArray:  # the positions' low-pass (one pass of the smoother)
        if opts.derivative == "savgol":
            return _smooth(x, rate, opts)
        return differentiate(x, rate, 0, method=opts.derivative, options=opts)

    def in_imu_axes(v: FloatArray) -> FloatArray:
        return np.einsum("sji,sj->si", R_wi, v)

    def in_world(v: FloatArray) -> FloatArray:
        return np.einsum("sij,sj->si", R_wi, v)

    fit = opts.imu_bias
    if fit:
        use = np.ones(S, dtype=bool) if fit_rows is None else np.asarray(fit_rows, dtype=bool).copy()
        half = sg_window(rate, opts.sg_window_s, opts.sg_polyorder, S) // 2
        fc = effective_cutoff(rate, opts)
        if fc is not None and (opts.derivative != "savgol" or fc < rate / 2):
            half = max(half, math.ceil(rate / fc))  # the filters' edge zones (RowFlag.EDGE)
        use[: min(half, S)] = False
        use[max(S - half, 0) :] = False
        w_kin = QD[:, ang].copy()  # the kinematic base rate and acceleration: unbiased references
        a_kin = base_origin_acceleration(base, QDD[:, lin], Q, QD)

    w_rows = base_angular_rate(mount, model, Q, QD, w)
    if fit:  # (I5) gyro: y_g = w_i - R_wi^T w_kin (w_rel cancels)
        b_g, _ = fit_bias(smooth0(in_imu_axes(base_rate_world(base, w_rows - w_kin, Q))), use, rate,
                          opts.imu_bias_time_s)  # fmt: skip
        w_rows = w_rows - base_rate_rows(base, in_world(b_g), Q)
    _check_gyro_gain(w_rows, QD[:, ang], base)
    w_s, dw_s, _ = derivatives(w_rows, rate, opts)
    QD[:, ang], QDD[:, ang] = w_s, dw_s

    a_P = smooth0(a_raw)
    a_O = a_P - relative_acceleration(mount, model, Q, QD, QDD)
    summary = None
    if fit:  # (I6) accelerometer: y_a = R_wi^T (a_O,imu - a_O,kin)
        b_a, _ = fit_bias(in_imu_axes(a_O - a_kin), use, rate, opts.imu_bias_time_s)
        a_O = a_O - smooth0(in_world(b_a))  # = the same filter applied to R_wi (f - b_a) + g
        acc, gyro = bias_summary("accelerometer", b_a, base, "m/s^2"), bias_summary("gyro", b_g, base, "rad/s")
        summary = f"estimated from the base kinematics over {int(use.sum())} rows: {acc}, {gyro}"
    QDD[:, lin] = base_linear_rows(base, a_O, Q, QD)
    return summary


def _check_gyro_gain(w_gyro: FloatArray, w_diff: FloatArray, base: str) -> None:
    """Least-squares gain of the gyro's base rate on the differentiated one; refuse a gain above
    10 (a log in deg/s: 57.3) or below 0 (a flipped axis), when the motion turns enough (rms of
    the differentiated rate above 0.02 rad/s) to tell."""
    for k in range(w_diff.shape[1]):
        d, g = w_diff[:, k], w_gyro[:, k]
        if np.sqrt(np.mean(d**2)) < 0.02:
            continue
        gain = float(d @ g / (d @ d))
        if gain > 10.0 or gain < 0.0:
            axis = "y" if base == "planar" else "xyz"[k]
            why = "in deg/s? multiply by pi/180" if gain > 10.0 else "sign or axis flipped?"
            raise LogError(
                f"the gyro's base rate is {gain:.3g} times the derivative of the base orientation: {why} "
                "(rad/s, right-handed about the IMU axes)",
                column=f"imu.gyro_{axis}",
            )


#: quasi-static rows (:attr:`Signals.quasi_static`): every joint and base velocity below this
#: [rad/s, m/s] and acceleration below the next [rad/s^2, m/s^2], from the positions alone; then the
#: centre of mass accelerates by well under 5 % of g and the contacts carry the weight within 10 %
QUASI_STATIC_SPEED = 0.05
QUASI_STATIC_ACCELERATION = 0.2


def _slow(v: FloatArray, a: FloatArray) -> np.ndarray:
    return (np.abs(v) < QUASI_STATIC_SPEED).all(axis=1) & (np.abs(a) < QUASI_STATIC_ACCELERATION).all(axis=1)


# -- unit consistency -------------------------------------------------------------------------------

#: a measured column whose least-squares gain on the same quantity derived from other columns lies
#: outside ``[1 / UNIT_GAIN_LIMIT, UNIT_GAIN_LIMIT]`` (or is negative) is in the wrong unit or sign:
#: deg for rad gives 57.3, mm for m 1000 (docs/log-format.md, "Units")
UNIT_GAIN_LIMIT = 5.0


def unit_gain(measured: FloatArray, reference: FloatArray) -> float:
    """Least-squares gain ``g`` of ``measured ~ g reference`` (1-D, finite rows)."""
    ok = np.isfinite(measured) & np.isfinite(reference)
    d, x = reference[ok], measured[ok]
    return float(d @ x / (d @ d))


def _check_unit_gain(
    measured: FloatArray,
    reference: FloatArray,
    names: list[str],
    what: str,
    min_rms: float,
    unit: str = "rad",
    *,
    min_corr: float = 0.0,
) -> None:
    """Refuse a column ``measured[:, k]`` whose :func:`unit_gain` on ``reference[:, k]`` is off
    by more than :data:`UNIT_GAIN_LIMIT`, where the reference moves enough to tell (rms above
    ``min_rms``: a standing log cannot tell deg/s from rad/s this way). ``min_corr > 0``: only a
    gain too large, and only when the two correlate by at least ``min_corr`` (a wrong unit of a
    consistent signal, not a log whose kinematics disagree)."""
    for k, name in enumerate(names):
        ref = reference[:, k]
        if not np.isfinite(ref).any() or np.sqrt(np.nanmean(ref**2)) < min_rms:
            continue
        gain = unit_gain(measured[:, k], ref)
        if min_corr > 0:
            ok = np.isfinite(measured[:, k]) & np.isfinite(ref)
            x, d = measured[ok, k], ref[ok]
            corr = float(x @ d / np.sqrt((x @ x) * (d @ d))) if (x @ x) > 0 else 0.0
            if gain <= UNIT_GAIN_LIMIT or corr < min_corr:
                continue
        if not (1.0 / UNIT_GAIN_LIMIT <= gain <= UNIT_GAIN_LIMIT):
            hint = {"rad": "in degrees? multiply by pi/180 (or declare the unit, --units)",
                    "m": "in millimetres? multiply by 1e-3 (or declare the unit, --units)"}[unit]  # fmt: skip
            why = hint if gain > UNIT_GAIN_LIMIT else "sign flipped, wrong column, or a wrong unit?"
            raise LogError(f"is {gain:.4g} times {what}: {why}", column=name)


def _check_stance_consistency(model: RobotModel, J: FloatArray, pitch: FloatArray, C: np.ndarray,
                              base_xz: FloatArray | None) -> None:  # fmt: skip
    """Units of the planar base columns from the stance foot, which holds still on the ground:
    while the lowest foot in contact stays the same, ``pitch + phi_foot(q)`` and
    ``base + R(pitch) r_foot(q)`` stay constant, so the changes of ``base.pitch`` (``base.x``,
    ``base.z``) must follow ``-phi`` (``-R r``) with gain ~1 (deg: 57.3, mm: 1000). Needs soles
    for the pitch (a point foot turns). Without motion (rms below 5 mrad, 2 mm) it cannot tell;
    the ground under the lowest foot must then lie within 10 leg lengths of ``z = 0``."""
    from castigliano.odometry import feet_in_base

    S = J.shape[0]
    if S < 3 or not C.any():
        return
    step = max(1, S // 4000)  # kinematics on at most ~4000 rows
    rows = np.arange(0, S, step)
    feet = feet_in_base(model, J[rows])
    Cr = C[rows]
    world = feet.in_world_axes(pitch[rows])  # (n, k, 2)
    z = np.where(Cr, world[..., 1], np.inf)
    low = np.argmin(z, axis=1)
    has = Cr.any(axis=1)
    # runs of the same lowest foot in contact: deviations from each run's mean
    run_id = np.cumsum(np.concatenate(([True], (low[1:] != low[:-1]) | (has[1:] != has[:-1]))))

    def centred(x: FloatArray) -> FloatArray:
        sums = np.bincount(run_id, weights=x, minlength=run_id.max() + 1)
        counts = np.bincount(run_id, minlength=run_id.max() + 1)
        return (x - (sums / np.maximum(counts, 1))[run_id])[has]

    i = np.arange(rows.size)
    if all(c.sole is not None for c in model.contacts):
        phi = centred(feet.pitch[i, low])
        if np.sqrt(np.mean(phi**2)) > 5e-3:
            _check_unit_gain(centred(pitch[rows])[:, None], -phi[:, None], ["base.pitch"],
                             "the pitch change the stance foot's kinematics imply", 0.0, min_corr=0.8)  # fmt: skip
    if base_xz is None:
        return
    r = world[i, low]  # (n, 2) base to stance foot, world axes
    for k, name in enumerate(("base.x", "base.z")):
        ref = -centred(r[:, k])
        if np.sqrt(np.mean(ref**2)) > 2e-3:
            what = "the base motion the stance foot's kinematics imply"
            _check_unit_gain(centred(base_xz[rows, k])[:, None], ref[:, None], [name], what, 0.0, unit="m",
                             min_corr=0.8)  # fmt: skip
    leg = float(np.median(np.linalg.norm(r[has], axis=1)))
    ground = float(np.median((base_xz[rows, 1] + r[:, 1])[has]))
    if leg > 0 and abs(ground) > 10.0 * leg:
        raise LogError(
            f"puts the ground under the stance foot at z = {ground:.4g} m, {abs(ground) / leg:.3g} leg lengths from 0: "
            "in millimetres? multiply by 1e-3 (or declare the unit, --units base.z=mm)",
            column="base.z",
        )


# -- prepare -------------------------------------------------------------------------------------


def _smooth(x: FloatArray, rate: float, opts: SignalOptions) -> FloatArray:
    """The position pre-filter of ``"savgol"``: the Butterworth low-pass. The ``"spline"`` and
    ``"kalman"`` smoothers act inside :func:`differentiate` (``method=``): ``x`` unchanged, so
    each signal is smoothed once."""
    if opts.derivative != "savgol" or opts.cutoff_hz is None or opts.cutoff_hz >= rate / 2:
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
    anchors: Anchors | None = None,
    carry: OdometryCarry | None = None,
    measurements: bool = True,
) -> Signals:
    """States, contacts and row validity for every row of a log (``docs/signals.md``).

    A log with holes in time (``LogInfo.segments``) is processed segment by segment: every
    filter, derivative and the odometry restart after a hole, each segment's end rows are
    ``EDGE``, and a segment too short to differentiate is ``SHORT_SEGMENT`` (not estimated).
    Isolated outliers (``LogInfo.spikes``) are bridged like NaN gaps (``SPIKE | FILLED``).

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
        anchors: the stance anchors of a base rebuilt from the feet (``Signals.anchors`` of an
            earlier call on the same log), instead of choosing them again.
        carry: the odometry of a window of a longer log, carried over from the rows before it
            (:class:`OdometryCarry`, the chunked pipeline); applies to the first segment.
        measurements: ``False``: leave out the SEA measurements from the motor encoders
            (:data:`SEA_FIELDS` are ``None``; the notes about them are kept), e.g. for the odometry
            fixed point's passes, whose energy estimate does not read them and which do not change them.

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
    if info.spikes:  # isolated outliers: bridged like NaN gaps
        df = df.copy()
        for c, rows in info.spikes.items():
            x = column(df, c).copy()
            x[rows] = np.nan
            df[c] = x
    if len(info.segments) > 1:
        return _prepare_segments(df, model, opts, info, unencoded_positions, anchors, carry, measurements)
    sig = _prepare_one(df, model, opts, info, unencoded_positions, anchors, carry, measurements)
    if info.spikes:
        sig.flags[info.spike_rows] |= np.uint8(RowFlag.SPIKE)
    return sig


def _sub_info(info: LogInfo, a: int, b: int) -> LogInfo:
    """The :class:`LogInfo` of rows ``a:b`` of a log without holes in time."""
    gaps = [(c, s - a, k) for c, s, k in info.gaps if a <= s < b]
    return replace(info, n_rows=b - a, gaps=gaps, gap_rows=info.gap_rows[a:b].copy(), warnings=[],
                   segments=((0, b - a),), spikes={})  # fmt: skip


def _prepare_segments(
    df: pd.DataFrame,
    model: RobotModel,
    opts: SignalOptions,
    info: LogInfo,
    unencoded_positions: FloatArray | None,
    anchors: Anchors | None,
    carry: OdometryCarry | None = None,
    measurements: bool = True,
) -> Signals:
    """:func:`prepare` of each segment between holes in time, put back together (nothing is
    filtered, differentiated or anchored across a hole). Anchors are concatenated per segment
    (a handover row ``h`` of segment ``[a, b)`` is stored as ``a + h``)."""
    S = info.n_rows
    need = max(opts.sg_polyorder + 2, 2 * (sg_window(info.rate, opts.sg_window_s, opts.sg_polyorder) // 2) + 1)
    if unencoded_positions is not None:
        unencoded_positions = _as_float(unencoded_positions, "unencoded_positions")
        if unencoded_positions.ndim != 2 or unencoded_positions.shape[0] != S:
            raise InputError(f"must have {S} rows, got shape {unencoded_positions.shape}",
                             parameter="unencoded_positions")  # fmt: skip
    t = column(df, "time")
    parts: list[tuple[int, int, Signals | None]] = []
    for a, b in info.segments:
        if b - a < need:
            parts.append((a, b, None))
            continue
        sub = df.iloc[a:b].reset_index(drop=True)
        sub.attrs = {}
        sub_anchors = None if anchors is None else anchors.window(a, b)
        qu = None if unencoded_positions is None else unencoded_positions[a:b]
        part_carry = carry if a == 0 else None  # the carried odometry continues the first segment only
        parts.append((a, b, _prepare_one(sub, model, opts, _sub_info(info, a, b), qu, sub_anchors, part_carry,
                                         measurements)))  # fmt: skip
    done = [p for _, _, p in parts if p is not None]
    if not done:
        raise LogError(
            f"every segment between the holes in time is shorter than {need} rows: nothing can be differentiated",
            column="time",
        )
    ref = done[0]
    Q = np.full((S, model.nq), np.nan)
    QD = np.full((S, model.nv), np.nan)
    QDD = np.full((S, model.nv), np.nan)
    C = np.zeros((S, len(model.contacts)), dtype=bool)
    flags = np.zeros(S, dtype=np.uint8)
    valid = np.zeros(S, dtype=bool)
    sea = {  # the SEA measurements, per segment
        name: None if getattr(ref, name) is None else np.full((S, getattr(ref, name).shape[1]), np.nan)
        for name in SEA_FIELDS
    }
    quasi = np.zeros(S, dtype=bool)
    anchor = np.zeros(S, dtype=np.int64)
    position = np.full((S, 2), np.nan)
    hand: list[np.ndarray] = []
    refs: list[np.ndarray] = []
    notes = list(info.warnings)
    short = 0
    for a, b, p in parts:
        if p is None:
            flags[a:b] = np.uint8(RowFlag.SHORT_SEGMENT | RowFlag.EDGE)
            short += b - a
            continue
        Q[a:b], QD[a:b], QDD[a:b], C[a:b] = p.Q, p.QD, p.QDD, p.contacts
        flags[a:b], valid[a:b] = p.flags, p.valid
        if p.quasi_static is not None:
            quasi[a:b] = p.quasi_static
        for name, arr in sea.items():
            if arr is not None and getattr(p, name) is not None:
                arr[a:b] = getattr(p, name)
        if p.anchors is not None:
            anchor[a:b] = p.anchors.anchor
            if p.anchors.position is not None:
                position[a:b] = p.anchors.position
            hand.append(p.anchors.handover_rows + a)
            refs.append(p.anchors.reference_rows + a)
        notes += [n for n in p.notes if n not in notes]
    if short:
        notes.append(f"{short} row(s) in segments shorter than {need} rows between holes in time: not estimated")
    if info.spikes:
        flags[info.spike_rows] |= np.uint8(RowFlag.SPIKE)
    anchors_out = None
    if ref.anchors is not None:
        cat = lambda xs: np.concatenate(xs) if xs else np.empty(0, dtype=np.int64)  # noqa: E731
        anchors_out = Anchors(anchor, cat(hand), cat(refs), position)
    return Signals(t.copy(), Q, QD, QDD, C, valid, flags, ref.rate, dict(ref.sources), notes, info, anchors_out,
                   quasi_static=quasi, **sea)  # fmt: skip


def _measurement_notes(model: RobotModel, info: LogInfo) -> list[str]:
    """The notes :func:`prepare` makes about the SEA measurements of a log, whether it computes them
    or not (``measurements``): the SEAs whose motor encoder is missing when the log has some."""
    motor_cols = info.groups.get("motor_encoders", ())
    missing = [e.joint for e in model.elements if e.encoder and f"motor.{e.joint}" not in motor_cols]
    if not motor_cols or not missing:
        return []
    return [f"motor encoders missing for {', '.join(missing)}: those springs are not measured"]


def _prepare_one(
    df: pd.DataFrame,
    model: RobotModel,
    opts: SignalOptions,
    info: LogInfo,
    unencoded_positions: FloatArray | None,
    anchors: Anchors | None,
    carry: OdometryCarry | None = None,
    measurements: bool = True,
) -> Signals:
    """:func:`prepare` of a log (or segment) without holes in time."""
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
    if opts.derivative == "savgol" and opts.cutoff_hz is not None and opts.cutoff_hz >= rate / 2:
        notes.append(
            f"cutoff {opts.cutoff_hz:g} Hz is not below the Nyquist frequency {rate / 2:g} Hz: low-pass disabled"
        )
    flags = np.zeros(S, dtype=np.uint8)
    flags[info.gap_rows] |= np.uint8(RowFlag.FILLED)
    sources: dict[str, str] = {}
    diff = {
        "rate": rate,
        "window_s": opts.sg_window_s,
        "polyorder": opts.sg_polyorder,
        "method": opts.derivative,
        "options": opts,
    }
    smoother = opts.derivative != "savgol"  # spline / kalman: positions and derivatives in one pass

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
    JD = np.zeros((S, nj))
    JDD = np.zeros((S, nj))
    if cols:
        J[:, cols], JD[:, cols], JDD[:, cols] = derivatives(Jraw[:, cols], rate, opts)
    quasi_static = _slow(JD, JDD)  # from the positions, before any measured column replaces them

    def filtered(x: FloatArray) -> FloatArray:  # the option filter_measured
        return differentiate(x, order=0, **diff) if smoother else _smooth(x, rate, opts)

    if info.has_velocities:
        sources["velocities"] = "measured"
        vel = np.stack([_filled(df, f"qd.{j}", t) for j in schema.encoder_joints], axis=1)
        enc = [schema.joints.index(j) for j in schema.encoder_joints]
        _check_unit_gain(vel, JD[:, enc], [f"qd.{j}" for j in schema.encoder_joints], "the derivative of q", 0.05)
        JD[:, enc] = filtered(vel) if opts.filter_measured else vel
        if not info.has_accelerations:
            JDD[:, enc] = differentiate(_smooth(vel, rate, opts), order=1, **diff)
    else:
        sources["velocities"] = "differentiated"
    if info.has_accelerations:
        sources["accelerations"] = "measured"
        acc = np.stack([_filled(df, f"qdd.{j}", t) for j in schema.encoder_joints], axis=1)
        enc = [schema.joints.index(j) for j in schema.encoder_joints]
        _check_unit_gain(acc, JDD[:, enc], [f"qdd.{j}" for j in schema.encoder_joints], "the 2nd derivative of q", 0.5)
        JDD[:, enc] = filtered(acc) if opts.filter_measured else acc
    else:
        sources["accelerations"] = "differentiated"

    # contacts (need the base orientation only)
    if model.base == "planar":
        pitch = _smooth(_filled(df, "base.pitch", t), rate, opts)  # spline / kalman: raw (smoothed below)
        base_pose = np.zeros((S, 3))
        base_pose[:, 2] = differentiate(pitch, order=0, **diff) if smoother else pitch  # (for the contacts)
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

    if model.base == "planar":
        xz_log = (np.stack([_filled(df, "base.x", t), _filled(df, "base.z", t)], axis=1)
                  if info.has_base_position else None)  # fmt: skip
        _check_stance_consistency(model, J, base_pose[:, 2], C, None if xz_log is None else _smooth(xz_log, rate, opts))

    if smoother and model.base == "planar":
        base_pose[:, 2] = pitch  # the raw pitch: smoothed once, with its derivatives, below

    # planar base position
    if model.base == "planar":
        if info.has_base_position:
            sources["base"] = "log"
            xz = np.stack([_filled(df, "base.x", t), _filled(df, "base.z", t)], axis=1)
            base_pose[:, :2] = _smooth(xz, rate, opts)
        else:
            sources["base"] = "stance"
            fuse = opts.pitch_crossover_hz
            if fuse is not None and fuse >= rate / 2:
                fuse = None
                notes.append(f"pitch crossover {opts.pitch_crossover_hz:g} Hz is not below Nyquist: IMU pitch alone")
            if fuse is not None and any(c.sole is None for c in model.contacts):
                fuse = None  # a point foot turns freely: its kinematics say nothing of the base pitch
                notes.append("pitch from the IMU alone: the stance-kinematics pitch needs a sole on every contact")
            base_pose, anchors = base_and_anchors(
                model, J, pitch, C, rate=rate, pitch_crossover_hz=fuse, filter_order=opts.filter_order,
                anchors=anchors,
                anchor_position=None if carry is None else (carry.row, carry.position),
                known_anchors=None if carry is None else carry.known,
            )  # fmt: skip
            if fuse is not None:
                sources["pitch"] = f"imu below {fuse:g} Hz, stance kinematics above"
        base_v = differentiate(base_pose, order=1, **diff)
        base_a = differentiate(base_pose, order=2, **diff)

    if smoother and model.base == "planar":  # base positions smoothed once, by the same smoother
        base_pose = differentiate(base_pose, order=0, **diff)
    quasi_static &= _slow(base_v, base_a)
    Q = configurations(model, base_pose, J)
    nb = model.n_base
    QD = np.empty((S, model.nv))
    QDD = np.empty((S, model.nv))
    QD[:, :nb], QDD[:, :nb] = base_v, base_a
    for i in range(nj):
        iv = model.pin.joints[i + 2].idx_v
        QD[:, iv], QDD[:, iv] = JD[:, i], JDD[:, i]
    if info.has_imu and opts.use_imu:
        bias = _imu_base(df, model, t, Q, QD, QDD, opts, rate, C.any(axis=1) & ~info.gap_rows)
        sources["base_acceleration"] = "imu"
        sources["imu_bias"] = "not estimated (imu_bias=False)" if bias is None else bias
        if bias is not None:
            notes.append(f"IMU biases {bias}")
    else:
        sources["base_acceleration"] = "differentiated"
        if info.has_imu:
            notes.append("IMU columns ignored (use_imu=False): base accelerations differentiated from the base pose")

    no_contact = ~C.any(axis=1)
    flags[no_contact] |= np.uint8(RowFlag.NO_CONTACT)
    half = sg_window(rate, opts.sg_window_s, opts.sg_polyorder, S) // 2
    fc = effective_cutoff(rate, opts)
    if fc is not None and (smoother or fc < rate / 2):
        half = max(half, math.ceil(rate / fc))  # the filter's edge transient: ~1/cutoff s
    half = min(half, S)
    if half:
        flags[:half] |= np.uint8(RowFlag.EDGE)
        flags[-half:] |= np.uint8(RowFlag.EDGE)
    if no_contact.any():
        notes.append(f"{int(no_contact.sum())} row(s) without contact (first: row {int(np.argmax(no_contact))})")
    valid = (flags & np.uint8(RowFlag.FILLED | RowFlag.NO_CONTACT)) == 0
    anchors = anchors if sources.get("base") == "stance" else None
    measured = measured_rate = full_band = full_band_rate = None
    motor_cols = info.groups.get("motor_encoders", ()) if measurements else ()
    if motor_cols:
        measured = np.full((S, len(model.elements)), np.nan)
        measured_rate = np.full((S, len(model.elements)), np.nan)
        ks = [
            k for k, e in enumerate(model.elements) if f"motor.{e.joint}" in motor_cols and f"q.{e.joint}" in df.columns
        ]
        if ks:
            raw = np.column_stack(
                [
                    _filled(df, f"motor.{model.elements[k].joint}", t) - _filled(df, f"q.{model.elements[k].joint}", t)
                    for k in ks
                ]
            )
            # one bandwidth with the positions: the same smoother and derivative filter
            measured[:, ks], measured_rate[:, ks], _ = derivatives(raw, rate, opts)
            full_band = np.full((S, len(model.elements)), np.nan)
            full_band_rate = np.full((S, len(model.elements)), np.nan)
            full_band[:, ks] = raw
            # the dampers' load at full bandwidth: a short quadratic Savitzky-Golay derivative
            # (FULL_BAND_RATE_WINDOW_S; quantization noise ~1e-3 rad/s at 1 kHz)
            full_band_rate[:, ks] = differentiate(raw, rate, 1, FULL_BAND_RATE_WINDOW_S, 2)
    notes += _measurement_notes(model, info)  # with or without the measurements themselves
    return Signals(
        t.copy(),
        Q,
        QD,
        QDD,
        C,
        valid,
        flags,
        rate,
        sources,
        notes,
        info,
        anchors,
        measured,
        measured_rate,
        full_band,
        full_band_rate,
        quasi_static,
    )


__all__ = [
    "DERIVATIVES",
    "RowFlag",
    "SignalOptions",
    "Signals",
    "base_from_stance",
    "configurations",
    "derivatives",
    "detect_contacts",
    "differentiate",
    "effective_cutoff",
    "kalman_derivatives",
    "kalman_jerk_psd",
    "lowpass",
    "prepare",
    "sg_window",
    "sole_positions",
    "spline_derivatives",
    "spline_lambda",
]

"""C3D force plates in, aligned with the robot's log (docs/lab-data.md).

A gait lab records its force plates in a C3D file, on its own clock. This module

1. reads the plates (:func:`read_plates`, with ``ezc3d``): the ``FORCE_PLATFORM`` parameters
   (``USED``, ``TYPE`` 2 or 4, ``CORNERS``, ``ORIGIN``, ``CHANNEL``, ``CAL_MATRIX``), the analog
   channels as ezc3d scales them (``ANALOG:SCALE``, ``OFFSET``, ``GEN_SCALE``) and the units
   (``POINT:UNITS``, ``ANALOG:UNITS``) give, per plate, the ground reaction wrench at the plate's
   origin in lab axes, the centre of pressure and the free moment (:class:`PlateRecording`), after
   the ``FORCE_PLATFORM:ZERO`` baseline (each channel's mean over the unloaded frames it names);
2. moves each plate into the robot's world frame by a declared pose (:func:`read_plate_setup`, a
   small TOML file: per plate its contact and the rotation/translation lab -> world);
3. finds the time offset between the two clocks by cross-correlating the plates' total vertical
   force with the robot's (:func:`align`: sub-sample peak, confidence, refusal when weak);
4. writes each plate's wrench at the robot's contact point as the estimate table's
   ``meas.<contact>.<component>`` columns (:func:`attach_plates`), so that
   ``castigliano validate`` scores the estimates against the lab plates.

Frames and signs: docs/conventions.md (world: REP-103, x forward, y left, z up). The formulas and
the C3D conventions used are written out in docs/lab-data.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomllib

from castigliano.errors import AlignmentError, InputError, LogError, MissingExtraError

__all__ = [
    "Alignment",
    "C3DPlates",
    "PlateInWorld",
    "PlatePose",
    "PlateRecording",
    "PlateSetup",
    "PlatesRun",
    "align",
    "attach_plates",
    "attach_plates_file",
    "read_plate_setup",
    "read_plates",
]

#: [N] a plate's centre of pressure and free moment are NaN below this normal force (lab practice:
#: the CoP of a plate carrying a few newtons of noise is meaningless)
MIN_NORMAL_FORCE = 10.0
#: [N] the reference CoPs ``meas.<contact>.cop_x`` of the estimate table: as the pipeline's
#: (:func:`castigliano.pipeline.reference_cops`)
TABLE_MIN_NORMAL_FORCE = 1.0
#: the load convention of the plate channels: ``applied`` = the load the subject applies *on* the
#: plate (the C3D convention, AMTI, Kistler, Bertec), ``reaction`` = the plate's reaction on the subject
LOADS = ("applied", "reaction")
#: the alignment trims this many periods of its cutoff at both ends of each low-passed signal (the
#: filter's edge transient; a 2nd-order Butterworth's impulse response is below 1e-3 after 2 periods)
EDGE_PERIODS = 3.0
#: the alignment's ambiguity test counts an unexplained variance 1 - rho² below this as this (two
#: near-perfect fits, e.g. of a noise-free periodic signal, are ambiguous, not told apart by rounding)
UNEXPLAINED_FLOOR = 1e-4
#: [s] the drift check (an offset per half of the overlap) needs this much overlap
DRIFT_MIN_S = 10.0
#: the registration uses the rows where a plate carries more than this fraction of its peak load
REGISTER_LOAD = 0.2
#: alignment signals: the summed vertical force of the plated contacts, or each contact's
SIGNALS = ("total", "contacts")
#: methods preferred as the alignment reference when ``reference="auto"`` (any method has the same
#: total vertical force: it is fixed by the base equations, not by the split)
REFERENCE_ORDER = ("fused", "energy", "energy_linear", "energy_exact", "nlp", "pinv")

_LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_FORCE_UNITS = {"n": 1.0, "kn": 1e3}
_MOMENT_UNITS = {"nm": 1.0, "ncm": 1e-2, "nmm": 1e-3, "knm": 1e3, "mn": 1.0, "mmn": 1e-3}


def _import_ezc3d() -> Any:
    try:
        import ezc3d
    except ImportError as exc:
        raise MissingExtraError("ezc3d", "c3d") from exc
    return ezc3d


# -- reading the plates -----------------------------------------------------------------------


@dataclass(frozen=True)
class PlateRecording:
    """One force plate of a C3D file, in the lab frame of the file and on its clock.

    The wrench is the **ground reaction on the subject** (the opposite of the load the C3D
    channels measure, unless read with ``load="reaction"``), in lab axes, SI units.

    Attributes:
        index: the plate's number in ``FORCE_PLATFORM`` (from 1).
        type: its ``FORCE_PLATFORM:TYPE`` (2: six channels Fx..Mz; 4: the same through ``CAL_MATRIX``).
        time: ``(S,)`` [s] sample times on the C3D clock (analog rate).
        force_in_lab: ``(S, 3)`` [N] reaction force.
        moment_at_origin: ``(S, 3)`` [N m] reaction moment about :attr:`origin_in_lab` (the plate's
            transducer origin), lab axes.
        origin_in_lab: ``(3,)`` [m] the plate's origin: ``centre_in_lab - R ORIGIN``.
        centre_in_lab: ``(3,)`` [m] the centre of the working surface (mean of the corners).
        corners_in_lab: ``(4, 3)`` [m] the ``CORNERS``.
        rotation_lab_plate: ``(3, 3)`` plate axes in the lab (columns x, y, z; z into the plate).
        normal_in_lab: ``(3,)`` unit normal out of the working surface (``-z`` of the plate).
        cop: ``(S, 3)`` [m] centre of pressure on the working surface, lab frame; NaN where the
            normal force is below ``min_normal_force``.
        free_moment: ``(S,)`` [N m] the reaction moment at the CoP about :attr:`normal_in_lab`.
        min_normal_force: [N] the CoP threshold used.
        baseline_force_in_lab: ``(3,)`` [N] the reaction force the ``FORCE_PLATFORM:ZERO`` baseline
            subtracted from :attr:`force_in_lab` (zeros when none was).
        baseline_moment_at_origin: ``(3,)`` [N m] the same for :attr:`moment_at_origin`.
    """

    index: int
    type: int
    time: np.ndarray
    force_in_lab: np.ndarray
    moment_at_origin: np.ndarray
    origin_in_lab: np.ndarray
    centre_in_lab: np.ndarray
    corners_in_lab: np.ndarray
    rotation_lab_plate: np.ndarray
    normal_in_lab: np.ndarray
    cop: np.ndarray
    free_moment: np.ndarray
    min_normal_force: float = MIN_NORMAL_FORCE
    baseline_force_in_lab: np.ndarray = field(default_factory=lambda: np.zeros(3))
    baseline_moment_at_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def rate(self) -> float:
        """[Hz] the sample rate."""
        return float(1.0 / np.median(np.diff(self.time))) if self.time.size > 1 else float("nan")

    def moment_about(self, point_in_lab: Any) -> np.ndarray:
        """``(S, 3)`` [N m] the reaction moment about ``point_in_lab`` ((3,) or (S, 3) [m]):
        ``M_P = M_O + (O - P) x F``."""
        p = np.asarray(point_in_lab, dtype=float)
        return self.moment_at_origin + np.cross(self.origin_in_lab - p, self.force_in_lab)

    def in_world(self, pose: PlatePose) -> PlateInWorld:
        """This plate in the robot's world frame: ``x_world = R x_lab + t`` for points, ``R v`` for
        forces and moments (about the transformed points); the free moment is invariant."""
        R, t = pose.rotation_world_lab, pose.translation_world_lab
        return PlateInWorld(
            index=self.index,
            contact=pose.contact,
            time=self.time,
            force_in_world=self.force_in_lab @ R.T,
            moment_at_origin=self.moment_at_origin @ R.T,
            origin_in_world=R @ self.origin_in_lab + t,
            centre_in_world=R @ self.centre_in_lab + t,
            normal_in_world=R @ self.normal_in_lab,
            cop_in_world=self.cop @ R.T + t,
            free_moment=self.free_moment,
        )


@dataclass(frozen=True)
class PlateInWorld:
    """A :class:`PlateRecording` in the robot's world frame (still on the C3D clock)."""

    index: int
    contact: str
    time: np.ndarray  #: (S,) [s] C3D clock
    force_in_world: np.ndarray  #: (S, 3) [N] ground reaction on the subject
    moment_at_origin: np.ndarray  #: (S, 3) [N m] about origin_in_world, world axes
    origin_in_world: np.ndarray  #: (3,) [m]
    centre_in_world: np.ndarray  #: (3,) [m] centre of the working surface
    normal_in_world: np.ndarray  #: (3,) unit normal out of the working surface
    cop_in_world: np.ndarray  #: (S, 3) [m]
    free_moment: np.ndarray  #: (S,) [N m]


@dataclass(frozen=True)
class C3DPlates:
    """The force plates of one C3D file (:func:`read_plates`)."""

    path: str
    analog_rate: float  #: [Hz]
    point_rate: float  #: [Hz]
    point_units: str  #: POINT:UNITS as used (``mm``, ``m``, ``cm``)
    plates: tuple[PlateRecording, ...]
    notes: tuple[str, ...] = ()
    #: the point frames (1-based, inclusive) whose channel means were subtracted
    #: (``FORCE_PLATFORM:ZERO``); None: no baseline was subtracted
    zero_frames: tuple[int, int] | None = None

    @property
    def time(self) -> np.ndarray:
        """(S,) [s] the analog sample times on the C3D clock."""
        return self.plates[0].time

    def plate(self, index: int) -> PlateRecording:
        """The plate numbered ``index`` (from 1)."""
        for p in self.plates:
            if p.index == index:
                return p
        raise InputError(
            f"{self.path}: no force plate {index}; the file has {len(self.plates)} (FORCE_PLATFORM:USED)",
            parameter="index",
        )


def read_plates(
    path: str | Path,
    *,
    load: str = "applied",
    moment_unit: str | None = None,
    min_normal_force: float = MIN_NORMAL_FORCE,
    zero: bool = True,
) -> C3DPlates:
    """Read every force plate of a C3D file into the ground reaction wrench, CoP and free moment.

    Per plate ``i`` (``FORCE_PLATFORM`` parameters; docs/lab-data.md for the conventions):

    * plate axes from ``CORNERS`` (lab, ``POINT:UNITS``): ``x = c1 - c2``, ``y = c1 - c4``,
      ``z = x × y`` (into the plate), ``y = z × x``, normalized: ``R_lab_plate = [x y z]``;
    * channels ``CHANNEL(1..6, i)`` as ezc3d gives them (``ANALOG:SCALE/OFFSET/GEN_SCALE``
      applied): ``(Fx, Fy, Fz, Mx, My, Mz)`` of the load on the plate about its origin, plate axes;
      TYPE 4 multiplies them by ``CAL_MATRIX(:, :, i)`` first;
    * units: forces N (``ANALOG:UNITS`` ``N`` or ``kN``), moments from ``ANALOG:UNITS`` (``Nmm``,
      ``N.mm``, ``Nm``...) for TYPE 2, N·``POINT:UNITS`` for TYPE 4 (the calibration matrix's
      convention) or when the units are not given; ``moment_unit`` overrides them;
    * ``ORIGIN(:, i)`` is the vector from the plate's origin to the centre ``C`` of its working
      surface, plate axes; stored with a positive z (the other sign convention in use) it is
      negated, as ezc3d, BTK and Visual3D do: ``O = C - R ORIGIN``;
    * reaction ``F = -R F_plate``, ``M_O = -R M_plate`` (``load="applied"``; ``"reaction"``: no
      sign change); CoP ``P = C + n × M_C / (n·F)`` with ``M_C = M_O + (O - C) × F`` and ``n = -z``
      the normal out of the surface; free moment ``T = (M_C - (P - C) × F)·n``; the CoP and ``T``
      are NaN where ``n·F < min_normal_force``.

    Baseline (``zero=True``, docs/lab-data.md): ``FORCE_PLATFORM:ZERO = (a, b)`` names the point
    frames (1-based, from the file's first frame; ``a = 0`` read as 1) over which the plates are
    unloaded: each plate channel's mean over the analog samples ``(a-1) r .. b r - 1`` (``r`` analog
    samples per point frame) is subtracted before the calibration matrix; ``(0, 0)`` or no ``ZERO``:
    none. A range outside the file, ``a > b``, negative or not two values is refused (``zero=False``
    reads the channels as stored), and so is a baseline that looked like a load (its normal
    reaction above ``min_normal_force``) after which the plate pulls on the subject (the plate was
    loaded during those frames). What was removed is said per plate in the notes.

    A loaded plate whose reaction points into its surface is refused (the wrong ``load`` convention, or corners in the
    other order). Raises :class:`InputError` naming the parameter (``FORCE_PLATFORM:CHANNEL``...),
    or :class:`MissingExtraError` without ezc3d.
    """
    if load not in LOADS:
        raise InputError(f"load must be one of {', '.join(LOADS)}, got {load!r}", parameter="load")
    if not (isinstance(min_normal_force, (int, float)) and math.isfinite(min_normal_force) and min_normal_force > 0):
        raise InputError(f"must be a positive number [N], got {min_normal_force!r}", parameter="min_normal_force")
    moment_factor = None if moment_unit is None else _unit_factor(moment_unit, _MOMENT_UNITS, "moment_unit", "")
    ezc3d = _import_ezc3d()
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise InputError(f"{where}: {'no such file' if not p.exists() else 'not a file'}", parameter="c3d")
    try:
        c = ezc3d.c3d(where)
    except Exception as exc:  # ezc3d raises RuntimeError / IOError with its own message
        raise InputError(f"{where}: not a readable C3D file ({type(exc).__name__}: {exc})", parameter="c3d") from exc
    params = c["parameters"]
    notes: list[str] = []

    if "FORCE_PLATFORM" not in params:
        raise InputError(f"{where}: no force plates (no FORCE_PLATFORM group)", parameter="FORCE_PLATFORM:USED")
    used_v = _values(params, "FORCE_PLATFORM", "USED", where)
    used = int(used_v[0]) if used_v.size else 0
    if used < 1:
        raise InputError(f"{where}: no force plates (FORCE_PLATFORM:USED = {used})", parameter="FORCE_PLATFORM:USED")
    types = _values(params, "FORCE_PLATFORM", "TYPE", where, need=used, per="one per plate").astype(int)
    corners_all = _values(params, "FORCE_PLATFORM", "CORNERS", where, need=12 * used, per="4 corners x 3 per plate")
    origin_all = _values(params, "FORCE_PLATFORM", "ORIGIN", where, need=3 * used, per="3 per plate")
    ch_param = params["FORCE_PLATFORM"].get("CHANNEL")
    if ch_param is None:
        raise InputError(f"{where}: missing parameter FORCE_PLATFORM:CHANNEL", parameter="FORCE_PLATFORM:CHANNEL")
    ch_val = np.asarray(ch_param["value"])
    ch_rows = int(ch_val.shape[0]) if ch_val.ndim >= 1 and ch_val.size else 0
    if ch_rows < 6 or ch_val.size < ch_rows * used:
        raise InputError(
            f"{where}: FORCE_PLATFORM:CHANNEL has shape {ch_val.shape}; {used} plates need (6, {used})",
            parameter="FORCE_PLATFORM:CHANNEL",
        )
    channels_all = ch_val.ravel(order="F").astype(int)

    analogs = np.asarray(c["data"]["analogs"], dtype=float)
    if analogs.ndim != 3 or analogs.shape[2] < 2:
        raise InputError(f"{where}: no analog data (shape {analogs.shape})", parameter="ANALOG")
    analogs = analogs[0]
    n_analog, S = analogs.shape
    header = c["header"]
    point_rate = float(header["points"]["frame_rate"])
    rate_v = _values(params, "ANALOG", "RATE", where, required=False)
    analog_rate = float(rate_v[0]) if rate_v.size and float(rate_v[0]) > 0 else float(header["analogs"]["frame_rate"])
    if not (math.isfinite(analog_rate) and analog_rate > 0):
        raise InputError(f"{where}: no analog rate (ANALOG:RATE, header)", parameter="ANALOG:RATE")
    first = int(header["points"]["first_frame"])
    t0 = first / point_rate if point_rate > 0 else 0.0
    time = t0 + np.arange(S) / analog_rate
    analog_units = [str(u).strip() for u in _strings(params, "ANALOG", "UNITS")]
    points = np.asarray(c["data"]["points"])
    n_frames = int(points.shape[2]) if points.ndim == 3 and points.shape[2] > 0 else 0
    if n_frames == 0 and point_rate > 0:
        n_frames = round(S * point_rate / analog_rate)
    zero_frames, zero_samples = _zero_range(params, n_frames, S, where, zero, notes)

    unit_text = next(iter(_strings(params, "POINT", "UNITS")), "").strip()
    corners_raw = corners_all[: 12 * used].reshape(used, 4, 3)
    length = _point_units(unit_text, corners_raw, where, notes)
    unit_text = unit_text if unit_text in _LENGTH_UNITS else {1.0: "m", 1e-2: "cm", 1e-3: "mm"}[length]

    cal_param = params["FORCE_PLATFORM"].get("CAL_MATRIX")
    plates = []
    for i in range(used):
        idx, kind = i + 1, int(types[i])
        if kind not in (2, 4):
            raise InputError(
                f"{where}: force plate {idx} has TYPE {kind}; castigliano reads TYPE 2 and 4 (six channels "
                "Fx Fy Fz Mx My Mz, TYPE 4 through CAL_MATRIX)",
                parameter="FORCE_PLATFORM:TYPE",
            )
        chans = channels_all[i * ch_rows : i * ch_rows + 6]
        bad = [int(k) for k in chans if not 1 <= k <= n_analog]
        if bad:
            raise InputError(
                f"{where}: force plate {idx} names analog channel {bad[0]}; the file has {n_analog} (from 1)",
                parameter="FORCE_PLATFORM:CHANNEL",
            )
        raw = analogs[chans - 1]  # (6, S)
        finite = np.isfinite(raw)
        if not finite.all():
            k, s = np.argwhere(~finite)[0]
            raise InputError(
                f"{where}: force plate {idx}: analog channel {chans[k]} is not finite at sample {s}",
                parameter="ANALOG",
            )
        base = np.zeros(6)
        if zero_samples is not None:
            base = raw[:, zero_samples[0] : zero_samples[1]].mean(axis=1)
            raw = raw - base[:, None]
        if kind == 4:
            cal = _cal_matrix(cal_param, i, where)
            raw = cal @ raw
            base = cal @ base
        f_unit, m_unit = _channel_units(kind, chans, analog_units, length, unit_text, where, idx, notes)
        if moment_factor is not None:
            m_unit = moment_factor
        corners = corners_raw[i] * length
        plates.append(
            _plate(idx, kind, time, raw[:3].T * f_unit, raw[3:].T * m_unit, corners,
                   origin_all[3 * i : 3 * i + 3] * length, load, min_normal_force, where, notes,
                   baseline=(base[:3] * f_unit, base[3:] * m_unit), zero_frames=zero_frames)
        )  # fmt: skip
    return C3DPlates(
        path=where,
        analog_rate=analog_rate,
        point_rate=point_rate,
        point_units=unit_text,
        plates=tuple(plates),
        notes=tuple(notes),
        zero_frames=zero_frames,
    )


def _zero_range(
    params: Any, n_frames: int, n_samples: int, where: str, apply: bool, notes: list[str]
) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    """``FORCE_PLATFORM:ZERO`` as the point frames ``(a, b)`` (1-based, inclusive) and the analog
    samples ``[i0, i1)`` to average, or ``(None, None)`` when no baseline is to be subtracted (said in
    ``notes``). c3d.org: ``(0, 0)``: no correction; ``(0, b)`` means ``(1, b)``; ``(a, 0)``, the
    placeholder BTK and ezc3d write: no correction."""
    g = params["FORCE_PLATFORM"]
    if "ZERO" not in g:
        notes.append("no FORCE_PLATFORM:ZERO: no baseline subtracted (the channels are used as stored)")
        return None, None
    v = np.asarray(g["ZERO"]["value"]).ravel(order="F")
    if not apply:
        notes.append(f"FORCE_PLATFORM:ZERO = {tuple(v.tolist())} not applied (zero=False): the channels are used as "
                     "stored")  # fmt: skip
        return None, None
    try:
        vals = [float(x) for x in v]
    except (TypeError, ValueError):
        vals = []
    if len(vals) != 2 or not all(math.isfinite(x) and x == int(x) for x in vals):
        raise InputError(f"{where}: FORCE_PLATFORM:ZERO must be two integer frame numbers, got {v.tolist()!r} "
                         "(zero=False / --no-zero reads the channels as stored)",
                         parameter="FORCE_PLATFORM:ZERO")  # fmt: skip
    a, b = int(vals[0]), int(vals[1])
    if a == 0 and b == 0:
        notes.append("FORCE_PLATFORM:ZERO = (0, 0): no baseline subtracted (the file says none)")
        return None, None
    if b == 0 and a >= 0:  # BTK's and ezc3d's placeholder when they create the group: no range
        notes.append(f"FORCE_PLATFORM:ZERO = ({a}, 0) ends at frame 0 (the placeholder BTK and ezc3d write): "
                     "no baseline subtracted")  # fmt: skip
        return None, None
    start = 1 if a == 0 else a
    if start < 0 or b < 1 or start > b or b > n_frames:
        why = ("negative" if min(a, b) < 0 else f"starts after it ends ({start} > {b})" if start > b
               else f"ends after the file's last frame ({n_frames})" if b > n_frames else "empty")  # fmt: skip
        raise InputError(f"{where}: FORCE_PLATFORM:ZERO = ({a}, {b}) is not a range of the file's point frames "
                         f"1..{n_frames}: {why} (zero=False / --no-zero reads the channels as stored)",
                         parameter="FORCE_PLATFORM:ZERO")  # fmt: skip
    per = n_samples // n_frames
    return (start, b), ((start - 1) * per, b * per)


def _plate(
    idx: int,
    kind: int,
    time: np.ndarray,
    force_plate: np.ndarray,
    moment_plate: np.ndarray,
    corners: np.ndarray,
    origin: np.ndarray,
    load: str,
    min_normal_force: float,
    where: str,
    notes: list[str],
    *,
    baseline: tuple[np.ndarray, np.ndarray] | None = None,
    zero_frames: tuple[int, int] | None = None,
) -> PlateRecording:
    x = corners[0] - corners[1]
    y = corners[0] - corners[3]
    z = np.cross(x, y)
    if min(np.linalg.norm(x), np.linalg.norm(y), np.linalg.norm(z)) < 1e-9:
        raise InputError(f"{where}: force plate {idx}: its CORNERS are degenerate", parameter="FORCE_PLATFORM:CORNERS")
    y = np.cross(z, x)
    R = np.column_stack([v / np.linalg.norm(v) for v in (x, y, z)])
    origin = np.asarray(origin, dtype=float).copy()
    if origin[2] > 0:
        origin = -origin
        notes.append(f"force plate {idx}: ORIGIN stored with z > 0: negated (the vector from the plate's origin to "
                     "its surface centre has z <= 0 in plate axes)")  # fmt: skip
    centre = corners.mean(axis=0)
    O = centre - R @ origin
    sign = -1.0 if load == "applied" else 1.0
    F = sign * force_plate @ R.T
    M_O = sign * moment_plate @ R.T
    n = -R[:, 2]
    M_C = M_O + np.cross(O - centre, F)
    fn = F @ n
    base_F = np.zeros(3) if baseline is None else sign * R @ baseline[0]
    base_M = np.zeros(3) if baseline is None else sign * R @ baseline[1]
    if zero_frames is not None:
        pulls = fn < -min_normal_force
        if base_F @ n > min_normal_force and pulls.sum() >= max(10, 0.01 * len(fn)):
            raise InputError(
                f"{where}: force plate {idx}: the FORCE_PLATFORM:ZERO baseline (frames {zero_frames[0]}-"
                f"{zero_frames[1]}) carries a load of {base_F @ n:.1f} N, and once it is subtracted the plate pulls "
                f"on {100 * pulls.mean():.0f} % of the samples (down to {fn.min():.1f} N): the plate was loaded "
                "during those frames; read with zero=False (--no-zero) or fix FORCE_PLATFORM:ZERO",
                parameter="FORCE_PLATFORM:ZERO",
            )
        notes.append(f"force plate {idx}: baseline of FORCE_PLATFORM:ZERO frames {zero_frames[0]}-{zero_frames[1]} "
                     f"subtracted: force ({', '.join(f'{v:+.2f}' for v in base_F)}) N, |F| {np.linalg.norm(base_F):.2f}"
                     f" N, moment ({', '.join(f'{v:+.3f}' for v in base_M)}) N m (reaction, lab axes)")  # fmt: skip
    loaded = fn >= min_normal_force
    strong = np.linalg.norm(F, axis=1) >= min_normal_force
    if strong.sum() >= max(10, 0.01 * len(fn)) and np.median(fn[strong]) < 0:
        raise InputError(
            f"{where}: force plate {idx}: its reaction points into its surface on most loaded samples "
            f"(median normal force {np.median(fn[strong]):.1f} N): the channels hold the reaction, not the load "
            "applied on the plate (read with load='reaction'), or the CORNERS are in the other order",
            parameter="load",
        )
    safe = np.where(loaded, fn, 1.0)
    d = np.cross(n, M_C) / safe[:, None]
    cop = np.where(loaded[:, None], centre + d, np.nan)
    free = np.where(loaded, (M_C - np.cross(d, F)) @ n, np.nan)
    return PlateRecording(
        index=idx,
        type=kind,
        time=time,
        force_in_lab=F,
        moment_at_origin=M_O,
        origin_in_lab=O,
        centre_in_lab=centre,
        corners_in_lab=corners,
        rotation_lab_plate=R,
        normal_in_lab=n,
        cop=cop,
        free_moment=free,
        min_normal_force=float(min_normal_force),
        baseline_force_in_lab=base_F,
        baseline_moment_at_origin=base_M,
    )


def _values(
    params: Any, group: str, name: str, where: str, *, need: int = 1, per: str = "", required: bool = True
) -> np.ndarray:
    """A numeric parameter's values, flattened in the C3D (Fortran) order."""
    g = params[group] if group in params else {}
    if name not in g:
        if not required:
            return np.zeros(0)
        raise InputError(f"{where}: missing parameter {group}:{name}", parameter=f"{group}:{name}")
    v = np.asarray(g[name]["value"])
    try:
        flat = v.ravel(order="F").astype(float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {group}:{name} is not numeric ({v!r})", parameter=f"{group}:{name}") from exc
    if required and flat.size < need:
        what = "is empty" if flat.size == 0 else f"has {flat.size} values"
        raise InputError(
            f"{where}: {group}:{name} {what}, needs {need}" + (f" ({per})" if per else ""),
            parameter=f"{group}:{name}",
        )
    return flat


def _strings(params: Any, group: str, name: str) -> list[str]:
    if group not in params or name not in params[group]:
        return []
    v = params[group][name]["value"]
    return [str(s) for s in v] if isinstance(v, (list, tuple)) else []


def _unit_factor(text: str, table: Mapping[str, float], parameter: str, where: str) -> float:
    key = text.strip().lower()
    for ch in " .*·-_":
        key = key.replace(ch, "")
    if key not in table:
        raise InputError(f"{where + ': ' if where else ''}unknown unit {text!r} ({', '.join(table)})",
                         parameter=parameter)  # fmt: skip
    return table[key]


def _point_units(text: str, corners: np.ndarray, where: str, notes: list[str]) -> float:
    """The length factor to m of POINT:UNITS, checked against the plates' size (0.05 m to 5 m wide)."""
    widths = np.linalg.norm(corners[:, 0] - corners[:, 1], axis=1)
    widest = float(widths.max())
    if text:
        if text not in _LENGTH_UNITS:
            raise InputError(f"{where}: unknown POINT:UNITS {text!r} (m, cm, mm)", parameter="POINT:UNITS")
        f = _LENGTH_UNITS[text]
        if not 0.05 <= widest * f <= 5.0:
            raise InputError(
                f"{where}: POINT:UNITS says {text}, but then a force plate would be {widest * f:.4g} m wide",
                parameter="POINT:UNITS",
            )
        return f
    for unit in ("m", "mm"):
        if 0.05 <= widest * _LENGTH_UNITS[unit] <= 5.0:
            notes.append(f"POINT:UNITS missing: lengths taken in {unit} (the plates are {widest:.4g} units wide)")
            return _LENGTH_UNITS[unit]
    raise InputError(f"{where}: POINT:UNITS missing and the plates' size ({widest:.4g}) tells neither m nor mm",
                     parameter="POINT:UNITS")  # fmt: skip


def _channel_units(
    kind: int, chans: np.ndarray, units: Sequence[str], length: float, point_units: str, where: str, idx: int,
    notes: list[str],
) -> tuple[float, float]:
    """[N per unit], [N m per unit] of a plate's force and moment channels."""
    default_m = length  # N·(POINT:UNITS)
    got = [units[k - 1] if k - 1 < len(units) else "" for k in chans]
    if kind == 4 or not any(got):
        if kind == 2:
            notes.append(f"force plate {idx}: no ANALOG:UNITS; forces taken in N, moments in N {point_units}")
        return 1.0, default_m
    fu = {_unit_factor(u, _FORCE_UNITS, "ANALOG:UNITS", f"{where}: force plate {idx}") for u in got[:3] if u}
    mu = {_unit_factor(u, _MOMENT_UNITS, "ANALOG:UNITS", f"{where}: force plate {idx}") for u in got[3:] if u}
    if len(fu) > 1 or len(mu) > 1:
        raise InputError(f"{where}: force plate {idx}: its channels mix units ({', '.join(got)})",
                         parameter="ANALOG:UNITS")  # fmt: skip
    return (fu.pop() if fu else 1.0), (mu.pop() if mu else default_m)


def _cal_matrix(param: Any, i: int, where: str) -> np.ndarray:
    if param is None:
        raise InputError(f"{where}: force plate {i + 1} is TYPE 4 but the file has no FORCE_PLATFORM:CAL_MATRIX",
                         parameter="FORCE_PLATFORM:CAL_MATRIX")  # fmt: skip
    v = np.asarray(param["value"], dtype=float)
    if v.size == 0:
        raise InputError(f"{where}: force plate {i + 1} is TYPE 4 but FORCE_PLATFORM:CAL_MATRIX is empty",
                         parameter="FORCE_PLATFORM:CAL_MATRIX")  # fmt: skip
    flat = v.ravel(order="F")
    if v.ndim < 2 or v.shape[0] != 6 or v.shape[1] != 6 or flat.size < 36 * (i + 1):
        raise InputError(
            f"{where}: FORCE_PLATFORM:CAL_MATRIX has shape {v.shape}; TYPE 4 plate {i + 1} needs (6, 6, >= {i + 1})",
            parameter="FORCE_PLATFORM:CAL_MATRIX",
        )
    M = flat[36 * i : 36 * (i + 1)].reshape(6, 6, order="F")  # column order (C3D)
    if not np.isfinite(M).all() or not np.any(M):
        raise InputError(f"{where}: force plate {i + 1}: its CAL_MATRIX is zero or not finite",
                         parameter="FORCE_PLATFORM:CAL_MATRIX")  # fmt: skip
    return M


# -- the plate setup ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PlatePose:
    """Which contact stands on plate ``index`` and where the lab is in the world:
    ``x_world = rotation_world_lab @ x_lab + translation_world_lab`` [m]."""

    index: int
    contact: str
    rotation_world_lab: np.ndarray
    translation_world_lab: np.ndarray


@dataclass(frozen=True)
class PlateSetup:
    """A plate setup file (:func:`read_plate_setup`): the plates used, their contacts and poses."""

    plates: tuple[PlatePose, ...]
    load: str = "applied"
    moment_unit: str | None = None
    source: str | None = None

    @property
    def contacts(self) -> list[str]:
        return list(dict.fromkeys(p.contact for p in self.plates))


_SETUP_KEYS = {"load", "moment_unit", "lab_to_world", "plate"}
_POSE_KEYS = {"rotation", "rpy", "translation"}


def read_plate_setup(source: str | Path | Mapping[str, Any]) -> PlateSetup:
    """Read a plate setup (TOML file or its parsed mapping; docs/lab-data.md):

    .. code-block:: toml

        load = "applied"                 # optional: the channels' convention (applied | reaction)
        [lab_to_world]                   # default pose of every plate: x_world = R x_lab + t
        rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]   # or rpy = [roll, pitch, yaw] [rad]
        translation = [0.0, 0.0, 0.0]    # [m]
        [[plate]]
        index = 1                        # FORCE_PLATFORM number, from 1
        contact = "left"
        [[plate]]
        index = 2
        contact = "right"                # a plate may override rotation / rpy / translation

    ``rpy`` is REP-103's fixed-axis roll, pitch, yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``. A rotation
    must be orthonormal with determinant +1 (to 1e-6). Errors name the entry (``plate[2].rotation``).
    """
    where = ""
    if isinstance(source, Mapping):
        spec: Mapping[str, Any] = source
    else:
        p = Path(source)
        where = str(p)
        if not p.is_file():
            raise InputError(f"{where}: {'no such file' if not p.exists() else 'not a file'}", parameter="plates")
        try:
            spec = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{where}: not a TOML file: {exc}", parameter="plates") from exc
    pre = f"{where}: " if where else ""
    extra = set(spec) - _SETUP_KEYS
    if extra:
        raise InputError(f"{pre}unknown key(s) {', '.join(sorted(extra))} ({', '.join(sorted(_SETUP_KEYS))})",
                         parameter=sorted(extra)[0])  # fmt: skip
    load = spec.get("load", "applied")
    if load not in LOADS:
        raise InputError(f"{pre}load must be one of {', '.join(LOADS)}, got {load!r}", parameter="load")
    moment_unit = spec.get("moment_unit")
    if moment_unit is not None:
        if not isinstance(moment_unit, str):
            raise InputError(f"{pre}moment_unit must be a string such as 'N mm'", parameter="moment_unit")
        _unit_factor(moment_unit, _MOMENT_UNITS, "moment_unit", where)
    default = spec.get("lab_to_world", {})
    if not isinstance(default, Mapping):
        raise InputError(f"{pre}[lab_to_world] must be a table", parameter="lab_to_world")
    R0, t0 = _pose(default, "lab_to_world", pre, np.eye(3), np.zeros(3))
    entries = spec.get("plate")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{pre}no plates: add a [[plate]] table per plate (index, contact)", parameter="plate")
    plates: list[PlatePose] = []
    for k, e in enumerate(entries):
        name = f"plate[{k + 1}]"
        if not isinstance(e, Mapping):
            raise InputError(f"{pre}{name} must be a table", parameter=name)
        extra = set(e) - _POSE_KEYS - {"index", "contact"}
        if extra:
            raise InputError(f"{pre}{name}: unknown key(s) {', '.join(sorted(extra))}",
                             parameter=f"{name}.{sorted(extra)[0]}")  # fmt: skip
        idx = e.get("index")
        if isinstance(idx, bool) or not isinstance(idx, int) or idx < 1:
            raise InputError(f"{pre}{name}.index must be an integer >= 1 (the FORCE_PLATFORM number), got {idx!r}",
                             parameter=f"{name}.index")  # fmt: skip
        if any(q.index == idx for q in plates):
            raise InputError(f"{pre}{name}: plate {idx} is listed twice", parameter=f"{name}.index")
        contact = e.get("contact")
        if not isinstance(contact, str) or not contact.strip():
            raise InputError(f"{pre}{name}.contact must be a contact name of the model", parameter=f"{name}.contact")
        R, t = _pose(e, name, pre, R0, t0)
        plates.append(PlatePose(index=idx, contact=contact.strip(), rotation_world_lab=R, translation_world_lab=t))
    return PlateSetup(plates=tuple(plates), load=load, moment_unit=moment_unit, source=where or None)


def _pose(e: Mapping[str, Any], name: str, pre: str, R0: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if "rotation" in e and "rpy" in e:
        raise InputError(f"{pre}{name}: give rotation or rpy, not both", parameter=f"{name}.rpy")
    R = R0
    if "rotation" in e:
        R = _floats(e["rotation"], (3, 3), f"{name}.rotation", pre)
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(
                f"{pre}{name}.rotation is not a rotation (|R^T R - I| = {err:.2g}, det {np.linalg.det(R):+.3f})",
                parameter=f"{name}.rotation",
            )
    elif "rpy" in e:
        r, p, y = _floats(e["rpy"], (3,), f"{name}.rpy", pre)
        R = _rz(y) @ _ry(p) @ _rx(r)
    t = _floats(e["translation"], (3,), f"{name}.translation", pre) if "translation" in e else t0
    return R, t


def _floats(v: Any, shape: tuple[int, ...], name: str, pre: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{pre}{name} must hold numbers, got {v!r}", parameter=name) from exc
    if a.shape != shape or not np.isfinite(a).all():
        raise InputError(f"{pre}{name} must be {'x'.join(map(str, shape))} finite numbers, got {v!r}", parameter=name)
    return a


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# -- time alignment ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    """The offset between the robot's clock and the C3D's: ``t_robot = t_c3d + offset``.

    Attributes:
        offset: [s] the offset (parabolic sub-sample refinement of the correlation peak).
        uncertainty: [s] its standard deviation (1σ), from the residuals of the aligned signals
            (a heteroscedasticity and autocorrelation consistent estimate; docs/lab-data.md).
        correlation: the peak normalized correlation (Pearson over the overlap).
        second_correlation: the highest other peak (outside the main lobe; NaN if none).
        second_offset: [s] its offset.
        overlap: [s] the overlapping span at the peak.
        dt: [s] the robot's median time step (the correlation grid).
        cutoff_hz: the low-pass applied to both signals first.
        signal: ``total`` or ``contacts``; reference: what the robot's side was.
    """

    offset: float
    uncertainty: float
    correlation: float
    second_correlation: float
    second_offset: float
    overlap: float
    dt: float
    cutoff_hz: float
    signal: str = "total"
    reference: str = ""
    declared: bool = False

    def __str__(self) -> str:
        if self.declared:
            return f"offset {self.offset:+.6f} s (declared, not searched)"
        second = (
            f", next peak {self.second_correlation:.3f} at {self.second_offset:+.4f} s"
            if math.isfinite(self.second_correlation) else ""
        )  # fmt: skip
        return (
            f"offset {self.offset:+.6f} s ± {self.uncertainty:.2g} s (1σ; {self.uncertainty / self.dt:.2g} samples), "
            f"peak correlation {self.correlation:.4f}{second}; {self.overlap:.1f} s overlap, "
            f"{self.signal} vertical force vs {self.reference}, both low-passed at {self.cutoff_hz:g} Hz"
        )


def align(
    reference_time: Any,
    reference: Any,
    plate_time: Any,
    plate: Any,
    *,
    cutoff_hz: float = 6.0,
    min_correlation: float = 0.9,
    min_ratio: float = 2.0,
    max_offset: float | None = None,
    offset_guess: float = 0.0,
    min_overlap: float = 0.5,
    signal: str = "total",
    reference_name: str = "",
) -> Alignment:
    """The offset ``t_robot = t_plate + offset`` that best aligns two recordings of the same force.

    ``reference (S_r,)`` or ``(S_r, C)`` at ``reference_time`` (the robot's; NaN rows are bridged
    linearly, at most half may be NaN) and ``plate (S_p,)`` / ``(S_p, C)`` at ``plate_time``; ``C``
    channels are correlated jointly (``Σ_c cov_c / sqrt(Σ_c var_r,c Σ_c var_p,c)``).

    1. both are low-passed at ``cutoff_hz`` (2nd-order Butterworth, forward-backward: no lag),
       sampled on uniform grids of the robot's median step ``dt`` (linear interpolation) and trimmed
       by :data:`EDGE_PERIODS` periods of the cutoff at both ends (the filters' edge transients);
    2. the Pearson correlation over the overlap ``rho(s)`` for every lag ``s`` (samples) whose
       overlap is at least ``min_overlap`` of the shorter signal (and, with ``max_offset``, whose
       offset is within ``max_offset`` of ``offset_guess``), by FFT and running sums;
    3. the best lag, refined by the parabola through its neighbours:
       ``δ = (rho₋ − rho₊) / (2 (rho₋ − 2 rho₀ + rho₊))``; ``offset = t_r0 − t_p0 − (s + δ) dt``;
    4. the uncertainty: linearizing ``r_k = a + b p(k + s) + e_k`` in ``s``,
       ``var(s) = Σ_{|j|≤m} w_j Σ_k u_k u_{k+j} / (Σ_k g_k²)²``, ``g = b ṗ``, ``u = g e``, Bartlett
       weights ``w_j = 1 − |j|/(m + 1)`` over the residuals' correlation time ``m = 2 / (cutoff dt)``.

    Raises :class:`AlignmentError` when the peak correlation is below ``min_correlation``, when
    another peak (a local maximum outside the main lobe, which ends at the first local minimum on
    each side) explains nearly as much: its unexplained variance ``1 − rho₂²`` less than ``min_ratio``
    times the best's ``1 − rho₁²`` (both floored at :data:`UNEXPLAINED_FLOOR`; ambiguous: a periodic
    motion, narrow the search with ``max_offset``), or when the best lag is at the edge of the
    searched range.
    """
    from scipy.signal import butter, sosfiltfilt

    if signal not in SIGNALS:
        raise InputError(f"signal must be one of {', '.join(SIGNALS)}, got {signal!r}", parameter="signal")
    for name, v, lo, hi in (("min_correlation", min_correlation, -1.0, 1.0), ("min_ratio", min_ratio, 1.0, 1e6),
                            ("min_overlap", min_overlap, 1e-6, 1.0)):  # fmt: skip
        if not (isinstance(v, (int, float)) and lo <= v <= hi):
            raise InputError(f"must be a number in [{lo:g}, {hi:g}], got {v!r}", parameter=name)
    if max_offset is not None and not (math.isfinite(max_offset) and max_offset > 0):
        raise InputError(f"must be a positive number [s], got {max_offset!r}", parameter="max_offset")
    tr, r = _series(reference_time, reference, "reference")
    tp, p = _series(plate_time, plate, "plate")
    if r.shape[1] != p.shape[1]:
        raise InputError(f"the reference has {r.shape[1]} channels, the plates {p.shape[1]}", parameter="plate")
    dt = float(np.median(np.diff(tr)))
    dtp = float(np.median(np.diff(tp)))
    nyquist = 0.5 / max(dt, dtp)
    if not (isinstance(cutoff_hz, (int, float)) and 0 < cutoff_hz < nyquist):
        raise InputError(f"must be in (0, {nyquist:g}) Hz (the slower signal's Nyquist), got {cutoff_hz!r}",
                         parameter="cutoff_hz")  # fmt: skip

    def lowpass(x: np.ndarray, step: float) -> np.ndarray:
        sos = butter(2, cutoff_hz, fs=1.0 / step, output="sos")
        return sosfiltfilt(sos, x, axis=0)

    def grid(t: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray]:
        n = math.floor((t[-1] - t[0]) / dt + 1e-9) + 1
        g = t[0] + dt * np.arange(n)
        return float(t[0]), np.column_stack([np.interp(g, t, x[:, c]) for c in range(x.shape[1])])

    r0, ru = grid(tr, lowpass(r, dt))
    p0, pu = grid(tp, lowpass(p, dtp))
    # the filters' edge transients differ between a recording and a window cut from it: trim them
    trim = math.ceil(EDGE_PERIODS / (cutoff_hz * dt))
    if min(len(ru), len(pu)) > 8 * trim:
        r0, ru = r0 + trim * dt, ru[trim:-trim]
        p0, pu = p0 + trim * dt, pu[trim:-trim]
    K, J = len(ru), len(pu)
    if min(K, J) < 8:
        raise InputError(f"too short to align: {K} reference and {J} plate samples at {dt:g} s", parameter="reference")
    ru = ru - ru.mean(axis=0)
    pu = pu - pu.mean(axis=0)

    s, n, cov, var_r, var_p = _lagged_moments(ru, pu)
    offsets = r0 - p0 - s * dt
    allowed = n >= min_overlap * min(K, J)
    if max_offset is not None:
        allowed &= np.abs(offsets - offset_guess) <= max_offset
    tiny = 1e-12 * max(float(np.max(var_r)), float(np.max(var_p)), 1e-300)
    allowed &= (var_r > tiny) & (var_p > tiny)
    if not allowed.any():
        raise AlignmentError("no offset to search: the recordings do not overlap enough (or are constant) within "
                             "the searched range")  # fmt: skip
    rho = np.full(len(s), -np.inf)
    rho[allowed] = cov[allowed] / np.sqrt(var_r[allowed] * var_p[allowed])
    i0 = int(np.argmax(rho))
    best = float(rho[i0])
    if not (allowed[i0 - 1] if i0 > 0 else False) or not (allowed[i0 + 1] if i0 + 1 < len(s) else False):
        raise AlignmentError(
            f"the best correlation ({best:.3f}) is at the edge of the searched offsets ({offsets[i0]:+.4f} s): "
            "widen max_offset or check that the recordings overlap",
            correlation=best, offset=float(offsets[i0]),
        )  # fmt: skip
    rm, rp = rho[i0 - 1], rho[i0 + 1]
    curv = rm - 2.0 * best + rp
    delta = float(np.clip(0.5 * (rm - rp) / curv, -0.5, 0.5)) if curv < 0 else 0.0
    peak = min(1.0, best - 0.25 * (rm - rp) * delta)
    lag = float(s[i0]) + delta
    offset = r0 - p0 - lag * dt

    # the main lobe: down to the first local minimum on each side; the best other local maximum
    lo = i0
    while lo > 0 and allowed[lo - 1] and rho[lo - 1] <= rho[lo]:
        lo -= 1
    hi = i0
    while hi + 1 < len(s) and allowed[hi + 1] and rho[hi + 1] <= rho[hi]:
        hi += 1
    inner = np.zeros(len(s), dtype=bool)
    inner[1:-1] = allowed[1:-1] & allowed[:-2] & allowed[2:] & (rho[1:-1] >= rho[:-2]) & (rho[1:-1] >= rho[2:])
    inner[lo : hi + 1] = False
    second, second_off = float("nan"), float("nan")
    if inner.any():
        j = int(np.flatnonzero(inner)[np.argmax(rho[inner])])
        second, second_off = float(rho[j]), float(offsets[j])
    if peak < min_correlation:
        raise AlignmentError(
            f"the plates' and the robot's vertical forces correlate too weakly to align them: peak {peak:.3f} at "
            f"{offset:+.4f} s < min_correlation {min_correlation:g} (too little motion in the force, the wrong "
            "plates or contacts, or unrelated recordings; try signal='contacts' or declare the offset)",
            correlation=peak, offset=offset,
        )  # fmt: skip
    unexplained = max(1.0 - peak**2, UNEXPLAINED_FLOOR)
    if math.isfinite(second) and max(1.0 - second**2, UNEXPLAINED_FLOOR) < min_ratio * unexplained:
        raise AlignmentError(
            f"ambiguous alignment: a second peak {second:.4f} at {second_off:+.4f} s explains nearly as much as the "
            f"best {peak:.4f} at {offset:+.4f} s (unexplained variance {1 - second**2:.3g} < {min_ratio:g} × "
            f"{unexplained:.3g}; a periodic motion?): narrow the search with max_offset around the expected offset, "
            "or declare the offset",
            correlation=peak, offset=offset,
        )  # fmt: skip
    sigma = _lag_std(ru, pu, lag, cutoff_hz * dt)
    return Alignment(
        offset=float(offset),
        uncertainty=float(sigma * dt),
        correlation=float(peak),
        second_correlation=second,
        second_offset=second_off,
        overlap=float(n[i0] * dt),
        dt=dt,
        cutoff_hz=float(cutoff_hz),
        signal=signal,
        reference=reference_name,
    )


def _lagged_moments(ru: np.ndarray, pu: np.ndarray) -> tuple[np.ndarray, ...]:
    """For every lag ``s = -(K-1) .. J-1`` (plate index = reference index + s) of ``ru (K, C)`` and
    ``pu (J, C)``: the overlap ``n(s)`` and, summed over the channels, the co-moment
    ``Σ (x - x̄)(y - ȳ)`` and the moments ``Σ (x - x̄)²``, ``Σ (y - ȳ)²`` over the overlap (means
    over the overlap): an FFT cross-correlation and running sums, ``O((K + J) log(K + J))``."""
    from scipy.signal import fftconvolve

    K, J = len(ru), len(pu)
    s = np.arange(-(K - 1), J)
    a = np.maximum(0, -s)
    b = np.minimum(K, J - s)
    n = (b - a).astype(float)
    cov = np.zeros(len(s))
    var_r = np.zeros(len(s))
    var_p = np.zeros(len(s))
    for c in range(ru.shape[1]):
        x, y = ru[:, c], pu[:, c]
        cross = fftconvolve(y, x[::-1], mode="full")
        cx = np.concatenate([[0.0], np.cumsum(x)])
        cxx = np.concatenate([[0.0], np.cumsum(x * x)])
        cy = np.concatenate([[0.0], np.cumsum(y)])
        cyy = np.concatenate([[0.0], np.cumsum(y * y)])
        sx, sxx = cx[b] - cx[a], cxx[b] - cxx[a]
        sy, syy = cy[b + s] - cy[a + s], cyy[b + s] - cyy[a + s]
        cov += cross - sx * sy / n
        var_r += sxx - sx * sx / n
        var_p += syy - sy * sy / n
    return s, n, cov, var_r, var_p


def _series(t: Any, x: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if t.ndim != 1 or x.ndim != 2 or x.shape[0] != t.shape[0] or t.size < 8:
        raise InputError(f"{name}: times {t.shape} and values {x.shape} do not match (at least 8 samples)",
                         parameter=name)  # fmt: skip
    if not np.isfinite(t).all() or np.any(np.diff(t) <= 0):
        raise InputError(f"{name}: times must be finite and strictly increasing", parameter=name)
    good = np.isfinite(x).all(axis=1)
    if good.mean() < 0.5 or good.sum() < 8:
        raise InputError(f"{name}: {int((~good).sum())} of {len(good)} samples are not finite", parameter=name)
    if not good.all():
        x = np.column_stack([np.interp(t, t[good], x[good, c]) for c in range(x.shape[1])])
    return t, x


def _lag_std(ru: np.ndarray, pu: np.ndarray, lag: float, cutoff_per_sample: float) -> float:
    """[samples] the standard deviation of the lag (see :func:`align`, step 4)."""
    K, J = len(ru), len(pu)
    k = np.arange(K, dtype=float)
    j = k + lag
    ok = (j >= 0) & (j <= J - 1)
    if ok.sum() < 8:
        return float("nan")
    jk = j[ok]
    m = max(1, math.ceil(2.0 / cutoff_per_sample))
    num = 0.0
    den = 0.0
    from scipy.signal import fftconvolve

    for c in range(ru.shape[1]):
        x = ru[ok, c]
        y = np.interp(jk, np.arange(J), pu[:, c])
        yd = np.interp(jk, np.arange(J), np.gradient(pu[:, c]))
        A = np.column_stack([np.ones_like(y), y])
        (a0, b0), *_ = np.linalg.lstsq(A, x, rcond=None)
        e = x - a0 - b0 * y
        g = b0 * yd
        u = g * e
        den += float(g @ g)
        ac = fftconvolve(u, u[::-1], mode="full")[len(u) - 1 : len(u) + m]  # lags 0..m
        w = 1.0 - np.arange(len(ac)) / (m + 1.0)
        num += float(ac[0] + 2.0 * np.sum(w[1:] * ac[1:]))
    if den <= 0:
        return float("inf")
    return math.sqrt(max(num, 0.0)) / den


# -- the plates into the estimate table ----------------------------------------------------------


@dataclass
class PlatesRun:
    """Result of :func:`attach_plates`: the estimate table with the plates' ``meas.*`` columns."""

    table: pd.DataFrame
    alignment: Alignment
    plates: tuple[PlateInWorld, ...]
    contacts: tuple[str, ...]
    notes: list[str] = field(default_factory=list)
    registration: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: [m] the plates' world shift
    #: (t1, offset1, t2, offset2, significant) of the overlap's halves, or None (declared, short, weak)
    drift: tuple[float, float, float, float, bool] | None = None

    def summary(self) -> str:
        lines = [f"plates -> contacts: {', '.join(f'{p.index} -> {p.contact}' for p in self.plates)}",
                 str(self.alignment)]  # fmt: skip
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def attach_plates(
    estimates: pd.DataFrame,
    plates: C3DPlates,
    setup: PlateSetup,
    *,
    reference: str = "auto",
    signal: str = "total",
    offset: float | None = None,
    cutoff_hz: float = 6.0,
    min_correlation: float = 0.9,
    min_ratio: float = 2.0,
    max_offset: float | None = None,
    offset_guess: float = 0.0,
    register: bool = False,
) -> PlatesRun:
    """The estimate table with each plated contact's ``meas.<contact>.*`` columns from the plates.

    The contact points come from the table's ``point.<contact>.x/.y/.z`` columns (written by
    ``castigliano estimate``). Steps (docs/lab-data.md):

    1. each plate into the world by its pose; plates of the same contact are summed;
    2. the offset ``t_robot = t_c3d + offset``: declared, or found by :func:`align` between the
       plates' vertical force and the robot's (``reference``: a method of the table, whose
       ``<m>.<contact>.Fz`` are summed over the plated contacts, or ``meas``; ``auto``: the first of
       :data:`REFERENCE_ORDER` present);
    3. the plates resampled at ``t_robot - offset``: a zero-phase low-pass at 0.4 × the robot's rate
       (anti-aliasing, when the plates are faster), then linear interpolation; rows outside the
       C3D's span are NaN (no extrapolation);
    4. moved to the contact point ``p``: ``F`` unchanged, ``M_p = M_O + (O − p) × F``; planar tables
       keep ``Fx, Fz, My``, spatial ones the six components; ``meas.<contact>.cop_x`` (``cop_y``)
       as the pipeline computes it, ``x_p − My/Fz`` (``y_p + Mx/Fz``), NaN below 1 N.

    ``register``: the world frame of a log without ``base.x`` is the odometry's (its origin at the
    first anchor foot's contact point, docs/signals.md), which the setup's translation may not know;
    the plates are then moved (one translation for all) so that their surfaces are at the contact
    points' height and their CoPs on the reference method's on average (:func:`_registration`):
    the CoP and ``My`` scores then carry no mean offset. When searched, the offset of each half of
    the overlap is found too (:attr:`PlatesRun.drift`); a significant difference is noted (the clocks
    drift; one constant offset is used).

    Existing ``meas.<contact>.*`` wrench columns of the plated contacts are replaced (said in the
    notes); every other column is kept.
    """
    df = estimates
    if signal not in SIGNALS:
        raise InputError(f"signal must be one of {', '.join(SIGNALS)}, got {signal!r}", parameter="signal")
    if "time" not in df.columns:
        raise LogError("the estimate table has no time column", column="time")
    known = list(dict.fromkeys(c.split(".")[1] for c in df.columns if isinstance(c, str)
                               and c.startswith("point.") and c.count(".") == 2))  # fmt: skip
    if not known:
        raise LogError(
            "the estimate table has no contact points (point.<contact>.x, .z columns): write it again with "
            "this version's castigliano estimate",
            column="point",
        )
    spatial = all(f"point.{c}.y" in df.columns for c in known)
    by_index = {p.index: p for p in plates.plates}
    for pose in setup.plates:
        if pose.index not in by_index:
            raise InputError(
                f"plate {pose.index} of the setup is not in {plates.path} (it has plates "
                f"{', '.join(str(i) for i in by_index)})",
                parameter="plate.index",
            )
        if pose.contact not in known:
            raise InputError(f"unknown contact {pose.contact!r} for plate {pose.index}; the table's contacts: "
                             f"{', '.join(known)}", parameter="plate.contact")  # fmt: skip
    notes: list[str] = []
    unused = [i for i in by_index if i not in {q.index for q in setup.plates}]
    if unused:
        notes.append(f"plates not in the setup, ignored: {', '.join(map(str, unused))}")
    world = tuple(by_index[pose.index].in_world(pose) for pose in setup.plates)
    contacts = tuple(setup.contacts)
    t_robot = _numeric(df, "time")
    if not (np.isfinite(t_robot).all() and np.all(np.diff(t_robot) > 0)):
        raise LogError("time must be finite and strictly increasing", column="time")
    tc = plates.time

    # 2. the offset
    plate_fz = np.column_stack([sum(w.force_in_world[:, 2] for w in world if w.contact == c) for c in contacts])
    if offset is not None:
        if not math.isfinite(offset):
            raise InputError(f"must be a finite number [s], got {offset!r}", parameter="offset")
        al = Alignment(offset=float(offset), uncertainty=0.0, correlation=float("nan"), second_correlation=float("nan"),
                       second_offset=float("nan"), overlap=float("nan"), dt=float(np.median(np.diff(t_robot))),
                       cutoff_hz=float("nan"), signal=signal, reference="declared", declared=True)  # fmt: skip
    else:
        ref_name = _reference(df, reference, contacts)
        ref = np.column_stack([_numeric(df, f"{ref_name}.{c}.Fz") for c in contacts])
        if signal == "total":
            ref, plate_sig = ref.sum(axis=1), plate_fz.sum(axis=1)
        else:
            plate_sig = plate_fz
        al = align(t_robot, ref, tc, plate_sig, cutoff_hz=cutoff_hz, min_correlation=min_correlation,
                   min_ratio=min_ratio, max_offset=max_offset, offset_guess=offset_guess, signal=signal,
                   reference_name=ref_name)  # fmt: skip

    # 3. resampled onto the robot's times
    tq = t_robot - al.offset
    inside = (tq >= tc[0]) & (tq <= tc[-1])
    if not inside.any():
        raise AlignmentError(f"with offset {al.offset:+.4f} s the C3D covers none of the table's rows",
                             correlation=al.correlation, offset=al.offset)  # fmt: skip
    if not inside.all():
        notes.append(f"{int((~inside).sum())} of {len(tq)} rows outside the C3D's span: their meas.* are NaN")
    drift = None
    if not al.declared:
        drift = _drift(t_robot, ref, tc, plate_sig, al, inside, cutoff_hz=cutoff_hz)
        if drift is not None and drift[4]:
            notes.append(f"the clocks drift: offset {drift[1]:+.6f} s around t = {drift[0]:.1f} s, {drift[3]:+.6f} s "
                         f"around t = {drift[2]:.1f} s ({1e6 * (drift[3] - drift[1]) / (drift[2] - drift[0]):+.0f} "
                         "ppm); one constant offset is used")  # fmt: skip
    robot_rate = 1.0 / float(np.median(np.diff(t_robot)))
    resampled = [(w, _resample(tc, w.force_in_world, tq, robot_rate), _resample(tc, w.moment_at_origin, tq, robot_rate))
                 for w in world]  # fmt: skip
    points = {c: np.column_stack([_numeric(df, f"point.{c}.{a}") if f"point.{c}.{a}" in df.columns
                                  else np.full(len(df), np.nan) for a in "xyz"]) for c in contacts}  # fmt: skip
    shift = np.zeros(3)
    if register:
        method = _reference(df, "auto" if reference in ("auto", "meas") else reference, contacts)
        shift = _registration(resampled, points, df, method, contacts, spatial, inside)
        notes.append(f"registered: the plates moved by ({', '.join(f'{v:+.4f}' for v in shift)}) m in the world "
                     f"(surfaces at the contact points' height, CoPs on {method}'s on average): the scores of "
                     "cop and My carry no mean offset")  # fmt: skip
        world = tuple(_shifted(w, shift) for w in world)
        resampled = [(_shifted(w, shift), F, M) for w, F, M in resampled]
    cols = _contact_columns(resampled, points, contacts, spatial, inside)
    out = df.copy()
    replaced = [name for name in cols if name in out.columns and not name.endswith((".cop_x", ".cop_y"))]
    for name, v in cols.items():
        out[name] = v
    for c in contacts:  # the plate's surface against the contact point: a wrong translation shows here
        fz = cols[f"meas.{c}.Fz"]
        pz = points[c][:, 2]
        heavy = np.isfinite(fz) & np.isfinite(pz) & (fz > 0.1 * np.nanmax(np.where(np.isfinite(fz), fz, 0.0)))
        if heavy.any():
            gap = float(np.median([w.centre_in_world[2] for w in world if w.contact == c]) - np.median(pz[heavy]))
            if abs(gap) > 0.02:
                notes.append(f"contact {c}: its plate's surface is {gap:+.3f} m above its contact point (z); "
                             "check the translation lab -> world (or register)")  # fmt: skip
    if replaced:
        notes.append(f"replaced the table's {', '.join(replaced)}")
    out.attrs = dict(df.attrs)
    out.attrs["c3d"] = {
        "file": plates.path,
        "offset_s": al.offset,
        "uncertainty_s": al.uncertainty,
        "correlation": al.correlation,
        "declared": al.declared,
        "registration_m": [float(v) for v in shift],
        "plates": {str(w.index): w.contact for w in world},
        "zero_frames": None if plates.zero_frames is None else list(plates.zero_frames),
        "baseline_force_in_lab_n": {str(p.index): [float(v) for v in p.baseline_force_in_lab] for p in plates.plates},
    }
    notes = [*plates.notes, *notes]
    return PlatesRun(table=out, alignment=al, plates=world, contacts=contacts, notes=notes, registration=shift,
                     drift=drift)  # fmt: skip


def _contact_columns(
    resampled: Sequence[tuple[PlateInWorld, np.ndarray, np.ndarray]],
    points: Mapping[str, np.ndarray],
    contacts: Sequence[str],
    spatial: bool,
    inside: np.ndarray,
) -> dict[str, np.ndarray]:
    """The ``meas.<contact>.*`` columns: each plate's resampled wrench moved to its contact point."""
    cols: dict[str, np.ndarray] = {}
    for c in contacts:
        p = points[c].copy()
        S = len(p)
        F = np.zeros((S, 3))
        M = np.zeros((S, 3))
        for w, Fi, Mi in resampled:
            if w.contact != c:
                continue
            o = w.origin_in_world
            if not spatial:
                p[:, 1] = o[1]  # the planar My does not depend on the point's y
            F += Fi
            M += Mi + np.cross(o - p, Fi)
        F[~inside] = np.nan
        M[~inside] = np.nan
        comps = {"Fx": F[:, 0], "Fy": F[:, 1], "Fz": F[:, 2], "Mx": M[:, 0], "My": M[:, 1], "Mz": M[:, 2]}
        for comp in ("Fx", "Fy", "Fz", "Mx", "My", "Mz") if spatial else ("Fx", "Fz", "My"):
            cols[f"meas.{c}.{comp}"] = comps[comp]
        fz = F[:, 2]
        loaded = np.isfinite(fz) & (fz > TABLE_MIN_NORMAL_FORCE)
        safe = np.where(loaded, fz, 1.0)
        cols[f"meas.{c}.cop_x"] = np.where(loaded, p[:, 0] - M[:, 1] / safe, np.nan)
        if spatial:
            cols[f"meas.{c}.cop_y"] = np.where(loaded, p[:, 1] + M[:, 0] / safe, np.nan)
    return cols


def _shifted(w: PlateInWorld, d: np.ndarray) -> PlateInWorld:
    from dataclasses import replace

    return replace(w, origin_in_world=w.origin_in_world + d, centre_in_world=w.centre_in_world + d,
                   cop_in_world=w.cop_in_world + d)  # fmt: skip


def _registration(
    resampled: Sequence[tuple[PlateInWorld, np.ndarray, np.ndarray]],
    points: Mapping[str, np.ndarray],
    df: pd.DataFrame,
    method: str,
    contacts: Sequence[str],
    spatial: bool,
    inside: np.ndarray,
) -> np.ndarray:
    """The world translation of all plates that puts their surfaces at the contact points' height
    (median over the rows where a plate carries more than :data:`REGISTER_LOAD` of its peak) and
    then their CoPs on ``method``'s (the median difference over those rows, all contacts pooled)."""
    dz, dx, dy = [], [], []
    for c in contacts:
        mine = [(w, F) for w, F, _ in resampled if w.contact == c]
        fz = sum(F[:, 2] for _, F in mine)
        heavy = inside & np.isfinite(fz) & (fz > REGISTER_LOAD * np.nanmax(np.where(inside, fz, -np.inf)))
        heavy &= np.isfinite(points[c][:, 2])
        if heavy.any():
            dz.append(points[c][heavy, 2] - np.median([w.centre_in_world[2] for w, _ in mine]))
    shift = np.array([0.0, 0.0, float(np.median(np.concatenate(dz))) if dz else 0.0])
    moved = [(_shifted(w, shift), F, M) for w, F, M in resampled]
    cols = _contact_columns(moved, points, contacts, spatial, inside)
    for c in contacts:
        fz = cols[f"meas.{c}.Fz"]
        heavy = np.isfinite(fz) & (fz > REGISTER_LOAD * np.nanmax(np.where(np.isfinite(fz), fz, -np.inf)))
        for axis, acc in (("x", dx), ("y", dy)) if spatial else (("x", dx),):
            name = f"{method}.{c}.cop_{axis}"
            if name in df.columns:
                d = _numeric(df, name) - cols[f"meas.{c}.cop_{axis}"]
                acc.append(d[heavy & np.isfinite(d)])
    for k, acc in ((0, dx), (1, dy)):
        vals = np.concatenate(acc) if acc else np.zeros(0)
        if vals.size:
            shift[k] = float(np.median(vals))
    if not dx or not np.concatenate(dx).size:
        raise InputError(f"cannot register: no loaded rows with {method}'s CoP", parameter="register")
    return shift


def _drift(
    t_robot: np.ndarray, ref: np.ndarray, tc: np.ndarray, plate: np.ndarray, al: Alignment, inside: np.ndarray,
    **options: Any,
) -> tuple[float, float, float, float, bool] | None:
    """The offset of each half of the overlap (searched within 20 σ + 2 samples of the whole one):
    ``(t1, offset1, t2, offset2, significant)``, ``significant`` when they differ by more than one
    sample and 3 σ of the difference; None when the overlap is shorter than 10 s or a half does
    not align."""
    rows = np.flatnonzero(inside)
    if rows.size < 2 or t_robot[rows[-1]] - t_robot[rows[0]] < DRIFT_MIN_S:
        return None
    halves = np.array_split(rows, 2)
    found = []
    for h in halves:
        t0, t1 = t_robot[h[0]], t_robot[h[-1]]
        keep = (tc + al.offset >= t0) & (tc + al.offset <= t1)
        try:
            a = align(t_robot[h], ref[h], tc[keep], plate[keep], max_offset=20 * al.uncertainty + 2 * al.dt,
                      offset_guess=al.offset, min_correlation=0.0, min_ratio=1.0, min_overlap=0.8,
                      signal=al.signal, **options)  # fmt: skip
        except (AlignmentError, InputError):
            return None
        found.append((0.5 * (t0 + t1), a.offset, a.uncertainty))
    (ta, oa, sa), (tb, ob, sb) = found
    return ta, oa, tb, ob, bool(abs(ob - oa) > max(al.dt, 3 * math.hypot(sa, sb)))


def _numeric(df: pd.DataFrame, name: str) -> np.ndarray:
    if name not in df.columns:
        raise LogError("missing column", column=name)
    try:
        return pd.to_numeric(df[name], errors="raise").to_numpy(dtype=float, na_value=np.nan)
    except (ValueError, TypeError) as exc:
        raise LogError(f"column is not numeric ({exc})", column=name) from exc


def _reference(df: pd.DataFrame, reference: str, contacts: Sequence[str]) -> str:
    def has(m: str) -> bool:
        return all(f"{m}.{c}.Fz" in df.columns for c in contacts)

    if reference == "auto":
        for m in REFERENCE_ORDER:
            if has(m) and (f"{m}.ok" in df.columns or f"{m}.status" in df.columns):
                return m
        raise InputError(f"no method of the table has {', '.join(f'<m>.{c}.Fz' for c in contacts)} to align on; "
                         "name one with reference=", parameter="reference")  # fmt: skip
    if not has(reference):
        missing = next(f"{reference}.{c}.Fz" for c in contacts if f"{reference}.{c}.Fz" not in df.columns)
        raise LogError(f"the alignment reference {reference!r} needs this column", column=missing)
    return reference


def _resample(t: np.ndarray, x: np.ndarray, tq: np.ndarray, rate_out: float) -> np.ndarray:
    """``x (S, 3)`` at ``t`` to the times ``tq``: anti-aliasing low-pass (zero-phase, 4th order at 0.4 ×
    ``rate_out``) when ``t`` is faster than ``rate_out``, then linear interpolation (NaN outside)."""
    from scipy.signal import butter, sosfiltfilt

    rate_in = 1.0 / float(np.median(np.diff(t)))
    if rate_in > rate_out * 1.000001 and len(t) > 30:
        sos = butter(4, 0.4 * rate_out, fs=rate_in, output="sos")
        x = sosfiltfilt(sos, x, axis=0)
    return np.column_stack([np.interp(tq, t, x[:, k], left=np.nan, right=np.nan) for k in range(x.shape[1])])


def attach_plates_file(
    c3d: str | Path,
    estimates: str | Path,
    setup: str | Path,
    output: str | Path,
    *,
    overwrite_input: bool = False,
    zero: bool = True,
    **options: Any,
) -> PlatesRun:
    """:func:`attach_plates` from files: read the C3D (with the setup's ``load`` and ``moment_unit``;
    ``zero``: subtract the ``FORCE_PLATFORM:ZERO`` baseline, :func:`read_plates`), the estimate table
    and the setup, write the table with the plates' columns to ``output``."""
    from castigliano.io import check_table_path, read_log, write_table

    out = check_table_path(output)
    est = Path(estimates)
    if not overwrite_input and out.exists() and est.exists() and out.resolve() == est.resolve():
        raise InputError(f"the output {str(out)!r} is the estimate table itself (pass overwrite_input=True)",
                         parameter="output")  # fmt: skip
    s = read_plate_setup(setup)
    plates = read_plates(c3d, load=s.load, moment_unit=s.moment_unit, zero=zero)
    run = attach_plates(read_log(est), plates, s, **options)
    write_table(run.table, out)
    return run

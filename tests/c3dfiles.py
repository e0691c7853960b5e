"""C3D files with force plates, written by ezc3d for the tests (and benchmarks/c3d_alignment.py).

The channel values are made from a known ground reaction by the physics of a plate (not by
castigliano.c3d): the load on the plate is the opposite of the reaction, its moment is taken about
the transducer origin and both are expressed in plate axes (C3D: x = c1 - c2, y = c1 - c4, z = x × y
into the plate; ORIGIN = the vector from the transducer origin to the surface centre, plate axes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Plate:
    """A plate to write: corners in the lab [file length units], ORIGIN [same], TYPE, and for TYPE 4
    the calibration matrix (the channels written are ``inv(cal) @ [F; M]``)."""

    corners: np.ndarray  # (4, 3)
    origin: np.ndarray  # (3,)
    type: int = 2
    cal: np.ndarray | None = None
    channels: Sequence[int] = field(default_factory=list)  # 1-based; set by write_c3d when empty


def axes(corners: np.ndarray) -> np.ndarray:
    """R_lab_plate (columns x, y, z) from the corners, as the C3D defines them."""
    x = corners[0] - corners[1]
    y = corners[0] - corners[3]
    z = np.cross(x, y)
    y = np.cross(z, x)
    with np.errstate(invalid="ignore"):  # degenerate corners (a bad file's test): NaN axes
        return np.column_stack([v / np.linalg.norm(v) for v in (x, y, z)])


def rectangle(x0: float, y0: float, width: float, depth: float, z: float = 0.0) -> np.ndarray:
    """Corners of a horizontal plate in a z-up lab, ordered so that the plate's z points down:
    c1 (+x, +y) ... with x = c1 - c2 along +x and y = c1 - c4 along -y."""
    return np.array(
        [[x0 + width, y0, z], [x0, y0, z], [x0, y0 + depth, z], [x0 + width, y0 + depth, z]], dtype=float
    )


def channels_for(
    plate: Plate,
    force: np.ndarray,
    moment: np.ndarray,
    point: np.ndarray,
    length: float,
    moment_unit: float,
) -> np.ndarray:
    """(6, S) channel values of ``plate`` for a ground reaction ``force (S, 3)`` [N] with
    ``moment (S, 3)`` [N m] about ``point (3,)`` [m], lab axes; ``length`` [m per file unit],
    ``moment_unit`` [N m per channel unit]."""
    R = axes(np.asarray(plate.corners, float) * length)
    centre = np.asarray(plate.corners, float).mean(axis=0) * length
    origin = np.asarray(plate.origin, float) * length
    if origin[2] > 0:
        origin = -origin
    O = centre - R @ origin
    M_O = moment + np.cross(np.asarray(point, float) - O, force)  # the reaction's moment about O
    f_plate = -(force @ R)  # the load on the plate, plate axes
    m_plate = -(M_O @ R) / moment_unit
    ch = np.vstack([f_plate.T, m_plate.T])
    if plate.type == 4:
        ch = np.linalg.solve(plate.cal, ch)
    return ch


def _param(value: object, kind: str) -> dict:
    import ezc3d

    t = {"int": ezc3d.ezc3d.INT, "float": ezc3d.ezc3d.FLOAT, "char": ezc3d.ezc3d.CHAR}[kind]
    if kind == "char":
        value = list(value) if isinstance(value, (list, tuple)) else [value]
    elif kind == "int":
        value = np.asarray(value, dtype=int)
    else:
        value = np.asarray(value, dtype=float)
    return {"type": t, "description": "", "is_locked": False, "value": value}


def write_c3d(
    path: Path,
    plates: Sequence[Plate],
    channels: np.ndarray,
    *,
    analog_rate: float = 2000.0,
    point_rate: float = 200.0,
    point_units: str | None = "mm",
    analog_units: Sequence[str] | None = None,
    scale: Sequence[float] | None = None,
    gen_scale: float = 1.0,
    omit: Sequence[str] = (),
    used: int | None = None,
    zero: Sequence[int] | None = (0, 0),
) -> Path:
    """Write a C3D with one marker (zeros), ``channels (n, S)`` as analogs (``S`` a multiple of the
    analog / point ratio) and the plates' FORCE_PLATFORM group. ``omit``: FORCE_PLATFORM parameter
    names left out (bad files). ``zero``: FORCE_PLATFORM:ZERO (default (0, 0): no baseline, the
    channels as written; None: no ZERO parameter)."""
    import ezc3d

    ratio = round(analog_rate / point_rate)
    n, S = channels.shape
    assert S % ratio == 0
    c = ezc3d.c3d()
    P = c["parameters"]
    P["POINT"]["RATE"]["value"] = [point_rate]
    P["POINT"]["LABELS"]["value"] = ("marker",)
    P["ANALOG"]["RATE"]["value"] = [analog_rate]
    P["ANALOG"]["LABELS"]["value"] = tuple(f"ch{k + 1}" for k in range(n))
    if analog_units is not None:
        P["ANALOG"]["UNITS"]["value"] = tuple(analog_units)
    if point_units is not None:
        P["POINT"]["UNITS"] = _param(point_units, "char")
    c["data"]["points"] = np.zeros((4, 1, S // ratio))
    c["data"]["points"][3] = 1.0
    c["data"]["analogs"] = channels[None].astype(float)
    if scale is not None:
        P["ANALOG"]["SCALE"] = _param(scale, "float")
    P["ANALOG"]["GEN_SCALE"] = _param([gen_scale], "float")
    k = len(plates)
    fp = {"__METADATA__": {"DESCRIPTION": "", "IS_LOCKED": False}}
    fp["USED"] = _param([k if used is None else used], "int")
    fp["TYPE"] = _param([p.type for p in plates], "int")
    if zero is not None:
        fp["ZERO"] = _param(list(zero), "int")
    fp["CORNERS"] = _param(np.stack([np.asarray(p.corners, float).T for p in plates], axis=2), "float")
    fp["ORIGIN"] = _param(np.stack([np.asarray(p.origin, float) for p in plates], axis=1), "float")
    chans = [list(p.channels) or list(range(6 * i + 1, 6 * i + 7)) for i, p in enumerate(plates)]
    fp["CHANNEL"] = _param(np.array(chans).T, "int")
    if any(p.type == 4 for p in plates):
        cal = np.stack([np.eye(6) if p.cal is None else p.cal for p in plates], axis=2)
        fp["CAL_MATRIX"] = _param(cal, "float")
    for name in omit:
        fp.pop(name, None)
    P["FORCE_PLATFORM"] = fp
    c.write(str(path))
    return path

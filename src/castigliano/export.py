"""Estimate tables out to OpenSim and Foxglove (docs/lab-data.md).

:func:`export_opensim` writes an OpenSim external-loads ``.mot`` file (per contact: the force, its
point of application at the centre of pressure, the free moment) and the ``ExternalLoads`` XML that
applies it to the model's bodies. :func:`export_mcap` writes every column of the table as MCAP
messages in JSON with JSON-schema channels, which Foxglove plots and scrubs.

Both stream the table in row blocks (an hour at 1 kHz is never held whole) and write to a
temporary file renamed at the end: an error leaves no half-written output.

Axes. castigliano's world is REP-103 (x forward, y left, z up; docs/conventions.md); OpenSim's
ground is x forward, y up, z right. The change keeps the handedness (a rotation by −90° about x):
``x_os = x``, ``y_os = z``, ``z_os = −y`` (:data:`R_OPENSIM_FROM_WORLD`), for forces, points and
torques alike.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import InputError, LogError, MissingExtraError

#: ``v_opensim = R v_world``: x_os = x (forward), y_os = z (up), z_os = −y (right); det = +1
R_OPENSIM_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: the contact wrench components an estimate table may hold (planar tables: Fx, Fz, My)
WRENCH_COMPONENTS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")

#: the estimate written to the .mot when none is named: the first of these the table holds
METHOD_PREFERENCE = ("fused", "energy", "energy_exact", "energy_linear", "nlp", "pinv")

#: OpenSim bodies of the contacts when ``bodies`` does not name them (gait2392 / Rajagopal models)
DEFAULT_BODIES = {"left": "calcn_l", "right": "calcn_r"}

#: rows per block read from the table
MOT_BLOCK_ROWS = 65_536
MCAP_BLOCK_ROWS = 8_192

_NOT_METHODS = frozenset({"meas", "true", "contact", "q", "qd", "qdd", "motor", "base", "imu", "total"})


# -- the table, in blocks ------------------------------------------------------------------------


class _Table:
    """An estimate table (a Parquet or CSV file, or a DataFrame) read in row blocks of some columns.
    A CSV file is staged as a temporary Parquet file first (:func:`castigliano.io.csv_to_parquet`)."""

    def __init__(self, estimates: str | Path | pd.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from castigliano.io import _check_names, _format, csv_to_parquet

        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._file: Any = None
        self._table: Any = None
        self.path: Path | None = None
        if isinstance(estimates, pd.DataFrame):
            where = "estimates"
            self.names = _check_names(list(estimates.columns), where)
            df = estimates.copy(deep=False)
            df.columns = self.names
            try:
                self._table = pa.Table.from_pandas(df, preserve_index=False)
            except (pa.ArrowException, TypeError, ValueError) as exc:
                raise LogError(f"cannot convert the table: {type(exc).__name__}: {exc}") from exc
            self.n_rows = len(df)
            self.attrs = dict(estimates.attrs)
            self.raw = dict(zip(self.names, self.names))
            return
        p = Path(estimates)
        self.path = p
        kind = _format(p)
        if not p.is_file():
            raise LogError("no such file" if not p.exists() else "not a file", path=str(p))
        if kind != "parquet":
            self._tmp = tempfile.TemporaryDirectory(prefix="castigliano-export-")
            staged = Path(self._tmp.name) / (p.name.split(".")[0] + ".parquet")
            csv_to_parquet(p, staged)
            p = staged
        try:
            self._file = pq.ParquetFile(p, pre_buffer=False, buffer_size=1 << 20)
            raw = list(self._file.schema_arrow.names)
        except Exception as exc:
            self.close()
            raise LogError(f"cannot read the Parquet file: {type(exc).__name__}: {exc}", path=str(self.path)) from exc
        self.names = _check_names(raw, str(self.path))
        self.raw = dict(zip(self.names, raw))
        self.n_rows = int(self._file.metadata.num_rows)
        from castigliano.validation import _file_attrs

        self.attrs = _file_attrs(self._file.schema_arrow)

    @property
    def where(self) -> str | None:
        return None if self.path is None else str(self.path)

    def blocks(self, columns: Sequence[str], block_rows: int) -> Iterator[Any]:
        """pyarrow tables of ``columns`` (named as in :attr:`names`), ``block_rows`` rows each, in order."""
        import pyarrow as pa

        cols = list(dict.fromkeys(columns))
        if self._table is not None:
            sub = self._table.select(cols)
            for a in range(0, self.n_rows, block_rows):
                yield sub.slice(a, block_rows)
            return
        raw = [self.raw[c] for c in cols]
        for batch in self._file.iter_batches(batch_size=block_rows, columns=raw, use_threads=False):
            yield pa.Table.from_batches([batch]).rename_columns(cols)

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> _Table:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _floats(block: Any, name: str | None) -> np.ndarray | None:
    """A column of a pyarrow block as float64 (nulls NaN), or None when ``name`` is None."""
    if name is None:
        return None
    import pyarrow as pa

    arr = block.column(name)
    if not (pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type) or pa.types.is_boolean(arr.type)):
        raise LogError(f"column is not numeric (type {arr.type})", column=name)
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)


def _prefixes(names: Sequence[str]) -> str:
    ps = dict.fromkeys(c.partition(".")[0] + ".*" if "." in c else c for c in names)
    return ", ".join(ps) or "(no columns)"


def _methods(names: Sequence[str]) -> list[str]:
    """The estimate methods of a table: heads ``m`` of ``m.<contact>.Fz`` columns that are a method
    name or carry ``m.ok`` / ``m.status`` (not the references ``meas``, ``true``)."""
    from castigliano.estimators.base import METHOD_NAMES

    have = set(names)
    heads = [c.split(".")[0] for c in names if c.count(".") == 2 and c.endswith(".Fz")]
    return [h for h in dict.fromkeys(heads)
            if h not in _NOT_METHODS and (h in METHOD_NAMES or f"{h}.ok" in have or f"{h}.status" in have)]  # fmt: skip


def _temporary_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    return Path(tmp)


class _TimeCheck:
    """``time`` finite and strictly increasing across blocks (a LogError names the first bad row)."""

    def __init__(self, where: str | None) -> None:
        self.last = -math.inf
        self.row = 0
        self.where = where

    def __call__(self, t: np.ndarray) -> None:
        bad = ~np.isfinite(t)
        if bad.any():
            r = int(np.argmax(bad))
            raise LogError(f"time is {t[r]!r}: every row needs a finite time", column="time", row=self.row + r,
                           path=self.where)  # fmt: skip
        steps = np.diff(np.concatenate([[self.last], t]))
        if (steps <= 0).any():
            r = int(np.argmax(steps <= 0))
            raise LogError(f"time must increase strictly (row {self.row + r} at {t[r]!r} s)", column="time",
                           row=self.row + r, path=self.where)  # fmt: skip
        self.last = float(t[-1])
        self.row += t.size


# -- OpenSim -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenSimExport:
    """What :func:`export_opensim` wrote.

    Attributes:
        mot: the external-loads data file.
        xml: the ``ExternalLoads`` XML referring to it.
        method: the estimate exported.
        bodies: contact → OpenSim body the force is applied to (the .mot columns are ``<contact>_...``).
        rows: data rows (``nRows``); columns: ``nColumns``, time included.
        zero_rows: per contact, rows written as zero force at the held point (no contact, CoP
            undefined, a NaN wrench, ``Fz`` below ``min_force_n``).
        not_ok_rows: rows whose ``<method>.ok`` is false (written as estimated when finite).
        spatial: whether the table had the spatial components (else they were written as zero).
        ground_height_m: the world height given to the points of application [m]; ``None``: each
            contact point's own height (the table's ``point.<c>.z``).
        min_force_n: the load below which a row was written as zero force [N] (0: the CoP's own rule).
        lateral_m: per contact of a planar table (no ``cop_y``), the world ``y`` given to its points
            of application [m] (REP-103: left > 0; OpenSim ``z_os = -y``).
        lateral_source: per such contact where that came from: ``"lateral"`` (given), ``"model <name>"``
            (its contact frame and sole, :func:`model_lateral_positions`) or ``"unknown"`` (0: the midline).
        notes: what the user should know (an unknown lateral position, a model other than the table's).
    """

    mot: Path
    xml: Path
    method: str
    bodies: dict[str, str]
    rows: int
    columns: int
    zero_rows: dict[str, int]
    not_ok_rows: int
    spatial: bool
    ground_height_m: float | None
    min_force_n: float = 0.0
    lateral_m: dict[str, float] = field(default_factory=dict)
    lateral_source: dict[str, str] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def summary(self) -> str:
        zeros = ", ".join(f"{c} {n}" for c, n in self.zero_rows.items())
        below = f" / Fz < {self.min_force_n:g} N" if self.min_force_n > 0 else ""
        return (f"OpenSim external loads from {self.method}: {self.rows} rows x {self.columns} columns, "
                + ", ".join(f"{c} -> {b}" for c, b in self.bodies.items())
                + f"; zero-force rows (no contact / CoP undefined / NaN{below}): {zeros}"
                + (f"; {self.not_ok_rows} rows not ok (written as estimated)" if self.not_ok_rows else "")
                + ("" if self.spatial else "; planar table: Fy, Mx, Mz written as zero")
                + ("; the CoP's world y: " + ", ".join(f"{c} {y:+.4g} m ({self.lateral_source.get(c, '')})"
                                                        for c, y in self.lateral_m.items()) if self.lateral_m else "")
                + "".join(f"\n  note: {n}" for n in self.notes))  # fmt: skip


def parse_bodies(bodies: str | Mapping[str, str] | None, contacts: Sequence[str]) -> dict[str, str]:
    """``contact -> OpenSim body`` for every contact: ``"left=calcn_l,right=calcn_r"`` or a mapping,
    the contacts it does not name from :data:`DEFAULT_BODIES`."""
    if bodies is None or (isinstance(bodies, str) and not bodies.strip()):
        given: dict[str, str] = {}
    elif isinstance(bodies, str):
        given = {}
        for item in bodies.split(","):
            key, eq, val = item.partition("=")
            if not eq or not key.strip() or not val.strip():
                raise InputError(f"expected contact=body items, e.g. left=calcn_l,right=calcn_r; got {item!r}",
                                 parameter="bodies")  # fmt: skip
            given[key.strip()] = val.strip()
    elif isinstance(bodies, Mapping):
        given = {str(k): str(v).strip() for k, v in bodies.items()}
    else:
        raise InputError(f"must be a 'contact=body,...' string or a mapping, got {type(bodies).__name__}",
                         parameter="bodies")  # fmt: skip
    unknown = [k for k in given if k not in contacts]
    if unknown:
        raise InputError(f"unknown contact {unknown[0]!r}; the table's contacts: {', '.join(contacts)}",
                         parameter="bodies")  # fmt: skip
    out = {c: given.get(c, DEFAULT_BODIES.get(c, "")) for c in contacts}
    missing = [c for c, b in out.items() if not b]
    if missing:
        raise InputError(f"no OpenSim body for contact(s) {', '.join(missing)}: name them, e.g. "
                         + ",".join(f"{c}=<body>" for c in missing), parameter="bodies")  # fmt: skip
    for c, b in out.items():
        if any(ch.isspace() for ch in b) or any(ch in b for ch in "<>&"):
            raise InputError(f"body name {b!r} of contact {c!r} has blanks or XML characters", parameter="bodies")
    return out


def parse_lateral(lateral: str | Mapping[str, float] | None, contacts: Sequence[str]) -> dict[str, float]:
    """``contact -> world y`` [m] (REP-103: left > 0) from ``"left=0.1,right=-0.1"`` or a mapping; only
    the contacts it names (each a contact of the table, a finite number)."""
    if lateral is None or (isinstance(lateral, str) and not lateral.strip()):
        return {}
    if isinstance(lateral, str):
        items: list[tuple[str, Any]] = []
        for item in lateral.split(","):
            key, eq, val = item.partition("=")
            if not eq or not key.strip() or not val.strip():
                raise InputError(f"expected contact=y items [m, world y, left > 0], e.g. left=0.1,right=-0.1; got "
                                 f"{item!r}", parameter="lateral")  # fmt: skip
            items.append((key.strip(), val.strip()))
    elif isinstance(lateral, Mapping):
        items = [(str(k), v) for k, v in lateral.items()]
    else:
        raise InputError(f"must be a 'contact=y,...' string or a mapping, got {type(lateral).__name__}",
                         parameter="lateral")  # fmt: skip
    out: dict[str, float] = {}
    for key, val in items:
        if key not in contacts:
            raise InputError(f"unknown contact {key!r}; the table's contacts: {', '.join(contacts)}",
                             parameter="lateral")  # fmt: skip
        if key in out:
            raise InputError(f"contact {key!r} is given twice", parameter="lateral")
        try:
            y = float(val) if not isinstance(val, bool) else math.nan
        except (TypeError, ValueError):
            y = math.nan
        if not math.isfinite(y):
            raise InputError(f"the lateral position of {key!r} must be a finite number [m], got {val!r}",
                             parameter="lateral")  # fmt: skip
        out[key] = y
    return out


def model_lateral_positions(model: Any) -> dict[str, float]:
    """``contact -> world y`` [m] of each contact of a model (a :class:`~castigliano.model.RobotModel`,
    a built-in name or a model file): its contact frame at the neutral configuration (base at the
    origin), moved to the middle of its sole's width when it has a sole polygon. A planar model's
    joints move in the x-z plane, so this ``y`` is its contacts' at every configuration (the exo2d
    builder: ``± hip_half_width``)."""
    import pinocchio as pin

    from castigliano.model import RobotModel

    if not isinstance(model, RobotModel):
        from castigliano.modelfile import load_model

        model = load_model(model)
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, model.neutral())
    out = {}
    for c in model.contacts:
        M = data.oMf[c.frame_id]
        local = np.zeros(3)
        sole = None if c.sole is None else np.asarray(c.sole, dtype=float)
        if sole is not None and sole.ndim == 2 and sole.shape[0] and sole.shape[1] >= 2:  # (x, y) vertices
            local[1] = 0.5 * (sole[:, 1].min() + sole[:, 1].max())  # only the width: the CoP's x is the table's
        out[c.name] = float((M.translation + M.rotation @ local)[1])
    return out


def mot_labels(contacts: Sequence[str]) -> list[str]:
    """The .mot's column labels: ``time``, then per contact ``<c>_force_vx|vy|vz`` (force [N]),
    ``<c>_force_px|py|pz`` (point of application [m]), ``<c>_torque_x|y|z`` (free moment [N m]),
    all in OpenSim's ground axes."""
    out = ["time"]
    for c in contacts:
        out += [f"{c}_force_v{a}" for a in "xyz"] + [f"{c}_force_p{a}" for a in "xyz"]
        out += [f"{c}_torque_{a}" for a in "xyz"]
    return out


def _identifiers(c: str) -> tuple[str, str, str]:
    return f"{c}_force_v", f"{c}_force_p", f"{c}_torque_"


class _Gaps:
    """The point of application over the rows of a contact without a wrench (docs/lab-data.md):
    within a run of such rows between two loaded rows, its first half holds the previous point, its
    second half the next one (the point moves where the force is zero on both sides, not at a
    touch-down or a lift-off); before the first loaded row the first point, after the last the
    last; a contact never loaded: ``origin``."""

    def __init__(self, valid: np.ndarray, edge_points: Mapping[int, np.ndarray], origin: np.ndarray) -> None:
        pad = np.diff(np.r_[0, valid.astype(np.int8), 0])
        self.starts = np.flatnonzero(pad == 1)  # first rows of the loaded runs
        self.ends = np.flatnonzero(pad == -1) - 1  # their last rows
        self.start_points = np.array([edge_points[int(r)] for r in self.starts]).reshape(-1, 3)
        self.end_points = np.array([edge_points[int(r)] for r in self.ends]).reshape(-1, 3)
        self.origin = origin
        self.n_missing = valid.size - int(valid.sum())

    def points(self, rows: np.ndarray) -> np.ndarray:
        """The held points of ``rows`` (table rows without a wrench), (len(rows), 3)."""
        out = np.tile(self.origin, (rows.size, 1))
        if rows.size == 0 or self.starts.size == 0:
            return out
        k = np.searchsorted(self.starts, rows)  # the next loaded run; k - 1 the previous one
        has_next = k < self.starts.size
        has_prev = k > 0
        nxt = np.where(has_next, self.starts[np.minimum(k, self.starts.size - 1)], 0)
        prv = np.where(has_prev, self.ends[np.maximum(k - 1, 0)], 0)
        use_next = has_next & (~has_prev | (nxt - rows < rows - prv))  # a tie: the previous point
        use_prev = has_prev & ~use_next
        out[use_next] = self.start_points[k[use_next]]
        out[use_prev] = self.end_points[k[use_prev] - 1]
        return out


def export_opensim(
    estimates: str | Path | pd.DataFrame,
    mot_path: str | Path,
    *,
    method: str | None = None,
    bodies: str | Mapping[str, str] | None = None,
    xml_path: str | Path | None = None,
    ground_height_m: float | None = None,
    min_force_n: float = 0.0,
    lateral: str | Mapping[str, float] | None = None,
    model: Any = None,
    block_rows: int = MOT_BLOCK_ROWS,
    progress: Callable[[int, int], None] | None = None,
) -> OpenSimExport:
    """Write an estimate's contact wrenches as an OpenSim external-loads ``.mot`` and its XML.

    Per contact ``c`` (docs/lab-data.md § OpenSim): the force ``F`` the ground exerts on the foot,
    applied at the centre of pressure ``p = (cop_x, cop_y, h)`` (``h``: the height of the contact point,
    ``point.<c>.z`` of the table, whose horizontal plane holds the CoP; ``ground_height_m`` when given or
    when the table has no ``point.*`` columns (0 by default: the odometry's stance soles); planar
    tables, which have no ``cop_y``: the contact's world ``y`` from ``lateral`` (``"left=0.1,right=-0.1"``
    or a mapping [m]), else from ``model`` (:func:`model_lateral_positions`), else 0 with a note),
    with the free moment about the vertical through it

        T_z = Mz + (Mx Fx + My Fy) / Fz,   T = (0, 0, T_z)

    (the table's moment ``M`` is about the contact point; the CoP lies on the horizontal plane
    through it, where the horizontal moments vanish). ``F``, ``p``, ``T`` go to OpenSim's ground by
    :data:`R_OPENSIM_FROM_WORLD`. A row without a CoP (no contact, ``Fz`` below the estimator's
    ``min_normal_force``) or with a NaN component writes zero force and torque at a held point
    (:class:`_Gaps`: the previous point of application over the first half of a run of such rows,
    the next one over the second half), so OpenSim's splines see no NaN and the point does not jump
    at a touch-down or a lift-off. ``min_force_n`` > 0 treats the rows whose ``Fz`` is below it the
    same way (gait labs threshold plates at 10-20 N: the CoP of a light load wanders). The table is
    read twice (the runs first), in blocks.

    The XML (``xml_path``, default: the ``.mot`` path with ``.xml``) holds one ``ExternalForce`` per
    contact (``applied_to_body`` from ``bodies``, force and point expressed in ground, identifiers
    ``<c>_force_v``, ``<c>_force_p``, ``<c>_torque_``) and ``datafile`` the ``.mot`` relative to the XML.
    ``progress(rows_done, rows)`` is called after each block.
    """
    mot = Path(mot_path)
    if mot.suffix.lower() not in (".mot", ".sto"):
        raise InputError(f"the OpenSim data file must end in .mot (or .sto), got {str(mot)!r}", parameter="opensim")
    xml = mot.with_suffix(".xml") if xml_path is None else Path(xml_path)
    if xml.suffix.lower() != ".xml" or xml.resolve() == mot.resolve():
        raise InputError(f"the ExternalLoads file must end in .xml, got {str(xml)!r}", parameter="xml")
    if ground_height_m is not None and (
        isinstance(ground_height_m, bool) or not isinstance(ground_height_m, int | float)
        or not math.isfinite(ground_height_m)
    ):
        raise InputError(f"must be a finite height [m], got {ground_height_m!r}", parameter="ground_height_m")
    if isinstance(min_force_n, bool) or not isinstance(min_force_n, int | float) or not min_force_n >= 0:
        raise InputError(f"must be a force >= 0 [N], got {min_force_n!r}", parameter="min_force_n")
    if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise InputError(f"must be an integer >= 1, got {block_rows!r}", parameter="block_rows")
    h = 0.0 if ground_height_m is None else float(ground_height_m)
    with _Table(estimates) as table:
        names = table.names
        have = set(names)
        methods = _methods(names)
        if not methods:
            raise LogError("no estimate columns (<method>.<contact>.Fz, written by castigliano estimate); the "
                           f"table has: {_prefixes(names)}", path=table.where)  # fmt: skip
        m = _pick_method(method, methods)
        contacts = [c.split(".")[1] for c in names if c.count(".") == 2 and c.startswith(f"{m}.") and c.endswith(".Fz")]
        comps = {c: {k: (f"{m}.{c}.{k}" if f"{m}.{c}.{k}" in have else None) for k in WRENCH_COMPONENTS}
                 for c in contacts}  # fmt: skip
        cops = {}
        for c in contacts:
            cx, cy = f"{m}.{c}.cop_x", f"{m}.{c}.cop_y"
            if cx not in have:
                raise LogError("missing: the centre of pressure of every contact is needed", column=cx,
                               path=table.where)  # fmt: skip
            if cy not in have and (comps[c]["Mx"] is not None or comps[c]["Fy"] is not None):
                raise LogError("missing: a spatial wrench needs the CoP's y", column=cy, path=table.where)
            cops[c] = (cx, cy if cy in have else None)
        from_table = ground_height_m is None
        heights = {c: (f"point.{c}.z" if from_table and f"point.{c}.z" in have else None) for c in contacts}
        spatial = any(comps[c][k] is not None for c in contacts for k in ("Fy", "Mx", "Mz"))
        for c in contacts:
            if any(ch.isspace() for ch in c):
                raise LogError(f"contact name {c!r} has blanks: it cannot name .mot columns",
                               column=f"{m}.{c}.Fz")  # fmt: skip
        body_of = parse_bodies(bodies, contacts)
        lateral_m, lateral_source, notes = _lateral(lateral, model, contacts, cops, table.attrs)
        labels = mot_labels(contacts)
        for c in contacts:  # OpenSim finds each vector by prefix: exactly three columns each
            for ident in _identifiers(c):
                n = sum(lab.startswith(ident) for lab in labels)
                if n != 3:
                    raise InputError(f"identifier {ident!r} of contact {c!r} matches {n} .mot columns, not 3: "
                                     "rename the contacts", parameter="bodies")  # fmt: skip
        if "time" not in have:
            raise LogError("missing: the .mot needs the time of every row", column="time", path=table.where)
        ok_col = f"{m}.ok" if f"{m}.ok" in have else None
        wcols = [n for c in contacts for n in (*comps[c].values(), *cops[c], heights[c]) if n is not None]
        cols = ["time", *wcols, *([ok_col] if ok_col else [])]
        if table.n_rows == 0:
            raise LogError("empty table: no rows to export", path=table.where)

        def wrench(block: Any, c: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            """Force, point of application, free moment (world, (n, 3)) and the rows that have them."""
            n = block.num_rows
            zero = np.zeros(n)
            v = {k: _floats(block, comps[c][k]) for k in WRENCH_COMPONENTS}
            F = np.stack([zero if v[k] is None else v[k] for k in ("Fx", "Fy", "Fz")], axis=1)
            M = np.stack([zero if v[k] is None else v[k] for k in ("Mx", "My", "Mz")], axis=1)
            cx, cy = (_floats(block, n_) for n_ in cops[c])
            hz = _floats(block, heights[c]) if heights[c] is not None else np.full(n, h)
            P = np.stack([cx, np.full(n, lateral_m.get(c, 0.0)) if cy is None else cy, hz], axis=1)
            T = np.zeros_like(F)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                T[:, 2] = M[:, 2] + (M[:, 0] * F[:, 0] + M[:, 1] * F[:, 1]) / F[:, 2]
            valid = np.isfinite(F).all(axis=1) & np.isfinite(P).all(axis=1) & np.isfinite(T[:, 2])
            if min_force_n > 0:
                valid &= F[:, 2] >= min_force_n
            return F, P, T, valid

        # first pass: the runs of rows with a wrench and their end points, per contact
        masks: dict[str, list[np.ndarray]] = {c: [] for c in contacts}
        edge_points: dict[str, dict[int, np.ndarray]] = {c: {} for c in contacts}
        row = 0
        for block in table.blocks(wcols, block_rows):
            for c in contacts:
                _, P, _, valid = wrench(block, c)
                masks[c].append(valid)
                ends = np.flatnonzero(valid & ~(np.r_[False, valid[:-1]] & np.r_[valid[1:], False]))
                edge_points[c].update({row + int(i): P[i] for i in ends})  # a run's first and last rows
            row += block.num_rows
        gaps = {c: _Gaps(np.concatenate(masks[c]), edge_points[c], np.array([0.0, lateral_m.get(c, 0.0), h]))
                for c in contacts}  # fmt: skip
        del masks, edge_points

        tmp = _temporary_beside(mot)
        zero_rows = {c: int(g.n_missing) for c, g in gaps.items()}
        not_ok = 0
        check = _TimeCheck(table.where)
        try:
            with open(tmp, "w", encoding="utf-8", newline="\n") as f:
                f.write(f"{mot.name}\nversion=1\nnRows={table.n_rows}\nnColumns={len(labels)}\ninDegrees=no\n"
                        "endheader\n" + "\t".join(labels) + "\n")  # fmt: skip
                for block in table.blocks(cols, block_rows):
                    t = _floats(block, "time")
                    assert t is not None
                    a = check.row
                    check(t)
                    if ok_col is not None:
                        okv = block.column(ok_col).to_numpy(zero_copy_only=False)
                        not_ok += int(np.sum(~np.asarray(okv, dtype=bool)))
                    out = [t]
                    for c in contacts:
                        F, P, T, valid = wrench(block, c)
                        F[~valid] = 0.0
                        T[~valid] = 0.0
                        miss = np.flatnonzero(~valid)
                        P[miss] = gaps[c].points(a + miss)
                        for v in (F, P, T):
                            os_v = v @ R_OPENSIM_FROM_WORLD.T
                            out += [os_v[:, 0], os_v[:, 1], os_v[:, 2]]
                    _write_rows(f, out)
                    if progress is not None:
                        progress(check.row, table.n_rows)
            os.replace(tmp, mot)
        finally:
            if tmp.exists():
                tmp.unlink()
    write_external_loads_xml(xml, mot, body_of, name=f"castigliano_{m}")
    return OpenSimExport(mot=mot, xml=xml, method=m, bodies=body_of, rows=table.n_rows, columns=len(labels),
                         zero_rows=zero_rows, not_ok_rows=not_ok, spatial=spatial,
                         ground_height_m=None if any(v is not None for v in heights.values()) else h,
                         min_force_n=float(min_force_n), lateral_m=lateral_m, lateral_source=lateral_source,
                         notes=tuple(notes))  # fmt: skip


def _lateral(
    lateral: str | Mapping[str, float] | None,
    model: Any,
    contacts: Sequence[str],
    cops: Mapping[str, tuple[str, str | None]],
    attrs: Mapping[str, Any],
) -> tuple[dict[str, float], dict[str, str], list[str]]:
    """The world y of the points of application of the contacts without ``cop_y``: given (``lateral``),
    from ``model``, else 0 (a note); with where each came from and the notes."""
    planar = [c for c in contacts if cops[c][1] is None]
    given = parse_lateral(lateral, contacts)
    spatial = [c for c in given if c not in planar]
    if spatial:
        raise InputError(f"contact {spatial[0]!r} has its CoP's y in the table (a spatial table): the lateral "
                         "position applies to planar tables only", parameter="lateral")  # fmt: skip
    notes: list[str] = []
    from_model: dict[str, float] = {}
    name = None
    if model is not None and planar:
        from castigliano.model import RobotModel

        if not isinstance(model, RobotModel):
            from castigliano.modelfile import load_model

            model = load_model(model)
        from_model, name = model_lateral_positions(model), model.name
        missing = [c for c in planar if c not in from_model]
        if missing:
            notes.append(f"model {name!r} has no contact {', '.join(missing)}")
        table_model = attrs.get("model")
        if table_model and name and str(table_model) != name:
            notes.append(f"the table was estimated with model {table_model!r}; the lateral positions are model "
                         f"{name!r}'s")  # fmt: skip
    ys: dict[str, float] = {}
    source: dict[str, str] = {}
    for c in planar:
        if c in given:
            ys[c], source[c] = given[c], "lateral"
        elif c in from_model:
            ys[c], source[c] = from_model[c], f"model {name}"
        else:
            ys[c], source[c] = 0.0, "unknown"
    unknown = [c for c in planar if source[c] == "unknown"]
    if unknown:
        example = ",".join(f"{c}={0.1 if c == 'left' else -0.1 if c == 'right' else 0.0:g}" for c in unknown)
        notes.append(f"planar table: no lateral position for {', '.join(unknown)}; written at world y = 0 (OpenSim "
                     "z = 0: on the midline, a 3-D OpenSim model would get frontal-plane moments that are not "
                     f"there): give --lateral {example} [m, world y, left > 0] or --model MODEL")  # fmt: skip
    return ys, source, notes


def _pick_method(method: str | None, methods: Sequence[str]) -> str:
    from castigliano.estimators.base import METHOD_NAMES

    if method is None:
        return next((m for m in METHOD_PREFERENCE if m in methods), methods[0])
    if method in methods:
        return method
    if method in METHOD_NAMES:
        raise InputError(f"method {method!r} is not in the table; it holds: {', '.join(methods)}", parameter="method")
    raise InputError(f"unknown method {method!r}; the table holds: {', '.join(methods)}", parameter="method")


def _write_rows(f: Any, columns: Sequence[np.ndarray]) -> None:
    """Tab-separated rows, each float as the shortest decimal that reads back to it."""
    import pyarrow as pa
    import pyarrow.compute as pc

    text = pc.binary_join_element_wise(*(pc.cast(pa.array(c), pa.string()) for c in columns), "\t")
    f.write("\n".join(text.to_pylist()))
    f.write("\n")


def write_external_loads_xml(path: str | Path, mot: str | Path, bodies: Mapping[str, str], *,
                             name: str = "castigliano") -> Path:  # fmt: skip
    """The ``ExternalLoads`` XML: one ``ExternalForce`` per contact of ``bodies`` reading the columns of
    :func:`mot_labels` from ``mot`` (``datafile`` relative to the XML's folder, as OpenSim resolves it)."""
    import xml.etree.ElementTree as ET

    path, mot = Path(path), Path(mot)
    rel = os.path.relpath(mot.resolve(), path.resolve().parent)
    doc = ET.Element("OpenSimDocument", Version="40000")
    loads = ET.SubElement(doc, "ExternalLoads", name=name)
    objects = ET.SubElement(loads, "objects")
    for c, body in bodies.items():
        fi, pi, ti = _identifiers(c)
        ef = ET.SubElement(objects, "ExternalForce", name=c)
        props = (("applied_to_body", body), ("force_expressed_in_body", "ground"),
                 ("point_expressed_in_body", "ground"), ("force_identifier", fi), ("point_identifier", pi),
                 ("torque_identifier", ti), ("data_source_name", mot.name))  # fmt: skip
        for tag, text in props:
            ET.SubElement(ef, tag).text = text
    ET.SubElement(loads, "groups")
    ET.SubElement(loads, "datafile").text = rel
    ET.indent(doc, space="\t")
    tmp = _temporary_beside(path)
    try:
        tmp.write_bytes(b'<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(doc, encoding="utf-8") + b"\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# -- MCAP (Foxglove) -----------------------------------------------------------------------------


def import_mcap() -> Any:
    """The ``mcap`` package's writer module, or :class:`MissingExtraError` (extra ``mcap``)."""
    try:
        import mcap.writer
    except ImportError as exc:
        raise MissingExtraError("mcap", "mcap") from exc
    return mcap.writer


@dataclass(frozen=True)
class McapTopic:
    """One MCAP channel: ``topic``, its JSON schema's ``schema_name`` and the message's fields, each a
    JSON path (``("force", "z")``) and the column it holds (None: the constant 0, a planar table's
    missing wrench component)."""

    topic: str
    schema_name: str
    fields: tuple[tuple[tuple[str, ...], str | None], ...]
    units: Mapping[tuple[str, ...], str] = field(default_factory=dict)

    def json_schema(self, types: Mapping[str, str]) -> dict[str, Any]:
        """The JSON schema of the messages; ``types`` maps a column to its JSON type."""
        root: dict[str, Any] = {"type": "object", "title": self.schema_name, "properties": {}}
        for path, col in self.fields:
            node = root
            for key in path[:-1]:
                node = node["properties"].setdefault(key, {"type": "object", "properties": {}})
            # a column's value may be null (NaN, a missing entry); a constant field is the number 0
            leaf: dict[str, Any] = {"type": "number" if col is None else [types[col], "null"]}
            if path in self.units:
                leaf["description"] = self.units[path]
            node["properties"][path[-1]] = leaf
        return root


_WRENCH_PATHS = {"Fx": ("force", "x"), "Fy": ("force", "y"), "Fz": ("force", "z"),
                 "Mx": ("torque", "x"), "My": ("torque", "y"), "Mz": ("torque", "z")}  # fmt: skip
_COP_PATHS = {"cop_x": ("cop", "x"), "cop_y": ("cop", "y")}


def mcap_topics(columns: Sequence[str]) -> list[McapTopic]:
    """The channels :func:`export_mcap` writes for a table's columns (docs/lab-data.md § Foxglove).

    - ``<src>.<contact>.<Fx..Mz|cop_x|cop_y>`` → ``/castigliano/<src>/<contact>/wrench``
      ``{force: {x, y, z}, torque: {x, y, z}, cop: {x[, y]}}`` (world axes, about the contact point;
      a planar table's missing force/torque components are 0); ``<Fx..Mz>_std`` →
      ``.../wrench_std`` with the components present; ``src`` is a method, ``meas`` or ``true``;
    - other columns ``<a>.<b>[...].<f>`` → ``/castigliano/<a>/<b>...`` field ``f`` (``energy.tau.<joint>``
      → ``/castigliano/energy/tau``); a method's own ``<m>.status|ok|energy|chi2...`` →
      ``/castigliano/<m>/status``; one-word columns (``time``, ``signal_flags``, ``contact_mode``,
      ``phase``) → ``/castigliano/status``.
    """
    names = [str(c) for c in columns]
    have = set(names)
    methods = {c.split(".")[0] for c in names if c.endswith((".ok", ".status")) and c.count(".") == 1}
    wrench_keys = (*WRENCH_COMPONENTS, *_COP_PATHS)
    std_keys = tuple(f"{k}_std" for k in WRENCH_COMPONENTS)
    topics: dict[str, dict[tuple[str, ...], str | None]] = {}
    kinds: dict[str, str] = {}

    def add(topic: str, kind: str, path: tuple[str, ...], col: str | None) -> None:
        fields = topics.setdefault(topic, {})
        kinds.setdefault(topic, kind)
        if path in fields:  # two columns on one field (e.g. 'status' and 'x.status'): the full name
            path = (col or ".".join(path),)
        fields[path] = col

    wrenches = {tuple(c.split(".")[:2]) for c in names if c.count(".") == 2 and c.split(".")[2] in WRENCH_COMPONENTS}
    for c in names:
        parts = c.split(".")
        if len(parts) == 3 and parts[2] in wrench_keys and (parts[0], parts[1]) in wrenches:
            src, contact, k = parts
            topic = f"/castigliano/{src}/{contact}/wrench"
            if topic not in topics:  # force and torque complete, in order
                for comp in WRENCH_COMPONENTS:
                    col = f"{src}.{contact}.{comp}"
                    add(topic, "wrench", _WRENCH_PATHS[comp], col if col in have else None)
            if k in _COP_PATHS:
                add(topic, "wrench", _COP_PATHS[k], c)
        elif len(parts) == 3 and parts[2] in std_keys:
            src, contact, k = parts
            add(f"/castigliano/{src}/{contact}/wrench_std", "wrench_std", _WRENCH_PATHS[k[:-4]], c)
        elif len(parts) == 1:
            add("/castigliano/status", "status", (c,), c)
        elif len(parts) == 2 and parts[0] in methods:
            add(f"/castigliano/{parts[0]}/status", "status", (parts[1],), c)
        else:
            add("/castigliano/" + "/".join(parts[:-1]), "values", (parts[-1],), c)
    out = []
    for topic, fields in topics.items():
        kind = kinds[topic]
        if kind == "wrench":
            schema = "castigliano.Wrench"
            units = {_WRENCH_PATHS[k]: "N, world axes (x forward, y left, z up)" for k in ("Fx", "Fy", "Fz")}
            units.update({_WRENCH_PATHS[k]: "N m about the contact point, world axes" for k in ("Mx", "My", "Mz")})
            units.update({p: "m, world frame (NaN/null: no CoP)" for p in _COP_PATHS.values()})
        elif kind == "wrench_std":
            schema, units = "castigliano.WrenchStd", {}
        else:
            schema, units = "castigliano." + topic.removeprefix("/castigliano/").replace("/", "."), {}
        # wrench fields: force, torque, cop in that order whatever the column order
        items = list(fields.items())
        if kind in ("wrench", "wrench_std"):
            order = {p: i for i, p in enumerate((*_WRENCH_PATHS.values(), *_COP_PATHS.values()))}
            items.sort(key=lambda kv: order.get(kv[0], len(order)))
        out.append(McapTopic(topic, schema, tuple(items), {p: u for p, u in units.items() if p in fields}))
    return out


@dataclass(frozen=True)
class McapExport:
    """What :func:`export_mcap` wrote: ``rows`` table rows as ``messages`` messages on ``topics``,
    in ``seconds`` of wall time."""

    path: Path
    rows: int
    messages: int
    topics: tuple[str, ...]
    seconds: float

    def summary(self) -> str:
        rate = self.messages / self.seconds if self.seconds > 0 else float("inf")
        return (f"MCAP: {self.rows} rows as {self.messages} messages on {len(self.topics)} topics "
                f"({rate:,.0f} messages/s)")  # fmt: skip


def _json_type(arrow_type: Any) -> str:
    import pyarrow as pa

    if pa.types.is_boolean(arrow_type):
        return "boolean"
    if pa.types.is_integer(arrow_type):
        return "integer"
    if pa.types.is_floating(arrow_type):
        return "number"
    return "string"


def _json_values(arr: Any) -> Any:
    """A pyarrow column as JSON value texts (no nulls): floats as the shortest decimal that reads back
    to them, non-finite floats and nulls as ``null``, strings quoted and escaped."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_decode()
    t = arr.type
    if pa.types.is_floating(t):
        text = pc.cast(arr, pa.string())
        return pc.if_else(pc.fill_null(pc.is_finite(arr), False), text, "null")
    if pa.types.is_integer(t) or pa.types.is_boolean(t):
        return pc.fill_null(pc.cast(arr, pa.string()), "null")
    strings = arr if pa.types.is_string(t) or pa.types.is_large_string(t) else pc.cast(arr, pa.string())
    enc = pc.dictionary_encode(strings)
    quoted = pa.array([json.dumps(s) for s in enc.dictionary.to_pylist()], pa.string())
    return pc.fill_null(pc.take(quoted, enc.indices), "null")


def _message_texts(block: Any, topic: McapTopic) -> list[bytes]:
    """The JSON text of each row's message on ``topic``, built column-wise (pyarrow compute)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    pieces: list[Any] = []
    lit = ""
    prev: tuple[str, ...] = ()
    for path, col in topic.fields:
        common = 0
        while common < min(len(prev), len(path) - 1) and prev[common] == path[common]:
            common += 1
        lit += "}" * (len(prev) - 1 - common) if prev else "{"
        if prev:
            lit += ","
        for key in path[common:-1]:
            lit += json.dumps(key) + ":{"
        lit += json.dumps(path[-1]) + ":"
        if col is None:
            lit += "0"
        else:
            pieces += [lit, _json_values(block.column(col))]
            lit = ""
        prev = path
    lit += "}" * len(prev)
    pieces.append(lit)
    if len(pieces) == 1:  # every field constant
        return [pieces[0].encode()] * block.num_rows
    joined = pc.binary_join_element_wise(*pieces, "")
    return pc.cast(joined, pa.binary()).to_pylist()


def export_mcap(
    estimates: str | Path | pd.DataFrame,
    mcap_path: str | Path,
    *,
    block_rows: int = MCAP_BLOCK_ROWS,
    compression: str = "zstd",
    topics: str | Sequence[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> McapExport:
    """Write every column of an estimate table as MCAP messages for Foxglove.

    One JSON-schema channel per group of columns (:func:`mcap_topics`), one message per row and
    channel, its log and publish time the row's ``time`` in nanoseconds (``round(time · 1e9)``; the
    exact float is the ``time`` field of ``/castigliano/status``). Floats are written as the shortest
    decimal that reads back to them, NaN as ``null``: read back, the messages equal the table.
    ``topics``: glob patterns (a list, or comma-separated) of the topics to write, e.g.
    ``"/castigliano/fused/*"``; default all. The mcap package's writer costs a few µs per message
    (docs/lab-data.md § Foxglove, *Speed*): fewer topics, proportionally faster. The table is read
    and written in blocks of ``block_rows`` rows (messages in time order); ``progress(rows_done,
    rows)`` is called after each.
    """
    import time as _time

    writer_mod = import_mcap()
    from castigliano import __version__

    p = Path(mcap_path)
    if p.suffix.lower() != ".mcap":
        raise InputError(f"the MCAP file must end in .mcap, got {str(p)!r}", parameter="mcap")
    if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise InputError(f"must be an integer >= 1, got {block_rows!r}", parameter="block_rows")
    kinds = {"zstd": "ZSTD", "lz4": "LZ4", "none": "NONE"}
    if compression not in kinds:
        raise InputError(f"must be one of {', '.join(kinds)}, got {compression!r}", parameter="compression")
    t0 = _time.perf_counter()
    with _Table(estimates) as table:
        if "time" not in table.names:
            raise LogError("missing: MCAP messages need the time of every row", column="time", path=table.where)
        if table.n_rows == 0:
            raise LogError("empty table: no rows to export", path=table.where)
        topics = _select_topics(mcap_topics(table.names), topics)
        schema_types = _column_types(table)
        tmp = _temporary_beside(p)
        messages = 0
        check = _TimeCheck(table.where)
        try:
            with open(tmp, "wb") as f:
                w = writer_mod.Writer(f, compression=getattr(writer_mod.CompressionType, kinds[compression]))
                w.start(profile="", library=f"castigliano {__version__}")
                schema_ids: dict[str, int] = {}
                channels = []
                for tp in topics:
                    data = json.dumps(tp.json_schema(schema_types), separators=(",", ":"))
                    key = tp.schema_name + "\0" + data
                    if key not in schema_ids:
                        schema_ids[key] = w.register_schema(name=tp.schema_name, encoding="jsonschema",
                                                            data=data.encode())  # fmt: skip
                    channels.append(w.register_channel(topic=tp.topic, message_encoding="json",
                                                       schema_id=schema_ids[key]))  # fmt: skip
                meta = {"source": "" if table.path is None else table.path.name, "rows": str(table.n_rows)}
                for k, v in table.attrs.items():  # the table's attributes (model, weight), as text
                    meta[str(k)] = v if isinstance(v, str) else json.dumps(v, default=str)
                w.add_metadata("castigliano", meta)
                add = w.add_message
                used = ["time", *(c for tp in topics for _, c in tp.fields if c is not None)]
                for block in table.blocks(used, block_rows):
                    t = _floats(block, "time")
                    assert t is not None
                    check(t)
                    if t[0] < 0:
                        raise LogError(f"time {t[0]!r} s is negative: MCAP log times are unsigned nanoseconds",
                                       column="time", row=check.row - t.size)  # fmt: skip
                    ns = np.round(t * 1e9).astype(np.int64).tolist()
                    texts = [_message_texts(block, tp) for tp in topics]
                    per_channel = list(zip(channels, texts))
                    for i, stamp in enumerate(ns):
                        for cid, msgs in per_channel:
                            add(cid, stamp, msgs[i], stamp)
                    messages += len(ns) * len(channels)
                    if progress is not None:
                        progress(check.row, table.n_rows)
                w.finish()
            os.replace(tmp, p)
        finally:
            if tmp.exists():
                tmp.unlink()
    return McapExport(path=p, rows=table.n_rows, messages=messages, topics=tuple(tp.topic for tp in topics),
                      seconds=_time.perf_counter() - t0)  # fmt: skip


def _select_topics(topics: list[McapTopic], patterns: str | Sequence[str] | None) -> list[McapTopic]:
    """The topics matching any of the glob ``patterns`` (all when None); InputError for a pattern that
    matches none."""
    from fnmatch import fnmatchcase

    if patterns is None:
        return topics
    pats = [x.strip() for x in patterns.split(",")] if isinstance(patterns, str) else [str(x) for x in patterns]
    pats = [x for x in pats if x]
    if not pats:
        raise InputError("no topic pattern given", parameter="topics")
    for pat in pats:
        if not any(fnmatchcase(tp.topic, pat) for tp in topics):
            raise InputError(f"pattern {pat!r} matches no topic; the table's topics: "
                             + ", ".join(tp.topic for tp in topics), parameter="topics")  # fmt: skip
    return [tp for tp in topics if any(fnmatchcase(tp.topic, pat) for pat in pats)]


def _column_types(table: _Table) -> dict[str, str]:
    import pyarrow as pa

    if table._table is not None:
        schema = table._table.schema
    else:
        schema = table._file.schema_arrow
    out = {}
    for name in table.names:
        t = schema.field(table.raw[name]).type
        if pa.types.is_dictionary(t):
            t = t.value_type
        out[name] = _json_type(t)
    return out

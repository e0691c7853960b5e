"""A 3D view of an estimate table: the robot moving, each method's contact forces beside the plates',
the centres of pressure, scrubbable in time (``castigliano view``, docs/view.md).

Two layers:

* :func:`build_scene` turns an estimate table (and the model) into a :class:`ViewScene` of plain
  arrays — the bodies' world poses per sample, their triangle meshes, one force track per source
  (method or reference) and contact — with numpy only, so that it is tested without a viewer;
* :func:`show` draws a scene with `viser <https://viser.studio>`_ (the ``view`` extra): a live
  server with a time slider (``serve=True``) and/or a self-contained HTML file with a playback bar
  (``save="view.html"``; ``.viser``: the raw recording), which :func:`load_recording` reads back.

Frames and signs (docs/conventions.md): world REP-103 (x forward, y left, z up). A contact's force
``F`` (world axes) is drawn as an arrow of length ``force_scale |F|`` [m] from the source's centre
of pressure ``x_cop = x_p − My/Fz`` (spatial also ``y_cop = y_p + Mx/Fz``) on the horizontal plane
through the contact point ``p`` (NaN when ``Fz < min_normal_force``: the arrow starts at ``p``).
On a planar model the sources stand side by side along y, ``spacing`` apart, centred on ``p``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import InputError, LogError, MissingExtraError
from castigliano.model import RobotModel

__all__ = [
    "Body",
    "ForceTrack",
    "ViewScene",
    "build_scene",
    "load_recording",
    "show",
]

#: default arrow scale [m/N]: 1 mm per newton (the exo2d's weight, 483 N, is a 0.48 m arrow)
FORCE_SCALE = 1e-3
#: [m] distance between the sources' arrows along y on a planar model
SPACING = 0.04
#: [N] below this normal force a centre of pressure is not drawn (as the pipeline's reference CoPs)
MIN_NORMAL_FORCE = 1.0
#: [m] radius of the capsules drawn along a link's segments
LINK_RADIUS = 0.025
#: [m] segments shorter than this are not drawn (the link gets its inertia box instead)
MIN_SEGMENT = 0.01
#: RGB of each source: the report's colours for the methods (docs/validation.md), black for the plates
COLORS: dict[str, tuple[int, int, int]] = {
    "meas": (20, 20, 20),
    "true": (120, 120, 120),
    "energy": (31, 119, 180),
    "energy_exact": (31, 119, 180),
    "pinv": (255, 127, 14),
    "energy_linear": (44, 160, 44),
    "nlp": (23, 190, 207),
    "fused": (148, 103, 189),
}
COLOR_NAMES = {(20, 20, 20): "black", (120, 120, 120): "grey", (31, 119, 180): "blue", (255, 127, 14): "orange",
               (44, 160, 44): "green", (23, 190, 207): "cyan", (148, 103, 189): "purple", (140, 86, 75): "brown",
               (227, 119, 194): "pink", (188, 189, 34): "olive"}  # fmt: skip
_OTHER = ((140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207))
REFERENCES = ("meas", "true")
_LINK_COLOR = (176, 182, 190)
_SOLE_COLOR = (90, 96, 104)


@dataclass(frozen=True)
class Body:
    """A rigid body drawn as one triangle mesh in the frame ``frame`` (a Pinocchio frame).

    Attributes:
        name: scene name (the URDF link, or ``sole/<contact>``).
        frame: the Pinocchio frame whose world placement moves the mesh.
        vertices: ``(n, 3)`` [m] in that frame; faces: ``(m, 3)`` int32 vertex indices.
        color: RGB.
        source: ``"urdf"`` (the URDF's visuals), ``"capsules"`` (segments to the child joints),
            ``"inertia"`` (the box of equal inertia at the centre of mass) or ``"sole"``.
    """

    name: str
    frame: str
    vertices: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    color: tuple[int, int, int] = _LINK_COLOR
    source: str = "capsules"


@dataclass(frozen=True)
class ForceTrack:
    """One source's force on one contact, per sample, in world axes.

    Attributes:
        source: a method of the table (``energy``, ``fused``, ``pinv``...) or a reference (``meas``, ``true``).
        contact: the contact name.
        force: ``(S, 3)`` [N] ``(Fx, Fy, Fz)`` (``Fy = 0`` planar); NaN rows are not drawn.
        point: ``(S, 3)`` [m] the contact point (the model's contact frame origin) from the configurations.
        cop: ``(S, 3)`` [m] the centre of pressure on the horizontal plane through ``point``, NaN
            below ``min_normal_force``.
        tail: ``(S, 3)`` [m] where the arrow starts: ``cop`` (or ``point`` where it is NaN) plus the
            planar side-by-side offset ``offset``.
        offset: ``(3,)`` [m] that offset (zero on a spatial model).
    """

    source: str
    contact: str
    force: np.ndarray = field(repr=False)
    point: np.ndarray = field(repr=False)
    cop: np.ndarray = field(repr=False)
    tail: np.ndarray = field(repr=False)
    offset: np.ndarray = field(repr=False)


@dataclass
class ViewScene:
    """Everything :func:`show` draws, as arrays (S samples, B bodies).

    Attributes:
        time: ``(S,)`` [s].
        bodies: the bodies; ``position (S, B, 3)`` [m] and ``wxyz (S, B, 4)`` (unit quaternion,
            scalar first) are their world placements (rows without a configuration keep the last one).
        tracks: one :class:`ForceTrack` per source and contact, methods first, then the reference.
        methods: the table's methods shown; reference: ``"meas"``, ``"true"`` or ``None``.
        force_scale: [m/N] arrow length per newton.
        states: where the configurations came from (``"table"``: the ``state.*`` columns, or ``"log"``).
        notes: what the scene left out or approximated.
    """

    time: np.ndarray
    bodies: tuple[Body, ...]
    position: np.ndarray
    wxyz: np.ndarray
    tracks: tuple[ForceTrack, ...]
    methods: tuple[str, ...]
    reference: str | None
    force_scale: float
    states: str
    model: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(t.source for t in self.tracks))

    def track(self, source: str, contact: str) -> ForceTrack:
        """The track of ``source`` on ``contact`` (:class:`InputError` naming the known ones)."""
        for t in self.tracks:
            if t.source == source and t.contact == contact:
                return t
        known = ", ".join(f"{t.source}/{t.contact}" for t in self.tracks)
        raise InputError(f"no force track {source}/{contact}; the scene has {known}", parameter="track")

    def arrow(self, source: str, contact: str, row: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(tail, head)`` [m] world points of the arrow at sample ``row``: ``head = tail +
        force_scale F``; ``None`` when that row has no force."""
        t = self.track(source, contact)
        f = t.force[row]
        if not np.all(np.isfinite(f)) or not np.all(np.isfinite(t.tail[row])):
            return None
        return t.tail[row].copy(), t.tail[row] + self.force_scale * f


def color(source: str, index: int = 0) -> tuple[int, int, int]:
    """RGB of a source (the report's colours; others cycle)."""
    return COLORS.get(source, _OTHER[index % len(_OTHER)])


# -- the model's geometry ------------------------------------------------------------------------


def _rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if text is None:
        return np.full(n, default)
    vals = [float(v) for v in text.split()]
    if len(vals) != n:
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return np.array(vals)


def _origin(el: ET.Element | None) -> tuple[np.ndarray, np.ndarray]:
    o = el.find("origin") if el is not None else None
    if o is None:
        return np.eye(3), np.zeros(3)
    return _rpy_matrix(_floats(o.get("rpy"), 3)), _floats(o.get("xyz"), 3)


def _urdf_text(model: RobotModel) -> tuple[str | None, Path | None]:
    """The URDF of a model loaded from a model file (the builder's generated text or the file) and
    the directory its relative mesh paths start from; ``(None, None)`` for a model built in memory."""
    mb = model.spec.get("multibody") if model.spec else None
    if not isinstance(mb, Mapping):
        return None, None
    base = model.source.parent if model.source is not None else Path.cwd()
    if "builder" in mb:
        from castigliano import exo2d

        return exo2d.urdf(model.spec["exo2d"], name=model.name), base
    path = base / str(mb.get("urdf", ""))
    try:
        return path.read_text(encoding="utf-8"), path.parent
    except OSError:
        return None, None


def _resolve_mesh(filename: str, urdf_dir: Path) -> Path | None:
    """A URDF mesh reference as a file: ``package://pkg/rel`` (``pkg`` looked for in the URDF's
    directory and its parents), ``file://`` or a path relative to the URDF."""
    if filename.startswith("file://"):
        p = Path(filename[7:])
        return p if p.exists() else None
    if filename.startswith("package://"):
        pkg, _, rel = filename[10:].partition("/")
        for d in (urdf_dir, *urdf_dir.parents):
            for cand in (d / pkg / rel, d / rel) if d.name != pkg else (d / rel,):
                if cand.exists():
                    return cand
        return None
    p = Path(filename)
    p = p if p.is_absolute() else urdf_dir / p
    return p if p.exists() else None


def _load_mesh(path: Path, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        import trimesh
    except ImportError as exc:  # viser depends on trimesh
        raise MissingExtraError("trimesh", "view") from exc
    mesh = trimesh.load(str(path), force="mesh")
    return np.asarray(mesh.vertices, dtype=float) * scale, np.asarray(mesh.faces, dtype=np.int32)


def _urdf_visuals(xml: str, urdf_dir: Path, notes: list[str]) -> tuple[dict[str, list], dict[str, tuple]]:
    """Per link: its visuals as ``(vertices, faces)`` in the link frame (``None`` for one that could
    not be read, with a note), and its inertial as ``(mass, com (3,), rotation (3, 3), inertia (3, 3))``
    (the inertia about the centre of mass in the inertial frame, rotated by ``rotation`` into the link's)."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        notes.append(f"the URDF could not be read for its visuals ({exc}); simple shapes")
        return {}, {}
    visuals: dict[str, list] = {}
    inertials: dict[str, tuple] = {}
    for link in root.iter("link"):
        name = link.get("name", "")
        ine = link.find("inertial")
        if ine is not None and ine.find("mass") is not None and ine.find("inertia") is not None:
            R, c = _origin(ine)
            i = ine.find("inertia")
            assert i is not None
            g = {k: float(i.get(k, "0")) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
            inertia = np.array(
                [[g["ixx"], g["ixy"], g["ixz"]], [g["ixy"], g["iyy"], g["iyz"]], [g["ixz"], g["iyz"], g["izz"]]]
            )
            inertials[name] = (float(ine.find("mass").get("value", "0")), c, R, inertia)  # type: ignore[union-attr]
        for vis in link.findall("visual"):
            geo = vis.find("geometry")
            if geo is None or len(geo) == 0:
                continue
            R, p = _origin(vis)
            shape = geo[0]
            try:
                if shape.tag == "box":
                    v, f = box_mesh(_floats(shape.get("size"), 3))
                elif shape.tag == "cylinder":
                    r, length = float(shape.get("radius", "0")), float(shape.get("length", "0"))
                    v, f = cylinder_mesh(r, length)
                elif shape.tag == "sphere":
                    v, f = capsule_mesh(np.zeros(3), np.zeros(3), float(shape.get("radius", "0")))
                elif shape.tag == "mesh":
                    path = _resolve_mesh(shape.get("filename", ""), urdf_dir)
                    if path is None:
                        notes.append(f"link {name}: mesh {shape.get('filename')!r} not found; drawn as simple shapes")
                        visuals.setdefault(name, [])
                        visuals[name].append(None)
                        continue
                    v, f = _load_mesh(path, _floats(shape.get("scale"), 3, 1.0))
                else:
                    continue
            except MissingExtraError:
                raise
            except Exception as exc:  # any reader error of trimesh: the link is drawn with simple shapes
                notes.append(f"link {name}: visual {shape.tag} unreadable ({exc}); drawn as simple shapes")
                visuals.setdefault(name, []).append(None)
                continue
            visuals.setdefault(name, []).append((v @ R.T + p, f))
    return visuals, inertials


def box_mesh(size: Sequence[float], center: Sequence[float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box of edge lengths ``size`` [m] centred on ``center``: ``(8, 3)`` vertices, ``(12, 3)`` faces."""
    h = 0.5 * np.asarray(size, dtype=float)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * h + center
    f = [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
    return v, np.array(f, dtype=np.int32)


def _frame_along(d: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is the unit vector ``d``."""
    z = d / np.linalg.norm(d)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def capsule_mesh(p0: Sequence[float], p1: Sequence[float], radius: float, n: int = 16, rings: int = 4) -> tuple:
    """A capsule (sphere-swept segment ``p0 → p1``, radius [m]); a sphere when ``p0 = p1``."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    R = _frame_along(d) if length > 0 else np.eye(3)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    polar = np.concatenate([np.linspace(-np.pi / 2, 0, rings + 1), np.linspace(0, np.pi / 2, rings + 1)])
    zoff = np.concatenate([np.zeros(rings + 1), np.full(rings + 1, length)])
    verts = []
    for th, zo in zip(polar, zoff):
        r, z = radius * math.cos(th), radius * math.sin(th) + zo
        verts.append(np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n, z)]))
    v = np.vstack(verts)
    faces = []
    for k in range(len(polar) - 1):
        for i in range(n):
            a, b = k * n + i, k * n + (i + 1) % n
            faces += [[a, b, b + n], [a, b + n, a + n]]
    return v @ R.T + p0, np.array(faces, dtype=np.int32)


def cylinder_mesh(radius: float, length: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along z, centred on the origin (the URDF's ``<cylinder>``)."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([radius * np.cos(phi), radius * np.sin(phi)])
    v = np.vstack(
        [
            np.column_stack([ring, np.full(n, -length / 2)]),
            np.column_stack([ring, np.full(n, length / 2)]),
            [[0, 0, -length / 2], [0, 0, length / 2]],
        ]
    )
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, j + n], [i, j + n, i + n], [2 * n, j, i], [2 * n + 1, i + n, j + n]]
    return v, np.array(f, dtype=np.int32)


def inertia_box(mass: float, inertia: np.ndarray) -> np.ndarray | None:
    """Edge lengths ``(a, b, c)`` [m] of the homogeneous box with the principal moments of ``inertia``
    (``I_x = m (b² + c²) / 12``...: ``a² = 6 (I_y + I_z − I_x) / m``); ``None`` for no mass."""
    if not mass > 0:
        return None
    w = np.linalg.eigvalsh(inertia)  # principal moments, sorted; the box is then rotated (see _inertia_body)
    sq = 6.0 * (w.sum() - 2.0 * w) / mass
    return np.sqrt(np.clip(sq, (0.01) ** 2, None))


def _merge(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.vstack(vs), np.vstack(fs).astype(np.int32)


def model_bodies(model: RobotModel, notes: list[str] | None = None) -> tuple[Body, ...]:
    """The bodies of ``model`` as meshes in their link frames: the URDF's visuals where present,
    else capsules from the link's origin to each child joint (or fixed joint) origin, else (no such
    segment, e.g. a foot or a payload) the box of equal inertia at the centre of mass; plus each
    contact's sole polygon as a thin plate in its contact frame."""
    import pinocchio as pin

    notes = [] if notes is None else notes
    xml, urdf_dir = _urdf_text(model)
    visuals, inertials = _urdf_visuals(xml, urdf_dir, notes) if xml is not None and urdf_dir is not None else ({}, {})
    P = model.pin
    bodies: list[Body] = []
    for fid, fr in enumerate(P.frames):
        if fr.type != pin.FrameType.BODY or fr.name == "universe":
            continue
        vis = visuals.get(fr.name, [])
        if vis and all(v is not None for v in vis):
            v, f = _merge(vis)
            bodies.append(Body(fr.name, fr.name, v, f, _LINK_COLOR, "urdf"))
            continue
        inv = fr.placement.inverse()
        segs = []
        for k, other in enumerate(P.frames):
            if k == fid or other.parentFrame != fid:
                continue
            if other.type == pin.FrameType.JOINT:  # a child joint: its origin from its joint placement
                jid = other.parentJoint
                end = (inv * P.jointPlacements[jid]).translation if P.parents[jid] == fr.parentJoint else None
            elif other.type == pin.FrameType.FIXED_JOINT:
                end = (inv * other.placement).translation
            else:
                end = None
            if end is not None and np.linalg.norm(end) >= MIN_SEGMENT:
                segs.append(capsule_mesh(np.zeros(3), end, LINK_RADIUS))
        if segs:
            v, f = _merge(segs)
            bodies.append(Body(fr.name, fr.name, v, f, _LINK_COLOR, "capsules"))
            continue
        ine = inertials.get(fr.name)
        if ine is None:  # a model without URDF text: the inertia Pinocchio holds for the body's joint
            I = P.inertias[fr.parentJoint]
            if P.frames[fr.parentFrame].type == pin.FrameType.JOINT and I.mass > 0:
                local = inv * pin.SE3(np.eye(3), I.lever)
                ine = (I.mass, local.translation, inv.rotation, I.inertia)
        if ine is None or not ine[0] > 0:
            continue
        mass, com, R, inertia = ine
        _, U = np.linalg.eigh(R @ inertia @ R.T)
        size = inertia_box(mass, inertia)
        v, f = box_mesh(size)
        v = v @ U.T + com
        bodies.append(Body(fr.name, fr.name, v, f, _LINK_COLOR, "inertia"))
    for c in model.contacts:
        if c.sole is None:
            v, f = capsule_mesh(np.zeros(3), np.zeros(3), 0.015)
        else:
            v, f = _sole_plate(np.asarray(c.sole, dtype=float))
        bodies.append(Body(f"sole/{c.name}", c.frame, v, f, _SOLE_COLOR, "sole"))
    return tuple(bodies)


def _sole_plate(poly: np.ndarray, thickness: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """A thin prism on the sole polygon ``(n, 2)`` [m], its top face at ``z = 0`` of the contact frame."""
    n = len(poly)
    top = np.column_stack([poly, np.zeros(n)])
    bottom = np.column_stack([poly, np.full(n, -thickness)])
    v = np.vstack([top, bottom])
    f = [[0, i, i + 1] for i in range(1, n - 1)] + [[n, n + i + 1, n + i] for i in range(1, n - 1)]
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j + n, j], [i, i + n, j + n]]
    return v, np.array(f, dtype=np.int32)


# -- states and forces from the tables -------------------------------------------------------------


def table_methods(table: pd.DataFrame, model: RobotModel) -> tuple[str, ...]:
    """The methods of an estimate table: heads ``m`` with ``m.status`` (or ``m.ok``) and every
    wrench column ``m.<contact>.<component>``."""
    heads = dict.fromkeys(str(c).partition(".")[0] for c in table.columns if "." in str(c))
    out = []
    for h in heads:
        if h in REFERENCES or not (f"{h}.status" in table.columns or f"{h}.ok" in table.columns):
            continue
        if all(f"{h}.{c}.{k}" in table.columns for c in model.contact_names for k in model.wrench_components):
            out.append(h)
    return tuple(out)


def _column(table: pd.DataFrame, name: str) -> np.ndarray:
    if name not in table.columns:
        raise LogError("missing column: the view needs it", column=name)
    try:
        return pd.to_numeric(table[name], errors="raise").to_numpy(dtype=float, na_value=np.nan)
    except (ValueError, TypeError) as exc:
        raise LogError(f"column is not numeric ({exc})", column=name) from exc


def view_columns(names: Sequence[str], model: RobotModel) -> list[str]:
    """The columns of an estimate table the view reads: ``time``, ``state.*``, every
    ``<source>.<contact>.<component>`` and the methods' ``.status`` / ``.ok``."""
    ends = tuple(f".{c}.{k}" for c in model.contact_names for k in model.wrench_components)
    return [n for n in names if n == "time" or n.startswith("state.") or n.endswith((*ends, ".status", ".ok"))]


def read_view_table(path: str | Path, model: RobotModel) -> pd.DataFrame:
    """The columns of the estimate table at ``path`` that the view needs (:func:`view_columns`; a
    Parquet file reads only those), numeric columns checked like a log's (:func:`castigliano.io.read_log`)."""
    from castigliano.io import _check_names, coerce_numeric, read_log

    p = Path(path)
    name = p.name.lower()
    if not p.exists():
        raise LogError("no such file", path=str(p))
    if not name.endswith((".parquet", ".pq")):
        df = read_log(p)
        return df[view_columns(list(df.columns), model)]
    import pyarrow.parquet as pq

    try:
        names = _check_names(pq.read_schema(p).names, str(p))
        df = pq.read_table(p, columns=view_columns(names, model)).to_pandas()
    except (OSError, ValueError) as exc:
        raise LogError(f"cannot read the Parquet file: {exc}", path=str(p)) from exc
    return coerce_numeric(df, path=str(p))


def configurations_from_log(model: RobotModel, table: pd.DataFrame, log: pd.DataFrame) -> np.ndarray:
    """``(S, nq)``: the configurations ``castigliano estimate`` (default options: odometry fixed
    point, contact check) rebuilds from the input ``log`` of ``table``, row for row (for a table
    written before the ``state.*`` columns; a table estimated with other options may differ)."""
    from castigliano.io import validate_log
    from castigliano.odometry import deflection_consistent_signals, odometry_applies
    from castigliano.pipeline import make_estimator
    from castigliano.signals import SignalOptions, prepare

    if len(log) != len(table):
        raise LogError(
            f"the input log has {len(log)} rows, the estimate table {len(table)}: not the table's log", column="time"
        )
    t_log, t_est = _column(log, "time"), _column(table, "time")
    bad = np.flatnonzero(~np.isclose(t_log, t_est, rtol=0.0, atol=1e-9))
    if bad.size:
        raise LogError(
            f"the input log's time {t_log[bad[0]]:.9g} s differs from the table's {t_est[bad[0]]:.9g} s: "
            "not the table's log",
            column="time",
            row=int(bad[0]),
        )
    opts = SignalOptions()
    info = validate_log(log, model, max_nan_gap=opts.max_nan_gap)
    if odometry_applies(model, info):
        sig, _, _ = deflection_consistent_signals(log, model, make_estimator("energy", model), opts, info)
    else:
        sig = prepare(log, model, opts, info=info)
    return sig.Q


def _quaternions_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1).reshape(*R.shape[:-2], 4)


def _ffill(x: np.ndarray) -> np.ndarray:
    """Rows with a NaN take the last finite row (the first finite one before it)."""
    ok = np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1)
    if ok.all() or not ok.any():
        return x
    idx = np.where(ok, np.arange(len(ok)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(ok))] = int(np.argmax(ok))
    return x[idx]


def build_scene(
    model: RobotModel,
    table: pd.DataFrame,
    *,
    log: pd.DataFrame | None = None,
    methods: Sequence[str] | None = None,
    reference: str | None = "meas",
    force_scale: float = FORCE_SCALE,
    spacing: float = SPACING,
    min_normal_force: float = MIN_NORMAL_FORCE,
) -> ViewScene:
    """The scene of an estimate table (docs/log-format.md, Estimate columns).

    The configurations are the table's ``state.*`` columns (what the estimators used), else rebuilt
    from the input ``log`` (:func:`configurations_from_log`). ``methods``: default every method of
    the table; ``reference``: ``"meas"`` (the plates), ``"true"`` (the simulator) or ``None``; a
    reference whose columns the table lacks is left out with a note (named explicitly: refused).

    Raises:
        LogError: a missing or non-numeric column (named), a log that is not the table's.
        InputError: a bad option (``methods``, ``reference``, ``force_scale``...).
    """
    from castigliano.kinematics import KinematicTree
    from castigliano.pipeline import STATE_PREFIX, state_configurations

    for name, v in (("force_scale", force_scale), ("spacing", spacing), ("min_normal_force", min_normal_force)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0) or (name == "force_scale" and v == 0):
            raise InputError(
                f"must be a finite number {'> 0' if name == 'force_scale' else '>= 0'}, got {v!r}", parameter=name
            )
    if reference not in (*REFERENCES, None):
        raise InputError(f"must be meas, true or None, got {reference!r}", parameter="reference")
    if len(table) == 0:
        raise LogError("the estimate table has no rows", column="time")
    time = _column(table, "time")
    found = table_methods(table, model)
    if methods is None:
        meths = found
        if not meths:
            raise LogError(
                "no method's wrench columns (<method>.<contact>.<component> with <method>.status) in the table; "
                f"contacts {', '.join(model.contact_names)}, components {', '.join(model.wrench_components)}",
                column=f"energy.{model.contact_names[0]}.{model.wrench_components[0]}",
            )
    else:
        meths = tuple(methods)
        for m in meths:
            for c in model.contact_names:
                for k in model.wrench_components:
                    if f"{m}.{c}.{k}" not in table.columns:
                        raise LogError(
                            f"no such method in the table (methods found: {', '.join(found) or 'none'})",
                            column=f"{m}.{c}.{k}",
                        )
    notes: list[str] = []
    ref = reference
    if ref is not None:
        cols = [f"{ref}.{c}.{k}" for c in model.contact_names for k in model.wrench_components]
        missing = [c for c in cols if c not in table.columns]
        if missing:
            notes.append(f"no {ref}.* wrench columns in the table ({missing[0]}...): no reference arrows")
            ref = None
    # configurations
    if any(str(c).startswith(STATE_PREFIX) for c in table.columns) or log is None:
        Q = state_configurations(model, table)
        states = "table"
    else:
        Q = configurations_from_log(model, table, log)
        states = "log"
        notes.append("configurations rebuilt from the input log (default estimate options)")
    finite = np.isfinite(Q).all(axis=1)
    if not finite.any():
        raise LogError(
            "no row has a finite configuration", column=f"{STATE_PREFIX}base.x" if states == "table" else None
        )
    Q = _ffill(Q)
    bodies = model_bodies(model, notes)
    frames = list(dict.fromkeys(b.frame for b in bodies))
    contact_frames = [c.frame for c in model.contacts]
    tree = KinematicTree.from_pinocchio(model.pin, frames + contact_frames)
    pos, rot = tree.frame_placements_batch(Q)
    fidx = {f: i for i, f in enumerate(frames)}
    bi = [fidx[b.frame] for b in bodies]
    position = pos[:, bi]
    wxyz = _quaternions_wxyz(rot[:, bi])
    points = pos[:, len(frames) :]  # (S, k, 3) contact points
    sources = [*meths, *([ref] if ref else [])]
    planar = model.base == "planar"
    tracks = []
    for s_i, src in enumerate(sources):
        off = np.array([0.0, (s_i - (len(sources) - 1) / 2) * spacing, 0.0]) if planar else np.zeros(3)
        for k, c in enumerate(model.contact_names):
            comp = {name: _column(table, f"{src}.{c}.{name}") for name in model.wrench_components}
            zero = np.zeros(len(table))
            force = np.column_stack([comp["Fx"], comp.get("Fy", zero), comp["Fz"]])
            p = points[:, k]
            fz = comp["Fz"]
            loaded = np.isfinite(fz) & (fz >= max(min_normal_force, 1e-12))
            safe = np.where(loaded, fz, 1.0)
            cop = p.copy()
            cop[:, 0] = p[:, 0] - comp["My"] / safe
            if not planar:
                cop[:, 1] = p[:, 1] + comp["Mx"] / safe
            cop[~loaded] = np.nan
            tail = np.where(np.isfinite(cop), cop, p) + off
            tracks.append(ForceTrack(src, c, force, p, cop, tail, off))
    return ViewScene(
        time, bodies, position, wxyz, tuple(tracks), tuple(meths), ref, float(force_scale), states, model.name, notes
    )


# -- the viewer (viser) ----------------------------------------------------------------------------


def import_viser() -> Any:
    """``viser``, or :class:`MissingExtraError` naming the ``view`` extra."""
    try:
        import viser
    except ImportError as exc:
        raise MissingExtraError("viser", "view") from exc
    return viser


#: [m] the arrows' shaft and head radii
_SHAFT, _HEAD = 0.011, 0.026
#: [m] radius of a centre-of-pressure marker
_COP_RADIUS = 0.018


class _Drawn:
    """The scene's viser nodes and how to move them to a sample."""

    def __init__(self, server: Any, scene: ViewScene):
        self.scene = scene
        sc = server.scene
        sc.set_up_direction("+z")
        lo = np.nanmin(scene.position[..., :2].reshape(-1, 2), axis=0) - 1.0
        hi = np.nanmax(scene.position[..., :2].reshape(-1, 2), axis=0) + 1.0
        size = np.ceil(hi - lo)
        sc.add_grid(
            "/ground",
            width=float(size[0]),
            height=float(size[1]),
            cell_size=0.1,
            section_size=1.0,
            plane="xy",
            position=(float(lo[0] + size[0] / 2), float(lo[1] + size[1] / 2), 0.0),
        )
        self.bodies = [
            sc.add_mesh_simple(
                f"/robot/{b.name}",
                vertices=b.vertices.astype(np.float32),
                faces=b.faces,
                color=b.color,
                flat_shading=False,
            )
            for b in scene.bodies
        ]
        self.arrows, self.cops = [], []
        for i, t in enumerate(scene.tracks):
            rgb = color(t.source, i)
            self.arrows.append(
                sc.add_arrows(
                    f"/forces/{t.source}/{t.contact}",
                    points=np.zeros((1, 2, 3), dtype=np.float32),
                    colors=rgb,
                    shaft_radius=_SHAFT,
                    head_radius=_HEAD,
                    head_length=0.06,
                )
            )
            self.cops.append(sc.add_icosphere(f"/cop/{t.source}/{t.contact}", radius=_COP_RADIUS, color=rgb))
        self.shown = -1

    def at(self, row: int) -> None:
        s = self.scene
        for b, h in enumerate(self.bodies):
            h.position = s.position[row, b]
            h.wxyz = s.wxyz[row, b]
        for t, a, c in zip(s.tracks, self.arrows, self.cops):
            arrow = s.arrow(t.source, t.contact, row)
            a.visible = arrow is not None and bool(np.linalg.norm(arrow[1] - arrow[0]) > 1e-4)
            if a.visible:
                a.points = np.stack(arrow)[None].astype(np.float32)
            cop = t.cop[row]
            c.visible = bool(np.all(np.isfinite(cop)))
            if c.visible:
                c.position = cop + t.offset
        self.shown = row


def _row(time: np.ndarray, t: float) -> int:
    """The first row at or after ``t`` [s] (the last row after the end)."""
    return int(np.clip(np.searchsorted(time, t - 1e-12), 0, len(time) - 1))


def _frames_at(time: np.ndarray, fps: float) -> np.ndarray:
    """Rows shown at ``fps`` frames per second of log time: the first row at or after each frame time."""
    t = np.arange(time[0], time[-1] + 0.5 / fps, 1.0 / fps)
    rows = np.searchsorted(time, t - 1e-12)
    return np.unique(np.clip(rows, 0, len(time) - 1))


def _camera(cam: Any, scene: ViewScene, row: int = 0) -> None:
    """From the robot's right side (−y, REP-103), a little ahead and above, the robot at ``row`` left of centre
    (the controls take the right of the page)."""
    c = np.nanmean(scene.position[row], axis=0)
    target = (float(c[0]) + 0.35, float(c[1]), 0.6 * float(c[2]))
    cam.fov = math.radians(45.0)
    cam.look_at = target
    cam.position = (target[0] + 1.1, target[1] - 2.9, target[2] + 0.35)
    cam.up = (0.0, 0.0, 1.0)


def show(
    scene: ViewScene,
    *,
    save: str | Path | None = None,
    serve: bool = False,
    host: str = "127.0.0.1",
    port: int = 8080,
    fps: float = 50.0,
    block: bool = True,
    start: float | None = None,
) -> Any:
    """Draw ``scene`` with viser.

    ``save``: write ``.html`` (self-contained: the viser client with the recording embedded and a
    playback bar to scrub, pause and change speed; opens offline in any browser) or ``.viser`` (the
    raw recording, for viser's own player); the recording holds the rows at ``fps`` frames per
    second of log time. ``serve``: a live server on ``host:port`` (the next free port if taken)
    with a time slider over every row (at ``start`` [s] first), play and speed; ``block`` keeps it running until Ctrl-C,
    else the server is returned (``server.stop()`` ends it).
    Returns the server when serving without blocking, else the path written (or ``None``)."""
    import contextlib
    import io

    viser = import_viser()
    if save is None and not serve:
        raise InputError("nothing to do: give save=<file.html|file.viser> and/or serve=True", parameter="save")
    if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
        raise InputError(f"must be a finite number > 0, got {fps!r}", parameter="fps")
    out = None
    if save is not None:
        out = Path(save)
        if out.suffix not in (".html", ".viser"):
            raise InputError(f"the recording must be a .html or .viser file, got {str(out)!r}", parameter="save")
        out.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: this server only records
            rec_server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
            try:
                _record(rec_server, scene, out, fps)
            finally:
                rec_server.stop()
    if not serve:
        return out
    with contextlib.redirect_stdout(io.StringIO()):  # the caller says where it serves (server.get_port())
        server = viser.ViserServer(host=host, port=port, verbose=False)
    _serve(server, scene, start)
    if not block:
        return server
    import time as _time

    try:
        while True:
            _time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return out


def _record(server: Any, scene: ViewScene, out: Path, fps: float) -> None:
    rec = server.get_scene_serializer()
    _camera(server.initial_camera, scene)
    drawn = _Drawn(server, scene)
    rows = _frames_at(scene.time, fps)
    prev = None
    for r in rows:
        if prev is not None:
            rec.insert_sleep(float(scene.time[r] - scene.time[prev]))
        drawn.at(int(r))
        prev = r
    if out.suffix == ".html":
        out.write_text(rec.as_html(), encoding="utf-8")
    else:
        out.write_bytes(rec.serialize())


def legend(scene: ViewScene) -> str:
    """The sources and their colours, and the arrows' scale (markdown)."""
    items = []
    for i, s in enumerate(scene.sources):
        name = COLOR_NAMES.get(color(s, i), "rgb" + str(color(s, i)))
        items.append(f"**{s}**{' (plates)' if s == 'meas' else ''}: {name}")
    return "  \n".join([*items, f"arrows: {scene.force_scale * 1e3:g} mm per N, from each CoP (spheres)"])


def _serve(server: Any, scene: ViewScene, start: float | None = None) -> None:
    S = len(scene.time)
    t0, t1 = float(scene.time[0]), float(scene.time[-1])
    _camera(server.initial_camera, scene, 0 if start is None else _row(scene.time, start))
    drawn = _Drawn(server, scene)
    gui = server.gui
    gui.add_markdown(legend(scene))
    step = float(np.median(np.diff(scene.time))) if S > 1 else 1.0
    first = t0 if start is None else float(np.clip(start, t0, t1))
    slider = gui.add_slider("time [s]", min=t0, max=max(t1, t0 + step), step=step, initial_value=first)
    playing = gui.add_checkbox("play", initial_value=False)
    speed = gui.add_dropdown("speed", options=("0.1x", "0.25x", "0.5x", "1x", "2x"), initial_value="1x")
    label = gui.add_text("row", initial_value="0", disabled=True)

    def goto(t: float) -> None:
        row = _row(scene.time, t)
        if row != drawn.shown:
            with server.atomic():
                drawn.at(row)
            label.value = str(row)

    slider.on_update(lambda _: goto(float(slider.value)))
    goto(first)

    import threading
    import time as _time

    def player() -> None:  # runs while "play" is ticked
        last = _time.monotonic()
        while playing.value:
            _time.sleep(1 / 30)
            now = _time.monotonic()
            t = float(slider.value) + (now - last) * float(speed.value.rstrip("x"))
            slider.value = t0 if t > t1 else t
            last = now

    playing.on_update(lambda _: threading.Thread(target=player, daemon=True).start() if playing.value else None)


def load_recording(path: str | Path) -> dict[str, Any]:
    """Read back a recording written by :func:`show` (``.html`` or ``.viser``): ``{"durationSeconds",
    "messages": [(time, message dict), ...], "viserVersion", ...}``. Raises :class:`LogError` for a
    file that holds no viser recording."""
    import base64
    import re

    try:
        import msgspec
        import zstandard
    except ImportError as exc:  # viser's dependencies
        raise MissingExtraError("viser", "view") from exc
    p = Path(path)
    if p.suffix == ".html":
        m = re.search(r'window\.__VISER_EMBED_DATA__="([A-Za-z0-9+/=]*)"', p.read_text(encoding="utf-8"))
        if m is None:
            raise LogError("no embedded viser recording in this HTML file", path=str(p))
        blob = base64.b64decode(m.group(1))
    else:
        blob = p.read_bytes()
    try:
        size = int.from_bytes(blob[:8], "little")
        inner = zstandard.ZstdDecompressor().decompress(blob[8:], max_output_size=size)
        n = int.from_bytes(inner[:8], "little")
        return msgspec.msgpack.decode(inner[8 : 8 + n])
    except (zstandard.ZstdError, msgspec.DecodeError, ValueError) as exc:
        raise LogError(f"not a viser recording ({exc})", path=str(p)) from exc

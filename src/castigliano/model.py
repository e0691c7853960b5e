"""Robot model: a rigid multibody (Pinocchio) + a floating base kind + named contacts +
compliant elements.

The rigid-body dynamics all come from Pinocchio; this module only says which rows of the
equations of motion belong to the floating base, which joints carry a spring and with which
law, and where each contact wrench is expressed.

Conventions (``docs/conventions.md``): SI units, world frame ROS REP-103 (x forward, y left,
z up), contact wrenches in world-aligned axes at the contact point, ordered
``(Fx, Fz, My)`` for a planar base and ``(Fx, Fy, Fz, Mx, My, Mz)`` for a spatial one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from castigliano.errors import InputError, ModelError, UnknownNameError
from castigliano.laws import ComplianceLaw, LawTable

BaseKind = Literal["planar", "spatial"]

#: wrench component names and their rows in Pinocchio's 6D (linear; angular) Jacobian
WRENCH_COMPONENTS: dict[str, tuple[tuple[str, ...], tuple[int, ...]]] = {
    "planar": (("Fx", "Fz", "My"), (0, 2, 4)),
    "spatial": (("Fx", "Fy", "Fz", "Mx", "My", "Mz"), (0, 1, 2, 3, 4, 5)),
}
N_BASE = {"planar": 3, "spatial": 6}

_REVOLUTE = (
    "JointModelRX",
    "JointModelRY",
    "JointModelRZ",
    "JointModelRevoluteUnaligned",
    "JointModelRUBX",
    "JointModelRUBY",
    "JointModelRUBZ",
    "JointModelRevoluteUnboundedUnaligned",
)
_PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")


ContactKind = Literal["flat", "point", "line"]
CONTACT_KINDS: tuple[str, ...] = ("flat", "point", "line")
#: default friction coefficient of a contact [-]: dry rubber or a shoe sole on a floor is ~0.6-1.0; the
#: bound is enforced only when violated, so the default errs high (it must not invent slip constraints)
FRICTION = 1.0


@dataclass(frozen=True)
class Contact:
    """A foot (or any body) that can touch the environment.

    Attributes:
        name: contact name used in results and logs (e.g. ``"left"``).
        frame: Pinocchio frame whose origin is the contact point where the wrench is expressed.
        frame_id: its index in the Pinocchio model.
        sole: sole polygon ``(n, 2)`` [m] in the contact frame's x-y plane, or ``None``.
        kind: ``"flat"`` (full wrench: 6D spatial, ``Fx, Fz, My`` planar), ``"point"`` (a force, no
            moment about the contact point) or ``"line"`` (no moment about the line's axis; planar:
            the same as a point, ``My = 0``).
        axis: ``(3,)`` unit direction of a line contact in the contact frame (default ``y``).
        friction: friction coefficient ``mu`` of the friction pyramid ``|F_t| <= mu F_z`` [-].
    """

    name: str
    frame: str
    frame_id: int
    sole: np.ndarray | None = field(default=None, repr=False)
    kind: ContactKind = "flat"
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]), repr=False)
    friction: float = FRICTION


#: default encoder counts of an SEA joint [rad]: a 17-bit link-side encoder, and a 14-bit motor-side
#: encoder behind a 100:1 gear (the MIRAD-like exo2d and its bench)
LINK_RESOLUTION = 2.0 * np.pi / 2**17
MOTOR_RESOLUTION = 2.0 * np.pi / 2**14 / 100.0
#: default relative uncertainty of a spring law's load (a calibrated SEA spring: a few %)
LAW_SIGMA = 0.02
#: default velocity scale of the smoothed Coulomb friction ``F tanh(qd / v)`` [rad/s | m/s]
FRICTION_VELOCITY = 0.01


@dataclass(frozen=True)
class CompliantElement:
    """A spring on one joint (SEA spring or structural compliance).

    Attributes:
        joint: joint name; the element's load is that joint's generalized force [N m | N].
        law: constitutive law ``load = f(deflection)``.
        kind: ``"rotational"`` (load N m, deflection rad) or ``"translational"`` (N, m).
        encoder: whether the joint position is measured; if not, the kinematics take it at 0.
        source: where the parameters come from (free text from the model file).
        link_resolution, motor_resolution: [rad | m] one count of the link-side and of the
            motor-side encoder at the joint (the fused estimator's measured deflection
            ``a = motor − q`` has the variance ``(link² + motor²) / 12`` of two quantizations).
        law_sigma: relative uncertainty of the law's load [-] (the fused estimator's weight).
        damping: [N m s/rad | N s/m] viscous damping ``c`` in parallel with the spring, on the
            deflection rate: the SEA's joint load is ``f(a) + c ȧ − F tanh(q̇ / v)`` (docs/design.md (F2)).
        friction: [N m | N] Coulomb friction level ``F`` of the joint's bearing, opposing the link's
            motion ``q̇``; friction_velocity: [rad/s | m/s] its smoothing scale ``v``; viscous:
            [N m s/rad | N s/m] the bearing's viscous friction ``b``, also on ``q̇``: the joint load
            is ``f(a) + c ȧ − F tanh(q̇ / v) − b q̇``.
    """

    joint: str
    law: ComplianceLaw
    kind: Literal["rotational", "translational"]
    encoder: bool = True
    source: str = ""
    link_resolution: float = LINK_RESOLUTION
    motor_resolution: float = MOTOR_RESOLUTION
    law_sigma: float = LAW_SIGMA
    damping: float = 0.0
    friction: float = 0.0
    friction_velocity: float = FRICTION_VELOCITY
    viscous: float = 0.0

    @property
    def measurement_variance(self) -> float:
        """Variance [rad² | m²] of a measured deflection ``motor − q`` from the two encoders' counts."""
        return (self.link_resolution**2 + self.motor_resolution**2) / 12.0


class RobotModel:
    """A floating-base robot with contacts and compliant elements.

    Build one with :func:`castigliano.load_model` (a built-in name or a model file) or directly
    from a Pinocchio model with :meth:`from_pinocchio`.
    """

    def __init__(
        self,
        name: str,
        pin_model: pin.Model,
        base: BaseKind,
        contacts: Sequence[tuple[Any, ...] | Contact],
        compliance: Sequence[CompliantElement],
        *,
        passive: Sequence[str] = (),
        length_scale: float = 1.0,
        spec: Mapping[str, Any] | None = None,
        source: Path | None = None,
    ):
        if base not in N_BASE:
            raise ModelError(f"base must be 'planar' or 'spatial', got {base!r}", parameter="model.base", value=base)
        if not (np.isfinite(length_scale) and length_scale > 0):
            raise ModelError(f"must be > 0, got {length_scale}", parameter="model.length_scale", value=length_scale)
        self.name = name
        self.pin = pin_model
        self.base: BaseKind = base
        self.length_scale = float(length_scale)
        self.spec: Mapping[str, Any] = spec or {}
        self.source = source
        self.n_base = N_BASE[base]
        root = pin_model.joints[1] if pin_model.njoints > 1 else None
        if root is None or root.nv != self.n_base or root.idx_v != 0:
            raise ModelError(
                f"a {base} base needs a root joint with {self.n_base} velocity coordinates first in the model",
                parameter="model.base",
                value=base,
            )
        # joints after the root: all must have one velocity coordinate
        self.joint_names: tuple[str, ...] = tuple(pin_model.names[2:])
        self._joint_ids: dict[str, int] = {}
        for jid in range(2, pin_model.njoints):
            jm = pin_model.joints[jid]
            if jm.nv != 1:
                raise ModelError(
                    f"joint {pin_model.names[jid]!r} has {jm.nv} velocity coordinates; only 1-dof joints are supported",
                    parameter="multibody",
                    value=pin_model.names[jid],
                )
            self._joint_ids[pin_model.names[jid]] = jid
        # contacts
        cts = []
        seen: set[str] = set()
        for spec_c in contacts:
            if isinstance(spec_c, Contact):
                axis = spec_c.axis if spec_c.kind == "line" else None
                spec_c = (spec_c.name, spec_c.frame, spec_c.sole, spec_c.kind, axis, spec_c.friction)
            cname, frame, sole = spec_c[:3]
            kind, axis, friction = (*spec_c[3:], *("flat", None, FRICTION)[len(spec_c) - 3 :])
            if cname in seen:
                raise ModelError(f"duplicate contact name {cname!r}", parameter="contact", value=cname)
            seen.add(cname)
            if not pin_model.existFrame(frame):
                raise UnknownNameError(
                    frame, "frame", [f.name for f in pin_model.frames], parameter=f"contact.{cname}.frame"
                )
            cts.append(_contact(cname, frame, pin_model.getFrameId(frame), sole, kind, axis, friction, base))
        if not cts:
            raise ModelError("a model needs at least one contact", parameter="contact")
        self.contacts: tuple[Contact, ...] = tuple(cts)
        # compliant elements
        els: list[CompliantElement] = []
        seen = set()
        for el in compliance:
            self._check_joint(el.joint, f"compliance.{el.joint}.joint")
            if el.joint in seen:
                raise ModelError(
                    f"joint {el.joint!r} has two compliance entries", parameter="compliance", value=el.joint
                )
            seen.add(el.joint)
            kind = self._joint_kind(el.joint)
            els.append(replace(el, kind=kind))
        self.elements: tuple[CompliantElement, ...] = tuple(els)
        for p in passive:
            self._check_joint(p, "model.passive")
            if p in seen:
                raise ModelError(f"joint {p!r} is both passive and compliant", parameter="model.passive", value=p)
        self.passive: tuple[str, ...] = tuple(passive)

    # -- construction helpers --------------------------------------------------------------
    def _check_joint(self, name: str, parameter: str) -> None:
        if name not in self._joint_ids:
            raise UnknownNameError(name, "joint", list(self.joint_names), parameter=parameter)

    def _joint_kind(self, name: str) -> Literal["rotational", "translational"]:
        short = self.pin.joints[self._joint_ids[name]].shortname()
        if short in _REVOLUTE:
            return "rotational"
        if short in _PRISMATIC:
            return "translational"
        raise ModelError(
            f"joint {name!r} of type {short} cannot carry a spring", parameter=f"compliance.{name}", value=short
        )

    def with_law(self, joint: str, law: ComplianceLaw) -> RobotModel:
        """A copy of this model with the law of ``joint``'s compliant element replaced."""
        if joint not in {e.joint for e in self.elements}:
            raise UnknownNameError(joint, "compliant joint", [e.joint for e in self.elements], parameter="joint")
        els = [replace(e, law=law) if e.joint == joint else e for e in self.elements]
        return self._copy(elements=els)

    def with_laws(self, laws: Mapping[str, ComplianceLaw]) -> RobotModel:
        """A copy with several laws replaced (``{joint: law}``)."""
        model = self
        for joint, law in laws.items():
            model = model.with_law(joint, law)
        return model

    def _copy(self, *, elements: Sequence[CompliantElement]) -> RobotModel:
        return RobotModel(
            self.name,
            self.pin,
            self.base,
            list(self.contacts),
            elements,
            passive=self.passive,
            length_scale=self.length_scale,
            spec=self.spec,
            source=self.source,
        )

    # -- derived quantities ---------------------------------------------------------------
    @property
    def nq(self) -> int:
        return int(self.pin.nq)

    @property
    def nv(self) -> int:
        return int(self.pin.nv)

    @property
    def n_joints(self) -> int:
        """Number of joint (non-base) velocity coordinates."""
        return self.nv - self.n_base

    @property
    def contact_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.contacts)

    @property
    def element_names(self) -> tuple[str, ...]:
        return tuple(e.joint for e in self.elements)

    @property
    def wrench_components(self) -> tuple[str, ...]:
        return WRENCH_COMPONENTS[self.base][0]

    @property
    def wrench_rows(self) -> tuple[int, ...]:
        """Rows of Pinocchio's 6D frame Jacobian (linear; angular) kept for each contact."""
        return WRENCH_COMPONENTS[self.base][1]

    @property
    def wrench_dim(self) -> int:
        return len(self.wrench_rows)

    @cached_property
    def wrench_scale(self) -> np.ndarray:
        """Per-component scale of the stacked contact wrench: 1 for forces, ``length_scale`` for
        moments. The energy estimator works in ``w / wrench_scale`` (all in newtons)."""
        per = np.array([1.0 if c.startswith("F") else self.length_scale for c in self.wrench_components])
        return np.tile(per, len(self.contacts))

    def joint_index(self, name: str) -> int:
        """Index of joint ``name`` among the joint (non-base) velocity coordinates."""
        self._check_joint(name, "joint")
        return int(self.pin.joints[self._joint_ids[name]].idx_v) - self.n_base

    @cached_property
    def element_indices(self) -> np.ndarray:
        """Joint-row index of each compliant element."""
        return np.array([self.joint_index(e.joint) for e in self.elements], dtype=np.int64)

    @cached_property
    def passive_indices(self) -> np.ndarray:
        return np.array([self.joint_index(p) for p in self.passive], dtype=np.int64)

    @cached_property
    def laws(self) -> LawTable:
        """The packed law table of the compliant elements, in element order."""
        return LawTable.pack([e.law for e in self.elements])

    @cached_property
    def contact_tree(self) -> Any:
        """The compiled :class:`~castigliano.kinematics.KinematicTree` of the contact frames (contact
        order), or ``None`` when Pinocchio has a joint type it does not support."""
        from castigliano.kinematics import KinematicTree

        try:
            return KinematicTree.from_robot(self)
        except ModelError:
            return None

    @cached_property
    def total_mass(self) -> float:
        """Total mass [kg]."""
        return float(pin.computeTotalMass(self.pin))

    @property
    def gravity(self) -> float:
        """Gravity magnitude [m/s^2] (along -z)."""
        return float(-self.pin.gravity.linear[2])

    @property
    def weight(self) -> float:
        """Total weight [N]."""
        return self.total_mass * self.gravity

    # -- configurations -------------------------------------------------------------------
    def neutral(self) -> np.ndarray:
        """Neutral configuration (base at the origin, all joints at zero)."""
        return pin.neutral(self.pin)

    def configuration(
        self,
        base: Sequence[float] | None = None,
        joints: Mapping[str, float] | None = None,
    ) -> np.ndarray:
        """Configuration vector ``q`` from a base pose and named joint positions.

        Args:
            base: planar ``(x, z, pitch)`` [m, m, rad]; spatial ``(x, y, z, qx, qy, qz, qw)``
                (position [m] and unit quaternion). Default: at the origin.
            joints: joint positions [rad | m] by name; joints not named stay at zero.
        """
        q = self.neutral()
        if base is not None:
            b = np.asarray(base, dtype=float)
            nq_root = self.pin.joints[1].nq
            if b.shape != (nq_root,):
                raise InputError(f"base pose must have {nq_root} entries, got shape {b.shape}", parameter="base")
            q[:nq_root] = b
        for name, value in (joints or {}).items():
            self._check_joint(name, "joints")
            jm = self.pin.joints[self._joint_ids[name]]
            if jm.nq == 2:  # unbounded revolute: (cos, sin)
                q[jm.idx_q : jm.idx_q + 2] = (np.cos(value), np.sin(value))
            else:
                q[jm.idx_q] = value
        return q

    def describe(self) -> str:
        """A short human-readable summary."""
        lines = [
            f"model {self.name!r}: {self.base} base, nq={self.nq}, nv={self.nv}, "
            f"total mass {self.total_mass:.2f} kg (weight {self.weight:.1f} N)",
            "contacts: " + ", ".join(f"{c.name} @ {c.frame}" for c in self.contacts),
            "compliant elements:",
        ]
        for e in self.elements:
            lines.append(f"  {e.joint:<16} {e.kind:<13} {e.law!r}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, base={self.base!r}, nv={self.nv}, contacts={self.contact_names})"


def _contact(
    name: str,
    frame: str,
    frame_id: int,
    sole: np.ndarray | None,
    kind: str,
    axis: Any,
    friction: Any,
    base: str,
) -> Contact:
    """A checked :class:`Contact` (``ModelError`` naming ``contact.<name>.<key>``)."""
    path = f"contact.{name}"
    if kind not in CONTACT_KINDS:
        raise ModelError(
            f"unknown contact kind {kind!r}; use 'flat', 'point' or 'line'", parameter=f"{path}.kind", value=kind
        )
    if kind == "point" and sole is not None:
        raise ModelError("a point contact has no sole (its centre of pressure is the point)", parameter=f"{path}.sole")
    if axis is None:
        axis = np.array([0.0, 1.0, 0.0])
    elif kind != "line":
        raise ModelError("only a line contact has an axis", parameter=f"{path}.axis", value=axis)
    try:
        ax = np.asarray(axis, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise ModelError("must be a direction [x, y, z]", parameter=f"{path}.axis", value=axis) from None
    norm = float(np.linalg.norm(ax))
    if not (np.all(np.isfinite(ax)) and norm > 0):
        raise ModelError("must be a finite non-zero direction [x, y, z]", parameter=f"{path}.axis", value=axis)
    ax = ax / norm
    if kind == "line" and base == "planar" and abs(ax[1]) < 1.0 - 1e-9:
        raise ModelError(
            "a planar line contact rolls about the plane's normal: its axis must be y ([0, 1, 0])",
            parameter=f"{path}.axis",
            value=axis,
        )
    if isinstance(friction, bool) or not isinstance(friction, int | float | np.floating):
        raise ModelError(f"must be a number, got {friction!r}", parameter=f"{path}.friction", value=friction)
    if not (np.isfinite(friction) and friction > 0):
        raise ModelError(f"must be a finite number > 0, got {friction}", parameter=f"{path}.friction", value=friction)
    return Contact(name, frame, frame_id, sole, kind, ax, float(friction))  # type: ignore[arg-type]


def planar_root_joint() -> pin.JointModel:
    """The planar sagittal floating base: translation x, translation z, rotation about y."""
    j = pin.JointModelComposite()
    j.addJoint(pin.JointModelPX())
    j.addJoint(pin.JointModelPZ())
    j.addJoint(pin.JointModelRY())
    return j


def root_joint(base: BaseKind) -> pin.JointModel:
    return planar_root_joint() if base == "planar" else pin.JointModelFreeFlyer()


def add_contact_frame(pin_model: pin.Model, name: str, parent_frame: str, point: np.ndarray) -> str:
    """Add an operational frame at ``point`` [m] in ``parent_frame``; returns its name."""
    fid = pin_model.getFrameId(parent_frame)
    parent = pin_model.frames[fid]
    placement = parent.placement * pin.SE3(np.eye(3), np.asarray(point, dtype=float))
    pin_model.addFrame(pin.Frame(name, parent.parentJoint, fid, placement, pin.FrameType.OP_FRAME))
    return name

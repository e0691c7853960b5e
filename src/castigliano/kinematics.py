"""Forward kinematics of the contact frames, compiled: a :class:`KinematicTree` extracted once
from a Pinocchio model, and numba functions on it that match Pinocchio to round-off.

``KinematicTree.arrays`` is a plain tuple of arrays (cheap to pass to numba, usable from other
compiled code); the compiled functions are in :mod:`castigliano.estimators._kinematics`:

* ``integrate(tree, q, v, q_out)`` -- ``pin.integrate`` (``q (+) v``);
* ``forward_kinematics(tree, q, oMi)`` -- every joint's world placement ``[R | p]``;
* ``frame_placements(tree, q, frames_idx, pos_out, rot_out, oMi)`` -- ``data.oMf`` of the frames;
* ``frame_jacobians(tree, q, frames_idx, rows, jac_out, pos_out, rot_out, oMi)`` -- ``data.oMf``
  and the rows ``rows`` of each frame's ``LOCAL_WORLD_ALIGNED`` Jacobian (``pin.getFrameJacobian``),
  stacked; ``frame_jacobians_batch`` over samples (what :class:`~castigliano.Dynamics` calls);
* ``contact_displacement(tree, q, v, frames_idx, pos_ref, rot_ref, out, q_work, oMi)`` --
  ``[p(q (+) v) - p_ref;  log3(R(q (+) v) R_ref^T)]`` per frame;
* ``log3(R, out)`` -- ``pin.log3``.

Supported joints: the planar composite root (PX, PZ, RY: ``q = (x, z, pitch)``; any composite of
supported 1-dof joints), the free flyer (``q = (x, y, z, qx, qy, qz, qw)``, tangent ``v = (v_lin,
w)`` in the local frame), RX/RY/RZ, RevoluteUnaligned, RUBX/RUBY/RUBZ and
RevoluteUnboundedUnaligned (``q = (cos, sin)``), PX/PY/PZ and PrismaticUnaligned. Any other
joint raises :class:`~castigliano.errors.ModelError`.

How the exact-geometry fixed point will use it (``EnergyEstimator(geometry="exact")``,
docs/design.md section 2): per sample, build the tree once per model and preallocate ``q_work
(nq,)``, ``oMi (n, 3, 4)``, ``out (k, 6)``; the reference contact placements ``p_c(q), R_c(q)`` are
the dynamics terms' ``contact_position`` / ``contact_rotation``. Each fixed-point iteration, after
the kernel solve with gap ``c_k`` gives the deflections ``a`` and the least-squares free
displacements ``delta``, assemble the tangent vector ``u`` (``a`` on the compliant joints, ``delta``
on the base and passive joints) and call ``contact_displacement(tree, q, u, active_frames,
p_ref, R_ref, out, q_work, oMi)``; its rows ``out[:, wrench_rows]`` are ``r(u)`` and ``c_{k+1} = c_k
- r(u)`` (precisely ``J u - r(u)``). All inside the kernel, without leaving compiled code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from castigliano.errors import ModelError, UnknownNameError
from castigliano.estimators import _kinematics as _k

__all__ = ["KinematicTree", "TreeArrays", "log3"]

#: ``(joint_index, joint_placement, joint_axis, frame_joint, frame_placement)``
TreeArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

_E = np.eye(3)
#: Pinocchio joint short name -> (type code, axis in the joint frame or None: read jm.axis)
_JOINTS: dict[str, tuple[int, np.ndarray | None]] = {
    "JointModelRX": (_k.REVOLUTE, _E[0]),
    "JointModelRY": (_k.REVOLUTE, _E[1]),
    "JointModelRZ": (_k.REVOLUTE, _E[2]),
    "JointModelRevoluteUnaligned": (_k.REVOLUTE, None),
    "JointModelRUBX": (_k.REVOLUTE_UNBOUNDED, _E[0]),
    "JointModelRUBY": (_k.REVOLUTE_UNBOUNDED, _E[1]),
    "JointModelRUBZ": (_k.REVOLUTE_UNBOUNDED, _E[2]),
    "JointModelRevoluteUnboundedUnaligned": (_k.REVOLUTE_UNBOUNDED, None),
    "JointModelPX": (_k.PRISMATIC, _E[0]),
    "JointModelPY": (_k.PRISMATIC, _E[1]),
    "JointModelPZ": (_k.PRISMATIC, _E[2]),
    "JointModelPrismaticUnaligned": (_k.PRISMATIC, None),
    "JointModelFreeFlyer": (_k.FREEFLYER, np.zeros(3)),
}
_NQ = {_k.REVOLUTE: 1, _k.REVOLUTE_UNBOUNDED: 2, _k.PRISMATIC: 1, _k.FREEFLYER: 7}
_NV = {_k.REVOLUTE: 1, _k.REVOLUTE_UNBOUNDED: 1, _k.PRISMATIC: 1, _k.FREEFLYER: 6}


def _mat34(M: pin.SE3) -> np.ndarray:
    return np.hstack([M.rotation, M.translation[:, None]])


def _unaligned_axis(jm: Any) -> np.ndarray:
    """Unit axis of an unaligned joint: its ``axis`` attribute, or (RevoluteUnboundedUnaligned,
    whose axis Pinocchio's Python bindings hide) probed from ``M(90 deg)``: ``R = [a]x + a a^T``,
    so ``a = vee(R - R^T) / 2`` exactly."""
    concrete = jm.extract() if hasattr(jm, "extract") else jm
    if hasattr(concrete, "axis"):
        axis = np.asarray(concrete.axis, dtype=float)
    else:
        jd = jm.createData()
        q = np.zeros(jm.idx_q + jm.nq)  # calc reads its coordinates at idx_q of a whole q
        q[jm.idx_q :] = (0.0, 1.0) if jm.nq == 2 else (np.pi / 2,)
        jm.calc(jd, q)
        R = jd.M.rotation
        axis = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return axis / np.linalg.norm(axis)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class KinematicTree:
    """The kinematic tree of a Pinocchio model and a set of frames, as plain arrays.

    Attributes:
        joint_index: ``(n, 4)`` int64 per elementary joint: parent elementary joint (-1: world),
            type code (``_kinematics.REVOLUTE`` ...), ``idx_q``, ``idx_v``.
        joint_placement: ``(n, 3, 4)`` ``[R | p]`` [-, m] of each joint in its parent's frame
            (Pinocchio's ``jointPlacements``; composite sub-joints carry their own).
        joint_axis: ``(n, 3)`` unit axis in the joint frame (zero for the free flyer).
        frame_joint: ``(k,)`` int64 elementary joint that carries each frame.
        frame_placement: ``(k, 3, 4)`` ``[R | p]`` of each frame in its joint's frame.
        joint_names: name of each elementary joint (composite sub-joints: ``"root_joint[1]"``).
        frame_names: the frames, in the order of the frame rows.
        nq, nv: configuration and tangent sizes of the whole model.
        body_joint: ``(njoints - 1,)`` int64 the elementary joint that carries the body of each
            Pinocchio joint ``1 .. njoints - 1`` (a composite's last sub-joint).
    """

    joint_index: np.ndarray
    joint_placement: np.ndarray
    joint_axis: np.ndarray
    frame_joint: np.ndarray
    frame_placement: np.ndarray
    joint_names: tuple[str, ...]
    frame_names: tuple[str, ...]
    nq: int
    nv: int
    body_joint: np.ndarray = field(default_factory=lambda: _readonly(np.zeros(0, dtype=np.int64)))

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_pinocchio(cls, pin_model: pin.Model, frames: Sequence[str]) -> KinematicTree:
        """Extract the tree of ``pin_model`` with the frames ``frames`` (names).

        Raises:
            ModelError: a joint type the compiled kinematics do not support (named).
            UnknownNameError: a frame that does not exist.
        """
        rows: list[tuple[int, int, int, int, np.ndarray, np.ndarray]] = []
        names: list[str] = []
        last = {0: -1}  # Pinocchio joint id -> its last elementary joint

        def add(jm: Any, name: str, parent: int, placement: pin.SE3, iq: int, iv: int) -> int:
            short = jm.shortname()
            if short == "JointModelComposite":
                comp = jm.extract() if hasattr(jm, "extract") else jm
                for s, (sub, P) in enumerate(zip(comp.joints, comp.jointPlacements)):
                    parent = add(sub, f"{name}[{s}]", parent, placement * P if s == 0 else P, iq, iv)
                    iq += sub.nq
                    iv += sub.nv
                return parent
            if short not in _JOINTS:
                raise ModelError(
                    f"joint {name!r} of type {short} is not supported by the compiled kinematics "
                    "(supported: " + ", ".join(s.removeprefix("JointModel") for s in _JOINTS) + ", Composite)",
                    parameter="multibody",
                    value=name,
                )
            code, axis = _JOINTS[short]
            if axis is None:
                axis = _unaligned_axis(jm)
            rows.append((parent, code, iq, iv, _mat34(placement), np.asarray(axis, dtype=float)))
            names.append(name)
            return len(rows) - 1

        for jid in range(1, pin_model.njoints):
            jm = pin_model.joints[jid]
            last[jid] = add(
                jm,
                pin_model.names[jid],
                last[int(pin_model.parents[jid])],
                pin_model.jointPlacements[jid],
                int(jm.idx_q),
                int(jm.idx_v),
            )
        fj, fp = [], []
        for name in frames:
            if not pin_model.existFrame(name):
                raise UnknownNameError(name, "frame", [f.name for f in pin_model.frames], parameter="frames")
            fr = pin_model.frames[pin_model.getFrameId(name)]
            fj.append(last[int(fr.parentJoint)])
            fp.append(_mat34(fr.placement))
        n = len(rows)
        return cls(
            joint_index=_readonly(np.array([r[:4] for r in rows], dtype=np.int64).reshape(n, 4)),
            joint_placement=_readonly(np.array([r[4] for r in rows], dtype=float).reshape(n, 3, 4)),
            joint_axis=_readonly(np.array([r[5] for r in rows], dtype=float).reshape(n, 3)),
            frame_joint=_readonly(np.array(fj, dtype=np.int64).reshape(len(fj))),
            frame_placement=_readonly(np.array(fp, dtype=float).reshape(len(fp), 3, 4)),
            joint_names=tuple(names),
            frame_names=tuple(frames),
            nq=int(pin_model.nq),
            nv=int(pin_model.nv),
            body_joint=_readonly(np.array([last[j] for j in range(1, pin_model.njoints)], dtype=np.int64)),
        )

    @classmethod
    def empty(cls) -> KinematicTree:
        """A tree without joints or frames: the typed placeholder the kernel takes when a model
        has none (linearized estimators of a model the compiled kinematics do not support)."""
        return cls(
            _readonly(np.zeros((0, 4), dtype=np.int64)),
            _readonly(np.zeros((0, 3, 4))),
            _readonly(np.zeros((0, 3))),
            _readonly(np.zeros(0, dtype=np.int64)),
            _readonly(np.zeros((0, 3, 4))),
            (),
            (),
            0,
            0,
        )

    @classmethod
    def from_robot(cls, model: Any) -> KinematicTree:
        """The tree of a :class:`~castigliano.RobotModel` with its contact frames, in contact order."""
        return cls.from_pinocchio(model.pin, [c.frame for c in model.contacts])

    # -- the compiled interface ---------------------------------------------------------------
    @property
    def arrays(self) -> TreeArrays:
        """``(joint_index, joint_placement, joint_axis, frame_joint, frame_placement)``: the
        ``tree`` argument of the compiled functions."""
        return (self.joint_index, self.joint_placement, self.joint_axis, self.frame_joint, self.frame_placement)

    @property
    def n_joints(self) -> int:
        """Number of elementary joints (composites flattened)."""
        return int(self.joint_index.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.frame_joint.shape[0])

    def work(self) -> np.ndarray:
        """A joint-placement work buffer ``oMi (n, 3, 4)``."""
        return np.zeros((self.n_joints, 3, 4))

    def _frames(self, frames_idx: Sequence[int] | np.ndarray | None) -> np.ndarray:
        if frames_idx is None:
            return np.arange(self.n_frames, dtype=np.int64)
        idx = np.asarray(frames_idx, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_frames):
            raise ModelError(f"frame indices must be in [0, {self.n_frames}), got {idx.tolist()}", parameter="frames")
        return idx

    def packed(
        self, rows: Sequence[int] = (0, 1, 2, 3, 4, 5), frames_idx: Sequence[int] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(ints, floats)``: the tree, the frames ``frames_idx``, the Jacobian rows ``rows`` and
        an ``oMi`` work buffer as two flat writable arrays, the first two arguments of
        ``_kinematics.frame_jacobians_packed`` (the layout is documented there). ``floats`` is
        written by every call (work buffer): one pair per caller."""
        idx = self._frames(frames_idx)
        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        if r.size == 0 or r.min() < 0 or r.max() > 5:
            raise ModelError(f"Jacobian rows must be in [0, 6), got {r.tolist()}", parameter="rows")
        n, k = self.n_joints, self.n_frames
        head = np.array([n, k, idx.size, r.size], dtype=np.int64)
        ints = np.concatenate([head, self.joint_index.ravel(), self.frame_joint, idx, r]).astype(np.int64)
        floats = np.concatenate(
            [self.joint_placement.ravel(), self.joint_axis.ravel(), self.frame_placement.ravel(), np.zeros(12 * n)]
        )
        return ints, floats

    # -- Python conveniences (allocate their outputs) -------------------------------------
    def mass_matrices(self, Q: np.ndarray, inertias: np.ndarray, armature: np.ndarray | None = None) -> np.ndarray:
        """Joint-space inertia matrices ``(S, nv, nv)`` [kg, kg m, kg m^2] of ``S`` configurations
        ``Q (S, nq)`` (Pinocchio's ``crba``, both triangles), with the bodies' inertias
        :func:`body_inertias` of the model this tree was taken from and its ``armature (nv,)``
        (rotor inertias on the diagonal, as ``crba`` adds them; default none)."""
        Q = np.ascontiguousarray(np.atleast_2d(Q), dtype=float)
        if inertias.shape != (self.body_joint.size, 13):
            raise ModelError(f"inertias must have shape ({self.body_joint.size}, 13), got {inertias.shape}",
                             parameter="inertias")  # fmt: skip
        out = np.empty((Q.shape[0], self.nv, self.nv))
        n = self.n_joints
        _k.mass_matrix_batch(self.arrays, self.body_joint, np.ascontiguousarray(inertias, dtype=float), Q, out,
                             self.work(), np.empty((6, self.nv)), np.empty((n, 6, 6)), np.empty(6))  # fmt: skip
        if armature is not None and np.any(armature):
            d = np.arange(self.nv)
            out[:, d, d] += np.asarray(armature, dtype=float).reshape(self.nv)
        return out

    def integrate(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``q (+) v`` (``pin.integrate``), ``q (nq,)``, ``v (nv,)``."""
        out = np.empty(self.nq)
        _k.integrate(self.arrays, np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(v, dtype=float), out)
        return out

    def frame_placements(
        self, q: np.ndarray, frames_idx: Sequence[int] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``(k, 3)`` [m] and rotations ``(k, 3, 3)`` of the frames at ``q``."""
        idx = self._frames(frames_idx)
        pos, rot = np.empty((idx.size, 3)), np.empty((idx.size, 3, 3))
        _k.frame_placements(self.arrays, np.ascontiguousarray(q, dtype=float), idx, pos, rot, self.work())
        return pos, rot

    def frame_placements_batch(
        self, Q: np.ndarray, frames_idx: Sequence[int] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`frame_placements` of ``S`` configurations ``Q (S, nq)``: ``(S, k, 3)``, ``(S, k, 3, 3)``."""
        idx = self._frames(frames_idx)
        Q = np.ascontiguousarray(Q, dtype=float)
        pos, rot = np.empty((Q.shape[0], idx.size, 3)), np.empty((Q.shape[0], idx.size, 3, 3))
        _k.frame_placements_batch(self.arrays, Q, idx, pos, rot, self.work())
        return pos, rot

    def frame_jacobians(
        self,
        q: np.ndarray,
        rows: Sequence[int] = (0, 1, 2, 3, 4, 5),
        frames_idx: Sequence[int] | np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``LOCAL_WORLD_ALIGNED`` frame Jacobians at ``q``: ``(k * len(rows), nv)``, the rows
        ``rows`` (0-2 linear [m/s per unit v], 3-5 angular [rad/s per unit v]) of each frame in
        turn; with the world positions ``(k, 3)`` [m] and rotations ``(k, 3, 3)``."""
        idx = self._frames(frames_idx)
        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        if r.size == 0 or r.min() < 0 or r.max() > 5:
            raise ModelError(f"Jacobian rows must be in [0, 6), got {r.tolist()}", parameter="rows")
        jac = np.empty((idx.size * r.size, self.nv))
        pos, rot = np.empty((idx.size, 3)), np.empty((idx.size, 3, 3))
        _k.frame_jacobians(self.arrays, np.ascontiguousarray(q, dtype=float), idx, r, jac, pos, rot, self.work())
        return jac, pos, rot

    def contact_displacement(
        self,
        q: np.ndarray,
        v: np.ndarray,
        pos_ref: np.ndarray,
        rot_ref: np.ndarray,
        frames_idx: Sequence[int] | np.ndarray | None = None,
    ) -> np.ndarray:
        """``(k, 6)``: ``[p(q (+) v) - pos_ref;  log3(R(q (+) v) rot_ref^T)]`` per frame [m, rad]."""
        idx = self._frames(frames_idx)
        out = np.empty((idx.size, 6))
        _k.contact_displacement(
            self.arrays,
            np.ascontiguousarray(q, dtype=float),
            np.ascontiguousarray(v, dtype=float),
            idx,
            np.ascontiguousarray(pos_ref, dtype=float).reshape(idx.size, 3),
            np.ascontiguousarray(rot_ref, dtype=float).reshape(idx.size, 3, 3),
            out,
            np.empty(self.nq),
            self.work(),
        )
        return out


def body_inertias(pin_model: pin.Model) -> np.ndarray:
    """``(njoints - 1, 13)`` the body of each Pinocchio joint ``1 .. njoints - 1``: mass [kg], centre of
    mass (3) [m] in the joint's frame, rotational inertia about it (3 x 3, row-major) [kg m^2]
    (:meth:`KinematicTree.mass_matrices`)."""
    out = np.zeros((pin_model.njoints - 1, 13))
    for j in range(1, pin_model.njoints):
        Y = pin_model.inertias[j]
        out[j - 1, 0] = Y.mass
        out[j - 1, 1:4] = Y.lever
        out[j - 1, 4:] = np.asarray(Y.inertia).reshape(9)
    return out


def log3(R: np.ndarray) -> np.ndarray:
    """``log3(R)`` (3,) [rad], compiled (matches ``pin.log3``)."""
    out = np.empty(3)
    _k.log3(np.ascontiguousarray(R, dtype=float), out)
    return out

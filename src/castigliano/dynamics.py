"""Dynamics terms: what the equations of motion need from the kinematics alone.

For a state ``(q, qd, qdd)`` the floating-base equations of motion read

    M(q) qdd + h(q, qd) = S^T tau + J(q)^T w

with ``w`` the stacked contact wrenches (world-aligned axes, at each contact point). Pinocchio
computes the "dynamic torque" ``tau_dyn = M qdd + h`` in one RNEA pass and the contact
Jacobians ``J`` (``LOCAL_WORLD_ALIGNED``, rows ``(Fx, Fz, My)`` planar or all six spatial).
Split into the base rows (no actuator) and the joint rows:

    base:    tau_dyn_b = J_b^T w              (the total contact wrench is known)
    joints:  tau       = tau_dyn_j - J_j^T w

:class:`DynamicsTerms` holds ``tau_dyn_b, tau_dyn_j, J_b, J_j`` for one sample or, with a leading
axis, for many samples. :class:`Dynamics` evaluates them: ``tau_dyn`` by Pinocchio's RNEA (the
reference rigid-body dynamics; batches through ``pin.rneaInParallel``), the contact placements and
Jacobians by the compiled kinematics of :mod:`castigliano.kinematics` (one compiled call per sample
or per batch, matching ``pin.getFrameJacobian(..., LOCAL_WORLD_ALIGNED)`` and ``data.oMf`` to
round-off). Models with joints the compiled kinematics do not support fall back to Pinocchio's
``computeJointJacobians`` + ``getFrameJacobian`` per contact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from castigliano.errors import InputError, ModelError
from castigliano.model import RobotModel

if TYPE_CHECKING:
    from castigliano.kinematics import KinematicTree

FloatArray = np.ndarray
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class DynamicsTerms:
    """Dynamics terms of one sample, or of ``S`` samples with a leading axis.

    Attributes:
        tau: ``(..., nv)`` dynamic torque ``M qdd + h`` [N | N m]; the first ``n_base`` entries
            are the base rows (planar ``(vx, vz, wy)`` in world axes; spatial: Pinocchio's free
            flyer, body axes), the rest the joint rows in the model's joint order.
        jacobian: ``(..., m_w, nv)`` stacked contact Jacobians, world-aligned axes at each
            contact point, rows = the wrench components of every contact in turn.
        contact_position: ``(..., k, 3)`` contact points in the world frame [m].
        contact_rotation: ``(..., k, 3, 3)`` contact frame orientations (world from contact).
        n_base: number of base rows.
    """

    tau: FloatArray
    jacobian: FloatArray
    contact_position: FloatArray
    contact_rotation: FloatArray
    n_base: int

    @property
    def tau_base(self) -> FloatArray:
        """``(..., n_b)`` base rows of ``M qdd + h``."""
        return self.tau[..., : self.n_base]

    @property
    def tau_joints(self) -> FloatArray:
        """``(..., n_j)`` joint rows of ``M qdd + h``."""
        return self.tau[..., self.n_base :]

    @property
    def jac_base(self) -> FloatArray:
        """``(..., m_w, n_b)`` base columns of the contact Jacobian (``J_b``)."""
        return self.jacobian[..., : self.n_base]

    @property
    def jac_joints(self) -> FloatArray:
        """``(..., m_w, n_j)`` joint columns of the contact Jacobian (``J_j``)."""
        return self.jacobian[..., self.n_base :]

    @property
    def n_samples(self) -> int | None:
        """Number of samples, or ``None`` for a single sample."""
        return None if self.tau.ndim == 1 else int(self.tau.shape[0])

    def __getitem__(self, i: int | slice | np.ndarray) -> DynamicsTerms:
        if self.n_samples is None:
            raise TypeError("a single-sample DynamicsTerms cannot be indexed")
        return DynamicsTerms(
            self.tau[i], self.jacobian[i], self.contact_position[i], self.contact_rotation[i], self.n_base
        )

    def as_batch(self) -> DynamicsTerms:
        """A one-sample batch view of a single sample (or ``self`` for a batch)."""
        if self.n_samples is not None:
            return self
        return DynamicsTerms(
            self.tau[None], self.jacobian[None], self.contact_position[None], self.contact_rotation[None], self.n_base
        )


def check_state(
    model: RobotModel, q: FloatArray, qd: FloatArray, qdd: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Validate a state or a batch of states; returns float arrays (copies when converted).

    Raises :class:`InputError` naming the argument, the first bad sample and component.
    """
    out = []
    batch = None
    for name, x, n in (("q", q, model.nq), ("qd", qd, model.nv), ("qdd", qdd, model.nv)):
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"must be an array of numbers, got {type(x).__name__}", parameter=name) from None
        if arr.ndim not in (1, 2) or arr.shape[-1] != n:
            raise InputError(f"must have shape ({n},) or (samples, {n}), got {arr.shape}", parameter=name)
        if batch is None:
            batch = arr.ndim == 2 and arr.shape
        elif (arr.ndim == 2) != bool(batch) or (arr.ndim == 2 and arr.shape[0] != batch[0]):
            raise InputError(
                f"q, qd and qdd must all be single states or batches of equal length; got {arr.shape}", parameter=name
            )
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = np.argwhere(bad)[0]
            sample = int(idx[0]) if arr.ndim == 2 else None
            raise InputError(f"NaN or inf value {arr[tuple(idx)]}", parameter=name, sample=sample, index=int(idx[-1]))
        out.append(arr)
    if model.base == "spatial":
        quat = out[0][..., 3:7]
        norm = np.linalg.norm(quat, axis=-1)
        bad = np.abs(norm - 1.0) > 1e-6
        if np.any(bad):
            first = int(np.flatnonzero(np.atleast_1d(bad))[0])
            raise InputError(
                f"base quaternion q[3:7] must have unit norm, got {np.atleast_1d(norm)[first]:.9g}",
                parameter="q",
                sample=first if out[0].ndim == 2 else None,
                index=3,
            )
    return out[0], out[1], out[2]


class Dynamics:
    """Evaluates :class:`DynamicsTerms`: Pinocchio's RNEA for ``tau_dyn = M qdd + h`` and the
    compiled kinematics (``castigliano.estimators._kinematics.frame_jacobians``; per sample its
    packed-argument form ``frame_jacobians_packed``) for the contact placements and the
    ``LOCAL_WORLD_ALIGNED`` contact Jacobians.

    >>> dyn = Dynamics(model)
    >>> terms = dyn(q, qd, qdd)                       # one sample
    >>> batch = dyn.batch(Q, QD, QDD)                 # (S, n) arrays

    Args:
        model: the robot.
        threads: OpenMP threads of ``pin.rneaInParallel`` in :meth:`batch` (measured on 2 shared
            cores: 1 thread is as fast as 2, see ``benchmarks/speed.py``).

    Attributes:
        tree: the :class:`~castigliano.kinematics.KinematicTree` of the contact frames, or
            ``None`` when the model has a joint the compiled kinematics do not support (then the
            Jacobians and placements come from Pinocchio, as :meth:`_eval_into_pinocchio`).
    """

    #: samples per compiled call of :meth:`batch` when a progress callback is given
    PROGRESS_EVERY = 1000

    def __init__(self, model: RobotModel, *, threads: int = 1):
        self.model = model
        self.data = model.pin.createData()
        self._fids = [c.frame_id for c in model.contacts]
        rows = model.wrench_rows
        self._rows = slice(0, 5, 2) if rows == (0, 2, 4) else slice(None) if rows == tuple(range(6)) else list(rows)
        self._dim = len(rows)
        self._nb = model.n_base
        self._threads = int(threads)
        if self._threads < 1:
            raise InputError(f"must be >= 1, got {threads!r}", parameter="threads")
        self._pool: pin.ModelPool | None = None  # built on the first batch
        # imported here: castigliano.estimators imports this module
        from castigliano.estimators import _kinematics
        from castigliano.kinematics import KinematicTree

        self._frame_jacobians = _kinematics.frame_jacobians_packed
        self._frame_jacobians_batch = _kinematics.frame_jacobians_batch
        try:
            self.tree: KinematicTree | None = KinematicTree.from_robot(model)
        except ModelError:
            self.tree = None
            self._eval_into = self._eval_into_pinocchio  # type: ignore[method-assign]
            return
        self._tree_arrays = self.tree.arrays
        self._frames_idx = np.arange(len(self._fids), dtype=np.int64)
        self._rows_idx = np.array(rows, dtype=np.int64)
        self._oMi = self.tree.work()
        self._packed = self.tree.packed(rows)  # (ints, floats): six-array streaming calls

    def _eval_into(
        self,
        q: FloatArray,
        v: FloatArray,
        a: FloatArray,
        tau: FloatArray,
        jac: FloatArray,
        pos: FloatArray,
        rot: FloatArray,
    ) -> None:
        """Fill ``tau (nv,)``, ``jac (k m, nv)``, ``pos (k, 3)``, ``rot (k, 3, 3)`` at one state
        (float arrays, checked by the caller): one RNEA call and one compiled kinematics call."""
        tau[:] = pin.rnea(self.model.pin, self.data, q, v, a)
        ints, floats = self._packed
        self._frame_jacobians(ints, floats, q, jac, pos, rot)

    def _eval_into_pinocchio(
        self,
        q: FloatArray,
        v: FloatArray,
        a: FloatArray,
        tau: FloatArray,
        jac: FloatArray,
        pos: FloatArray,
        rot: FloatArray,
    ) -> None:
        """:meth:`_eval_into` through Pinocchio alone (models the compiled kinematics do not support)."""
        m, d, dim, rows = self.model.pin, self.data, self._dim, self._rows
        pin.computeJointJacobians(m, d, q)  # forward kinematics + joint Jacobians
        tau[:] = pin.rnea(m, d, q, v, a)  # RNEA does not update the world placements d.oMi
        for c, fid in enumerate(self._fids):
            jac[c * dim : (c + 1) * dim] = pin.getFrameJacobian(m, d, fid, _LWA)[rows]  # updates d.oMf[fid]
            H = d.oMf[fid].homogeneous
            pos[c] = H[:3, 3]
            rot[c] = H[:3, :3]

    def __call__(self, q: FloatArray, qd: FloatArray, qdd: FloatArray, *, check: bool = True) -> DynamicsTerms:
        """Dynamics terms of one state ``q (nq,), qd (nv,), qdd (nv,)``."""
        if check:
            q, qd, qdd = check_state(self.model, q, qd, qdd)
            if q.ndim != 1:
                raise InputError("use Dynamics.batch for arrays of samples", parameter="q")
        k, nv, dim = len(self._fids), self.model.nv, self._dim
        tau = np.empty(nv)
        jac = np.empty((k * dim, nv))
        pos = np.empty((k, 3))
        rot = np.empty((k, 3, 3))
        self._eval_into(q, qd, qdd, tau, jac, pos, rot)
        return DynamicsTerms(tau, jac, pos, rot, self._nb)

    def batch(
        self,
        Q: FloatArray,
        QD: FloatArray,
        QDD: FloatArray,
        *,
        check: bool = True,
        progress: Callable[[int], None] | None = None,
    ) -> DynamicsTerms:
        """Dynamics terms of ``S`` states (arrays ``(S, nq)``, ``(S, nv)``, ``(S, nv)``).

        ``tau`` by ``pin.rneaInParallel`` over the batch, the Jacobians and placements by one
        compiled call (:func:`~castigliano.estimators._kinematics.frame_jacobians_batch`); both
        in chunks of :attr:`PROGRESS_EVERY` samples when ``progress`` is given, which is then
        called every 1000 samples with the number done.
        """
        if check:
            Q, QD, QDD = check_state(self.model, Q, QD, QDD)
            if Q.ndim != 2:
                raise InputError("use Dynamics.__call__ for a single sample", parameter="q")
        S, k, nv, dim = Q.shape[0], len(self._fids), self.model.nv, self._dim
        tau = np.empty((S, nv))
        jac = np.empty((S, k * dim, nv))
        pos = np.empty((S, k, 3))
        rot = np.empty((S, k, 3, 3))
        if self.tree is None:
            for i in range(S):
                self._eval_into(Q[i], QD[i], QDD[i], tau[i], jac[i], pos[i], rot[i])
                if progress is not None and (i + 1) % 1000 == 0:
                    progress(i + 1)
            return DynamicsTerms(tau, jac, pos, rot, self._nb)
        Q, QD, QDD = (np.ascontiguousarray(x, dtype=float) for x in (Q, QD, QDD))
        step = self.PROGRESS_EVERY if progress is not None else max(S, 1)
        for i0 in range(0, S, step):
            sl = slice(i0, min(i0 + step, S))
            self._rnea_batch(Q[sl], QD[sl], QDD[sl], tau[sl])
            self._frame_jacobians_batch(
                self._tree_arrays, Q[sl], self._frames_idx, self._rows_idx, jac[sl], pos[sl], rot[sl], self._oMi
            )
            if progress is not None and sl.stop % 1000 == 0:
                progress(sl.stop)
        return DynamicsTerms(tau, jac, pos, rot, self._nb)

    def _rnea_batch(self, Q: FloatArray, QD: FloatArray, QDD: FloatArray, tau: FloatArray) -> None:
        """``tau[i] = rnea(Q[i], QD[i], QDD[i])`` for C-contiguous ``(S, n)`` arrays, by
        ``pin.rneaInParallel`` on the transposed (column-per-sample, Fortran-ordered: no copy) views."""
        if self._pool is None:
            self._pool = pin.ModelPool(self.model.pin, self._threads)
        pin.rneaInParallel(self._threads, self._pool, Q.T, QD.T, QDD.T, tau.T)

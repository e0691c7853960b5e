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
axis, for many samples. :class:`Dynamics` evaluates them with preallocated Pinocchio data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from castigliano.errors import InputError
from castigliano.model import RobotModel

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
    """Evaluates :class:`DynamicsTerms` with Pinocchio, reusing one ``pin.Data``.

    >>> dyn = Dynamics(model)
    >>> terms = dyn(q, qd, qdd)                       # one sample
    >>> batch = dyn.batch(Q, QD, QDD)                 # (S, n) arrays
    """

    def __init__(self, model: RobotModel):
        self.model = model
        self.data = model.pin.createData()
        self._fids = [c.frame_id for c in model.contacts]
        rows = model.wrench_rows
        self._rows = slice(0, 5, 2) if rows == (0, 2, 4) else slice(None) if rows == tuple(range(6)) else list(rows)
        self._dim = len(rows)
        self._nb = model.n_base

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

        ``progress(n)`` is called every 1000 samples with the number done.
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
        for i in range(S):
            self._eval_into(Q[i], QD[i], QDD[i], tau[i], jac[i], pos[i], rot[i])
            if progress is not None and (i + 1) % 1000 == 0:
                progress(i + 1)
        return DynamicsTerms(tau, jac, pos, rot, self._nb)

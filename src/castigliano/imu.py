"""The base's angular rate and accelerations from an IMU (gyroscope and accelerometer columns).

The IMU's pose on the robot is the model file's optional ``[imu]`` table (``docs/model-file.md``):
``frame`` (a Pinocchio frame, default the base body), ``position`` [m] and ``rpy`` [rad] of the
IMU in that frame. :func:`imu_mount` resolves it into the parent joint and the placement
``M_ji`` of the IMU in that joint's frame. The math (``docs/signals.md`` § IMU), with ``R_wi``
the IMU's orientation in the world, ``f`` the specific force (what the accelerometer reads,
``+g`` along its up axis at rest), ``w_i`` the gyro reading, both in IMU axes, and
``g = (0, 0, -9.81)``:

    a_P = R_wi f + g                                      (I1: the IMU point's acceleration, world)
    w_base = R_wi w_i - w_rel(q, qd)                      (I2: w_rel = 0 for an IMU on the base)
    a_O = a_P - alpha x r - w x (w x r)                   (I3: base body, r = R_wb r_b)
    a_O = a_P - a_P|(v_O = 0, a_O = 0)                    (I3': any body, Pinocchio's kinematics)

(I3') holds because the classical acceleration of any point is ``a_O`` plus terms in the base
rotation and the joints only: a uniform translation of the whole robot changes no relative
motion. The functions here work on arrays of samples and know nothing of logs (see
:func:`castigliano.signals.prepare`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
from numba import njit

from castigliano import _params as P
from castigliano.errors import ModelError, UnknownNameError

FloatArray = np.ndarray

#: the IMU columns of a log, by base kind (a group is used only when all of its columns are present)
IMU_COLUMNS: dict[str, tuple[str, ...]] = {
    "planar": ("imu.acc_x", "imu.acc_z", "imu.gyro_y"),
    "spatial": ("imu.acc_x", "imu.acc_y", "imu.acc_z", "imu.gyro_x", "imu.gyro_y", "imu.gyro_z"),
}

#: sustained gyro rates above this [rad/s] look like deg/s (a walking robot's trunk turns < 10 rad/s)
GYRO_LIMIT = 30.0


@dataclass(frozen=True)
class ImuMount:
    """Where the IMU sits (resolved ``[imu]`` table).

    Attributes:
        frame: the Pinocchio frame it was given in (the base body by default).
        joint_id: the Pinocchio joint whose body carries it (1: the root joint, the base body).
        rotation: ``(3, 3)`` ``R_ji``, the IMU axes in that joint's frame.
        translation: ``(3,)`` [m] the IMU point in that joint's frame.
    """

    frame: str
    joint_id: int
    rotation: FloatArray
    translation: FloatArray

    @property
    def on_base(self) -> bool:
        """Whether the IMU is on the base body (the closed form (I3) applies)."""
        return self.joint_id == 1

    @property
    def placement(self) -> pin.SE3:
        return pin.SE3(self.rotation, self.translation)


def mount_from_spec(table: Mapping[str, Any] | None, pin_model: pin.Model, base: str) -> ImuMount:
    """Resolve an ``[imu]`` table (``None``: the defaults) against a Pinocchio model.

    Raises:
        ModelError: unknown key, a frame not in the model, a non-finite or wrongly sized
            ``position`` / ``rpy``; for a planar model an IMU whose y axis is not the plane's
            normal (only ``acc_x``, ``acc_z``, ``gyro_y`` are logged: ``rpy`` must be
            ``[0, pitch, 0]`` in a frame whose y axis is the joint's).
    """
    t = {} if table is None else table
    if not isinstance(t, Mapping):
        raise ModelError(f"must be a table, got {type(t).__name__}", parameter="imu", value=t)
    P.check_keys(t, {"frame", "position", "rpy"}, "imu")
    if "frame" in t:
        frame = P.string(t, "frame", "imu")
        if not pin_model.existFrame(frame):
            raise UnknownNameError(frame, "frame", [f.name for f in pin_model.frames], parameter="imu.frame")
        fr = pin_model.frames[pin_model.getFrameId(frame)]
        joint_id, M_jf = int(fr.parentJoint), fr.placement
    else:
        frame, joint_id, M_jf = pin_model.names[1], 1, pin.SE3.Identity()
    if joint_id == 0:
        raise ModelError(f"frame {frame!r} is fixed to the world, not on the robot", parameter="imu.frame", value=frame)
    position = P.vector(t, "position", "imu", 3, default=[0.0, 0.0, 0.0])
    rpy = P.vector(t, "rpy", "imu", 3, default=[0.0, 0.0, 0.0])
    M = M_jf * pin.SE3(pin.rpy.rpyToMatrix(*rpy), position)
    if base == "planar" and np.linalg.norm(M.rotation[:, 1] - np.array([0.0, 1.0, 0.0])) > 1e-9:
        raise ModelError(
            "a planar model's IMU must have its y axis along the frame's y (rpy = [0, pitch, 0]): "
            "its log has only imu.acc_x, imu.acc_z, imu.gyro_y",
            parameter="imu.rpy",
            value=list(rpy),
        )
    return ImuMount(frame, joint_id, M.rotation.copy(), M.translation.copy())


def imu_mount(model: Any) -> ImuMount:
    """The :class:`ImuMount` of a :class:`~castigliano.model.RobotModel` (its model file's
    ``[imu]`` table, or the defaults: at the base origin, base axes)."""
    return mount_from_spec(model.spec.get("imu"), model.pin, model.base)


def imu_vectors(base: str, columns: Mapping[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
    """``(S, 3)`` specific force [m/s^2] and angular rate [rad/s] in IMU axes from the log's
    columns (planar: ``f = (acc_x, 0, acc_z)``, ``w = (0, gyro_y, 0)``)."""
    if base == "planar":
        z = np.zeros_like(columns["imu.acc_x"])
        f = np.stack([columns["imu.acc_x"], z, columns["imu.acc_z"]], axis=1)
        w = np.stack([z, columns["imu.gyro_y"], z], axis=1)
    else:
        f = np.stack([columns[f"imu.acc_{a}"] for a in "xyz"], axis=1)
        w = np.stack([columns[f"imu.gyro_{a}"] for a in "xyz"], axis=1)
    return f, w


def base_rotations(base: str, Q: FloatArray) -> FloatArray:
    """``(S, 3, 3)`` world rotations ``R_wb`` of the base for configurations ``Q`` (planar
    ``R_y(pitch)``; spatial from the unit quaternion ``(qx, qy, qz, qw)``)."""
    if base == "planar":
        c, s = np.cos(Q[:, 2]), np.sin(Q[:, 2])
        R = np.zeros((Q.shape[0], 3, 3))
        R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
        return R
    x, y, z, w = Q[:, 3], Q[:, 4], Q[:, 5], Q[:, 6]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def _base_rate_rows(base: str, omega_w: FloatArray, R_wb: FloatArray) -> FloatArray:
    """Base angular velocity in the root joint's coordinates: planar ``w_y`` (the pitch rate,
    ``(S, 1)``), spatial the body-axes ``R_wb^T w`` (``(S, 3)``)."""
    if base == "planar":
        return omega_w[:, 1:2]
    return np.einsum("sji,sj->si", R_wb, omega_w)


def imu_world(mount: ImuMount, model: Any, Q: FloatArray) -> FloatArray:
    """``(S, 3, 3)`` ``R_wi``: the IMU axes in the world for configurations ``Q``."""
    if mount.on_base:
        return base_rotations(model.base, Q) @ mount.rotation
    m = model.pin
    d = m.createData()
    out = np.empty((Q.shape[0], 3, 3))
    for s in range(Q.shape[0]):
        pin.forwardKinematics(m, d, Q[s])
        out[s] = d.oMi[mount.joint_id].rotation @ mount.rotation
    return out


def base_angular_rate(mount: ImuMount, model: Any, Q: FloatArray, QD: FloatArray, gyro: FloatArray) -> FloatArray:
    """Base angular-velocity rows of ``QD`` from the gyro (I2), ``(S, 1)`` planar (pitch rate)
    or ``(S, 3)`` spatial (body axes): ``w_base = R_wi w_i - w_rel``, ``w_rel`` the world angular
    velocity of the IMU's body for the joint rates ``QD`` with the base still (0 on the base).
    ``QD``'s base rows are not read."""
    R_wi = imu_world(mount, model, Q)
    omega_w = np.einsum("sij,sj->si", R_wi, gyro)
    if not mount.on_base:
        m = model.pin
        d = m.createData()
        nb = model.n_base
        for s in range(Q.shape[0]):
            v = QD[s].copy()
            v[:nb] = 0.0
            pin.forwardKinematics(m, d, Q[s], v)
            omega_w[s] -= d.oMi[mount.joint_id].rotation @ d.v[mount.joint_id].angular
    return _base_rate_rows(model.base, omega_w, base_rotations(model.base, Q))


def point_acceleration(mount: ImuMount, model: Any, Q: FloatArray, specific_force: FloatArray) -> FloatArray:
    """``(S, 3)`` world acceleration [m/s^2] of the IMU point (I1): ``a_P = R_wi f + g`` with
    ``g = (0, 0, -model.gravity)``."""
    R_wi = imu_world(mount, model, Q)
    return np.einsum("sij,sj->si", R_wi, specific_force) + np.array([0.0, 0.0, -model.gravity])


def _base_vectors(base: str, rows: FloatArray) -> FloatArray:
    """``(S, 3)`` angular vectors in base axes from the base angular rows (planar: ``(0, w, 0)``)."""
    if base == "planar":
        z = np.zeros(rows.shape[0])
        return np.stack([z, rows[:, 0], z], axis=1)
    return rows


def relative_acceleration(
    mount: ImuMount,
    model: Any,
    Q: FloatArray,
    QD: FloatArray,
    QDD: FloatArray,
    *,
    closed_form: bool | None = None,
) -> FloatArray:
    """``(S, 3)`` world acceleration of the IMU point relative to the base origin's, ``a_P - a_O``,
    from the base rotation (the angular rows of ``QD``, ``QDD``) and the joints.

    On the base body (``closed_form`` default): ``alpha x r + w x (w x r)`` with ``r = R_wb r_b``,
    ``w = R_wb w_b``, ``alpha = R_wb dw_b/dt`` (I3). On another body (or ``closed_form=False``):
    Pinocchio's forward kinematics with the base's linear velocity and acceleration rows set to
    zero (base origin still), the IMU point's classical acceleration ``a + w x v`` of the joint's
    motion moved to the IMU placement (I3'). Planar rows are ``(x, z, pitch)``; spatial
    free-flyer rows ``(v_body, w_body)`` and their derivatives (with ``v_body = 0``, ``a_O = 0``).
    """
    base = model.base
    ang = slice(2, 3) if base == "planar" else slice(3, 6)
    if closed_form is None:
        closed_form = mount.on_base
    if closed_form:
        if not mount.on_base:
            raise ValueError("the closed form needs an IMU on the base body")
        R_wb = base_rotations(base, Q)
        w = np.einsum("sij,sj->si", R_wb, _base_vectors(base, QD[:, ang]))
        alpha = np.einsum("sij,sj->si", R_wb, _base_vectors(base, QDD[:, ang]))
        r = np.einsum("sij,j->si", R_wb, mount.translation)
        return np.cross(alpha, r) + np.cross(w, np.cross(w, r))
    m = model.pin
    d = m.createData()
    M = mount.placement
    out = np.empty((Q.shape[0], 3))
    lin = slice(0, 2) if base == "planar" else slice(0, 3)
    for s in range(Q.shape[0]):
        v, a = QD[s].copy(), QDD[s].copy()
        v[lin], a[lin] = 0.0, 0.0
        pin.forwardKinematics(m, d, Q[s], v, a)
        vi, ai = M.actInv(d.v[mount.joint_id]), M.actInv(d.a[mount.joint_id])
        acc_local = ai.linear + np.cross(vi.angular, vi.linear)
        out[s] = (d.oMi[mount.joint_id] * M).rotation @ acc_local
    return out


def base_linear_rows(base: str, a_origin: FloatArray, Q: FloatArray, QD: FloatArray) -> FloatArray:
    """The base's linear acceleration rows of ``QDD`` from the base origin's world acceleration
    ``a_O``: planar ``(a_x, a_z)``; spatial free flyer ``R^T a_O - w_b x v_b`` (Pinocchio's
    body-frame ``dv/dt`` with ``v_b = R^T p'``)."""
    if base == "planar":
        return a_origin[:, [0, 2]]
    R_wb = base_rotations(base, Q)
    return np.einsum("sji,sj->si", R_wb, a_origin) - np.cross(QD[:, 3:6], QD[:, 0:3])


def base_origin_acceleration(base: str, lin_rows: FloatArray, Q: FloatArray, QD: FloatArray) -> FloatArray:
    """``(S, 3)`` world acceleration ``a_O`` of the base origin from the linear acceleration rows
    of ``QDD``: the inverse of :func:`base_linear_rows` (planar ``(a_x, 0, a_z)``; spatial
    ``R (dv_b/dt + w_b x v_b)``)."""
    if base == "planar":
        return np.stack([lin_rows[:, 0], np.zeros(lin_rows.shape[0]), lin_rows[:, 1]], axis=1)
    R_wb = base_rotations(base, Q)
    return np.einsum("sij,sj->si", R_wb, lin_rows + np.cross(QD[:, 3:6], QD[:, 0:3]))


def base_rate_world(base: str, rows: FloatArray, Q: FloatArray) -> FloatArray:
    """``(S, 3)`` world angular velocity of the base from its angular rows of ``QD`` (planar the
    pitch rate ``(S, 1)``, spatial body axes ``(S, 3)``): the inverse of ``_base_rate_rows``."""
    if base == "planar":
        return _base_vectors(base, rows)
    return np.einsum("sij,sj->si", base_rotations(base, Q), rows)


def base_rate_rows(base: str, omega_w: FloatArray, Q: FloatArray) -> FloatArray:
    """The base angular rows of ``QD`` of a world angular velocity ``omega_w (S, 3)``."""
    return _base_rate_rows(base, omega_w, base_rotations(base, Q))


# -- bias ---------------------------------------------------------------------------------------

#: Tukey biweight constant of the robust bias fit, in units of the residuals' robust scale
#: (1.4826 x their median absolute deviation from the fit): 95 % efficiency on Gaussian residuals,
#: rows farther than 4.685 scales (the kinematic base's kinks at anchor handovers, impacts) get
#: no weight
BIAS_TUKEY_C = 4.685
#: reweighting passes of the robust fit (the first is the plain least-squares fit)
BIAS_PASSES = 4


@njit(cache=True)
def _random_walk_smoother(y: np.ndarray, w: np.ndarray, q: float) -> np.ndarray:  # pragma: no cover - numba
    """Rauch–Tung–Striebel smoother of a random walk ``b_{k+1} = b_k + n_k`` (``var n = q``, the
    same for every column) measured as ``y_k = b_k + e_k`` with ``var e_k = 1 / w_k`` (``w_k = 0``:
    not measured). No prior: the first measured row initialises the filter (with ``q = 0`` the
    result is the ``w``-weighted mean in every row). Rows before the first measured one take its
    smoothed value. Returns ``(S, m)``; NaN everywhere when no row is measured."""
    S, m = y.shape
    xf = np.empty((S, m))
    P = np.empty(S)  # filtered variance (inf: nothing measured yet)
    x = np.zeros(m)
    p = np.inf
    for k in range(S):
        if p < np.inf:
            p += q
        if w[k] > 0.0:
            if p == np.inf:
                for j in range(m):
                    x[j] = y[k, j]
                p = 1.0 / w[k]
            else:
                g = p / (p + 1.0 / w[k])
                for j in range(m):
                    x[j] += g * (y[k, j] - x[j])
                p = (1.0 - g) * p
        P[k] = p
        for j in range(m):
            xf[k, j] = x[j]
    xs = np.empty((S, m))
    if P[S - 1] == np.inf:
        xs[:] = np.nan
        return xs
    xs[S - 1] = xf[S - 1]
    for k in range(S - 2, -1, -1):
        c = 1.0 if P[k] == np.inf else P[k] / (P[k] + q)
        for j in range(m):
            xs[k, j] = xf[k, j] + c * (xs[k + 1, j] - xf[k, j])
    return xs


def fit_bias(
    residual: FloatArray,
    use: np.ndarray,
    rate: float,
    time_constant_s: float | None = None,
    *,
    robust: bool = True,
) -> tuple[FloatArray, np.ndarray]:
    """A slowly varying sensor bias ``b(t)`` from residuals ``y = b + e`` (``(S, 3)``, sensor axes;
    ``docs/signals.md`` § IMU (I5), (I6)).

    ``b`` is a random walk whose smoothing time constant is ``time_constant_s`` (the steady
    smoother averages over about that time each side; ``None``: a constant, the weighted mean),
    estimated by a Rauch–Tung–Striebel smoother over the rows ``use``, reweighted
    :data:`BIAS_PASSES` times by Tukey's biweight of each row's residual norm
    (:data:`BIAS_TUKEY_C`; ``robust=False``: plain least squares). The measurement noise scale
    cancels (only the ratio of process to measurement noise, ``(h / time_constant_s)^2``, is
    used). Linear in ``S``. Returns the bias ``(S, 3)`` (zeros when no row is usable) and the
    final row weights ``(S,)``."""
    y = np.ascontiguousarray(residual, dtype=float)
    S = y.shape[0]
    w = (np.asarray(use, dtype=bool) & np.isfinite(y).all(axis=1)).astype(float)
    if not w.any():
        return np.zeros_like(y), w
    y = np.where(np.isfinite(y), y, 0.0)
    q = 0.0 if time_constant_s is None else (1.0 / (rate * time_constant_s)) ** 2
    used = w > 0
    b = _random_walk_smoother(y, w, q)
    for _ in range(BIAS_PASSES - 1 if robust else 0):
        e = np.linalg.norm(y - b, axis=1)
        scale = 1.4826 * float(np.median(e[used]))
        if not scale > 0.0:
            break
        u = e / (BIAS_TUKEY_C * scale)
        w = np.where(used & (u < 1.0), (1.0 - u**2) ** 2, 0.0)
        if not w.any():
            break
        b = _random_walk_smoother(y, w, q)
    assert b.shape == (S, y.shape[1])
    return b, w


def bias_summary(name: str, bias: FloatArray, base: str, unit: str) -> str:
    """``"<name> (x, z) = (0.0123, -0.0456) m/s^2"`` (spatial: x, y, z; a varying bias: its
    mean and the range of each axis)."""
    axes = (0, 2) if base == "planar" else (0, 1, 2)
    if name.startswith("gyro") and base == "planar":
        axes = (1,)
    label = ", ".join("xyz"[a] for a in axes)
    mean = bias[:, axes].mean(axis=0)
    spread = np.ptp(bias[:, axes], axis=0)
    text = f"{name} ({label}) = ({', '.join(f'{v:.4g}' for v in mean)}) {unit}"
    if np.any(spread > 1e-12 * np.maximum(np.abs(mean), 1e-300)):
        text += f" (mean; range {', '.join(f'{v:.3g}' for v in spread)})"
    return text


__all__ = [
    "BIAS_PASSES",
    "BIAS_TUKEY_C",
    "GYRO_LIMIT",
    "IMU_COLUMNS",
    "ImuMount",
    "base_angular_rate",
    "base_linear_rows",
    "base_origin_acceleration",
    "base_rate_rows",
    "base_rate_world",
    "base_rotations",
    "bias_summary",
    "fit_bias",
    "imu_mount",
    "imu_vectors",
    "imu_world",
    "mount_from_spec",
    "point_acceleration",
    "relative_acceleration",
]

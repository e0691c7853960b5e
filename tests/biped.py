"""A spatial (free-flyer) biped with 12 series elastic joints, written as a URDF + a model file.

Test helper: :func:`write_biped` writes ``biped.urdf`` and ``biped.toml`` into a directory and
returns the model file's path; :func:`stance_configuration` builds double-stance configurations
with both soles flat on the ground ``z = 0`` (checked with Pinocchio's forward kinematics).

The robot (SI units, ROS REP-103 axes: x forward, y left, z up, all joint angles right-handed):

* ``pelvis``: pelvis + trunk, 20 kg, origin midway between the hip yaw axes, trunk centre of
  mass 0.2 m above it (inertia of a 0.30 x 0.35 x 0.50 m box).
* per leg (``left_`` / ``right_``; the hips at y = +/-0.1 m):
  ``hip_yaw`` (z) -> ``hip_roll`` (x) -> ``hip_pitch`` (y) -> thigh 0.40 m -> ``knee`` (y) ->
  shank 0.40 m -> ``ankle_pitch`` (y) -> ``ankle_roll`` (x) -> foot; the fixed joint
  ``<side>_sole`` puts the sole frame 0.08 m below the ankle axes. 9.8 kg per leg.

With the legs straight and all joints at zero the soles are 0.05 + 0.40 + 0.40 + 0.08 = 0.93 m
below the pelvis origin. A positive knee angle bends the knee forward (human-like); the pose
``hip_pitch = ankle_pitch = -knee / 2`` keeps the ankle under the hip and the foot parallel to
the pelvis, and ``hip_roll = -ankle_roll = lean`` moves the pelvis sideways, still level.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from castigliano import RobotModel

SIDES = ("left", "right")
LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
HIP_Y = 0.1  # [m] lateral position of each hip
HIP_DROP = 0.05  # [m] hip roll/pitch axes below the hip yaw joint
THIGH = 0.40  # [m]
SHANK = 0.40  # [m]
SOLE_DROP = 0.08  # [m] sole below the ankle axes
SOLE = [[-0.08, -0.05], [0.16, -0.05], [0.16, 0.05], [-0.08, 0.05]]  # [m] in the sole frame

Vec3 = tuple[float, float, float]

#: per joint: (axis, k1 [N m/rad], k3 [N m/rad^3]) of the SEA spring (same on both legs)
SPRINGS: dict[str, tuple[str, float, float]] = {
    "hip_yaw": ("0 0 1", 300.0, 0.8e4),
    "hip_roll": ("1 0 0", 700.0, 1.5e4),
    "hip_pitch": ("0 1 0", 600.0, 1.2e4),
    "knee": ("0 1 0", 500.0, 1.0e4),
    "ankle_pitch": ("0 1 0", 800.0, 1.5e4),
    "ankle_roll": ("1 0 0", 400.0, 1.0e4),
}

# link: (mass [kg], centre of mass [m] in the link frame, principal inertia [kg m^2] about it)
_LINKS: dict[str, tuple[float, Vec3, Vec3]] = {
    "hip_yaw_link": (1.0, (0.0, 0.0, -0.025), (1.5e-3, 1.5e-3, 1.0e-3)),
    "hip_roll_link": (1.0, (0.0, 0.0, 0.0), (1.2e-3, 1.5e-3, 1.2e-3)),
    "thigh": (4.0, (0.0, 0.0, -0.17), (0.055, 0.055, 0.006)),  # rod 4 kg, 0.4 m
    "shank": (2.5, (0.0, 0.0, -0.16), (0.034, 0.034, 0.003)),  # rod 2.5 kg, 0.4 m
    "ankle_link": (0.3, (0.0, 0.0, 0.0), (2e-4, 2e-4, 2e-4)),
    "foot": (1.0, (0.04, 0.0, -0.05), (1.1e-3, 4.3e-3, 4.9e-3)),  # plate 0.24 x 0.10 x 0.05 m
}
_PELVIS = (20.0, (-0.01, 0.0, 0.20), (0.62, 0.57, 0.35))  # box 0.30 x 0.35 x 0.50 m


def _inertial(mass: float, com: Vec3, inertia: Vec3) -> str:
    ixx, iyy, izz = inertia
    return (
        f'    <inertial><origin xyz="{com[0]} {com[1]} {com[2]}" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>\n'
    )


def _link(name: str, mass: float | None = None, com: Vec3 = (0.0, 0.0, 0.0), inertia: Vec3 = (0.0, 0.0, 0.0)) -> str:
    body = _inertial(mass, com, inertia) if mass is not None else ""
    return f'  <link name="{name}">\n{body}  </link>\n'


def _joint(name: str, kind: str, parent: str, child: str, xyz: Vec3, axis: str | None) -> str:
    s = f'  <joint name="{name}" type="{kind}">\n'
    s += f'    <parent link="{parent}"/><child link="{child}"/>\n'
    s += f'    <origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="0 0 0"/>\n'
    if axis is not None:
        s += f'    <axis xyz="{axis}"/><limit lower="-2.5" upper="2.5" effort="300" velocity="10"/>\n'
    return s + "  </joint>\n"


def biped_urdf(name: str = "biped") -> str:
    """URDF text of the biped."""
    out = [f'<?xml version="1.0"?>\n<robot name="{name}">\n', _link("pelvis", *_PELVIS)]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        chain = [
            ("hip_yaw", "pelvis", "hip_yaw_link", (0.0, sign * HIP_Y, 0.0)),
            ("hip_roll", "hip_yaw_link", "hip_roll_link", (0.0, 0.0, -HIP_DROP)),
            ("hip_pitch", "hip_roll_link", "thigh", (0.0, 0.0, 0.0)),
            ("knee", "thigh", "shank", (0.0, 0.0, -THIGH)),
            ("ankle_pitch", "shank", "ankle_link", (0.0, 0.0, -SHANK)),
            ("ankle_roll", "ankle_link", "foot", (0.0, 0.0, 0.0)),
        ]
        for joint, parent, child, xyz in chain:
            p = parent if parent == "pelvis" else f"{side}_{parent}"
            out.append(_link(f"{side}_{child}", *_LINKS[child]))
            out.append(_joint(f"{side}_{joint}", "revolute", p, f"{side}_{child}", xyz, SPRINGS[joint][0]))
        out.append(_link(f"{side}_sole_link"))
        out.append(_joint(f"{side}_sole", "fixed", f"{side}_foot", f"{side}_sole_link", (0.0, 0.0, -SOLE_DROP), None))
    out.append("</robot>\n")
    return "".join(out)


def biped_toml(*, stiffness_scale_right: float = 1.0, law: str = "cubic", urdf: str = "biped.urdf") -> str:
    """Model-file text of the biped (springs of the right leg scaled by ``stiffness_scale_right``)."""
    if law not in ("cubic", "linear"):
        raise ValueError(f"law must be 'cubic' or 'linear', got {law!r}")
    sole = "[" + ", ".join(f"[{x}, {y}]" for x, y in SOLE) + "]"
    lines = [
        "# spatial biped test model (tests/biped.py)",
        "[model]",
        'name = "biped"',
        'description = "spatial biped, 6 series elastic joints per leg"',
        'base = "spatial"',
        "length_scale = 1.0",
        "gravity = 9.81",
        "",
        "[multibody]",
        f'urdf = "{urdf}"',
        "",
    ]
    for side in SIDES:
        lines += ["[[contact]]", f'name = "{side}"', f'frame = "{side}_sole"', f"sole = {sole}", ""]
    for side in SIDES:
        scale = stiffness_scale_right if side == "right" else 1.0
        for joint in LEG_JOINTS:
            _, k1, k3 = SPRINGS[joint]
            lines += ["[[compliance]]", f'joint = "{side}_{joint}"', f'law = "{law}"']
            if law == "cubic":
                lines += [f"k = [0.0, {k1 * scale!r}, 0.0, {k3 * scale!r}]", "deflection_range = [-0.4, 0.4]"]
            else:
                lines += [f"stiffness = {k1 * scale!r}"]
            lines += ['source = "rotary SEA, stiffening torsion spring (test model)"', ""]
    return "\n".join(lines)


def write_biped(tmp_dir: Path, *, stiffness_scale_right: float = 1.0, law: str = "cubic") -> Path:
    """Write ``biped.urdf`` and ``biped.toml`` into ``tmp_dir``; returns the model file's path."""
    tmp_dir = Path(tmp_dir)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    (tmp_dir / "biped.urdf").write_text(biped_urdf())
    path = tmp_dir / "biped.toml"
    path.write_text(biped_toml(stiffness_scale_right=stiffness_scale_right, law=law))
    return path


# -- configurations ------------------------------------------------------------------------------
def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _leg_q_indices(model: RobotModel, side: str) -> np.ndarray:
    return np.array([model.pin.joints[model.pin.getJointId(f"{side}_{j}")].idx_q for j in LEG_JOINTS])


def sole_placements(model: RobotModel, q: np.ndarray) -> dict[str, pin.SE3]:
    """World placements of the two sole frames at ``q``."""
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, q)
    return {side: data.oMf[model.pin.getFrameId(f"{side}_sole")].copy() for side in SIDES}


def _solve_leg(model: RobotModel, q: np.ndarray, side: str, target: pin.SE3) -> None:
    """Inverse kinematics of one leg (base fixed at ``q[:7]``): sole placement = ``target``."""
    idx = _leg_q_indices(model, side)
    fid = model.pin.getFrameId(f"{side}_sole")
    data = model.pin.createData()
    qq = q.copy()

    def residual(x: np.ndarray) -> np.ndarray:
        qq[idx] = x
        pin.framesForwardKinematics(model.pin, data, qq)
        return pin.log6(target.actInv(data.oMf[fid])).vector

    sol = least_squares(residual, q[idx], xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    err = np.max(np.abs(residual(sol.x)))
    if err > 1e-10:
        raise AssertionError(f"inverse kinematics of the {side} leg failed (residual {err:.3g})")
    q[idx] = sol.x


def stance_configuration(
    model: RobotModel,
    *,
    knee: float = 0.6,
    lean: float = 0.0,
    step: float = 0.0,
    pitch: float = 0.0,
    heading: float = 0.0,
    position: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """A double-stance configuration ``q`` (nq = 7 + 12) with both soles flat on ``z = 0``.

    Args:
        knee: knee flexion of both legs [rad] (``> 0`` bends the knees forward); hip and ankle
            pitch are ``-knee / 2`` so each ankle is under its hip and the foot level.
        lean: hip roll ``= -ankle roll`` [rad] on both legs: the pelvis stays level and moves
            sideways by ``0.8 cos(knee / 2) sin(lean)`` m, towards the right foot (-y) for
            ``lean > 0``.
        step: the right sole this far ahead (+x) of where the symmetric pose puts it [m]
            (the right leg is then solved by inverse kinematics: its hip, knee and ankle
            angles differ from the left leg's).
        pitch: forward pitch of the pelvis [rad] (both legs solved by inverse kinematics).
        heading: rotation of the whole robot about the world z axis [rad].
        position: world (x, y) of the pelvis origin [m].

    The base is placed so that the left sole is at ``z = 0``; the function checks with forward
    kinematics that both soles are at ``z = 0`` with orientation ``Rz(heading)``.
    """
    q = pin.neutral(model.pin)
    q[6] = 1.0
    for side in SIDES:
        idx = _leg_q_indices(model, side)
        q[idx] = (0.0, lean, -knee / 2, knee, -knee / 2, -lean)
    # targets of the soles with the pelvis level at the origin (the analytic pose)
    level = sole_placements(model, q)
    targets = {side: level[side].copy() for side in SIDES}
    targets["right"].translation = targets["right"].translation + np.array([step, 0.0, 0.0])
    R_pitch = _rot_y(pitch)
    q[3:7] = pin.Quaternion(R_pitch).coeffs()
    for side in SIDES:
        if pitch != 0.0 or (side == "right" and step != 0.0):
            _solve_leg(model, q, side, targets[side])
    # the whole robot: turn about z by heading, lift so that the soles are on z = 0
    R = _rot_z(heading) @ R_pitch
    q[3:7] = pin.Quaternion(R).coeffs()
    q[3:7] /= np.linalg.norm(q[3:7])
    q[0:3] = (position[0], position[1], -level["left"].translation[2])
    soles = sole_placements(model, q)
    Rh = _rot_z(heading)
    for side, M in soles.items():
        if abs(M.translation[2]) > 1e-9:
            raise AssertionError(f"{side} sole at z = {M.translation[2]:.3g} m, not on the ground")
        if np.max(np.abs(M.rotation - Rh)) > 1e-9:
            raise AssertionError(f"{side} sole not flat with heading {heading}: R = {M.rotation}")
    return q


def stance_motion(
    model: RobotModel,
    q: np.ndarray,
    rng: np.random.Generator,
    *,
    speed: float = 0.3,
    acceleration: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Random ``qd, qdd`` that keep both soles fixed on the ground at ``q`` (double stance).

    ``qd = N x`` and ``qdd = N y - J^+ (dJ qd)`` with ``J`` the stacked 6D sole Jacobians
    (LOCAL frames), ``N`` an orthonormal basis of its null space and ``x, y`` normal with
    standard deviations ``speed``, ``acceleration``. Checks that the soles' 6D velocities and
    accelerations are zero.
    """
    m, data = model.pin, model.pin.createData()
    fids = [m.getFrameId(f"{side}_sole") for side in SIDES]
    local = pin.ReferenceFrame.LOCAL
    pin.computeJointJacobians(m, data, q)
    J = np.vstack([pin.getFrameJacobian(m, data, f, local) for f in fids])
    _, s, Vt = np.linalg.svd(J)
    rank = int(np.sum(s > 1e-9 * s[0]))
    N = Vt[rank:].T
    qd = N @ rng.normal(0.0, speed, N.shape[1])
    pin.forwardKinematics(m, data, q, qd, np.zeros(m.nv))
    drift = np.concatenate([pin.getFrameAcceleration(m, data, f, local).vector for f in fids])
    qdd = N @ rng.normal(0.0, acceleration, N.shape[1]) - np.linalg.pinv(J) @ drift
    pin.forwardKinematics(m, data, q, qd, qdd)
    for f in fids:
        v = pin.getFrameVelocity(m, data, f, local).vector
        a = pin.getFrameAcceleration(m, data, f, local).vector
        if max(np.max(np.abs(v)), np.max(np.abs(a))) > 1e-9:
            raise AssertionError(f"sole {m.frames[f].name} moves: v = {v}, a = {a}")
    return qd, qdd

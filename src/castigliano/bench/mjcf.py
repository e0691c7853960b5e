"""MJCF of the bench, generated from the estimator's own model (one source of truth).

The robot is a walk over the Pinocchio model of a :class:`~castigliano.model.RobotModel`: one
MuJoCo body per Pinocchio joint, placed at ``pin.jointPlacements[j]`` in its parent body, with
the inertia ``pin.inertias[j]`` (mass, lever = centre of mass in the joint frame, rotational
inertia about the centre of mass) of everything rigidly attached to that joint (Pinocchio has
already merged fixed links, e.g. the payload into the pelvis). The planar root becomes
``slide x, slide z, hinge y`` in that order, so that MuJoCo's ``qpos[:3]`` is Pinocchio's
``q = (x, z, pitch)``. Each contact frame becomes a site; each foot gets a collision box whose
bottom face is the sole polygon's bounding rectangle (``[exo2d.foot]`` heel/toe/half-width) at the
sole frame's height. Each foot stands on its own force plate: a body welded to the world with a
box geom (top face at ``z = 0``) and a force + torque sensor at a site at the plate's centre of
mass. The base (pelvis) body carries the IMU: a site ``imu`` (its frame = the base frame) with an
``accelerometer`` and a ``gyro``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from castigliano.errors import BenchError
from castigliano.model import RobotModel

_AXIS = {"X": "1 0 0", "Y": "0 1 0", "Z": "0 0 1"}


@dataclass(frozen=True)
class ContactSettings:
    """MuJoCo solver and contact parameters of the bench (see ``docs/bench.md``).

    The defaults make the foot-plate contact practically rigid and non-creeping: a small
    timestep, the elliptic friction cone with a large ``impratio`` (friction constraints much
    stiffer than the normal ones), the no-slip post-solver (removes the residual tangential
    creep of MuJoCo's soft constraints), and a stiff normal ``solref``/``solimp``.

    Attributes:
        timestep: simulation step [s].
        solref: MuJoCo ``solref`` ``(timeconst [s], dampratio)``; ``timeconst >= 2 timestep``.
        solimp: MuJoCo ``solimp`` ``(dmin, dmax, width [m], midpoint, power)``.
        friction: sliding friction coefficient of the foot-plate contacts.
        impratio: ratio of frictional to normal constraint impedance (elliptic cone).
        noslip_iterations: iterations of the no-slip post-solver.
        noslip_tolerance: its tolerance.
        iterations: main solver iterations.
        tolerance: main solver tolerance.
        integrator: MuJoCo integrator name.
    """

    timestep: float = 2.5e-4
    solref: tuple[float, float] = (5e-4, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 1e-4, 0.5, 2.0)
    friction: float = 1.0
    impratio: float = 100.0
    noslip_iterations: int = 20
    noslip_tolerance: float = 1e-10
    iterations: int = 100
    tolerance: float = 1e-10
    integrator: str = "Euler"


@dataclass(frozen=True)
class PlateSpec:
    """A force plate: a box welded to the world, its top face at ``z = 0``.

    Attributes:
        center: ``(x, y)`` of the top face centre in the world [m].
        size: ``(length x, width y, thickness z)`` [m].
        mass: plate mass above the sensor [kg]; the sensor weighs it.
    """

    center: tuple[float, float]
    size: tuple[float, float, float] = (0.60, 0.18, 0.05)
    mass: float = 12.0

    @property
    def sensor_point(self) -> np.ndarray:
        """World position of the force/torque sensor site (the plate's centre of mass) [m]."""
        return np.array([self.center[0], self.center[1], -0.5 * self.size[2]])


@dataclass(frozen=True)
class FootBox:
    """Collision box of a foot in the sole (contact) frame [m]: x in ``[x_min, x_max]``, y in
    ``[-half_width, half_width]``, z in ``[0, thickness]`` (the bottom face is the sole)."""

    x_min: float
    x_max: float
    half_width: float
    thickness: float = 0.02


def _f(v: float) -> str:
    return f"{float(v):.17g}"


def _vec(v: np.ndarray) -> str:
    return " ".join(_f(x) for x in np.asarray(v, dtype=float).ravel())


def _quat(R: np.ndarray) -> str:
    q = pin.Quaternion(R)  # (x, y, z, w)
    return _vec(np.array([q.w, q.x, q.y, q.z]))


def foot_boxes(model: RobotModel, thickness: float = 0.02) -> dict[str, FootBox]:
    """Collision box of each contact in its sole frame.

    From ``[exo2d.foot]`` (``heel``, ``toe``, ``half_width``) when the model has it, otherwise
    from the bounding rectangle of the contact's sole polygon.
    """
    out: dict[str, FootBox] = {}
    foot = model.spec.get("exo2d", {}).get("foot") if isinstance(model.spec.get("exo2d"), Mapping) else None
    for c in model.contacts:
        if foot is not None:
            out[c.name] = FootBox(-float(foot["heel"]), float(foot["toe"]), float(foot["half_width"]), thickness)
        elif c.sole is not None:
            s = np.asarray(c.sole)
            out[c.name] = FootBox(float(s[:, 0].min()), float(s[:, 0].max()), float(np.abs(s[:, 1]).max()), thickness)
        else:
            raise BenchError(f"contact {c.name!r} has neither a sole polygon nor [exo2d.foot]: no foot geometry")
    return out


def _body_name(model: RobotModel, jid: int) -> str:
    """The link a joint moves: the first BODY frame attached to the joint."""
    for f in model.pin.frames:
        if f.parentJoint == jid and f.type == pin.FrameType.BODY:
            return str(f.name)
    return f"{model.pin.names[jid]}_body"


def _inertial(inertia: pin.Inertia) -> str:
    I = inertia.inertia
    m = float(inertia.mass)
    if m <= 0:
        raise BenchError("MuJoCo needs a positive mass on every moving body; Pinocchio has a massless joint")
    full = _vec(np.array([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))
    return f'<inertial pos="{_vec(inertia.lever)}" mass="{_f(m)}" fullinertia="{full}"/>'


def _joints_xml(model: RobotModel, jid: int) -> list[str]:
    jm = model.pin.joints[jid]
    name = model.pin.names[jid]
    short = jm.shortname()
    if jid == 1:
        if model.base != "planar":
            raise BenchError("the bench supports the planar base (slide x, slide z, hinge y) only")
        return [
            '<joint name="root_x" type="slide" axis="1 0 0" limited="false"/>',
            '<joint name="root_z" type="slide" axis="0 0 1" limited="false"/>',
            '<joint name="root_pitch" type="hinge" axis="0 1 0" limited="false"/>',
        ]
    if short in ("JointModelRX", "JointModelRY", "JointModelRZ"):
        return [f'<joint name="{name}" type="hinge" axis="{_AXIS[short[-1]]}" limited="false"/>']
    if short in ("JointModelPX", "JointModelPY", "JointModelPZ"):
        return [f'<joint name="{name}" type="slide" axis="{_AXIS[short[-1]]}" limited="false"/>']
    raise BenchError(f"joint {name!r} of type {short} has no MJCF counterpart in the bench")


def plates_under_feet(
    model: RobotModel, q: np.ndarray, boxes: Mapping[str, FootBox] | None = None
) -> dict[str, PlateSpec]:
    """One plate per contact, centred under the foot box at configuration ``q``."""
    boxes = boxes or foot_boxes(model)
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, q)
    out = {}
    for c in model.contacts:
        p = data.oMf[c.frame_id].translation
        b = boxes[c.name]
        out[c.name] = PlateSpec(center=(float(p[0] + 0.5 * (b.x_min + b.x_max)), float(p[1])))
    return out


def build_mjcf(
    model: RobotModel,
    plates: Mapping[str, PlateSpec] | None = None,
    *,
    settings: ContactSettings | None = None,
    q0: np.ndarray | None = None,
    imu_position: Sequence[float] = (0.0, 0.0, 0.0),
) -> str:
    """MJCF text of ``model`` standing on one force plate per contact.

    Args:
        model: the robot model (planar base, 1-dof revolute/prismatic joints).
        plates: plate per contact name; default: centred under the feet at ``q0``.
        settings: solver and contact parameters (:class:`ContactSettings`).
        q0: configuration used to place default plates (default: a neutral stance from
            :func:`castigliano.exo2d.stance_joint_angles` if the model is exo2d, else neutral).
        imu_position: position of the IMU site on the base body, base frame [m].

    Names: bodies after Pinocchio's links, joints after Pinocchio's joints (root: ``root_x``,
    ``root_z``, ``root_pitch``), sites ``<contact frame>`` on the feet, plate bodies
    ``<contact>_plate`` with sites ``<contact>_plate_ft`` and sensors ``<contact>_plate_force``
    / ``<contact>_plate_torque``, foot geoms ``<contact>_foot``, plate geoms ``<contact>_plate``;
    the IMU site ``imu`` on the base body (axes of the base frame) with the sensors ``imu_acc``
    (``accelerometer``: specific force ``R^T (a - g)`` of the site, +9.81 m/s^2 up at rest) and
    ``imu_gyro`` (angular velocity in the site frame), listed after the plates' sensors.
    """
    settings = settings or ContactSettings()
    pm = model.pin
    boxes = foot_boxes(model)
    if plates is None:
        if q0 is None:
            q0 = model.neutral()
        plates = plates_under_feet(model, q0, boxes)
    missing = [c.name for c in model.contacts if c.name not in plates]
    if missing:
        raise BenchError(f"no force plate for contact(s) {missing}")
    if settings.solref[0] < 2 * settings.timestep:
        raise BenchError(
            f"solref timeconst {settings.solref[0]} s < 2 x timestep {settings.timestep} s: MuJoCo would clamp it"
        )
    # contact sites and foot boxes per joint; the IMU site on the base
    extras: dict[int, list[str]] = {1: [f'<site name="imu" pos="{_vec(np.asarray(imu_position))}" size="0.01"/>']}
    for c in model.contacts:
        fr = pm.frames[c.frame_id]
        M = fr.placement
        b = boxes[c.name]
        center_in_sole = np.array([0.5 * (b.x_min + b.x_max), 0.0, 0.5 * b.thickness])
        center = M.act(center_in_sole)
        half = np.array([0.5 * (b.x_max - b.x_min), b.half_width, 0.5 * b.thickness])
        extras.setdefault(fr.parentJoint, []).extend(
            [
                f'<site name="{c.frame}" pos="{_vec(M.translation)}" quat="{_quat(M.rotation)}" size="0.005"/>',
                f'<geom name="{c.name}_foot" class="foot" type="box" pos="{_vec(center)}" '
                f'quat="{_quat(M.rotation)}" size="{_vec(half)}"/>',
            ]
        )
    children: dict[int, list[int]] = {}
    for j in range(2, pm.njoints):
        children.setdefault(pm.parents[j], []).append(j)

    def body(jid: int, indent: str) -> list[str]:
        M = pm.jointPlacements[jid]
        lines = [
            f'{indent}<body name="{_body_name(model, jid)}" pos="{_vec(M.translation)}" quat="{_quat(M.rotation)}">'
        ]
        inner = indent + "  "
        lines += [inner + s for s in _joints_xml(model, jid)]
        lines.append(inner + _inertial(pm.inertias[jid]))
        lines += [inner + s for s in extras.get(jid, [])]
        for ch in children.get(jid, []):
            lines += body(ch, inner)
        lines.append(f"{indent}</body>")
        return lines

    s = settings
    g = model.gravity
    out = [
        f'<mujoco model="{model.name}_bench">',
        '  <compiler angle="radian" inertiafromgeom="false" boundmass="0" boundinertia="0"/>',
        f'  <option timestep="{_f(s.timestep)}" gravity="0 0 {_f(-g)}" integrator="{s.integrator}" '
        f'cone="elliptic" impratio="{_f(s.impratio)}" noslip_iterations="{s.noslip_iterations}" '
        f'noslip_tolerance="{_f(s.noslip_tolerance)}" iterations="{s.iterations}" tolerance="{_f(s.tolerance)}"/>',
        '  <size memory="4M"/>',
        "  <default>",
        '    <geom contype="0" conaffinity="0" condim="3" '
        f'friction="{_f(s.friction)} 0.005 0.0001" solref="{_vec(np.array(s.solref))}" '
        f'solimp="{_vec(np.array(s.solimp))}" margin="0" gap="0"/>',
        '    <default class="foot"><geom contype="1" conaffinity="0" rgba="0.2 0.4 0.8 1"/></default>',
        '    <default class="plate"><geom contype="0" conaffinity="1" rgba="0.6 0.6 0.6 1"/></default>',
        "  </default>",
        "  <worldbody>",
    ]
    for c in model.contacts:
        p = plates[c.name]
        L, W, H = p.size
        out += [
            f'    <body name="{c.name}_plate" pos="{_f(p.center[0])} {_f(p.center[1])} 0">',
            f'      <inertial pos="0 0 {_f(-H / 2)}" mass="{_f(p.mass)}" diaginertia="1 1 1"/>',
            f'      <geom name="{c.name}_plate" class="plate" type="box" pos="0 0 {_f(-H / 2)}" '
            f'size="{_f(L / 2)} {_f(W / 2)} {_f(H / 2)}"/>',
            f'      <site name="{c.name}_plate_ft" pos="0 0 {_f(-H / 2)}" size="0.01"/>',
            "    </body>",
        ]
    out += body(1, "    ")
    out += ["  </worldbody>", "  <sensor>"]
    for c in model.contacts:
        out += [
            f'    <force name="{c.name}_plate_force" site="{c.name}_plate_ft"/>',
            f'    <torque name="{c.name}_plate_torque" site="{c.name}_plate_ft"/>',
        ]
    out += [
        '    <accelerometer name="imu_acc" site="imu"/>',
        '    <gyro name="imu_gyro" site="imu"/>',
        "  </sensor>",
        "</mujoco>",
    ]
    return "\n".join(out)

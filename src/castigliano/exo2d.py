"""The built-in planar exoskeleton: URDF generated from the ``[exo2d]`` tables of a model file,
and closed-form stance kinematics (both feet flat on level ground).

Kinematic tree (all revolute axes along +y, REP-103):

    pelvis (floating, planar: x, z, pitch) ── payload (fixed)
      └─ <side>_pelvis_x (prismatic x, compliant) ── <side>_slider
           └─ <side>_pelvis_z (prismatic z, compliant) ── <side>_hip_bracket
                └─ <side>_hip (revolute y, SEA) ── <side>_thigh
                     └─ <side>_knee (revolute y, SEA) ── <side>_shank
                          └─ <side>_ankle (revolute y, SEA) ── <side>_foot ── <side>_sole (fixed)

with ``side`` in (left, right) at ``y = +/- hip_half_width``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from castigliano import _params as P
from castigliano.errors import InputError
from castigliano.laws import CubicLaw

if TYPE_CHECKING:  # modelfile imports this module: no runtime import of the model
    from castigliano.model import RobotModel

SIDES = (("left", 1.0), ("right", -1.0))


@dataclass(frozen=True)
class Exo2dGeometry:
    """Lengths of the exo2d legs [m], read from the model file."""

    hip_half_width: float
    thigh: float
    shank: float
    ankle_height: float
    heel: float
    toe: float
    half_width: float


def _segment(spec: Mapping[str, Any], name: str, *, com_default: bool = False) -> dict[str, Any]:
    path = f"exo2d.{name}"
    t = P.table(spec, name, "exo2d")
    return {
        "mass": P.number(t, "mass", path, positive=True),
        "com": P.vector(t, "com", path, 3, default=[0.0, 0.0, 0.0]) if com_default else P.vector(t, "com", path, 3),
        "inertia": P.vector(t, "inertia", path, 3, positive=True),
        "table": t,
    }


def geometry(spec: Mapping[str, Any]) -> Exo2dGeometry:
    """Validated leg geometry from the ``[exo2d]`` table."""
    pel = P.table(spec, "pelvis", "exo2d")
    th = P.table(spec, "thigh", "exo2d")
    sh = P.table(spec, "shank", "exo2d")
    ft = P.table(spec, "foot", "exo2d")
    return Exo2dGeometry(
        hip_half_width=P.number(pel, "hip_half_width", "exo2d.pelvis", positive=True),
        thigh=P.number(th, "length", "exo2d.thigh", positive=True),
        shank=P.number(sh, "length", "exo2d.shank", positive=True),
        ankle_height=P.number(ft, "ankle_height", "exo2d.foot", positive=True),
        heel=P.number(ft, "heel", "exo2d.foot", nonnegative=True),
        toe=P.number(ft, "toe", "exo2d.foot", positive=True),
        half_width=P.number(ft, "half_width", "exo2d.foot", positive=True),
    )


def _inertial(seg: Mapping[str, Any]) -> str:
    c = seg["com"]
    i = seg["inertia"]
    return (
        f'<inertial><origin xyz="{c[0]:.17g} {c[1]:.17g} {c[2]:.17g}" rpy="0 0 0"/>'
        f'<mass value="{seg["mass"]:.17g}"/>'
        f'<inertia ixx="{i[0]:.17g}" iyy="{i[1]:.17g}" izz="{i[2]:.17g}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def _joint(name: str, kind: str, parent: str, child: str, xyz: tuple[float, float, float], axis: str) -> str:
    limit = (
        '<limit lower="-0.1" upper="0.1" effort="1e5" velocity="10"/>'
        if kind == "prismatic"
        else '<limit lower="-3.14159" upper="3.14159" effort="1e4" velocity="20"/>'
    )
    body = f'<axis xyz="{axis}"/>{limit}' if kind != "fixed" else ""
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]:.17g} {xyz[1]:.17g} {xyz[2]:.17g}" rpy="0 0 0"/>{body}</joint>'
    )


def urdf(spec: Mapping[str, Any], name: str = "exo2d") -> str:
    """URDF text of the exoskeleton described by the ``[exo2d]`` table (no root joint)."""
    P.check_keys(spec, {"pelvis", "payload", "slider", "hip_bracket", "thigh", "shank", "foot"}, "exo2d")
    g = geometry(spec)
    pelvis = _segment(spec, "pelvis")
    payload = _segment(spec, "payload")
    slider = _segment(spec, "slider", com_default=True)
    bracket = _segment(spec, "hip_bracket", com_default=True)
    thigh = _segment(spec, "thigh")
    shank = _segment(spec, "shank")
    foot = _segment(spec, "foot")
    parts = [f'<robot name="{name}">', f'<link name="pelvis">{_inertial(pelvis)}</link>']
    parts.append(f'<link name="payload">{_inertial(payload)}</link>')
    parts.append(_joint("payload_mount", "fixed", "pelvis", "payload", (0, 0, 0), ""))
    for side, sign in SIDES:
        s = side
        parts += [
            f'<link name="{s}_slider">{_inertial(slider)}</link>',
            _joint(f"{s}_pelvis_x", "prismatic", "pelvis", f"{s}_slider", (0, sign * g.hip_half_width, 0), "1 0 0"),
            f'<link name="{s}_hip_bracket">{_inertial(bracket)}</link>',
            _joint(f"{s}_pelvis_z", "prismatic", f"{s}_slider", f"{s}_hip_bracket", (0, 0, 0), "0 0 1"),
            f'<link name="{s}_thigh">{_inertial(thigh)}</link>',
            _joint(f"{s}_hip", "revolute", f"{s}_hip_bracket", f"{s}_thigh", (0, 0, 0), "0 1 0"),
            f'<link name="{s}_shank">{_inertial(shank)}</link>',
            _joint(f"{s}_knee", "revolute", f"{s}_thigh", f"{s}_shank", (0, 0, -g.thigh), "0 1 0"),
            f'<link name="{s}_foot">{_inertial(foot)}</link>',
            _joint(f"{s}_ankle", "revolute", f"{s}_shank", f"{s}_foot", (0, 0, -g.shank), "0 1 0"),
            f'<link name="{s}_sole"/>',
            _joint(f"{s}_sole_mount", "fixed", f"{s}_foot", f"{s}_sole", (0, 0, -g.ankle_height), ""),
        ]
    parts.append("</robot>")
    return "\n".join(parts)


@dataclass(frozen=True)
class LegAngles:
    """Joint angles of one leg [rad] (right-handed about +y)."""

    hip: float
    knee: float
    ankle: float


def leg_inverse_kinematics(
    g: Exo2dGeometry,
    pelvis_x: float,
    pelvis_z: float,
    pelvis_pitch: float,
    sole_x: float,
    sole_z: float = 0.0,
    *,
    leg: str = "leg",
) -> LegAngles:
    """Hip, knee, ankle angles that put the sole point at ``(sole_x, sole_z)`` with the foot flat.

    Closed form for a planar 2-link leg, knee flexed (``knee >= 0``). The pelvis slides are taken
    at zero. Segment absolute pitch: ``phi_thigh = pitch + hip``, ``phi_shank = phi_thigh + knee``,
    ``phi_foot = phi_shank + ankle = 0``; a segment of length L pointing down from its joint at
    absolute pitch phi ends at ``(-L sin phi, -L cos phi)``.
    """
    dx = sole_x - pelvis_x
    dz = sole_z + g.ankle_height - pelvis_z  # ankle relative to hip
    dist = math.hypot(dx, dz)
    lt, ls = g.thigh, g.shank
    if dist > lt + ls or dist < abs(lt - ls):
        raise InputError(
            f"{leg} sole at x={sole_x:.3f} m is out of reach from the pelvis at "
            f"({pelvis_x:.3f}, {pelvis_z:.3f}) m: hip-ankle distance {dist:.3f} m, "
            f"leg reach [{abs(lt - ls):.3f}, {lt + ls:.3f}] m",
            parameter=leg,
        )
    cos_knee = (dist**2 - lt**2 - ls**2) / (2 * lt * ls)
    knee = math.acos(min(1.0, max(-1.0, cos_knee)))
    psi = math.atan2(-dx, -dz)
    beta = math.atan2(ls * math.sin(knee), lt + ls * math.cos(knee))
    phi_thigh = psi - beta
    return LegAngles(hip=phi_thigh - pelvis_pitch, knee=knee, ankle=-(phi_thigh + knee))


def stance_joint_angles(
    g: Exo2dGeometry,
    pelvis_x: float,
    pelvis_z: float,
    pelvis_pitch: float,
    left_sole_x: float,
    right_sole_x: float,
) -> dict[str, float]:
    """Named joint angles [rad] of a double stance with both feet flat on the ground ``z = 0``."""
    out: dict[str, float] = {}
    for side, x in (("left", left_sole_x), ("right", right_sole_x)):
        a = leg_inverse_kinematics(g, pelvis_x, pelvis_z, pelvis_pitch, x, leg=f"{side} leg")
        out[f"{side}_hip"], out[f"{side}_knee"], out[f"{side}_ankle"] = a.hip, a.knee, a.ankle
    return out


def stance_trajectory(
    g: Exo2dGeometry,
    time: np.ndarray,
    pelvis_x: np.ndarray,
    pelvis_z: np.ndarray,
    pelvis_pitch: np.ndarray,
    left_sole_x: float,
    right_sole_x: float,
) -> dict[str, np.ndarray]:
    """Joint angle histories [rad] for a pelvis trajectory with both feet flat on the ground."""
    names = [f"{s}_{j}" for s, _ in SIDES for j in ("hip", "knee", "ankle")]
    out = {n: np.empty_like(time, dtype=float) for n in names}
    for i in range(time.size):
        ang = stance_joint_angles(g, pelvis_x[i], pelvis_z[i], pelvis_pitch[i], left_sole_x, right_sole_x)
        for n in names:
            out[n][i] = ang[n]
    return out


@dataclass(frozen=True)
class Stance:
    """A static double stance of exo2d: pelvis pose and sole positions on the ground."""

    title: str
    pelvis_x: float  # [m]
    pelvis_z: float  # [m]
    pelvis_pitch: float  # [rad]
    left_sole_x: float  # [m]
    right_sole_x: float  # [m]

    def configuration(self, model: RobotModel) -> np.ndarray:
        g = geometry(model.spec["exo2d"])
        joints = stance_joint_angles(
            g, self.pelvis_x, self.pelvis_z, self.pelvis_pitch, self.left_sole_x, self.right_sole_x
        )
        return model.configuration(base=[self.pelvis_x, self.pelvis_z, self.pelvis_pitch], joints=joints)


CONFIG1 = Stance("configuration 1: feet side by side", 0.02, 0.90, 0.05, 0.0, 0.0)
CONFIG2 = Stance("configuration 2: right foot 0.3 m ahead", 0.03, 0.88, 0.05, -0.15, 0.15)


def weight_shift(model: RobotModel, duration: float = 4.0, rate: float = 200.0) -> tuple[np.ndarray, ...]:
    """Pelvis moving from behind the back foot's CoP to over the front foot in configuration 2.

    ``x(t) = x_c + A sin(2 pi t / T)`` with A = 0.08 m, T = duration: a slow shift (peak
    acceleration ~0.2 m/s^2). Returns ``(t, Q, QD, QDD)``; velocities and accelerations by
    central differences.
    """
    g = geometry(model.spec["exo2d"])
    t = np.arange(0.0, duration, 1.0 / rate)
    px = CONFIG2.pelvis_x + 0.08 * np.sin(2 * np.pi * t / duration)
    pz = np.full_like(t, CONFIG2.pelvis_z)
    pitch = np.full_like(t, CONFIG2.pelvis_pitch)
    ang = stance_trajectory(g, t, px, pz, pitch, CONFIG2.left_sole_x, CONFIG2.right_sole_x)
    Q = np.stack(
        [
            model.configuration(base=[px[i], pz[i], pitch[i]], joints={n: v[i] for n, v in ang.items()})
            for i in range(t.size)
        ]
    )
    QD = np.gradient(Q, t, axis=0)
    QDD = np.gradient(QD, t, axis=0)
    return t, Q, QD, QDD


def scaled_law(model: RobotModel, joint: str, factor: float) -> CubicLaw:
    """The compliant ``joint``'s cubic law with all stiffness coefficients scaled by ``factor``."""
    law = next((e.law for e in model.elements if e.joint == joint), None)
    if not isinstance(law, CubicLaw):
        raise InputError(f"{joint!r} is not a compliant joint with a cubic law", parameter="joint")
    return CubicLaw(*(factor * k for k in law.k), deflection_range=law.deflection_range)

"""A spatial quadruped with four point feet and 12 series elastic joints (URDF + model file).

Test helper, like ``tests/biped.py``: :func:`write_quadruped` writes ``quadruped.urdf`` and
``quadruped.toml`` (contacts of ``kind = "point"``, or ``"flat"`` with ``kind="flat"``) into a
directory; :func:`standing_configuration` puts the four feet on ``z = 0``.

The robot (SI, REP-103): a 12 kg body (0.6 x 0.3 x 0.15 m box), hips at ``(+-0.25, +-0.12, 0)``;
per leg (``fl, fr, hl, hr``) ``hip_roll`` (x) -> ``hip_pitch`` (y) -> thigh 0.25 m -> ``knee``
(y) -> shank 0.25 m -> the foot frame ``<leg>_foot`` at the shank's tip. 1.5 kg per leg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from castigliano import RobotModel

LEGS = {"fl": (0.25, 0.12), "fr": (0.25, -0.12), "hl": (-0.25, 0.12), "hr": (-0.25, -0.12)}
JOINTS = ("hip_roll", "hip_pitch", "knee")
THIGH = 0.25
SHANK = 0.25
#: per joint: (axis, stiffness [N m/rad]) of the SEA spring
SPRINGS = {"hip_roll": ("1 0 0", 150.0), "hip_pitch": ("0 1 0", 200.0), "knee": ("0 1 0", 120.0)}


def _inertial(mass: float, com: tuple[float, float, float], inertia: tuple[float, float, float]) -> str:
    return (
        f'<inertial><origin xyz="{com[0]} {com[1]} {com[2]}"/><mass value="{mass}"/>'
        f'<inertia ixx="{inertia[0]}" ixy="0" ixz="0" iyy="{inertia[1]}" iyz="0" izz="{inertia[2]}"/></inertial>'
    )


def quadruped_urdf() -> str:
    out = ['<?xml version="1.0"?>\n<robot name="quadruped">\n']
    out.append(f'<link name="body">{_inertial(12.0, (0.02, 0.0, 0.01), (0.11, 0.38, 0.45))}</link>\n')
    for leg, (x, y) in LEGS.items():
        links = [
            (f"{leg}_hip", 0.3, (0.0, 0.0, 0.0), (3e-4, 3e-4, 3e-4)),
            (f"{leg}_thigh", 0.8, (0.0, 0.0, -0.11), (4.5e-3, 4.5e-3, 5e-4)),
            (f"{leg}_shank", 0.4, (0.0, 0.0, -0.12), (2.2e-3, 2.2e-3, 2e-4)),
        ]
        for name, mass, com, inertia in links:
            out.append(f'<link name="{name}">{_inertial(mass, com, inertia)}</link>\n')
        out.append(f'<link name="{leg}_foot_link"/>\n')
        chain = [
            ("hip_roll", "body", f"{leg}_hip", (x, y, 0.0)),
            ("hip_pitch", f"{leg}_hip", f"{leg}_thigh", (0.0, 0.0, 0.0)),
            ("knee", f"{leg}_thigh", f"{leg}_shank", (0.0, 0.0, -THIGH)),
        ]
        for joint, parent, child, xyz in chain:
            out.append(
                f'<joint name="{leg}_{joint}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}"/><axis xyz="{SPRINGS[joint][0]}"/>'
                '<limit lower="-3" upper="3" effort="100" velocity="10"/></joint>\n'
            )
        out.append(
            f'<joint name="{leg}_foot" type="fixed"><parent link="{leg}_shank"/><child link="{leg}_foot_link"/>'
            f'<origin xyz="0 0 {-SHANK}"/></joint>\n'
        )
    out.append("</robot>\n")
    return "".join(out)


def quadruped_toml(*, kind: str = "point", friction: float | None = None) -> str:
    lines = ["[model]", 'name = "quadruped"', 'base = "spatial"', "", "[multibody]", 'urdf = "quadruped.urdf"', ""]
    for leg in LEGS:
        lines += ["[[contact]]", f'name = "{leg}"', f'frame = "{leg}_foot"', f'kind = "{kind}"']
        if friction is not None:
            lines += [f"friction = {friction!r}"]
        lines += [""]
    for leg in LEGS:
        for joint in JOINTS:
            lines += [
                "[[compliance]]",
                f'joint = "{leg}_{joint}"',
                'law = "linear"',
                f"stiffness = {SPRINGS[joint][1]}",
            ]
            lines += [""]
    return "\n".join(lines)


def write_quadruped(tmp_dir: Path, *, kind: str = "point", friction: float | None = None) -> Path:
    tmp_dir = Path(tmp_dir)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    (tmp_dir / "quadruped.urdf").write_text(quadruped_urdf())
    path = tmp_dir / f"quadruped_{kind}.toml"
    path.write_text(quadruped_toml(kind=kind, friction=friction))
    return path


def standing_configuration(model: RobotModel, *, knee: float = 0.8, rolls: np.ndarray | None = None) -> np.ndarray:
    """The body level with every foot on ``z = 0``: ``hip_pitch = -knee / 2`` puts each foot under
    its hip; ``rolls`` (4,) hip roll angles (default 0) move the feet sideways (heights equalized by
    lifting the body to the lowest foot and checked)."""
    q = pin.neutral(model.pin)
    rolls = np.zeros(4) if rolls is None else np.asarray(rolls, dtype=float)
    for leg, roll in zip(LEGS, rolls, strict=True):
        for joint, v in zip(JOINTS, (roll, -knee / 2, knee), strict=True):
            q[model.pin.joints[model.pin.getJointId(f"{leg}_{joint}")].idx_q] = v
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, q)
    z = [data.oMf[model.pin.getFrameId(f"{leg}_foot")].translation[2] for leg in LEGS]
    q[2] = -z[0]
    if np.ptp(z) > 1e-12:
        raise AssertionError(f"feet at different heights {z}: use equal |rolls|")
    return q

"""Run a scenario in MuJoCo and write a log in the ``docs/log-format.md`` schema.

Physics per step (timestep ``ContactSettings.timestep``, control and logging at ``rate``):

* SEA ``e`` on joint ``j``: ideal position-source motor ``q_m`` (held over a control period) and
  the model's law in series, applied as the generalized force on the link joint
  ``qfrc_applied[j] = f_e(a) + c_e da/dt``, ``a = q_m - q_j``;
* pelvis slide: ``qfrc_applied[j] = f_e(a) + c_e da/dt``, ``a = -q_j``;
* ``c_e = 2 zeta sqrt(k_e I_e)``: structural damping, ``zeta`` of critical w.r.t. the tangent
  stiffness at zero load ``k_e`` and the joint's own inertia ``I_e = M_jj`` (Pinocchio CRBA at the
  initial pose);
* optional link-side bearing friction (:class:`JointFriction`) on the SEA joints:
  ``f_fric = -(F_c tanh(qd_j / v_s) + b qd_j)`` on the joint's own (relative) velocity.

``true.tau.<joint>`` is the total load the joint receives (spring + damper + friction);
``true.damp.<joint>`` is the damper share and ``true.fric.<joint>`` the friction share, so
``true.tau - true.damp - true.fric = law(true.defl)``.

Wrenches at the contact point ``p`` (the sole frame), world axes, ON the foot:

* from contacts (``true.*``): ``mj_contactForce`` gives the force geom1 exerts on geom2 in the
  contact frame (rows of ``contact.frame``: normal from geom1 to geom2, then the tangents), so
  ``F_i = +/- frame^T f_i`` (``+`` if the foot is geom2), ``F = sum F_i``,
  ``M_p = sum (x_i - p) x F_i``;
* from the plate (``meas.*``): MuJoCo's force/torque sensors at a site of a body give the force
  and torque the parent (here the world) exerts on that body, in the site frame, torque about
  the site (checked by a test). The plate is static, so the ground's wrench on the foot is
  ``F = R F_s + m_plate g_vec`` (the plate's weight subtracted) and
  ``M_p = R T_s + (s - p) x F`` with the site ``s`` at the plate's centre of mass.

IMU on the base (``true.imu.*``, noisy ``imu.*``): MuJoCo's ``accelerometer`` at the site
``imu`` gives the specific force ``f = R^T (a_site - g_vec)`` in the site (= base) frame, centripetal
and angular-acceleration terms included (+9.81 m/s^2 along the base's z at rest; both checked by
a test), and its ``gyro`` the angular velocity in the site frame. The accelerometer is an
acceleration-stage sensor: read after ``mj_step2`` it belongs to ``qacc`` of the logged state
(the first physics step of the sample), like the plates; the gyro to its ``qvel``.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import pinocchio as pin
from numba import njit

from castigliano import exo2d
from castigliano._piecewise import law_load
from castigliano.bench.controller import Controller, PostureGains
from castigliano.bench.mjcf import ContactSettings, PlateSpec, build_mjcf, plates_under_feet
from castigliano.bench.scenarios import Scenario, get_scenario
from castigliano.bench.sensors import SensorModel, SensorReader
from castigliano.errors import BenchError, InputError, MissingExtraError
from castigliano.model import RobotModel


def import_mujoco() -> Any:
    """Import MuJoCo or raise :class:`MissingExtraError` (``pip install 'castigliano[sim]'``)."""
    try:
        import mujoco
    except ImportError as exc:
        raise MissingExtraError("mujoco", "sim") from exc
    return mujoco


@njit(cache=True)
def _servo(qm, qmd, cmd, sea, w, dt):  # pragma: no cover
    """Stiff motor servo, critically damped: ``qm'' = w^2 (cmd - qm) - 2 w qm'`` (semi-implicit)."""
    for e in sea:
        qmd[e] += dt * (w * w * (cmd[e] - qm[e]) - 2.0 * w * qmd[e])
        qm[e] += dt * qmd[e]


@njit(cache=True)
def _spring_forces(
    qpos, qvel, qm, qmd, qadr, vadr, damp, brake, X, C, Y, NK, AS, qfrc, defl, elastic, damper, fc, fv, vs, fric
):  # pragma: no cover
    """Loads of all compliant elements: ``a = qm - q``, ``l = f(a) + c (qmd - qd)``; plus a
    settling brake ``-b qd`` on the joint (zero after settling) and, where ``fc`` or ``fv`` is
    non-zero, the bearing friction ``-(fc tanh(qd / vs) + fv qd)``."""
    for e in range(qadr.size):
        a = qm[e] - qpos[qadr[e]]
        qd = qvel[vadr[e]]
        ad = qmd[e] - qd
        f = law_load(X, C, Y, NK, AS, e, a)
        defl[e] = a
        elastic[e] = f
        damper[e] = damp[e] * ad - brake[e] * qd
        if fc[e] != 0.0 or fv[e] != 0.0:
            fric[e] = -(fc[e] * math.tanh(qd / vs) + fv[e] * qd)
            qfrc[vadr[e]] = f + damper[e] + fric[e]
        else:
            fric[e] = 0.0
            qfrc[vadr[e]] = f + damper[e]


@dataclass(frozen=True)
class JointFriction:
    """Link-side bearing friction of the SEA joints (docs/bench.md, "Joint friction"):

        f_fric = -(F_c tanh(qd / v_s) + b qd)

    on the joint's relative angular velocity ``qd`` [rad/s]: a Coulomb term smoothed by ``tanh``
    over the velocity scale ``v_s`` plus a viscous term. The motor side's (gearbox) friction is
    not modelled: the motor is an ideal position source, and what it loses never reaches the
    link. Joints are matched by the end of their name (``<side>_hip`` -> ``"hip"``); SEA joints of
    another kind take ``"default"``; the compliant pelvis slides (structural, no bearing) none.

    Attributes:
        coulomb: ``F_c`` per joint kind [N m].
        viscous: ``b`` per joint kind [N m s/rad].
        velocity_scale: ``v_s`` [rad/s].
    """

    coulomb: Mapping[str, float] = field(
        default_factory=lambda: {"hip": 0.4, "knee": 0.4, "ankle": 0.25, "default": 0.3}
    )
    viscous: Mapping[str, float] = field(
        default_factory=lambda: {"hip": 0.03, "knee": 0.03, "ankle": 0.02, "default": 0.03}
    )
    velocity_scale: float = 0.01

    def parameters(self, joint: str) -> tuple[float, float]:
        """``(F_c [N m], b [N m s/rad])`` of an SEA joint by its name."""
        kind = next((k for k in self.coulomb if k != "default" and joint.endswith(f"_{k}")), "default")
        return float(self.coulomb.get(kind, 0.0)), float(self.viscous.get(kind, 0.0))

    def load(self, joint: str, velocity: np.ndarray) -> np.ndarray:
        """The friction load on ``joint`` at the relative velocity ``velocity`` [rad/s] [N m]."""
        fc, fv = self.parameters(joint)
        v = np.asarray(velocity, dtype=float)
        return -(fc * np.tanh(v / self.velocity_scale) + fv * v)


# ---------------------------------------------------------------------------------------------
@dataclass
class SanityReport:
    """Physical checks of one run (settled samples: phase != ``settle``).

    Attributes:
        weight: total robot weight [N].
        fz_sum_mean, fz_sum_max: mean and max |sum of plate Fz - weight| in double stance [N].
        fz_sum_dyn_max: max |sum Fz - weight - m a_com,z| over contact samples [N].
        plate_vs_contact: max |plate - contact-force wrench| per component over all samples
            ``{"Fx", "Fz", "My"}`` [N, N, N m] (noise-free plate).
        drift: max sole-point displacement on its plate while in contact, per foot [m]; for a
            foot that touched down, from ``landing_time`` after the touchdown.
        tilt: max |foot pitch change| while in contact, per foot [rad] (same reference).
        landing_tilt: max |foot pitch| at a touchdown (the first contact sample), per foot [rad].
        max_deflection: max |deflection| per compliant element [rad | m].
        law_residual: max |elastic load - law(true deflection)| over all elements [N m | N].
        damper_share: max |damper load| / peak |total load| per element [-].
        friction_share: max |friction load| / peak |total load| per element with friction [-].
        settle_time: settling duration [s].
        wall_time: wall-clock time of the simulation [s].
        sim_time: simulated time [s].
    """

    weight: float
    fz_sum_mean: float
    fz_sum_max: float
    fz_sum_dyn_max: float
    plate_vs_contact: dict[str, float]
    drift: dict[str, float]
    tilt: dict[str, float]
    landing_tilt: dict[str, float]
    max_deflection: dict[str, float]
    law_residual: float
    damper_share: dict[str, float]
    settle_time: float
    wall_time: float
    sim_time: float
    notes: list[str] = field(default_factory=list)
    friction_share: dict[str, float] = field(default_factory=dict)

    def __str__(self) -> str:
        rows = [
            ("weight [N]", f"{self.weight:.2f}"),
            ("double stance: mean |sum Fz - W| [N]", f"{self.fz_sum_mean:.3g}"),
            ("double stance: max |sum Fz - W| [N]", f"{self.fz_sum_max:.3g}"),
            ("max |sum Fz - W - m a_com,z| [N]", f"{self.fz_sum_dyn_max:.3g}"),
        ]
        rows += [(f"max |plate - contacts| {k}", f"{v:.2e}") for k, v in self.plate_vs_contact.items()]
        rows += [(f"foot drift {k} [mm]", f"{v * 1e3:.4f}") for k, v in self.drift.items()]
        rows += [(f"foot tilt {k} [mrad]", f"{v * 1e3:.4f}") for k, v in self.tilt.items()]
        rows += [(f"foot pitch at touchdown {k} [mrad]", f"{v * 1e3:.4f}") for k, v in self.landing_tilt.items() if v]
        for k, v in self.max_deflection.items():
            unit, s = ("deg", math.degrees(1.0)) if "pelvis" not in k else ("mm", 1e3)
            rows.append((f"max deflection {k} [{unit}]", f"{v * s:.3f}"))
        rows.append(("max |spring load - law(defl)|", f"{self.law_residual:.2e}"))
        rows += [(f"damper share {k} [%]", f"{100 * v:.2f}") for k, v in self.damper_share.items()]
        rows += [(f"friction share {k} [%]", f"{100 * v:.2f}") for k, v in self.friction_share.items()]
        rows.append(("simulated / wall time [s]", f"{self.sim_time:.1f} / {self.wall_time:.1f}"))
        w = max(len(r[0]) for r in rows)
        out = [f"{a:<{w}}  {b:>12}" for a, b in rows]
        return "\n".join(out + [f"note: {n}" for n in self.notes])


@dataclass
class BenchRun:
    """One simulated run.

    Attributes:
        log: the log (``docs/log-format.md``: sensor, ``meas.*``, ``true.*``, ``phase`` columns).
        sanity: physical checks.
        scenario: the scenario.
        sensors: the sensor model.
        settings: MuJoCo settings.
        mjcf: the MJCF text simulated.
        plates: force plates per contact.
    """

    log: pd.DataFrame
    sanity: SanityReport
    scenario: Scenario
    sensors: SensorModel
    settings: ContactSettings
    mjcf: str
    plates: dict[str, PlateSpec]


def contact_wrenches(
    mujoco: Any, m: Any, d: Any, geom_body: dict[int, str], points: dict[str, np.ndarray], buf: np.ndarray | None = None
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Sum of the contact forces ON each named geom, world axes, moment about ``points[name]``.

    ``mj_contactForce`` returns the force geom1 exerts on geom2 in the contact frame, whose rows
    (``contact.frame``) are the normal (from geom1 to geom2) and two tangents: the force on
    geom2 in the world is ``frame^T f[:3]``, on geom1 its opposite.

    Returns ``{name: (force_in_world [N], moment_about_point_in_world [N m])}``.
    """
    buf = np.zeros(6) if buf is None else buf
    out = {n: (np.zeros(3), np.zeros(3)) for n in points}
    for ic in range(d.ncon):
        con = d.contact[ic]
        g1, g2 = int(con.geom1), int(con.geom2)
        if g1 in geom_body:
            name, sgn = geom_body[g1], -1.0
        elif g2 in geom_body:
            name, sgn = geom_body[g2], 1.0
        else:
            continue
        mujoco.mj_contactForce(m, d, ic, buf)
        force_in_world = sgn * (con.frame.reshape(3, 3).T @ buf[:3])
        F, M = out[name]
        F += force_in_world
        M += np.cross(con.pos - points[name], force_in_world)
    return out


def plate_wrench(
    force_in_site: np.ndarray,
    torque_in_site: np.ndarray,
    site_rotation: np.ndarray,
    site_position: np.ndarray,
    plate_mass: float,
    gravity_vector: np.ndarray,
    point: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Wrench of the ground ON the foot from a plate's force/torque sensor.

    MuJoCo's ``force``/``torque`` sensors give the wrench the parent (the world) exerts on the
    plate body, in the site frame, torque about the site (see ``tests/test_bench.py``). The
    plate is static: world-on-plate + weight + foot-on-plate = 0, so ground-on-foot =
    ``R F_s + m_plate g_vec``; with the site at the plate's centre of mass the weight has no
    moment about it, and ``M_p = R T_s + (s - p) x F``.

    Returns ``(force_in_world [N], moment_about_point_in_world [N m])``.
    """
    F = site_rotation @ np.asarray(force_in_site) + plate_mass * np.asarray(gravity_vector)
    M = site_rotation @ np.asarray(torque_in_site) + np.cross(np.asarray(site_position) - np.asarray(point), F)
    return F, M


def _planar(F: np.ndarray, M: np.ndarray) -> tuple[float, float, float]:
    return float(F[0]), float(F[2]), float(M[1])


def simulate(
    model: RobotModel,
    scenario: str | Scenario,
    *,
    duration: float | None = None,
    rate: float = 1000.0,
    sensors: SensorModel | None = None,
    seed: int = 0,
    settings: ContactSettings | None = None,
    gains: PostureGains | None = None,
    damping: float = 0.03,
    friction: JointFriction | bool | None = None,
    settle_damping: float = 0.5,
    servo_bandwidth: float = 0.0,
    max_drift: float | None = None,
    max_tilt: float | None = None,
    contact_force: float = 0.5,
    landing_time: float = 0.1,
    progress: Callable[[float], None] | None = None,
) -> BenchRun:
    """Simulate ``scenario`` on ``model`` (exo2d) and return the log and its sanity report.

    Args:
        model: the estimator's model; the MJCF is generated from it.
        scenario: a name in ``SCENARIOS`` or a :class:`Scenario`.
        duration: motion duration after settling [s] (default: the scenario's).
        rate: control and log rate [Hz]; must divide the physics rate (4000 Hz by default);
            the posture loop and the damping injection are tuned for ~1 kHz (below ~200 Hz the
            controller goes unstable and the robot falls).
        sensors: sensor model (default ``SensorModel()``).
        seed: seed of the sensor noise.
        settings: MuJoCo contact/solver settings.
        gains: posture loop gains.
        damping: structural damping ratio ``zeta`` of every compliant element [-].
        friction: link-side bearing friction of the SEA joints: a :class:`JointFriction`,
            ``True`` (the defaults), ``False`` (none); ``None``: the scenario's ``friction`` flag.
        settle_damping: damping ratio of a settling brake on every compliant joint
            (``-b qd``), ramped out over the second half of the settle.
        servo_bandwidth: motor servo bandwidth [Hz]: the motor angle follows the command as a
            critically damped second-order system; ``0`` (default) makes it an ideal position
            source (the command is held over each control period).
        max_drift, max_tilt: a foot that moves more than this on its plate while in contact
            [m] / tilts more [rad] raises :class:`BenchError` (the run is attached as ``.run``);
            default: the scenario's guard (1 mm / 5 mrad; 5 mm / 20 mrad for ``step``).
        contact_force: ``true.contact.<c>`` is 1 when the contact forces on that foot have
            ``Fz`` above this [N].
        landing_time: after a touchdown, drift and tilt are measured from this long after the
            first contact [s] (the foot meets the plate heel or toe first and rolls flat).
        progress: called with the fraction done (0..1) about every simulated second.

    Raises:
        MissingExtraError: MuJoCo is not installed.
        BenchError: the robot fell, a foot slid, a foot missed its touchdown.
    """
    mujoco = import_mujoco()
    sc = get_scenario(scenario)
    if duration is not None and not (np.isfinite(duration) and duration >= 0):
        raise InputError(f"must be >= 0 s (the motion time after settling), got {duration}", parameter="duration")
    if duration is not None:
        sc = Scenario(**{**sc.__dict__, "duration": float(duration)})
    sensors = sensors or SensorModel()
    settings = settings or ContactSettings()
    gains = gains or PostureGains()
    if "exo2d" not in model.spec:
        raise BenchError("the bench scenarios need the exo2d builder (an [exo2d] table)", scenario=sc.name)
    if not (np.isfinite(rate) and rate > 0):
        raise InputError(f"must be a positive rate [Hz], got {rate}", parameter="rate")
    n_sub = round(1.0 / (rate * settings.timestep))
    if n_sub < 1 or abs(n_sub * settings.timestep * rate - 1.0) > 1e-9:
        raise InputError(f"rate {rate} Hz must divide the physics rate {1 / settings.timestep:g} Hz", parameter="rate")
    g = exo2d.geometry(model.spec["exo2d"])
    contacts = model.contact_names
    seas = [e.joint for e in model.elements if e.encoder]
    ctrl = Controller(
        g,
        sc,
        seas,
        1.0 / rate,
        gains,
        transfer=_transfer_deflections(model, seas),
        hang=_hanging_deflections(model, seas),
        measured=_measured_transfer(model, seas),
    )
    # initial state: link = motor = undeflected IK pose, feet flat on the plates
    qm0 = ctrl.initial_motor_pose()
    q0 = model.configuration(base=sc.nominal, joints=dict(zip(seas, qm0)))
    plates = plates_under_feet(model, q0)
    for c, (x0, x1) in sc.plates.items():  # long plates: one per foot lane (a walkway)
        if c not in plates or not (np.isfinite(x0) and np.isfinite(x1) and x1 > x0):
            raise BenchError(f"bad long plate {c!r}: ({x0}, {x1})", scenario=sc.name)
        p = plates[c]
        plates[c] = PlateSpec(center=(0.5 * (x0 + x1), p.center[1]), size=(x1 - x0, *p.size[1:]), mass=p.mass)
    if len(sensors.imu_position) != 3 or not np.all(np.isfinite(sensors.imu_position)):
        raise InputError(
            f"SensorModel.imu_position must be 3 finite numbers [m], got {sensors.imu_position!r}",
            parameter="sensors",
        )
    xml = build_mjcf(model, plates, settings=settings, imu_position=sensors.imu_position)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    # index maps (MuJoCo qpos == Pinocchio q for this tree; checked)
    for j, name in enumerate(model.pin.names[2:], start=2):
        jm = model.pin.joints[j]
        mj = m.joint(name)
        if int(mj.qposadr[0]) != jm.idx_q or int(mj.dofadr[0]) != jm.idx_v:
            raise BenchError(f"MuJoCo and Pinocchio order joint {name!r} differently")
    els = model.elements
    qadr = np.array([model.pin.joints[model.pin.getJointId(e.joint)].idx_q for e in els], dtype=np.int64)
    vadr = np.array([model.pin.joints[model.pin.getJointId(e.joint)].idx_v for e in els], dtype=np.int64)
    sea_el = np.array([i for i, e in enumerate(els) if e.encoder], dtype=np.int64)
    sea_order = [els[i].joint for i in sea_el]
    if sea_order != seas:
        raise BenchError("internal: SEA order mismatch")
    lt = model.laws
    k_tan = np.array([float(e.law.stiffness(e.law.unloaded_deflection)) for e in els])
    pdata = model.pin.createData()
    Mq = pin.crba(model.pin, pdata, q0)
    inert = np.array([Mq[v, v] for v in vadr])
    c_struct = 2.0 * damping * np.sqrt(k_tan * inert)
    c_settle = 2.0 * settle_damping * np.sqrt(k_tan * inert)
    if friction is None:
        friction = sc.friction
    if friction is True:
        friction = JointFriction()
    fc_el, fv_el = np.zeros(len(els)), np.zeros(len(els))
    if isinstance(friction, JointFriction):
        if not (np.isfinite(friction.velocity_scale) and friction.velocity_scale > 0):
            raise InputError(f"must be > 0 rad/s, got {friction.velocity_scale}", parameter="friction")
        for n, e in enumerate(els):
            if e.encoder:
                fc_el[n], fv_el[n] = friction.parameters(e.joint)
        if not (
            np.all(np.isfinite(fc_el)) and np.all(fc_el >= 0) and np.all(np.isfinite(fv_el)) and np.all(fv_el >= 0)
        ):
            raise InputError("friction parameters must be finite and >= 0", parameter="friction")
    v_scale = friction.velocity_scale if isinstance(friction, JointFriction) else 1.0
    # MuJoCo handles
    foot_geom = {c: m.geom(f"{c}_foot").id for c in contacts}
    geom_foot = {v: k for k, v in foot_geom.items()}
    sole_site = {c.name: m.site(c.frame).id for c in model.contacts}
    plate_site = {c: m.site(f"{c}_plate_ft").id for c in contacts}
    f_adr = {c: int(m.sensor(f"{c}_plate_force").adr[0]) for c in contacts}
    t_adr = {c: int(m.sensor(f"{c}_plate_torque").adr[0]) for c in contacts}
    acc_adr = int(m.sensor("imu_acc").adr[0])
    gyro_adr = int(m.sensor("imu_gyro").adr[0])
    plate_mass = {c: plates[c].mass for c in contacts}
    gvec = np.array([0.0, 0.0, -model.gravity])
    total_mass = model.total_mass
    # state
    d.qpos[:] = q0
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    T_total = sc.settle + sc.duration
    N = round(T_total * rate) + 1
    reader = SensorReader(sensors, seed)
    ne = len(els)
    qm_full = np.zeros(ne)
    qmd_full = np.zeros(ne)
    qm_full[sea_el] = qm0
    cmd_full = qm_full.copy()
    w_servo = 2 * math.pi * servo_bandwidth
    dt = settings.timestep
    defl = np.zeros(ne)
    elastic = np.zeros(ne)
    damper = np.zeros(ne)
    fric = np.zeros(ne)
    damp = c_struct
    brake = c_settle.copy()
    X, Cc, Y, NK, AS = lt.X, lt.C, lt.Y, lt.NK, lt.AS
    # logs
    L: dict[str, np.ndarray] = {}

    def col(name: str) -> np.ndarray:
        return L.setdefault(name, np.full(N, np.nan))

    phases: list[str] = []
    t_q = np.zeros((N, model.nq))
    t_v = np.zeros((N, model.nv))
    a_com_z = np.zeros(N)
    true_w = np.zeros((N, len(contacts), 3))
    plate_w = np.zeros((N, len(contacts), 3))
    meas_w = np.zeros((N, len(contacts), 3))
    sole_xz = np.zeros((N, len(contacts), 2))
    foot_pitch = np.zeros((N, len(contacts)))
    true_contact = np.zeros((N, len(contacts)), dtype=bool)
    flags = np.zeros((N, len(contacts)), dtype=bool)
    enc_link = np.zeros((N, len(seas)))
    enc_motor = np.zeros((N, len(seas)))
    imu = np.zeros(N)
    true_acc = np.zeros((N, 2))  # specific force (x, z) in the IMU frame [m/s^2]
    true_gyro = np.zeros(N)  # base angular rate about y [rad/s]
    base_pos_meas = np.zeros((N, 2))
    D_defl = np.zeros((N, ne))
    D_el = np.zeros((N, ne))
    D_damp = np.zeros((N, ne))
    D_fric = np.zeros((N, ne))
    plate_fz_meas = {c: 0.0 for c in contacts}
    f6 = np.zeros(6)
    link_q = np.zeros(len(seas))
    sea_qadr = qadr[sea_el]
    z_nominal = sc.nominal[1]
    wall0 = _time.perf_counter()
    next_report = 0.0
    qpos, qvel, qfrc = d.qpos, d.qvel, d.qfrc_applied  # views on MuJoCo's state (stable memory)

    def apply_springs(brake: np.ndarray) -> None:
        """The laws (and damping) as joint forces in ``qfrc_applied``; fills defl/elastic/damper."""
        _spring_forces(
            qpos, qvel, qm_full, qmd_full, qadr, vadr, damp, brake, X, Cc, Y, NK, AS, qfrc, defl, elastic, damper,
            fc_el, fv_el, v_scale, fric,
        )  # fmt: skip

    for k in range(N):
        t = k / rate
        mujoco.mj_step1(m, d)
        t_q[k] = d.qpos
        t_v[k] = d.qvel
        # sensors (before the control update)
        link_q[:] = d.qpos[sea_qadr]
        enc_link[k] = reader.link(link_q)
        imu[k] = reader.pitch(float(d.qpos[2]))
        if sensors.base_position:
            base_pos_meas[k] = reader.base_position(np.array([d.qpos[0], d.qpos[1]]))
        out = ctrl.update(t, enc_link[k], imu[k], plate_fz_meas)
        if t >= sc.settle * 0.5:  # the settling brake ramps out over the second half of the settle
            r = min(1.0, (t - 0.5 * sc.settle) / max(0.5 * sc.settle, 1e-9))
            brake = (1.0 - r) * c_settle
        cmd_full[sea_el] = out.q_motor
        if servo_bandwidth <= 0:  # ideal position source
            qm_full[sea_el] = out.q_motor
        enc_motor[k] = reader.motor(qm_full[sea_el])
        phases.append(out.phase)
        for i, c in enumerate(contacts):
            flags[k, i] = out.contacts[c]
        apply_springs(brake)
        D_defl[k] = defl
        D_el[k] = elastic
        D_damp[k] = damper
        D_fric[k] = fric
        mujoco.mj_step2(m, d)  # forces below belong to the state t_q[k]
        if servo_bandwidth > 0:
            _servo(qm_full, qmd_full, cmd_full, sea_el, w_servo, dt)
        true_acc[k, 0] = d.sensordata[acc_adr]
        true_acc[k, 1] = d.sensordata[acc_adr + 2]
        true_gyro[k] = d.sensordata[gyro_adr + 1]
        # contact-force wrenches at the sole points
        P = {c: d.site_xpos[sole_site[c]].copy() for c in contacts}
        cw = contact_wrenches(mujoco, m, d, geom_foot, P, f6)
        for i, c in enumerate(contacts):
            F, Mo = cw[c]
            true_w[k, i] = _planar(F, Mo)
            true_contact[k, i] = F[2] > contact_force
            Fp, Mp = plate_wrench(
                d.sensordata[f_adr[c] : f_adr[c] + 3],
                d.sensordata[t_adr[c] : t_adr[c] + 3],
                d.site_xmat[plate_site[c]].reshape(3, 3),
                d.site_xpos[plate_site[c]],
                plate_mass[c],
                gvec,
                P[c],
            )
            plate_w[k, i] = _planar(Fp, Mp)
            meas_w[k, i] = reader.plate(plate_w[k, i])
            plate_fz_meas[c] = float(meas_w[k, i, 1])
            sole_xz[k, i] = (P[c][0], P[c][2])
            Rf = d.site_xmat[sole_site[c]].reshape(3, 3)
            foot_pitch[k, i] = math.atan2(Rf[0, 2], Rf[2, 2])
        a_com_z[k] = 0.0
        for _ in range(n_sub - 1):
            apply_springs(brake)
            mujoco.mj_step(m, d)
            if servo_bandwidth > 0:
                _servo(qm_full, qmd_full, cmd_full, sea_el, w_servo, dt)
        # falls
        if not np.all(np.isfinite(d.qpos)) or abs(d.qpos[1] - z_nominal) > 0.25 or abs(d.qpos[2]) > 0.6:
            slow = (
                f" at the control rate {rate:g} Hz: the posture loop is tuned for ~1 kHz and goes unstable at low "
                "rates (below ~200 Hz); use a higher --rate"
                if rate < 1000.0
                else ""
            )
            raise BenchError(
                f"the robot fell: base z = {d.qpos[1]:.3f} m, pitch = {d.qpos[2]:.3f} rad{slow}",
                scenario=sc.name,
                time=t,
            )
        if progress is not None and t >= next_report:
            progress(t / T_total)
            next_report += 1.0
    wall = _time.perf_counter() - wall0
    if progress is not None:
        progress(1.0)
    time_s = np.arange(N) / rate
    meas_acc, meas_gyro = reader.imu(true_acc, true_gyro)
    phase_arr = np.array(phases, dtype=object)
    # ---- log ----------------------------------------------------------------------------
    cols: dict[str, Any] = {"time": time_s}
    for i, j in enumerate(seas):
        cols[f"q.{j}"] = enc_link[:, i]
    for i, j in enumerate(seas):
        cols[f"motor.{j}"] = enc_motor[:, i]
    cols["base.pitch"] = imu
    if sensors.base_position:
        cols["base.x"] = base_pos_meas[:, 0]
        cols["base.z"] = base_pos_meas[:, 1]
    cols["imu.acc_x"] = meas_acc[:, 0]
    cols["imu.acc_z"] = meas_acc[:, 1]
    cols["imu.gyro_y"] = meas_gyro
    for i, c in enumerate(contacts):
        cols[f"contact.{c}"] = flags[:, i].astype(np.int8)
    for i, c in enumerate(contacts):
        for n, comp in enumerate(("Fx", "Fz", "My")):
            cols[f"meas.{c}.{comp}"] = meas_w[:, i, n]
    el_index = {e.joint: n for n, e in enumerate(els)}
    for i, j in enumerate(seas):
        law = els[el_index[j]].law
        cols[f"meas.tau.{j}"] = law.load(enc_motor[:, i] - enc_link[:, i])
    for j, name in enumerate(model.pin.names[2:], start=2):
        cols[f"true.q.{name}"] = t_q[:, model.pin.joints[j].idx_q]
    cols["true.base.x"] = t_q[:, 0]
    cols["true.base.z"] = t_q[:, 1]
    cols["true.base.pitch"] = t_q[:, 2]
    cols["true.imu.acc_x"] = true_acc[:, 0]
    cols["true.imu.acc_z"] = true_acc[:, 1]
    cols["true.imu.gyro_y"] = true_gyro
    for i, c in enumerate(contacts):
        for n, comp in enumerate(("Fx", "Fz", "My")):
            cols[f"true.{c}.{comp}"] = true_w[:, i, n]
    for n, e in enumerate(els):
        cols[f"true.tau.{e.joint}"] = (
            D_el[:, n] + D_damp[:, n] + D_fric[:, n] if fc_el[n] or fv_el[n] else D_el[:, n] + D_damp[:, n]
        )
    for n, e in enumerate(els):
        cols[f"true.defl.{e.joint}"] = D_defl[:, n]
    for n, e in enumerate(els):
        cols[f"true.damp.{e.joint}"] = D_damp[:, n]
    for n, e in enumerate(els):
        cols[f"true.fric.{e.joint}"] = D_fric[:, n]
    for i, c in enumerate(contacts):
        cols[f"true.contact.{c}"] = true_contact[:, i].astype(np.int8)
    cols["phase"] = phase_arr
    log = pd.DataFrame(cols)
    # ---- sanity ---------------------------------------------------------------------------
    settled = phase_arr != "settle"
    weight = model.weight
    dbl = settled & (phase_arr == "double")
    fz_sum = plate_w[:, :, 1].sum(axis=1)
    dev = np.abs(fz_sum - weight)
    # total vertical momentum rate from Pinocchio on the true kinematics: m a_com,z
    V = np.gradient(t_v, time_s, axis=0)
    a_com = np.array([_com_acc(model, pdata, t_q[i], t_v[i], V[i]) for i in range(0, N, 10)])
    dyn = np.abs(fz_sum[::10] - weight - total_mass * a_com)[settled[::10] & true_contact[::10].any(axis=1)]
    pvc = {comp: float(np.max(np.abs(plate_w[:, :, n] - true_w[:, :, n]))) for n, comp in enumerate(("Fx", "Fz", "My"))}
    drift, tilt, landing = {}, {}, {}
    first_settled = int(np.argmax(settled))
    n_land = round(landing_time * rate)
    for i, c in enumerate(contacts):
        dmax, tmax, lmax = 0.0, 0.0, 0.0
        on = true_contact[:, i]
        start = None
        for kk in range(N):
            if on[kk] and start is None:
                start = kk
                if kk > first_settled:  # a touchdown: the foot pitch when it meets the plate
                    lmax = max(lmax, abs(float(foot_pitch[kk, i])))
            if not on[kk]:
                start = None
                continue
            # reference: first settled sample of this contact period; after a touchdown, the
            # sample landing_time later (the foot has rolled flat onto the plate by then)
            ref = first_settled if start <= first_settled else start + n_land
            if settled[kk] and kk >= ref:
                dmax = max(dmax, float(np.hypot(*(sole_xz[kk, i] - sole_xz[ref, i]))))
                tmax = max(tmax, abs(float(foot_pitch[kk, i] - foot_pitch[ref, i])))
        drift[c], tilt[c], landing[c] = dmax, tmax, lmax
    maxdef = {e.joint: float(np.max(np.abs(D_defl[settled, n]))) for n, e in enumerate(els)}
    law_res = 0.0
    for n, e in enumerate(els):
        law_res = max(law_res, float(np.max(np.abs(D_el[:, n] - e.law.load(D_defl[:, n])))))
    share = {}
    for n, e in enumerate(els):
        tot = np.abs(D_el[settled, n] + D_damp[settled, n])
        share[e.joint] = float(np.max(np.abs(D_damp[settled, n])) / max(float(tot.max()), 1e-12))
    fshare = {}
    for n, e in enumerate(els):
        if fc_el[n] or fv_el[n]:
            tot = np.abs(D_el[settled, n] + D_damp[settled, n] + D_fric[settled, n])
            fshare[e.joint] = float(np.max(np.abs(D_fric[settled, n])) / max(float(tot.max()), 1e-12))
    sanity = SanityReport(
        weight=weight,
        fz_sum_mean=float(dev[dbl].mean()) if dbl.any() else math.nan,
        fz_sum_max=float(dev[dbl].max()) if dbl.any() else math.nan,
        fz_sum_dyn_max=float(dyn.max()) if dyn.size else math.nan,
        plate_vs_contact=pvc,
        drift=drift,
        tilt=tilt,
        landing_tilt=landing,
        max_deflection=maxdef,
        law_residual=law_res,
        damper_share=share,
        friction_share=fshare,
        settle_time=sc.settle,
        wall_time=wall,
        sim_time=T_total,
    )
    run = BenchRun(log, sanity, sc, sensors, settings, xml, plates)
    max_drift = sc.max_drift if max_drift is None else max_drift
    max_tilt = sc.max_tilt if max_tilt is None else max_tilt
    for c in contacts:
        if drift[c] > max_drift or tilt[c] > max_tilt:
            err = BenchError(
                f"the {c} foot moved on its plate: drift {drift[c] * 1e3:.2f} mm, tilt {tilt[c] * 1e3:.2f} mrad "
                f"(limits {max_drift * 1e3:g} mm, {max_tilt * 1e3:g} mrad): it slid or tipped over an edge",
                scenario=sc.name,
            )
            err.run = run  # type: ignore[attr-defined]
            raise err
    return run


class _LegStatics:
    """Static loads of each leg of the exo2d model at given link angles and base pitch (pelvis
    slides at zero), for the controller's feed-forwards.

    ``loads(q_sea, pitch)`` returns per contact ``c`` the leg's gravity torques ``g_leg`` and the
    part ``(J_c^T F_c)_leg`` taken by a single support on foot ``c``, where ``F_c = (S_b J_c^T)^-1
    S_b g`` (the three base rows of ``g = J_c^T F_c``); ``law_inv(c, tau)`` inverts the leg's
    spring laws [rad]. Legs are indexed in SEA order (``seas``)."""

    def __init__(self, model: RobotModel, seas: list[str]):
        self.model = model
        self.rows = [0, 2, 4]  # planar wrench (Fx, Fz, My) at the sole point, world axes
        self.data = model.pin.createData()
        self.q = model.neutral()
        jid = model.pin.getJointId
        self.iq = np.array([model.pin.joints[jid(j)].idx_q for j in seas])
        self.leg = {c: [seas.index(f"{c}_{j}") for j in ("hip", "knee", "ankle")] for c in model.contact_names}
        self.leg_v = {c: np.array([model.pin.joints[jid(seas[i])].idx_v for i in v]) for c, v in self.leg.items()}
        law = {e.joint: e.law for e in model.elements}
        self.laws = {c: [law[seas[i]] for i in v] for c, v in self.leg.items()}
        self.frame = {c.name: c.frame_id for c in model.contacts}

    def law(self, c: str, defl: np.ndarray) -> np.ndarray:
        return np.array([float(lw.load(x)) for lw, x in zip(self.laws[c], defl)])

    def law_inv(self, c: str, tau: np.ndarray) -> np.ndarray:
        return np.array([float(lw.deflection(x)) for lw, x in zip(self.laws[c], tau)])

    def loads(self, q_sea: np.ndarray, pitch: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        m, data, q = self.model.pin, self.data, self.q
        q[:] = 0.0
        q[2] = pitch
        q[self.iq] = q_sea
        g = pin.computeGeneralizedGravity(m, data, q).copy()
        pin.computeJointJacobians(m, data, q)
        pin.updateFramePlacements(m, data)
        out = {}
        for c, v in self.leg_v.items():
            J = pin.getFrameJacobian(m, data, self.frame[c], pin.LOCAL_WORLD_ALIGNED)[self.rows]
            F = np.linalg.solve(J[:, :3].T, g[:3])  # single support on foot c
            out[c] = (g[v], (J.T @ F)[v])
        return out


def _transfer_deflections(
    model: RobotModel, seas: list[str]
) -> Callable[[np.ndarray, float, str, float, float], np.ndarray]:
    """The controller's weight-transfer feed-forward: ``(q_sea, pitch, swing, s, air) -> offsets``.

    Static torques of each leg, from the model at the link angles ``q_sea`` and the base pitch
    (pelvis slides at zero): with a single support on foot ``A`` the planar wrench on it is
    ``F_A = (S_b J_A^T)^-1 S_b g`` (the three base rows of ``g = J_A^T F_A``) and the leg's
    joints carry ``tau = g - J_A^T F_A``. A leg carrying a fraction ``beta`` of that support
    carries ``tau(beta) = g_leg - beta (J_A^T F_A)_leg``; ``beta = 0`` is the leg hanging from
    the hip (``g`` of a tree: the gravity torque of everything distal to the joint). With both
    soles at the same x (``step`` stands with its feet side by side) ``beta = 1/2`` on each foot
    is the double-stance equilibrium. At blend ``s`` the stance leg carries ``(1 + s)/2`` and
    the swing leg ``(1 - s)/2``; the motor offsets are
    ``law^-1(tau(beta(s))) - law^-1(tau(1/2))`` (zero in double stance), so the link pose is
    unchanged when the weight moves: the swing foot unloads and the stance leg takes the body
    without the posture loop having to react. While the foot is in the air (weight ``air``)
    the swing leg's IK uses the measured base instead of ``base_cmd``: its offset becomes
    ``law^-1(g_leg) - (1 - air) law^-1(tau(1/2))``, so that at ``air = 1`` the link pose is the
    IK pose from the measured base (foot placed in the world)."""
    st = _LegStatics(model, seas)
    out = np.zeros(len(seas))

    def fn(q_sea: np.ndarray, pitch: float, swing: str, s: float, air: float) -> np.ndarray:
        out[:] = 0.0
        for c, (g_leg, support) in st.loads(q_sea, pitch).items():
            beta = 0.5 * (1.0 - s) if c == swing else 0.5 * (1.0 + s)
            ref = (1.0 - air) if c == swing else 1.0
            out[st.leg[c]] = st.law_inv(c, g_leg - beta * support) - ref * st.law_inv(c, g_leg - 0.5 * support)
        return out

    return fn


def _hanging_deflections(
    model: RobotModel, seas: list[str]
) -> Callable[[np.ndarray, float, str, float, float, np.ndarray], np.ndarray]:
    """The single-support feed-forward of a ``prestress=False`` cycle:
    ``(q_sea, pitch, swing, air, w, d0) -> offsets`` [rad], SEA order.

    At the link angles ``q_sea`` and the base pitch (pelvis slides at zero), with a single
    support on the stance foot ``A``: ``F_A = (S_b J_A^T)^-1 S_b g`` and the stance leg carries
    ``g_leg - (J_A^T F_A)_leg``; the swing leg, hanging, carries ``g_leg``. The offsets are
    ``air * law^-1(g_leg)`` on the swing leg and ``w * (law^-1(g_stance - (J_A^T F_A)) - d0)``
    on the stance leg, where ``d0`` [rad, SEA order] is the stance leg's deflection from its IK pose
    when the lift started (known to the controller: its own IK minus the link encoders). In single
    stance the loads are determinate, so these offsets are not a pre-stress; the stance leg takes
    the body without the link pose moving, as the swing foot's last load goes."""
    st = _LegStatics(model, seas)
    out = np.zeros(len(seas))

    def fn(q_sea: np.ndarray, pitch: float, swing: str, air: float, w: float, d0: np.ndarray) -> np.ndarray:
        out[:] = 0.0
        for c, (g_leg, support) in st.loads(q_sea, pitch).items():
            if c == swing:
                out[st.leg[c]] = air * st.law_inv(c, g_leg)
            else:
                out[st.leg[c]] = w * (st.law_inv(c, g_leg - support) - d0[st.leg[c]])
        return out

    return fn


def _measured_transfer(
    model: RobotModel, seas: list[str]
) -> Callable[[np.ndarray, float, str, float, float, np.ndarray, bool], np.ndarray]:
    """The weight-transfer feed-forward of ``transfer="measured"`` cycles, for any stance:
    ``(q_sea, pitch, swing, s, air, d0, loading) -> offsets`` [rad], SEA order.

    ``d0`` [rad] are the springs' deflections when the unload starts (the controller's IK pose
    minus its link encoders), so ``law(d0)`` are the loads the legs then carry, whatever split
    the compliances set. The target at ``s = 1`` is single support on the stance foot ``A``:
    the stance leg carries ``g_leg - (J_A^T F_A)_leg`` with ``F_A = (S_b J_A^T)^-1 S_b g`` and the
    swing leg hangs, ``g_leg`` (see :class:`_LegStatics`). The loads blend linearly,
    ``tau(s) = (1 - s) law(d0) + s tau_1`` (both ends balance the same gravity with contact
    wrenches, so does every blend: the swing foot's wrench falls linearly to zero), and the
    motor offsets are ``law^-1(tau(s)) - d0``: the link pose stays where it was while the load
    moves. In the air (weight ``air``) the swing leg's IK follows the measured base and its
    offset becomes ``law^-1(tau(s)) - (1 - air) d0`` (link at the IK pose). Zero at ``s = 0,
    air = 0``. After the touchdown (``loading``) the swing leg's IK blends from the measured base
    back to ``base_cmd`` with ``air = s`` (set by the controller) and the offsets fade out in
    deflection space, ``s (law^-1(tau_1) - d0_stance)`` and ``s law^-1(g_leg)`` on the landed leg
    (``d0`` belongs to where that foot stood before), continuous at the touchdown; at ``s = 0``
    the motor pose is the compatible IK pose of the new stance. This is how an SEA controller
    shifts weight: by pre-stressing the motors, which the link kinematics do not show."""
    st = _LegStatics(model, seas)
    out = np.zeros(len(seas))

    def fn(
        q_sea: np.ndarray, pitch: float, swing: str, s: float, air: float, d0: np.ndarray, loading: bool
    ) -> np.ndarray:
        out[:] = 0.0
        for c, (g_leg, support) in st.loads(q_sea, pitch).items():
            d = d0[st.leg[c]]
            if c == swing:
                target, ref = g_leg, (0.0 if loading else 1.0 - air)
            else:
                target, ref = g_leg - support, 1.0
            if loading:  # the single-support offsets fade out: the landed foot takes its share
                out[st.leg[c]] = s * (st.law_inv(c, target) - ref * d)
            else:
                out[st.leg[c]] = st.law_inv(c, (1.0 - s) * st.law(c, d) + s * target) - ref * d
        return out

    return fn


def _com_acc(model: RobotModel, data: pin.Data, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> float:
    pin.centerOfMass(model.pin, data, q, v, a)
    return float(data.acom[0][2])

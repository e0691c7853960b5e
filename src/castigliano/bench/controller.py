"""The bench's controller: motor trajectories that close the chain, a posture loop, a step schedule.

Motors are ideal position sources. Their configuration always comes from the closed-form
inverse kinematics of the motor side (pelvis slides at zero, feet flat):

    q_motor,leg = IK(base_ref,leg, foot_target,leg)

In double stance both legs use the same commanded base pose

    base_cmd = base_des + Kp e + Ki int(e),     e = base_des - base_meas

so the motor configuration is itself a closed chain with the feet where they are: the springs
deflect only under load (no pre-stress). ``base_meas``: pitch from the IMU, ``x, z`` from the
stance-foot kinematics of the link encoders (``base = sole - FK_leg(pitch, hip, knee, ankle)``,
averaged over the feet the controller believes in contact, slides taken at zero).

Steps (:class:`~castigliano.bench.scenarios.StepCycle`, event-driven): during ``unload``
(``s: 0 -> 1``) a weight-transfer feed-forward (``transfer``, built from the model by
``bench.simulate``) offsets the motors by ``law^-1(tau(beta(s))) - law^-1(tau(1/2))``, so that the
stance leg's springs take the body and the swing leg's springs end up holding only the leg
(``law^-1(g_leg)``) while the link pose stays put. Then the foot target rises ``height``, holds,
comes down to ``clearance`` and descends slowly until the plate reports the touchdown. In the air
the swing leg's IK uses the measured (low-passed) base instead of ``base_cmd``, so the foot is
placed in the world. On touchdown the controller re-measures where the foot landed (kinematics
from the stance foot), ramps the IK target there over ``retarget_time`` (never a step: the
damping injection differentiates the reference), and ``load`` (``s: 1 -> 0``) reloads the leg.
During the blends the motor pose of the two legs is not one closed chain: the controller
deliberately sets an internal force (that is how a weight shift between two feet at the same x
is made), which no estimator working from link kinematics alone can observe.

That is the ``prestress=True`` cycle (scenario ``step_prestress``). A ``prestress=False`` cycle
(scenario ``step``, feet in a step stance) has no weight-transfer feed-forward: during ``unload``
the desired pelvis pose moves by ``s * shift`` (the COM over the stance foot) while both legs
stay on the chain-closing IK of ``base_cmd``, so the swing foot unloads through the geometry.
Only the swing leg's gravity feed-forward ``air * law^-1(g_leg)`` (``hang``) is added, and it is
zero whenever the foot is on the plate in double stance (``air`` rises over ``lift`` and falls
over the re-target ramp after the touchdown).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from castigliano import exo2d
from castigliano.bench.scenarios import Scenario, StepCycle, smoothstep
from castigliano.errors import BenchError

LEG_JOINTS = ("hip", "knee", "ankle")


@dataclass(frozen=True)
class PostureGains:
    """Posture loop gains per base axis ``(x, z, pitch)``.

    Attributes:
        kp: proportional gains [-].
        ki: integral gains [1/s].
        kd: derivative gains [s], on the base velocity from the stance-leg kinematics of the link
            encoders (pitch rate ``-(hip + knee + ankle)'`` of a flat stance foot), low-passed.
        velocity_cutoff: first-order low-pass cut-off of the velocities [Hz].
        joint_damping: collocated damping injection ``Kv`` [s]: each motor command is offset by
            ``-Kv (qd_link - qd_ref)`` (link velocity from the encoders, low-passed; ``qd_ref`` the
            velocity of the IK reference), which through the spring acts as a joint damper
            ``k Kv``. A closed chain's velocity is a compatible motion, so the offset keeps the
            motor configuration compatible to first order.
        limit: clamp of the correction ``|base_cmd - base_des|`` [m, m, rad].
        liftoff_force: the controller flags a foot off the plate below this measured ``Fz`` [N].
        touchdown_force: and on the plate again above this one [N].
        retarget_time: after a touchdown the swing foot's IK target moves from the scheduled
            target to the re-measured landing point along a C2 ramp of this duration [s] (a jump
            would be differentiated by the damping injection's ``qd_ref``: ``Kv / dt`` = 50 x).
        base_cutoff: low-pass cut-off of the measured base pose that the swing leg's IK uses while
            the foot is in the air (foot placement in the world) [Hz].
        feedforward: use the controller's weight-transfer feed-forward (``Controller.transfer``)
            when one is given.
        reload_time: ``prestress=False`` cycles: after a touchdown the stance leg's
            single-support feed-forward ramps out over this time [s] (C2).
    """

    kp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ki: tuple[float, float, float] = (0.3, 1.0, 0.3)
    kd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_cutoff: float = 80.0
    joint_damping: float = 0.05
    limit: tuple[float, float, float] = (0.06, 0.10, 0.25)
    liftoff_force: float = 5.0
    touchdown_force: float = 15.0
    retarget_time: float = 0.1
    base_cutoff: float = 2.0
    feedforward: bool = True
    reload_time: float = 0.3


def sole_offset(
    g: exo2d.Exo2dGeometry, pitch: float, hip: float, knee: float, ankle: float
) -> tuple[float, float, float]:
    """Sole point relative to the hip (= pelvis origin in x, z) and foot pitch, slides at zero.

    ``phi_t = pitch + hip``, ``phi_s = phi_t + knee``, ``phi_f = phi_s + ankle``; a segment of
    length L at absolute pitch phi spans ``(-L sin phi, -L cos phi)``. Returns ``(dx, dz, phi_f)``
    [m, m, rad].
    """
    pt = pitch + hip
    ps = pt + knee
    pf = ps + ankle
    dx = -g.thigh * math.sin(pt) - g.shank * math.sin(ps) - g.ankle_height * math.sin(pf)
    dz = -g.thigh * math.cos(pt) - g.shank * math.cos(ps) - g.ankle_height * math.cos(pf)
    return dx, dz, pf


@dataclass
class _FootState:
    target_x: float  # [m] where the controller believes the sole point is (or goes)
    contact: bool = True  # the controller's contact flag
    # re-target ramp after a touchdown: from (x, z) at time t0 to (target_x, 0) over `ramp` s
    ramp_from: tuple[float, float] | None = None
    ramp_t0: float = 0.0
    # landing offset of the leg's IK base (base_f - base_cmd at the touchdown), faded over `fade` s
    delta: np.ndarray | None = None
    delta_t0: float = 0.0
    fade: float = 0.0

    def delta_weight(self, t: float) -> float:
        """Weight of ``delta`` at time ``t`` [s]: 1 -> 0 over ``fade`` (C2), 1 for ``fade = inf``."""
        if self.delta is None or self.fade <= 0:
            return 0.0
        return 1.0 - smoothstep((t - self.delta_t0) / self.fade) if math.isfinite(self.fade) else 1.0

    def target(self, t: float, ramp: float, dz: float) -> tuple[float, float]:
        """IK target of the sole point ``(x, z)`` at time ``t`` [s]; ``dz``: scheduled height [m]."""
        if self.ramp_from is None:
            return self.target_x, dz
        r = smoothstep((t - self.ramp_t0) / ramp) if ramp > 0 else 1.0
        if r >= 1.0:
            self.ramp_from = None
            return self.target_x, dz
        x0, z0 = self.ramp_from
        return x0 + r * (self.target_x - x0), z0 + r * (dz - z0)


@dataclass
class ControlOutput:
    """One control tick: motor angles (SEA joint order) [rad], phase label, contact flags."""

    q_motor: np.ndarray
    phase: str
    contacts: dict[str, bool]
    base_meas: np.ndarray
    base_cmd: np.ndarray


@dataclass
class Controller:
    """Posture loop + step schedule of one run (see the module docstring).

    Args:
        geometry: exo2d leg geometry.
        scenario: the scenario.
        sea_joints: SEA joint names in the order of ``q_motor``.
        dt: control period [s].
        gains: posture loop gains.
        transfer: weight-transfer feed-forward ``(q_sea, pitch, swing, s, air) -> motor offsets`` [rad]
            (SEA order) that move the static load from the swing foot to the stance foot at blend
            ``s`` (zero at ``s = 0``; at ``s = 1`` the swing leg's springs hold the leg itself:
            ``law^-1(g_leg)``); see ``castigliano.bench.simulate._transfer_deflections``.
            ``None``: the older scheme (the swing leg's base reference blended to ``base_des``).
            Used by ``prestress=True`` cycles only.
        hang: single-support feed-forward ``(q_sea, pitch, swing, air, w, d0) -> motor offsets``
            [rad] of ``prestress=False`` cycles: ``air * law^-1(g_leg)`` on the swing leg and
            ``w * (law^-1(tau_single) - d0)`` on the stance leg (``d0``: its deflection from the
            IK pose when the lift started; ``w``: the fraction of the swing plate's load at the
            lift start that has gone, 1 in the air, ramped to 0 over ``reload_time`` after the
            touchdown); see ``castigliano.bench.simulate._hanging_deflections``.
        measured: weight-transfer feed-forward of ``transfer="measured"`` cycles (any stance)
            ``(q_sea, pitch, swing, s, air, d0, loading) -> motor offsets`` [rad]: the spring loads blend
            from ``law(d0)`` (``d0``: the controller's IK pose minus its link encoders when the
            unload starts) to the single-support loads at ``s = 1``, the link pose held; see
            ``castigliano.bench.simulate._measured_transfer``.
    """

    geometry: exo2d.Exo2dGeometry
    scenario: Scenario
    sea_joints: Sequence[str]
    dt: float
    gains: PostureGains = field(default_factory=PostureGains)
    transfer: Callable[[np.ndarray, float, str, float, float], np.ndarray] | None = None
    hang: Callable[[np.ndarray, float, str, float, float, np.ndarray], np.ndarray] | None = None
    measured: Callable[[np.ndarray, float, str, float, float, np.ndarray, bool], np.ndarray] | None = None

    def __post_init__(self) -> None:
        self.feet = {c: _FootState(float(x)) for c, x in self.scenario.sole_x.items()}
        self.sides = tuple(self.feet)
        self._integ = np.zeros(3)
        self._kp = np.asarray(self.gains.kp, dtype=float)
        self._ki = np.asarray(self.gains.ki, dtype=float)
        self._kd = np.asarray(self.gains.kd, dtype=float)
        self._vel = np.zeros(3)
        self._kin_prev: np.ndarray | None = None
        self._key: tuple[bool, ...] = ()
        self._qd = np.zeros(len(self.sea_joints))
        self._q_prev: np.ndarray | None = None
        self._ref_prev: np.ndarray | None = None
        self._des_prev: np.ndarray | None = None
        wc = 2 * math.pi * self.gains.velocity_cutoff * self.dt
        self._alpha = wc / (1.0 + wc)
        wb = 2 * math.pi * self.gains.base_cutoff * self.dt
        self._alpha_base = wb / (1.0 + wb)
        self._base_f: np.ndarray | None = None
        self._lim = np.asarray(self.gains.limit, dtype=float)
        self._index = {j: i for i, j in enumerate(self.sea_joints)}
        for side in self.sides:
            for j in LEG_JOINTS:
                if f"{side}_{j}" not in self._index:
                    raise BenchError(f"controller: no SEA joint {side}_{j}", scenario=self.scenario.name)
        self.base_cmd = np.asarray(self.scenario.nominal, dtype=float)
        self._touched: set[int] = set()
        self._touchdown: dict[int, float] = {}  # cycle -> motion time of the touchdown
        self._lifted: set[int] = set()
        self.events: list[tuple[float, str, str]] = []  # (t, "liftoff" | "touchdown", foot)
        self._defl = np.zeros(len(self.sea_joints))  # IK pose - link encoders, previous tick
        self._d0: dict[int, np.ndarray] = {}  # cycle -> self._defl when its lift started
        self._fz0: dict[int, float] = {}  # cycle -> swing plate Fz when its lift started
        self._plate_fz: Mapping[str, float] = {}
        self._du: dict[int, np.ndarray] = {}  # cycle -> self._defl when its unload started
        self._iu: dict[int, np.ndarray] = {}  # cycle -> integrator when its unload started
        self._irw: dict[int, tuple[np.ndarray, float]] = {}  # cycle -> (integrator to take back, done)

    # -- kinematics ----------------------------------------------------------------------
    def motor_pose(self, base_ref: Mapping[str, np.ndarray], sole: Mapping[str, tuple[float, float]]) -> np.ndarray:
        """``q_motor`` [rad] from each leg's base reference ``(x, z, pitch)`` and sole target ``(x, z)``."""
        q = np.empty(len(self.sea_joints))
        for side in self.sides:
            b = base_ref[side]
            a = exo2d.leg_inverse_kinematics(
                self.geometry, b[0], b[1], b[2], sole[side][0], sole[side][1], leg=f"{side} leg"
            )
            q[self._index[f"{side}_hip"]] = a.hip
            q[self._index[f"{side}_knee"]] = a.knee
            q[self._index[f"{side}_ankle"]] = a.ankle
        return q

    def initial_motor_pose(self) -> np.ndarray:
        """The undeflected IK pose at the nominal base and the scenario's foot positions."""
        b = np.asarray(self.scenario.nominal, dtype=float)
        return self.motor_pose({s: b for s in self.sides}, {s: (f.target_x, 0.0) for s, f in self.feet.items()})

    def _leg_offset(self, side: str, pitch: float, q_link: np.ndarray) -> tuple[float, float, float]:
        i = self._index
        return sole_offset(
            self.geometry, pitch, q_link[i[f"{side}_hip"]], q_link[i[f"{side}_knee"]], q_link[i[f"{side}_ankle"]]
        )

    def measure_base(self, q_link: np.ndarray, pitch: float) -> np.ndarray:
        """Base pose from the stance-foot kinematics of the link encoders and the IMU pitch."""
        return self._measure(q_link, pitch)[0]

    def _measure(self, q_link: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
        """(base pose with the IMU pitch, base pose from the link encoders only: pitch
        ``-(hip + knee + ankle)`` of a flat stance foot; far less noisy, used for velocities)."""
        xs, zs, ps = [], [], []
        i = self._index
        for side, f in self.feet.items():
            if f.contact:
                dx, dz, _ = self._leg_offset(side, pitch, q_link)
                xs.append(f.target_x - dx)
                zs.append(0.0 - dz)
                pk = -(q_link[i[f"{side}_hip"]] + q_link[i[f"{side}_knee"]] + q_link[i[f"{side}_ankle"]])
                kx, kz, _ = self._leg_offset(side, pk, q_link)
                ps.append((f.target_x - kx, -kz, pk))
        if not xs:
            raise BenchError("controller: no foot in contact", scenario=self.scenario.name)
        n = len(xs)
        meas = np.array([sum(xs) / n, sum(zs) / n, pitch])
        return meas, np.array(ps).mean(axis=0)

    # -- schedule ------------------------------------------------------------------------
    def _cycle(self, tau: float) -> tuple[int, StepCycle, str, float, float, float] | None:
        """Active step cycle at motion time ``tau``: (index, cycle, segment, blend s, lift dz,
        air weight w: 0 -> 1 over ``lift``, 1 until the touchdown, 1 -> 0 over the re-target ramp).

        Segments ``unload``, ``lift``, ``hold``, ``lower`` are timed from the cycle's start; then
        ``approach`` (the target descends at ``approach_speed``) lasts until the touchdown, and
        ``load`` is timed from the touchdown."""
        for k, c in enumerate(self.scenario.steps):
            if tau < c.start:
                continue
            td = self._touchdown.get(k)
            if td is not None:
                u = tau - td
                if u >= c.load:
                    continue  # done
                w = 1.0 - smoothstep(u / self.gains.retarget_time) if self.gains.retarget_time > 0 else 0.0
                return k, c, "load", 1.0 - smoothstep(u / c.load), 0.0, w
            u = tau - c.start
            if u < c.unload:
                return k, c, "unload", smoothstep(u / c.unload), 0.0, 0.0
            u -= c.unload
            if u < c.lift:
                r = smoothstep(u / c.lift)
                return k, c, "lift", 1.0, c.height * r, r
            u -= c.lift
            if u < c.hold:
                return k, c, "hold", 1.0, c.height, 1.0
            u -= c.hold
            if u < c.lower:
                dz = c.clearance + (c.height - c.clearance) * (1.0 - smoothstep(u / c.lower))
                return k, c, "lower", 1.0, dz, 1.0
            u -= c.lower
            return k, c, "approach", 1.0, c.clearance - c.approach_speed * u, 1.0
        return None

    def _stride(self, k: int, c: StepCycle, tau: float) -> float:
        """Forward progress of the swing foot's target [m] before its touchdown: ``stride`` times a
        C2 ramp from 30 % into ``lift`` to 70 % into ``lower`` (the foot is off the plate by
        then and not yet down again); 0 once the foot has landed (its target is re-measured)."""
        if not c.stride or k in self._touchdown:
            return 0.0
        t0 = c.start + c.unload + 0.3 * c.lift
        t1 = c.start + c.unload + c.lift + c.hold + 0.7 * c.lower
        return c.stride * smoothstep((tau - t0) / (t1 - t0))

    # -- one tick ------------------------------------------------------------------------
    def update(self, t: float, q_link: np.ndarray, pitch: float, plate_fz: Mapping[str, float]) -> ControlOutput:
        """One control tick at time ``t`` [s] from the link encoders (SEA order) [rad], the IMU
        pitch [rad] and the measured plate ``Fz`` [N] (previous sample)."""
        sc = self.scenario
        tau = t - sc.settle
        self._plate_fz = plate_fz
        des = np.asarray(sc.base_desired(tau), dtype=float)
        cyc = self._cycle(tau) if tau >= 0 else None
        # contact events of the swinging foot
        if cyc is not None:
            k, c, seg, s, dz, _ = cyc
            foot = self.feet[c.swing]
            if seg in ("lift", "hold") and foot.contact and plate_fz[c.swing] < self.gains.liftoff_force:
                foot.contact = False
                self._lifted.add(k)
                self.events.append((t, "liftoff", c.swing))
            elif seg in ("lower", "approach") and not foot.contact and plate_fz[c.swing] > self.gains.touchdown_force:
                # touchdown: re-measure where the foot landed, from the stance foot's kinematics
                # (x; z is the plate's, a flat floor), and ramp the IK target there
                x_old, _ = foot.target(t, self.gains.retarget_time, dz)
                x_old += self._stride(k, c, tau)
                base = self.measure_base(q_link, pitch)
                dx, _, _ = self._leg_offset(c.swing, pitch, q_link)
                foot.ramp_from = (x_old, dz)
                foot.ramp_t0 = t
                foot.target_x = float(base[0] + dx)
                foot.contact = True
                if c.landing_fade > 0 and self._base_f is not None:
                    foot.delta, foot.delta_t0, foot.fade = self._base_f - self.base_cmd, t, c.landing_fade
                self._touched.add(k)
                self._touchdown[k] = tau
                self.events.append((t, "touchdown", c.swing))
                cyc = self._cycle(tau)
                assert cyc is not None
            if seg in ("lower", "approach") and k not in self._lifted:
                raise BenchError(f"the {c.swing} foot did not lift off", scenario=sc.name, time=t)
            if seg == "approach" and not foot.contact and dz < -c.overshoot:
                raise BenchError(f"the {c.swing} foot did not touch down", scenario=sc.name, time=t)
        if cyc is not None and any(cyc[1].shift):  # weight shift: the COM over the stance foot
            des = des + cyc[3] * np.asarray(cyc[1].shift, dtype=float)
        base, kin = self._measure(q_link, pitch)
        if self._base_f is None:
            self._base_f = base.copy()
        self._base_f += self._alpha_base * (base - self._base_f)
        key = tuple(f.contact for f in self.feet.values())
        if self._kin_prev is None or key != self._key:
            self._kin_prev = kin  # the kinematic estimate jumps when the stance set changes
        if self._des_prev is None:
            self._des_prev = des
        self._key = key
        raw = (kin - self._kin_prev) / self.dt
        self._vel += self._alpha * (raw - self._vel)
        v_des = (des - self._des_prev) / self.dt
        self._kin_prev, self._des_prev = kin, des
        e = des - base
        if cyc is not None and cyc[1].rewind:
            k, c = cyc[0], cyc[1]
            self._iu.setdefault(k, self._integ.copy())
            if k in self._touchdown:
                back, done = self._irw.setdefault(k, (self._integ - self._iu[k], 0.0))
                r = smoothstep((tau - self._touchdown[k]) / c.load) if c.load > 0 else 1.0
                self._integ = self._integ - (r - done) * back
                self._irw[k] = (back, r)
        self._integ = np.clip(
            self._integ + e * self.dt, -self._lim / np.maximum(self._ki, 1e-12), self._lim / np.maximum(self._ki, 1e-12)
        )
        corr = np.clip(self._kp * e + self._ki * self._integ + self._kd * (v_des - self._vel), -self._lim, self._lim)
        self.base_cmd = des + corr
        refs = {side: self.base_cmd for side in self.sides}
        for side, f in self.feet.items():
            wd = f.delta_weight(t)
            if wd > 0.0:
                refs[side] = self.base_cmd + wd * f.delta
        soles = {side: f.target(t, self.gains.retarget_time, 0.0) for side, f in self.feet.items()}
        phase = "settle" if tau < 0 else "double"
        ff_side, ff_weight, ff_air, ff_prestress, ff_measured = None, 0.0, 0.0, True, False
        if cyc is not None:
            k, c, seg, s, dz, air = cyc
            if seg == "load" and c.prestress and c.transfer == "measured":
                air = s  # the landed leg's IK returns to base_cmd as its offsets fade
            use_ff = self.transfer is not None and self.gains.feedforward
            if c.prestress and not use_ff:  # no model: unload by dropping the swing leg's share of the correction
                refs[c.swing] = (1.0 - s) * self.base_cmd + s * des
            else:  # foot placement in the world: follow the measured posture error in the air
                refs[c.swing] = (1.0 - air) * refs[c.swing] + air * self._base_f
            sx, sz = self.feet[c.swing].target(t, self.gains.retarget_time, dz)
            soles[c.swing] = (sx + self._stride(k, c, tau), sz)
            other = next(side for side in self.sides if side != c.swing)
            if not self.feet[c.swing].contact:
                phase = f"single_{other}"
            elif seg in ("unload", "lift", "hold"):
                phase = f"unloading_{c.swing}"
            else:
                phase = f"loading_{c.swing}"
            ff_side, ff_weight, ff_air, ff_prestress = c.swing, s, air, c.prestress
            ff_measured = c.transfer == "measured"
        q_ref = self.motor_pose(refs, soles)
        if self._q_prev is None:
            self._q_prev, self._ref_prev = q_link.copy(), q_ref
        self._qd += self._alpha * ((q_link - self._q_prev) / self.dt - self._qd)
        qd_ref = (q_ref - self._ref_prev) / self.dt
        self._q_prev, self._ref_prev = q_link.copy(), q_ref
        q_motor = q_ref - self.gains.joint_damping * (self._qd - qd_ref)
        if ff_side is None or not self.gains.feedforward:
            pass
        elif ff_prestress and ff_measured:
            if self.measured is None:
                raise BenchError("controller: a 'measured' transfer needs a model", scenario=sc.name)
            assert cyc is not None
            k = cyc[0]
            if k not in self._du:
                self._du[k] = self._defl.copy()  # the spring deflections when the unload starts
            if ff_weight > 0.0 or ff_air > 0.0:
                loading = cyc[2] == "load"
                q_motor = q_motor + self.measured(q_link, pitch, ff_side, ff_weight, ff_air, self._du[k], loading)
        elif ff_prestress:
            if ff_weight > 0.0 and self.transfer is not None:
                # the static load moves from the swing leg to the stance leg through the springs
                q_motor = q_motor + self.transfer(q_link, pitch, ff_side, ff_weight, ff_air)
        elif self.hang is not None and cyc is not None:
            k = cyc[0]
            if cyc[2] == "lift" and k not in self._d0:
                self._d0[k] = self._defl.copy()
                self._fz0[k] = max(float(plate_fz[ff_side]), self.gains.touchdown_force)
            if k in self._d0:
                if k in self._touchdown:
                    u = tau - self._touchdown[k]
                    rt = self.gains.reload_time
                    w = 1.0 - smoothstep(u / rt) if rt > 0 else 0.0
                elif not self.feet[ff_side].contact:
                    w = 1.0
                else:  # the lift unloads the foot: the stance leg takes what the swing foot sheds
                    w = min(1.0, max(0.0, 1.0 - float(plate_fz[ff_side]) / self._fz0[k]))
                if ff_air > 0.0 or w > 0.0:
                    # single support: the swing leg holds itself, the stance leg takes the body
                    q_motor = q_motor + self.hang(q_link, pitch, ff_side, ff_air, w, self._d0[k])
        if self.hang is not None or self.measured is not None:
            self._defl = q_ref - q_link
        return ControlOutput(q_motor, phase, {s: f.contact for s, f in self.feet.items()}, base, self.base_cmd.copy())

"""Bench scenarios: foot placement, desired pelvis motion and step schedule.

Times: a run starts with ``settle`` seconds in which the motors ramp from the undeflected
inverse-kinematics pose (phase ``settle``), then the motion time ``tau = t - settle`` runs for
``duration`` seconds. The desired pelvis pose is

    base_des(tau) = nominal + env(tau) * sum_k A_k sin(2 pi tau / T_k + phi_k)

with a C2 envelope ``env`` rising from 0 to 1 over ``ramp`` seconds (so that the motion starts
with zero velocity and acceleration). A :class:`StepCycle` unloads one foot, lifts it
``height`` metres, lowers it and loads it again (see :mod:`castigliano.bench.controller`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

AXES = ("x", "z", "pitch")


@dataclass(frozen=True)
class Wave:
    """One sinusoidal component of the desired pelvis motion.

    Attributes:
        axis: ``"x"`` [m], ``"z"`` [m] or ``"pitch"`` [rad].
        amplitude: ``A`` [m | rad].
        period: ``T`` [s]; peak acceleration ``A (2 pi / T)^2``.
        phase: ``phi`` [rad].
    """

    axis: str
    amplitude: float
    period: float
    phase: float = 0.0

    @property
    def peak_acceleration(self) -> float:
        """``A (2 pi / T)^2`` [m/s^2 | rad/s^2]."""
        return abs(self.amplitude) * (2 * math.pi / self.period) ** 2


@dataclass(frozen=True)
class StepCycle:
    """Unload one foot, lift it, hold, lower it, touch down softly, load it again.

    The schedule is event-driven (see :mod:`castigliano.bench.controller`): ``unload``, ``lift``,
    ``hold`` and ``lower`` are timed from ``start``; ``lower`` brings the foot target down to
    ``clearance`` above the plate, then it descends at ``approach_speed`` until the plate reports
    the touchdown; ``load`` is timed from the touchdown.

    Two ways to move the weight off the swing foot during ``unload`` (blend ``s: 0 -> 1``, and
    back during ``load``):

    * ``prestress=False`` (the ``step`` scenario): the desired pelvis pose moves by ``s * shift``,
      which carries the COM over the stance foot; the motors stay on the chain-closing inverse
      kinematics, so the swing foot unloads through the geometry (observable in the link
      kinematics). Only in the air does the swing leg get its gravity feed-forward.
    * ``prestress=True`` (``step_prestress``, feet side by side): the weight-transfer
      feed-forward offsets the motors away from the chain-closing pose; the split between the
      feet is then set by an internal force that the link kinematics do not show.

    Attributes:
        swing: contact name of the foot that lifts.
        start: motion time at which unloading starts [s].
        unload, lift, hold, lower, load: durations of the sub-phases [s].
        height: lift of the foot target above the plate [m].
        clearance: foot target height at the end of ``lower`` [m].
        approach_speed: final descent speed of the foot target [m/s].
        overshoot: the foot target may go this far below the plate before the touchdown counts
            as missed [m].
        shift: offset of the desired pelvis pose ``(x [m], z [m], pitch [rad])`` at full weight
            transfer (``s = 1``).
        prestress: unload with the weight-transfer feed-forward (motor pose not compatible in
            double stance) instead of by the ``shift`` alone.
        transfer: the weight-transfer feed-forward of a ``prestress=True`` cycle: ``"split"``
            (feet side by side: each leg carries a share ``beta`` of the single-support wrench,
            ``beta = 1/2`` in double stance) or ``"measured"`` (any stance: the spring loads blend
            from those the controller measures when the unload starts, ``law(d0)``, to the
            single-support loads; see :mod:`castigliano.bench.controller`).
        stride: the swing foot's target moves this far forward [m] while it is in the air (over
            ``lift``, ``hold`` and ``lower``, C2); it lands ``stride`` ahead of where it lifted.
        landing_fade: in the air the swing leg's IK uses the measured base; at the touchdown the
            controller keeps the difference ``base_f - base_cmd`` on that leg's IK base and fades
            it out over this time [s] (C2; ``inf``: kept until that foot lifts again) instead of
            over the 0.1 s re-target ramp (``0``, the default).
        rewind: over ``load`` (C2), take back what the posture loop's integrator gathered from
            the start of ``unload`` to the touchdown (it compensated the single-support
            feed-forward's mismatch, which fades with it; kept, it drives the body back as the
            landed foot loads).
    """

    swing: str
    start: float
    unload: float = 1.5
    lift: float = 0.6
    hold: float = 0.8
    lower: float = 0.6
    load: float = 1.5
    height: float = 0.04
    clearance: float = 0.004
    approach_speed: float = 0.01
    overshoot: float = 0.01
    shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    prestress: bool = True
    transfer: str = "split"
    stride: float = 0.0
    landing_fade: float = 0.0
    rewind: bool = False

    def __post_init__(self) -> None:
        if self.transfer not in ("split", "measured"):
            from castigliano.errors import InputError

            raise InputError(f"must be 'split' or 'measured', got {self.transfer!r}", parameter="transfer")

    @property
    def approach(self) -> float:
        """Nominal duration of the final descent, clearance / approach speed [s]."""
        return self.clearance / self.approach_speed

    @property
    def end(self) -> float:
        """Nominal end (touchdown at the plate height, after the nominal approach) [s]."""
        return self.start + self.unload + self.lift + self.hold + self.lower + self.approach + self.load


def smoothstep(u: float) -> float:
    """C2 ramp 0 -> 1 on ``u`` in [0, 1]: ``10 u^3 - 15 u^4 + 6 u^5``."""
    u = min(1.0, max(0.0, u))
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


@dataclass(frozen=True)
class Scenario:
    """A bench experiment.

    Attributes:
        name: registry key.
        description: one line.
        sole_x: ``{contact: x}`` sole-point positions on the plates [m] (feet flat, ``z = 0``).
        nominal: nominal pelvis pose ``(x [m], z [m], pitch [rad])``.
        waves: sinusoidal components of the pelvis motion.
        steps: step cycles.
        duration: motion time after settling [s].
        settle: settling time at the start [s] (phase ``settle``).
        ramp: envelope rise time of the waves [s].
        max_drift, max_tilt: the bench's slip guard for this scenario [m, rad]: a foot that moves
            more than this on its plate while in contact ends the run with a ``BenchError``
            (``simulate()`` arguments override it).
        path: pelvis progression, knots ``(motion time [s], x offset [m])`` added to ``base_desired``'s
            x: constant before the first knot and after the last, C2 (``smoothstep``) between
            consecutive knots (a walk moves the pelvis forward step by step). Empty: none.
        plates: ``{contact: (x_min, x_max)}`` [m]: long force plates, one per foot lane (an
            instrumented walkway), centred on the foot's y, spanning ``x_min .. x_max``. Empty:
            one 0.6 m plate centred under each foot at the start (the default bench).
        friction: the joints' bearing friction, on by default (``simulate(friction=)``: the default
            :class:`~castigliano.bench.simulate.JointFriction`).
    """

    name: str
    description: str
    sole_x: Mapping[str, float]
    nominal: tuple[float, float, float]
    waves: tuple[Wave, ...] = ()
    steps: tuple[StepCycle, ...] = ()
    duration: float = 20.0
    settle: float = 5.0
    ramp: float = 2.0
    max_drift: float = 1e-3
    max_tilt: float = 5e-3
    path: tuple[tuple[float, float], ...] = ()
    plates: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    friction: bool = True

    def path_x(self, tau: float) -> float:
        """Pelvis progression at motion time ``tau`` [s] (``path``) [m]."""
        if not self.path:
            return 0.0
        if tau <= self.path[0][0]:
            return self.path[0][1]
        for (t0, x0), (t1, x1) in zip(self.path, self.path[1:]):
            if tau < t1:
                return x0 + (x1 - x0) * smoothstep((tau - t0) / (t1 - t0)) if t1 > t0 else x1
        return self.path[-1][1]

    def base_desired(self, tau: float) -> tuple[float, float, float]:
        """Desired pelvis pose ``(x, z, pitch)`` at motion time ``tau`` [s] (nominal before 0)."""
        out = list(self.nominal)
        if self.path:
            out[0] += self.path_x(max(tau, 0.0))
        if tau <= 0 or not self.waves:
            return out[0], out[1], out[2]
        env = smoothstep(tau / self.ramp) if self.ramp > 0 else 1.0
        for w in self.waves:
            out[AXES.index(w.axis)] += env * w.amplitude * math.sin(2 * math.pi * tau / w.period + w.phase)
        return out[0], out[1], out[2]

    @property
    def peak_acceleration(self) -> float:
        """Upper bound of the desired pelvis translational acceleration [m/s^2]."""
        return math.hypot(
            sum(w.peak_acceleration for w in self.waves if w.axis == "x"),
            sum(w.peak_acceleration for w in self.waves if w.axis == "z"),
        )


_CONFIG1 = {"left": 0.0, "right": 0.0}
_CONFIG2 = {"left": -0.15, "right": 0.15}
# `step`: pelvis shifts that put the COM of the nominal pose ~3 cm ahead of the stance sole point
# (the foot spans -7 cm .. +19 cm about it): over the right (front) foot, pelvis x +0.195 m ->
# COM x +0.18 m; over the left (rear) foot, pelvis x -0.175 m -> COM x -0.12 m.
_STEP_TIMING = {"unload": 2.5, "hold": 0.5, "load": 2.0, "prestress": False}
_STEP_FRONT = {**_STEP_TIMING, "shift": (0.185, 0.0, 0.0)}  # the rear (left) foot lifts
_STEP_REAR = {**_STEP_TIMING, "shift": (-0.165, 0.0, 0.0)}  # the front (right) foot lifts

# `step`, front-foot lift: the COM over the rear (left) foot by a smaller pelvis shift, the weight
# moved by motor pre-stress from the measured loads to single support (docs/bench.md)
_STEP_BACK = {"unload": 2.0, "hold": 0.5, "load": 1.5, "prestress": True, "transfer": "measured"}
_STEP_REAR_LIFT = {**_STEP_BACK, "shift": (-0.13, 0.0, 0.0)}  # the front (right) foot lifts


def walk_scenario(
    steps: int = 4,
    step_length: float = 0.25,
    *,
    com_ahead: float = 0.05,
    unload: float = 2.5,
    lift: float = 0.5,
    hold: float = 0.4,
    lower: float = 0.6,
    load: float = 2.0,
    gap: float = 0.4,
    arrive: float = 1.0,
    prestress: bool = False,
    landing_fade: float = 2.0,
    rewind: bool = True,
    name: str = "walk",
) -> Scenario:
    """A forward walk on a walkway (one long force plate per foot lane).

    The feet start ``step_length`` apart (left behind). Step ``k`` swings the rear foot forward
    by ``2 step_length`` over the stance foot: the pelvis arrives ``com_ahead`` ahead of the
    stance sole point at the fraction ``arrive`` of ``unload``, and over ``unload`` the weight
    moves to the stance foot by motor pre-stress
    (``transfer="measured"``); the foot lifts, travels in the air, touches down softly and is
    reloaded (``load``). The pelvis moves on to the next stance foot from just after the
    touchdown until the end of the next unload. After the last step it comes to rest midway
    between the feet. Legs alternate: left, right, left, ...
    """
    sole = {"left": -0.5 * step_length, "right": 0.5 * step_length}
    x = dict(sole)
    cycles, path = [], [(0.0, 0.0)]
    t = 1.0
    for k in range(steps):
        swing = ("left", "right")[k % 2]
        stance = ("right", "left")[k % 2]
        c = StepCycle(swing, t, unload=unload, lift=lift, hold=hold, lower=lower, load=load,
                      prestress=prestress, transfer="measured", stride=2 * step_length,
                      landing_fade=landing_fade, rewind=rewind)  # fmt: skip
        cycles.append(c)
        path.append((t + arrive * unload, x[stance] + com_ahead))
        x[swing] += 2 * step_length
        touchdown = t + unload + lift + hold + lower + 0.5 * c.approach
        path.append((touchdown + 0.2, x[stance] + com_ahead))
        t = c.end + gap
    end = path[-1][0] + 2.0
    path.append((end, 0.5 * (x["left"] + x["right"])))
    lo = min(sole.values()) - 0.25
    hi = max(x.values()) + 0.35
    return Scenario(
        name,
        f"walkway (one long plate per foot lane); {steps} steps forward of {step_length:g} m, alternating legs "
        "(left first), weight moved by motor pre-stress, swing foot lands 2 x step length ahead",
        sole,
        (0.0, 0.87, 0.05),
        steps=tuple(cycles),
        duration=end + 0.5,
        path=tuple(path),
        plates={"left": (lo, hi), "right": (lo, hi)},
        friction=True,
        # the landings still rock: measured drift 7-8 mm, tilt 90-120 mrad (docs/bench.md, known
        # limitations); the scenario's own guard, reported per run
        max_drift=1.5e-2,
        max_tilt=0.2,
    )


SCENARIOS: Mapping[str, Scenario] = MappingProxyType(
    {
        s.name: s
        for s in (
            Scenario(
                "config1",
                "feet side by side; slow squat (z 0.87 +/- 0.04 m, 8 s) and fore/aft weight shift (x +/- 4 cm, 10 s)",
                _CONFIG1,
                (0.03, 0.87, 0.05),
                (Wave("z", 0.04, 8.0), Wave("x", 0.04, 10.0)),
            ),
            Scenario(
                "config2",
                "step stance, right foot 0.3 m ahead; slow weight shift from foot to foot (x +/- 8 cm, 10 s)",
                _CONFIG2,
                (0.0, 0.87, 0.05),
                (Wave("x", 0.08, 10.0), Wave("z", 0.015, 7.0)),
            ),
            Scenario(
                "dynamic",
                "step stance; faster weight shifting (x +/- 3 cm, 3 s) and bobbing (z +/- 1.2 cm, 0.9 s, 0.6 m/s^2)",
                _CONFIG2,
                (0.0, 0.87, 0.05),
                (Wave("x", 0.03, 3.0), Wave("z", 0.012, 0.9)),
                ramp=2.0,
            ),
            Scenario(
                "step",
                "step stance; the COM moves over the front foot, the rear foot lifts 4 cm, holds, lands "
                "softly, reloads as the COM moves back; then the front foot lifts with the COM over the rear foot "
                "and the weight moved by motor pre-stress; rear, front, rear, front",
                _CONFIG2,
                (0.0, 0.87, 0.05),
                steps=(
                    StepCycle("left", 1.0, **_STEP_FRONT),
                    StepCycle("right", 8.2, **_STEP_REAR_LIFT),
                    StepCycle("left", 14.4, **_STEP_FRONT),
                    StepCycle("right", 21.6, **_STEP_REAR_LIFT),
                ),
                duration=28.0,
                # the landings of this scenario still slip ~1-2 mm and rock 6-11 mrad
                # (docs/bench.md, known limitations): guard at 5 mm / 20 mrad, reported per run
                max_drift=5e-3,
                # the front landings (measured-pre-stress cycles) rock 21 mrad: 25 mrad guard
                max_tilt=2.5e-2,
                friction=True,
            ),
            walk_scenario(),
            Scenario(
                "step_prestress",
                "feet side by side (limit case): one foot unloads by motor pre-stress, lifts 4 cm, holds, "
                "lands softly and reloads; right, left, right, left",
                _CONFIG1,
                (0.04, 0.87, 0.05),
                steps=(
                    StepCycle("right", 1.0),
                    StepCycle("left", 7.0),
                    StepCycle("right", 13.0),
                    StepCycle("left", 19.0),
                ),
                duration=25.0,
            ),
        )
    }
)


def get_scenario(scenario: str | Scenario) -> Scenario:
    """A scenario by name (``SCENARIOS``) or the scenario itself."""
    from castigliano.errors import BenchError

    if isinstance(scenario, Scenario):
        return scenario
    try:
        return SCENARIOS[scenario]
    except KeyError:
        raise BenchError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}") from None


__all__ = ["AXES", "SCENARIOS", "Scenario", "StepCycle", "Wave", "get_scenario", "smoothstep", "walk_scenario"]

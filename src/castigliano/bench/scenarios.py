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
from dataclasses import dataclass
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

    def base_desired(self, tau: float) -> tuple[float, float, float]:
        """Desired pelvis pose ``(x, z, pitch)`` at motion time ``tau`` [s] (nominal before 0)."""
        out = list(self.nominal)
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
                "softly, reloads as the COM moves back; three times (the front-foot lift is not stable yet)",
                _CONFIG2,
                (0.0, 0.87, 0.05),
                steps=(
                    StepCycle("left", 1.0, **_STEP_FRONT),
                    StepCycle("left", 7.9, **_STEP_FRONT),
                    StepCycle("left", 14.8, **_STEP_FRONT),
                ),
                duration=22.0,
                # the landings of this scenario still slip ~1-2 mm and rock 6-11 mrad
                # (docs/bench.md, known limitations): guard at 5 mm / 20 mrad, reported per run
                max_drift=5e-3,
                max_tilt=2e-2,
            ),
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


__all__ = ["AXES", "SCENARIOS", "Scenario", "StepCycle", "Wave", "get_scenario", "smoothstep"]

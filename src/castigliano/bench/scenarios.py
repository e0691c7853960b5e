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

    Attributes:
        swing: contact name of the foot that lifts.
        start: motion time at which unloading starts [s].
        unload, lift, hold, lower, load: durations of the sub-phases [s].
        height: lift of the foot target above the plate [m].
        clearance: foot target height at the end of ``lower`` [m].
        approach_speed: final descent speed of the foot target [m/s].
        overshoot: the foot target may go this far below the plate before the touchdown counts
            as missed [m].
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
                "feet side by side; one foot unloads, lifts 4 cm, holds, lands softly and reloads; "
                "right, left, right, left",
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

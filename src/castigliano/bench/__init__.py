"""Ground-truth bench: the exoskeleton simulated in MuJoCo on force plates (extra ``sim``).

>>> import castigliano as cg
>>> from castigliano import bench
>>> run = bench.simulate(cg.load_model("exo2d"), "config2")     # doctest: +SKIP
>>> print(run.sanity); run.log.to_parquet("config2.parquet")     # doctest: +SKIP
>>> print(bench.truth_check(model, run.log))                     # doctest: +SKIP

The MJCF is generated from the estimator's own :class:`~castigliano.RobotModel` (one source of
truth); MuJoCo is imported lazily, only when a simulation is built, so that this package and
``import castigliano`` work without it (:class:`~castigliano.MissingExtraError` otherwise).
See ``docs/bench.md``.
"""

from castigliano.bench.check import GROUPS, TruthCheck, phase_groups, true_state, truth_check
from castigliano.bench.controller import Controller, PostureGains
from castigliano.bench.mjcf import ContactSettings, FootBox, PlateSpec, build_mjcf, foot_boxes, plates_under_feet
from castigliano.bench.scenarios import SCENARIOS, Scenario, StepCycle, Wave, get_scenario, walk_scenario
from castigliano.bench.sensors import SensorModel
from castigliano.bench.simulate import (
    BenchRun,
    JointFriction,
    SanityReport,
    contact_wrenches,
    import_mujoco,
    plate_wrench,
    simulate,
)

__all__ = [
    "GROUPS",
    "SCENARIOS",
    "BenchRun",
    "ContactSettings",
    "Controller",
    "FootBox",
    "JointFriction",
    "PlateSpec",
    "PostureGains",
    "SanityReport",
    "Scenario",
    "SensorModel",
    "StepCycle",
    "TruthCheck",
    "Wave",
    "build_mjcf",
    "contact_wrenches",
    "foot_boxes",
    "get_scenario",
    "import_mujoco",
    "phase_groups",
    "plate_wrench",
    "plates_under_feet",
    "simulate",
    "true_state",
    "truth_check",
    "walk_scenario",
]

"""castigliano: ground reaction wrenches and actuator torques of compliant legged robots.

Minimum complementary energy (Castigliano, Crotti–Engesser) resolves the statically
indeterminate split of the contact wrench between the feet in double stance.

>>> import castigliano as cg
>>> model = cg.load_model("exo2d")
>>> est = cg.EnergyEstimator(model).estimate(q, qd, qdd)
>>> est.component("left", "Fz")
"""

from castigliano.dynamics import Dynamics, DynamicsTerms
from castigliano.errors import (
    BenchError,
    CastiglianoError,
    InputError,
    LawError,
    LogError,
    MissingExtraError,
    ModelError,
    NonMonotoneLawError,
    SingularPoseError,
    SolverError,
    UnknownNameError,
)
from castigliano.estimators import EnergyEstimator, Estimator, FusedEstimator, PinvEstimator, make_estimator
from castigliano.laws import ComplianceLaw, CubicLaw, LinearLaw, TabulatedLaw
from castigliano.model import CompliantElement, Contact, RobotModel
from castigliano.modelfile import BUILTIN_MODELS, load_model, model_from_spec
from castigliano.results import ContactWrench, Estimate, Status

__version__ = "0.1.0"

__all__ = [
    "BUILTIN_MODELS",
    "BenchError",
    "CastiglianoError",
    "ComplianceLaw",
    "CompliantElement",
    "Contact",
    "ContactWrench",
    "CubicLaw",
    "Dynamics",
    "DynamicsTerms",
    "EnergyEstimator",
    "Estimate",
    "Estimator",
    "FusedEstimator",
    "InputError",
    "LawError",
    "LinearLaw",
    "LogError",
    "MissingExtraError",
    "ModelError",
    "NonMonotoneLawError",
    "PinvEstimator",
    "RobotModel",
    "SingularPoseError",
    "SolverError",
    "Status",
    "TabulatedLaw",
    "UnknownNameError",
    "load_model",
    "make_estimator",
    "model_from_spec",
]

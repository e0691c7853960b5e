"""Estimators of contact wrenches and joint torques (see :mod:`castigliano.estimators.base`)."""

from castigliano.estimators.base import (
    ESTIMATORS,
    EnergyEstimator,
    Estimator,
    FusedEstimator,
    PinvEstimator,
    make_estimator,
)

__all__ = ["ESTIMATORS", "EnergyEstimator", "Estimator", "FusedEstimator", "PinvEstimator", "make_estimator"]

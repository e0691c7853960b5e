"""Shared fixtures: the built-in exo2d model, its stances and estimators."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import castigliano as cg
from castigliano import exo2d


@pytest.fixture(scope="session")
def model() -> cg.RobotModel:
    return cg.load_model("exo2d")


@pytest.fixture(scope="session")
def geometry(model: cg.RobotModel) -> exo2d.Exo2dGeometry:
    return exo2d.geometry(model.spec["exo2d"])


@pytest.fixture(scope="session")
def exo_spec(model: cg.RobotModel) -> dict:
    return copy.deepcopy(dict(model.spec))


def stance_q(model: cg.RobotModel, pelvis=(0.0, 0.9, 0.0), left_x: float = 0.0, right_x: float = 0.0) -> np.ndarray:
    """Both exo2d feet flat on the ground, pelvis at (x, z, pitch)."""
    g = exo2d.geometry(model.spec["exo2d"])
    joints = exo2d.stance_joint_angles(g, pelvis[0], pelvis[1], pelvis[2], left_x, right_x)
    return model.configuration(base=list(pelvis), joints=joints)


def random_stances(model: cg.RobotModel, n: int, seed: int = 0, dynamic: bool = True):  # type: ignore[no-untyped-def]
    """Random double stances (feet flat, random pelvis pose and foot placement) with random
    velocities and accelerations; returns Q, QD, QDD."""
    rng = np.random.default_rng(seed)
    Q, QD, QDD = [], [], []
    while len(Q) < n:
        lx, rx = rng.uniform(-0.25, 0.25, 2)
        px = rng.uniform(min(lx, rx) - 0.05, max(lx, rx) + 0.05)
        pz = rng.uniform(0.80, 0.95)
        pitch = rng.uniform(-0.15, 0.15)
        try:
            q = stance_q(model, (px, pz, pitch), lx, rx)
        except cg.InputError:
            continue
        Q.append(q)
        QD.append(rng.normal(0, 0.3, model.nv) if dynamic else np.zeros(model.nv))
        QDD.append(rng.normal(0, 1.5, model.nv) if dynamic else np.zeros(model.nv))
    return np.array(Q), np.array(QD), np.array(QDD)

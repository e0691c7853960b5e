"""Fuzz suite (issue 8): hypothesis corruptions of a valid log and of the model file.

Each case corrupts one thing (a value, a unit, a shape, a flag, the time, the model file) and
checks the guarantees of docs/reliability.md:

* nothing but a :class:`castigliano.CastiglianoError` is raised;
* an estimate keeps one row per input row;
* every row whose input was corrupted is refused (the whole log) or not ``ok``.

The base log is a kinematically consistent double-stance weight shift of exo2d (the feet hold
still: the model's own kinematics), 2 s at 200 Hz with encoder-like noise, contact flags and the
base position. ``python -m castigliano.reliability`` builds the bad-input table from the same
corruptions (``tests/test_fuzz.py`` and the table share :mod:`castigliano.reliability`).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano import reliability as R

_STATS = {"cases": 0, "seconds": 0.0}
_FUZZ = settings(
    max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow], database=None
)


@pytest.fixture(scope="module")
def base(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    return R.base_log(model)


def _run(model: cg.RobotModel, case: R.Case) -> None:
    t0 = time.perf_counter()
    outcome = R.run_case(model, case)
    _STATS["cases"] += 1
    _STATS["seconds"] += time.perf_counter() - t0
    assert outcome.kind != "traceback", f"{case.label}: {outcome.detail}"
    assert outcome.kind != "silent wrong", f"{case.label}: {outcome.detail}"


@given(data=st.data())
@_FUZZ
def test_fuzz_log_corruptions(model: cg.RobotModel, base, data) -> None:  # type: ignore[no-untyped-def]
    kind = data.draw(st.sampled_from(R.LOG_CORRUPTIONS), label="kind")
    seed = data.draw(st.integers(0, 2**31 - 1), label="seed")
    _run(model, R.log_case(base, kind, np.random.default_rng(seed)))


@given(data=st.data())
@settings(_FUZZ, max_examples=80)
def test_fuzz_model_file_corruptions(model: cg.RobotModel, base, tmp_path_factory, data) -> None:  # type: ignore[no-untyped-def]
    kind = data.draw(st.sampled_from(R.MODEL_CORRUPTIONS), label="kind")
    seed = data.draw(st.integers(0, 2**31 - 1), label="seed")
    path = tmp_path_factory.mktemp("model") / "m.toml"
    _run(model, R.model_case(base, kind, np.random.default_rng(seed), path))


def test_every_corruption_class_once(model: cg.RobotModel, base, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The table's classes, one deterministic case each (what docs/reliability.md counts)."""
    for i, case in enumerate(R.table_cases(base, tmp_path, per_kind=1)):
        _run(model, case)
        assert i < 200


def test_fuzz_report() -> None:
    """Prints the case count and time of this module's fuzz cases (run after the others)."""
    print(f"\nfuzz: {_STATS['cases']} cases in {_STATS['seconds']:.1f} s")

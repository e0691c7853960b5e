"""The test suite's one tolerance policy (see docs/testing.md).

EXACT      identities that hold to round-off (a few ulps of the magnitudes involved)
SOLVER     results of the Newton solver, converged to a compatibility residual of 1e-10
NLP        agreement with an independent general NLP solution (IPOPT at tol 1e-12)
FD         finite-difference checks (central differences, step chosen per quantity)
FLOAT32    values read back from a file that stores 32-bit floats (C3D analogs and parameters)
"""

EXACT = 1e-12
SOLVER = 1e-9
NLP = 1e-7
FD = 1e-6
#: a few float32 ulps (2**-23 = 1.2e-7) through a well-conditioned 6x6 calibration and a plate's geometry
FLOAT32 = 1e-6


def rel_err(a, b) -> float:  # type: ignore[no-untyped-def]
    """max |a - b| / max(|b|, tiny): the relative error used throughout the tests."""
    import numpy as np

    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    return float(np.max(np.abs(a - b))) / scale

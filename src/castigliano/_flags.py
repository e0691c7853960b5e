"""Status flag bits of an estimate: a leaf module read by the compiled kernel and by
:class:`castigliano.results.Status` (which documents each flag)."""

CONVERGED = 1
DETERMINATE = 2
NO_CONTACT = 4
RANK_DEFICIENT = 8
BASE_UNBALANCED = 16
MAX_ITER = 32
LINE_SEARCH_FAILED = 64
OUT_OF_RANGE = 128
COP_OUTSIDE_SOLE = 256
TENSILE_CONTACT = 512
BAD_INPUT = 1024
MEASUREMENT_MISMATCH = 2048
IMPLAUSIBLE_WRENCH = 4096
CONSTRAINED = 16384

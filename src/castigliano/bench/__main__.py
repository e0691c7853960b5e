"""``python -m castigliano.bench [--linear] [scenario ...]``: simulate, print the sanity report and the
true-kinematics estimator check (the tables of ``docs/bench.md``). Default: config1, config2,
dynamic (``step`` and ``step_prestress`` on request: their tables are per phase group, see
``docs/bench.md``). ``energy`` is the exact-geometry estimator (the default); ``--linear`` adds the
linearized one (``energy_linear``)."""

from __future__ import annotations

import sys
import time

from castigliano.bench.check import truth_check
from castigliano.bench.scenarios import SCENARIOS
from castigliano.bench.simulate import simulate
from castigliano.modelfile import load_model


def main(argv: list[str] | None = None) -> None:
    args = list(argv if argv is not None else sys.argv[1:])
    linear = "--linear" in args  # also the linearized compatibility
    args = [a for a in args if a != "--linear"]
    if any(a in ("-h", "--help") for a in args):
        print(__doc__)
        print("scenarios: " + ", ".join(f"{n} ({s.description})" for n, s in SCENARIOS.items()))
        return
    unknown = [a for a in args if a not in SCENARIOS]
    if unknown:
        print(f"error: unknown scenario(s) {', '.join(unknown)}; known: {', '.join(SCENARIOS)}", file=sys.stderr)
        sys.exit(2)
    names = args or [n for n in SCENARIOS if not n.startswith("step")]
    model = load_model("exo2d")
    for name in names:
        t0 = time.perf_counter()
        run = simulate(model, name)
        t1 = time.perf_counter()
        chk = truth_check(model, run.log, scenario=name, linear=linear)
        t2 = time.perf_counter()
        print(f"=== {name}: {run.scenario.description}")
        print(f"simulation {t1 - t0:.1f} s wall for {run.sanity.sim_time:.1f} s simulated; estimation {t2 - t1:.1f} s")
        print(run.sanity)
        print(chk)
        print()


if __name__ == "__main__":
    main()

"""Speed benchmarks of castigliano on the built-in ``exo2d`` model in double stance.

Run with ``make bench`` or ``.venv/bin/python benchmarks/speed.py [--samples N] [--quick]``.

Workload: the tour's slow weight shift (``exo2d.weight_shift``: configuration 2, 4 s at 200 Hz)
tiled to ``--samples`` samples, plus smooth random joint-space perturbations (a few random
sinusoids per coordinate, 0.2-2.5 Hz: ~3 mm / 0.01 rad on the base, ~0.015 rad on the
hips/knees/ankles, ~0.2 mm on the pelvis springs); velocities and accelerations by central
differences of the whole trajectory.

Every figure below is measured by this script (time.perf_counter; numba compilation and other
first-call costs are excluded by warm-up runs; batch figures are medians over ``--repeats``).
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

import castigliano as cg
from castigliano.exo2d import weight_shift

TARGET_RATIO = 0.50  # energy estimator cost alone / dynamics terms cost
TARGET_STREAM_US = 50.0  # median EnergyEstimator.estimate() call, dynamics included
TARGET_STEP_LINEAR_US = 12.0  # median stream().step(), linearized compatibility, dynamics included
TARGET_STEP_EXACT_US = 25.0  # median stream().step(), exact geometry (the default), dynamics included
TARGET_EXACT_OVER_LINEAR = 1.5  # exact geometry is the default while its step is within this of the linear one
TARGET_FUSED_OVER_ENERGY = 1.5  # the fused streaming step against the energy one (issue 7)
TARGET_NLP_SPEEDUP = 100.0  # NLP time per sample / energy time per sample
TARGET_NLP_AGREEMENT = 1e-7  # max|w_energy - w_nlp| / max|w_energy|

US = 1e6


# -- command line --------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=None, help="samples of the batch figures (default 100000)")
    p.add_argument("--stream", type=int, default=None, help="consecutive samples of the streaming figures (20000)")
    p.add_argument("--nlp", type=int, default=None, help="samples solved by the NLP estimator (200; 0 to skip)")
    p.add_argument("--profile", type=int, default=None, help="streaming calls of the stage breakdown (5000; 0 to skip)")
    p.add_argument("--repeats", type=int, default=None, help="rounds of the batch figures (5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random perturbations")
    p.add_argument("--quick", action="store_true", help="small run: 5000 / 1000 / 20 / 500 samples, 2 repeats")
    a = p.parse_args(argv)
    quick = {"samples": 5000, "stream": 1000, "nlp": 20, "profile": 500, "repeats": 2}
    full = {"samples": 100_000, "stream": 20_000, "nlp": 200, "profile": 5000, "repeats": 5}
    for k, v in (quick if a.quick else full).items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    if a.samples < 10:
        p.error("--samples must be >= 10")
    if a.repeats < 1:
        p.error("--repeats must be >= 1")
    a.stream = max(1, min(a.stream, a.samples))
    a.nlp = max(0, min(a.nlp, a.samples))
    a.profile = max(0, min(a.profile, a.samples))
    return a


# -- output helpers ------------------------------------------------------------------------------
def banner(title: str) -> None:
    print()
    print(title)
    print("-" * len(title))


def table(rows: list[tuple[str, ...]], header: tuple[str, ...]) -> None:
    cols = list(zip(header, *rows))
    widths = [max(len(str(c)) for c in col) for col in cols]
    line = "  ".join(f"{h:<{widths[0]}}" if i == 0 else f"{h:>{widths[i]}}" for i, h in enumerate(header))
    print(line)
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(f"{c:<{widths[0]}}" if i == 0 else f"{c:>{widths[i]}}" for i, c in enumerate(r)))


def fmt(x: float, digits: int = 2) -> str:
    return f"{x:,.{digits}f}"


# -- timing helpers ------------------------------------------------------------------------------
def timed_rounds(jobs: dict[str, Callable[[dict[str, Any]], Any]], repeats: int) -> tuple[dict[str, list[float]], dict]:
    """Run the jobs in turn, ``repeats`` rounds; returns the wall times of each job per round and
    the outputs of the last round. Interleaving keeps slow drifts of a shared machine out of the
    ratios (computed per round). Each job gets the outputs of the earlier jobs of its round."""
    times: dict[str, list[float]] = {k: [] for k in jobs}
    out: dict[str, Any] = {}
    for _ in range(repeats):
        out = {}
        for k, fn in jobs.items():
            gc.collect()
            t0 = time.perf_counter()
            out[k] = fn(out)
            times[k].append(time.perf_counter() - t0)
    return times, out


def maxrss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)  # bytes on macOS, KiB on Linux


# -- workload ------------------------------------------------------------------------------------
def make_workload(
    model: cg.RobotModel, n: int, seed: int, rate: float = 200.0
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` samples at ``rate`` [Hz]: the weight shift tiled, with smooth random joint-space perturbations."""
    _, Q0, _, _ = weight_shift(model, duration=4.0, rate=rate)  # one period of a sine: tiles seamlessly
    reps = -(-n // Q0.shape[0])
    Q = np.tile(Q0, (reps, 1))[:n].copy()
    dt = 1.0 / rate
    t = np.arange(n) * dt
    # per-coordinate amplitude of the perturbation, from the Pinocchio joint types
    amp = np.zeros(model.nq)
    for j in model.pin.joints[1:]:
        name = j.shortname()
        sl = slice(j.idx_q, j.idx_q + j.nq)
        if j.idx_q == 0 and model.base == "planar":  # root: (x, z, pitch)
            amp[0:2], amp[2] = 0.003, 0.01
        elif j.idx_q == 0:
            amp[0:3] = 0.003  # spatial root: position only (keep the quaternion unit)
        elif "Prismatic" in name or name.startswith("JointModelP"):
            amp[sl] = 0.0002
        elif j.nq == 1:
            amp[sl] = 0.015
    rng = np.random.default_rng(seed)
    k = 4
    freq = rng.uniform(0.2, 2.5, size=(k, model.nq))
    phase = rng.uniform(0.0, 2 * np.pi, size=(k, model.nq))
    weight = rng.uniform(0.5, 1.0, size=(k, model.nq))
    weight /= weight.sum(axis=0)
    for i in range(k):
        Q += amp * weight[i] * np.sin(2 * np.pi * freq[i] * t[:, None] + phase[i])
    QD = np.gradient(Q, dt, axis=0)
    QDD = np.gradient(QD, dt, axis=0)
    return dt, Q, QD, QDD


# -- stage breakdowns ---------------------------------------------------------------------------
class Breakdown:
    """Timers on named functions; nesting is taken from the actual call stack, so the tree of
    stages follows whatever the current implementation calls (private names: the stages that
    do not exist in this version are skipped, the ones never called do not show).

    Times are inclusive; each parent is followed by its children and its own "self" time.
    """

    def __init__(self) -> None:
        self.labels: dict[str, str] = {}
        self.stack: list[str] = []
        self.acc: dict[tuple[str, ...], float] = {}
        self.ncalls: dict[tuple[str, ...], int] = {}
        self.per_call: dict[tuple[str, ...], list[float]] = {}
        self.count: dict[tuple[str, ...], list[int]] = {}
        self.n = 0
        self._undo: list[Callable[[], None]] = []

    def wrap(self, key: str, label: str, owner: Any, attr: str) -> bool:
        """Replace ``owner.attr`` (module, class or instance attribute) by a timed version."""
        if owner is None or not hasattr(owner, attr) or not callable(getattr(owner, attr)):
            return False
        fn = getattr(owner, attr)
        self.labels[key] = label
        clock, stack, acc, ncalls = time.perf_counter, self.stack, self.acc, self.ncalls

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            stack.append(key)
            path = tuple(stack)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[path] = acc.get(path, 0.0) + clock() - t0
                ncalls[path] = ncalls.get(path, 0) + 1
                stack.pop()

        own = vars(owner)
        had, raw = attr in own, own.get(attr)
        setattr(owner, attr, wrapper)
        self._undo.append(lambda: setattr(owner, attr, raw) if had else delattr(owner, attr))
        return True

    def new_call(self) -> None:
        self.acc.clear()
        self.ncalls.clear()

    def end_call(self) -> None:
        for path in self.acc:
            if path not in self.per_call:  # first seen now: zero in the earlier calls
                self.per_call[path] = [0.0] * self.n
                self.count[path] = [0] * self.n
        for path, lst in self.per_call.items():
            lst.append(self.acc.get(path, 0.0))
            self.count[path].append(self.ncalls.get(path, 0))
        self.n += 1

    def restore(self) -> None:
        for u in reversed(self._undo):
            u()
        self._undo.clear()

    def rows(self) -> list[tuple[str, int, np.ndarray, float]]:
        """(label, depth, per-call times, mean calls per outer call) in tree order."""
        paths = list(self.per_call)  # first-seen order: parents before children
        out: list[tuple[str, int, np.ndarray, float]] = []

        def emit(path: tuple[str, ...]) -> None:
            v = np.asarray(self.per_call[path])
            out.append((self.labels[path[-1]], len(path) - 1, v, float(np.mean(self.count[path]))))
            kids = [p for p in paths if len(p) == len(path) + 1 and p[:-1] == path]
            for k in kids:
                emit(k)
            if kids:
                rest = v - sum(np.asarray(self.per_call[k]) for k in kids)
                out.append((f"rest of {self.labels[path[-1]].split(' ')[0]} (self time)", len(path), rest, 1.0))

        for p in paths:
            if len(p) == 1:
                emit(p)
        return out


def wrap_stages(bd: Breakdown, est: cg.Estimator) -> None:
    """Timers on the estimator's front end, the dynamics, the compiled calls and the result assembly."""
    import pinocchio as pin

    from castigliano import dynamics as D
    from castigliano import results as R
    from castigliano.estimators import _kernel as K
    from castigliano.estimators import base as B

    bd.wrap("estimate", "estimate() total", est, "estimate")
    bd.wrap("solve", "solve()", est, "solve")
    bd.wrap("step", "Stream.step", getattr(B, "Stream", None), "step")
    bd.wrap("check", "check_state", B, "check_state")
    bd.wrap("dyn", "Dynamics.__call__", D.Dynamics, "__call__")
    bd.wrap("eval", "Dynamics._eval_into", est.dynamics, "_eval_into")
    bd.wrap("rnea", "pin.rnea", pin, "rnea")
    bd.wrap("fjac", "frame_jacobians (numba call)", est.dynamics, "_frame_jacobians")  # older versions: absent
    bd.wrap("active", "_active", est, "_active")
    bd.wrap("_solve", "_solve", est, "_solve")
    bd.wrap("rows", "_rows", est, "_rows")
    bd.wrap("kernel", "K.solve_batch (numba call)", K, "solve_batch")
    bd.wrap("assemble", "_assemble", est, "_assemble")
    bd.wrap("cop", "_cop", est, "_cop")  # older versions: centres of pressure in numpy
    bd.wrap("poly", "_in_polygon", B, "_in_polygon")
    bd.wrap("contact", "K.contact_outputs (numba call)", K, "contact_outputs")
    bd.wrap("getitem", "Estimate.__getitem__", R.Estimate, "__getitem__")
    bd.wrap("copy", "Estimate.copy", R.Estimate, "copy")


def timer_overhead() -> float:
    """Cost of one timer wrapper [µs]."""

    def noop() -> None:
        return None

    holder = type("H", (), {"f": staticmethod(noop)})
    bd = Breakdown()
    bd.wrap("noop", "noop", holder, "f")
    f, n = holder.f, 20000
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    wrapped = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        noop()
    bare = (time.perf_counter() - t0) / n
    bd.restore()
    return (wrapped - bare) * US


def streaming_breakdown(model: cg.RobotModel, Q: np.ndarray, QD: np.ndarray, QDD: np.ndarray, n: int) -> Breakdown:
    est = cg.EnergyEstimator(model)
    for i in range(min(200, n)):  # warm up (compiled code, caches)
        est.estimate(Q[i], QD[i], QDD[i])
    bd = Breakdown()
    try:
        wrap_stages(bd, est)
        est.reset()  # rebuilds any per-stream state with the timed functions
        est.estimate(Q[0], QD[0], QDD[0])
        for i in range(1, n):
            bd.new_call()
            est.estimate(Q[i], QD[i], QDD[i])
            bd.end_call()
    finally:
        bd.restore()
    return bd


def batch_split(model: cg.RobotModel, terms: cg.DynamicsTerms) -> dict[str, Breakdown]:
    """Where the time of ``solve(terms)`` goes in batch, per estimator (one timed call each)."""
    out = {}
    for cls in (cg.PinvEstimator, cg.EnergyEstimator):
        est = cls(model) if cls is cg.PinvEstimator else cls(model, geometry="linear")  # solve(terms): linearized
        est.solve(terms[:100])
        bd = Breakdown()
        try:
            wrap_stages(bd, est)
            gc.collect()
            bd.new_call()
            est.solve(terms)
            bd.end_call()
        finally:
            bd.restore()
        out[cls.__name__] = bd
    return out


def dispatch_cost(model: cg.RobotModel, Q: np.ndarray, QD: np.ndarray, QDD: np.ndarray) -> tuple[float, int]:
    """Per-call time of a no-op numba function taking the arguments of one streaming call of
    ``K.solve_batch`` (numba's argument unboxing and type dispatch) [µs], number of arguments."""
    from numba import njit

    from castigliano.estimators import _kernel as K

    est = cg.EnergyEstimator(model)
    for i in range(10):
        est.estimate(Q[i], QD[i], QDD[i])
    calls: list[tuple[tuple, dict]] = []
    orig = K.solve_batch

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append((args, kwargs))
        return orig(*args, **kwargs)

    K.solve_batch = spy
    try:
        est.reset()
        est.estimate(Q[10], QD[10], QDD[10])
    finally:
        K.solve_batch = orig
    args, kwargs = calls[-1]

    @njit
    def noop(*a):  # type: ignore[no-untyped-def]
        return 0

    for _ in range(50):
        noop(*args, **kwargs)
    n = 5000
    t0 = time.perf_counter()
    for _ in range(n):
        noop(*args, **kwargs)
    return (time.perf_counter() - t0) / n * US, len(args) + len(kwargs)


def print_breakdowns(
    model: cg.RobotModel, Q: np.ndarray, QD: np.ndarray, QDD: np.ndarray, T: cg.DynamicsTerms, n: int
) -> None:
    over = timer_overhead()
    bd = streaming_breakdown(model, Q, QD, QDD, n)
    rows = bd.rows()
    total = float(np.mean(rows[0][2]))
    banner(f"streaming breakdown: {bd.n:,} EnergyEstimator.estimate calls (inclusive times per call)")
    table(
        [
            ("  " * d + label + (f" (x{c:g})" if c > 1 else ""), fmt(float(np.median(v)) * US, 1),
             fmt(float(np.mean(v)) * US, 1), f"{np.mean(v) / total:.0%}")
            for label, d, v, c in rows
        ],
        ("stage", "median µs", "mean µs", "share"),
    )
    split = batch_split(model, T)
    S = int(T.n_samples)  # type: ignore[arg-type]
    names = list(split)
    order: list[tuple[str, int]] = []
    vals: dict[str, dict[tuple[str, int], float]] = {}
    for name, b in split.items():
        vals[name] = {}
        for label, d, v, _ in b.rows():
            if (label, d) not in order:
                order.append((label, d))
            vals[name][(label, d)] = float(v[0]) / S * US
    banner(f"batch breakdown: solve(terms) on {S:,} samples (µs per sample)")
    table([("  " * d + label, *(fmt(vals[nm][(label, d)], 2) if (label, d) in vals[nm] else "-" for nm in names))
           for label, d in order], ("stage", *names))
    noop, nargs = dispatch_cost(model, Q, QD, QDD)
    print(
        f"   timer overhead ~{over:.2f} µs per timed call (included in the streaming figures); numba's dispatch of "
        f"the {nargs} arguments of one streaming K.solve_batch call costs ~{noop:.1f} µs (a no-op jitted function "
        "with the same arguments)"
    )


# -- main ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    rss_start = maxrss_mb()
    model = cg.load_model("exo2d")
    S, R = args.samples, args.repeats
    print(f"castigliano {cg.__version__} speed benchmark — {model.describe().splitlines()[0]}")
    print(f"contacts {', '.join(model.contact_names)} (double stance), {len(model.elements)} compliant elements; "
          f"source: {_git_state()}")

    t0 = time.perf_counter()
    dt, Q, QD, QDD = make_workload(model, S, args.seed)
    t_work = time.perf_counter() - t0
    print(
        f"workload: {S:,} samples ({S * dt:,.0f} s at {1 / dt:.0f} Hz): weight shift tiled + random perturbations "
        f"(seed {args.seed}); built in {t_work:.2f} s; {R} timing rounds"
    )

    dyn = cg.Dynamics(model)
    pinv = cg.PinvEstimator(model)
    energy = cg.EnergyEstimator(model, geometry="linear")  # the solve(terms) figures: no configurations needed
    exact = cg.EnergyEstimator(model)  # exact geometry, the default
    all_active = np.ones((S, len(model.contacts)), dtype=bool)

    # -- warm up: compile / load numba caches, Pinocchio first calls ---------------------------
    t0 = time.perf_counter()
    w = slice(0, min(S, 500))
    Tw = dyn.batch(Q[w], QD[w], QDD[w])
    pinv.solve(Tw)
    energy.solve(Tw)
    pinv.estimate_batch(Q[w], QD[w], QDD[w])
    energy.estimate_batch(Q[w], QD[w], QDD[w])
    exact.estimate_batch(Q[w], QD[w], QDD[w])
    for i in range(20):
        energy.estimate(Q[i], QD[i], QDD[i])
        dyn(Q[i], QD[i], QDD[i])
    energy.reset()
    t_warm = time.perf_counter() - t0
    print(f"warm-up (numba compilation / cache load, first calls): {t_warm:.2f} s, excluded from the figures")

    # -- 6. memory of the batch (first, so that the ru_maxrss delta is meaningful) ---------------
    gc.collect()
    rss0 = maxrss_mb()
    tracemalloc.start()
    est_mem = energy.estimate_batch(Q, QD, QDD)
    _, peak_est = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = maxrss_mb()
    del est_mem
    gc.collect()
    tracemalloc.start()
    T_mem = dyn.batch(Q, QD, QDD)
    _, peak_dyn = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del T_mem
    gc.collect()
    input_mb = (Q.nbytes + QD.nbytes + QDD.nbytes) / 2**20

    # -- 1. dynamics terms in batch -----------------------------------------------------------
    times, last = timed_rounds(
        {
            "dyn": lambda o: dyn.batch(Q, QD, QDD),
            # -- 2. estimators on precomputed terms, and end to end ---------------------------
            "pinv": lambda o: pinv.solve(o["dyn"]),
            "energy": lambda o: energy.solve(o["dyn"]),
            "pinv_e2e": lambda o: _discard(pinv.estimate_batch(Q, QD, QDD)),
            "energy_e2e": lambda o: energy.estimate_batch(Q, QD, QDD),
            "exact": lambda o: _discard(exact._solve_states(Q, o["dyn"], all_active)),
            "exact_e2e": lambda o: _discard(exact.estimate_batch(Q, QD, QDD)),
        },
        R,
    )
    T, est_energy, est_e2e = last["dyn"], last["energy"], last["energy_e2e"]
    del last
    us = {k: float(np.median(v)) / S * US for k, v in times.items()}
    run_s = {k: float(np.median(v)) for k, v in times.items()}
    ratios = np.array(times["energy"]) / np.array(times["dyn"])
    ratio = float(np.median(ratios))
    consistent = bool(np.array_equal(est_e2e.wrench, est_energy.wrench))
    it = est_energy.iterations
    ok_frac = float(np.mean(est_energy.ok))
    flags = np.bitwise_or.reduce(est_energy.status)

    banner(f"batch: {S:,} samples (median of {R} interleaved rounds; per-sample time = run time / samples)")
    spread = lambda k: f"{min(times[k]) / S * US:.2f}-{max(times[k]) / S * US:.2f}"  # noqa: E731
    labels = {
        "dyn": "1. Dynamics.batch (dynamics terms)",
        "pinv": "2. PinvEstimator.solve(terms)",
        "energy": "2. EnergyEstimator(geometry='linear').solve(terms)",
        "exact": "2. EnergyEstimator() exact geometry, solve(terms, Q)",
        "pinv_e2e": "2. PinvEstimator.estimate_batch",
        "energy_e2e": "2. EnergyEstimator(geometry='linear').estimate_batch",
        "exact_e2e": "2. EnergyEstimator().estimate_batch (exact geometry)",
    }
    table([(lab, fmt(us[k]), fmt(run_s[k], 3), spread(k)) for k, lab in labels.items()],
          ("", "µs/sample", "run [s]", "range µs/sample"))
    print(f"3. energy estimator cost alone / dynamics terms cost = {ratio:.0%} (linearized; median of the per-round "
          f"ratios {', '.join(f'{r:.0%}' for r in ratios)}; target <= {TARGET_RATIO:.0%}); exact geometry: "
          f"{float(np.median(np.array(times['exact']) / np.array(times['dyn']))):.0%}")
    print(
        f"   energy solve: Newton iterations mean {it.mean():.2f}, max {int(it.max())}; all ok: {ok_frac == 1.0} "
        f"({ok_frac:.2%}); status flags seen: {cg.Status.describe(int(flags))}; "
        f"estimate_batch == solve(terms): {consistent}"
    )
    print(
        "6. memory of the batch: EnergyEstimator.estimate_batch peak traced (tracemalloc) "
        f"{peak_est / 2**20:,.1f} MB ({peak_est / S / 1024:.2f} kB/sample), ru_maxrss delta {rss1 - rss0:,.1f} MB; "
        f"Dynamics.batch peak traced {peak_dyn / 2**20:,.1f} MB; inputs Q, QD, QDD ({input_mb:,.1f} MB) not included"
    )

    # -- 4. streaming (a 1 kHz control loop: consecutive samples 1 ms apart) -----------------------
    n_s = args.stream
    Qb, QDb, QDDb = Q, QD, QDD  # the batch workload (200 Hz)
    _, Q, QD, QDD = make_workload(model, n_s + 200, args.seed, rate=1000.0)
    stream = cg.EnergyEstimator(model)
    for i in range(min(200, S)):
        stream.estimate(Q[-1 - i], QD[-1 - i], QDD[-1 - i])  # warm up on other samples
    stream.reset()
    ts = np.empty(n_s)
    iters = np.empty(n_s, dtype=int)
    ws = np.empty((n_s, est_energy.wrench[0].size))
    clock = time.perf_counter
    gc.collect()
    for i in range(n_s):
        q, qd, qdd = Q[i], QD[i], QDD[i]
        t0 = clock()
        e = stream.estimate(q, qd, qdd)
        ts[i] = clock() - t0
        iters[i] = int(e.iterations)
        ws[i] = e.wrench.ravel()
    def per_call(fn: Callable[..., Any], **kw: Any) -> np.ndarray:
        out = np.empty(n_s)
        for i in range(n_s):
            q, qd, qdd = Q[i], QD[i], QDD[i]
            t0 = clock()
            fn(q, qd, qdd, **kw)
            out[i] = clock() - t0
        return out

    td = per_call(dyn)
    tdn = per_call(dyn, check=False)
    stepper_lin = cg.EnergyEstimator(model, geometry="linear").stream()
    for i in range(min(200, S)):
        stepper_lin.step(Q[-1 - i], QD[-1 - i], QDD[-1 - i])
    stepper_lin.reset()
    tsl = per_call(stepper_lin.step)
    # the energy (exact geometry) and fused steps interleaved, sample by sample: their ratio (issue 7)
    # is then measured under the same load of a shared machine
    stepper = cg.EnergyEstimator(model).stream()  # allocation-free stepper (returns the same Estimate each step)
    fused = cg.FusedEstimator(model)  # measured deflections: the exact estimate's own, 1 mrad off
    meas = exact.estimate_batch(Q[:n_s], QD[:n_s], QDD[:n_s]).deflection + 1e-3
    meas[:, [not e.encoder for e in model.elements]] = np.nan
    stepper_f = fused.stream()
    for i in range(min(200, n_s)):
        stepper.step(Q[-1 - i], QD[-1 - i], QDD[-1 - i])
        stepper_f.step(Q[-1 - i], QD[-1 - i], QDD[-1 - i], measured_deflection=meas[i])
    stepper.reset()
    stepper_f.reset()
    tst = np.empty(n_s)
    tsf = np.empty(n_s)
    iters_f = np.empty(n_s, dtype=int)
    geom_e = np.empty(n_s, dtype=int)
    geom_f = np.empty(n_s, dtype=int)
    for i in range(n_s):
        q, qd, qdd, mi = Q[i], QD[i], QDD[i], meas[i]
        t0 = clock()
        stepper.step(q, qd, qdd)
        tst[i] = clock() - t0
        t0 = clock()
        ef = stepper_f.step(q, qd, qdd, measured_deflection=mi)
        tsf[i] = clock() - t0
        iters_f[i] = int(ef.iterations)
        geom_e[i] = stepper.geometry_iterations
        geom_f[i] = stepper_f.geometry_iterations
    step_exact = float(np.median(tst)) * US
    step_linear = float(np.median(tsl)) * US
    step_fused = float(np.median(tsf)) * US
    stream_med, stream_p99 = float(np.median(ts)) * US, float(np.percentile(ts, 99)) * US
    Ts = dyn.batch(Q[:n_s], QD[:n_s], QDD[:n_s])
    w_stream = exact._solve_states(Q[:n_s], Ts, all_active[:n_s]).wrench  # the same samples in one batch
    Q, QD, QDD = Qb, QDb, QDDb  # back to the batch workload
    banner(f"4. streaming: {n_s:,} consecutive samples at 1 kHz, EnergyEstimator.estimate(q, qd, qdd) calls "
           "(warm start active)")

    def stats(label: str, x: np.ndarray) -> tuple[str, ...]:
        return (label, *(fmt(float(v) * US, 1) for v in (np.median(x), np.percentile(x, 99), np.mean(x), x.max())))

    table(
        [
            stats("EnergyEstimator.estimate (incl. dynamics)", ts),
            stats("EnergyEstimator().stream().step (exact, no copy)", tst),
            stats("EnergyEstimator(geometry='linear').stream().step", tsl),
            stats("FusedEstimator().stream().step (6 SEAs measured)", tsf),
            stats("Dynamics.__call__ alone (checks included)", td),
            stats("Dynamics.__call__(check=False)", tdn),
        ],
        ("", "median µs", "p99 µs", "mean µs", "max µs"),
    )
    w_ref = w_stream.reshape(n_s, -1)
    print(
        f"   Newton iterations per call: mean {iters.mean():.2f}, max {int(iters.max())}; streaming vs batch "
        f"wrenches on the same samples: max relative difference {np.abs(ws - w_ref).max() / np.abs(w_ref).max():.1e}"
    )
    print(
        f"   fused step: Newton iterations of its last solve mean {iters_f.mean():.2f}, max {int(iters_f.max())}; "
        f"closure iterations per step mean {geom_f.mean():.2f} (energy step {geom_e.mean():.2f}); fused / energy "
        f"step, median of the per-sample ratios (interleaved) {float(np.median(tsf / tst)):.2f}x"
    )

    # -- 5. NLP solver ----------------------------------------------------------------------------
    nlp_res: dict[str, float] | None = None
    nlp_msg = ""
    if args.nlp:
        try:
            from castigliano.estimators.nlp import NlpEstimator

            nlp = NlpEstimator(model)
        except Exception as exc:  # missing extra (casadi) or a broken install
            nlp_msg = f"skipped: {type(exc).__name__}: {exc}"
        else:
            idx = np.unique(np.linspace(0, S - 1, args.nlp).astype(int))
            Tn = T[idx]
            nlp.solve(Tn[0:1])  # warm up: builds the CasADi solver of this contact set
            tn = np.empty(idx.size)
            for j in range(idx.size):
                sub = Tn[j : j + 1]
                t0 = clock()
                nlp.solve(sub)
                tn[j] = clock() - t0
            gc.collect()
            t0 = clock()
            est_nlp = nlp.solve(Tn)
            nlp_batch = (clock() - t0) / idx.size
            w_e = est_energy.wrench[idx]
            diff = float(np.abs(w_e - est_nlp.wrench).max() / np.abs(w_e).max())
            nlp_med = float(np.median(tn))
            per_nlp = min(nlp_med, nlp_batch)  # conservative: the smaller of the two NLP figures
            nlp_res = {
                "n": idx.size, "median_us": nlp_med * US, "batch_us": nlp_batch * US,
                "speedup": per_nlp * US / us["energy"], "speedup_stream": nlp_med * US / stream_med, "diff": diff,
                "ok": float(np.mean(est_nlp.ok)), "iters": float(np.mean(est_nlp.iterations)),
            }
    banner(f"5. general NLP solver (NlpEstimator, CasADi/IPOPT) on {args.nlp} samples spread over the trajectory")
    if nlp_res is None:
        print(nlp_msg or "skipped (--nlp 0)")
    else:
        table(
            [
                ("NlpEstimator.solve, one sample per call (median)", fmt(nlp_res["median_us"], 1)),
                (f"NlpEstimator.solve, {nlp_res['n']} samples in one call (mean)", fmt(nlp_res["batch_us"], 1)),
                ("EnergyEstimator.solve in batch (from 2.)", fmt(us["energy"], 2)),
            ],
            ("", "µs/sample"),
        )
        print(
            f"   speed-up energy vs NLP (estimator cost alone, smaller NLP figure / energy batch figure): "
            f"{nlp_res['speedup']:,.0f}x (target >= {TARGET_NLP_SPEEDUP:.0f}x); "
            f"NLP per call / streaming estimate(): {nlp_res['speedup_stream']:,.1f}x"
        )
        print(
            f"   max|w_energy - w_nlp| / max|w_energy| = {nlp_res['diff']:.2e} (target <= {TARGET_NLP_AGREEMENT:.0e}); "
            f"IPOPT converged on {nlp_res['ok']:.0%}, mean {nlp_res['iters']:.1f} iterations"
        )

    # -- exact geometry vs linearized ----------------------------------------------------------------
    n_x = min(S, 2000)
    est_x = exact.estimate_batch(Q[:n_x], QD[:n_x], QDD[:n_x])
    d_x = float(np.abs(est_x.wrench - est_e2e.wrench[:n_x]).max())
    banner(f"exact geometry (the default) vs linearized compatibility on {n_x:,} samples")
    print(
        f"   batch {us['exact_e2e']:,.2f} µs/sample incl. dynamics ({us['exact_e2e'] / us['energy_e2e']:.2f}x the "
        f"linearized estimate_batch), at most {exact.geometry_iterations} fixed-point iterations per sample; "
        f"streaming step {step_exact:.1f} vs {step_linear:.1f} µs ({step_exact / step_linear:.2f}x); "
        f"max |w_exact - w_linear| = {d_x:.3g} N / N m (the second-order correction on this workload); "
        f"all ok: {bool(np.all(est_x.ok))}"
    )

    # -- streaming stage breakdown -----------------------------------------------------------------
    if args.profile:
        try:
            print_breakdowns(model, Q, QD, QDD, T, args.profile)
        except Exception as exc:  # private internals changed: keep the figures above
            print(f"\nstage breakdown failed ({type(exc).__name__}: {exc}); the figures above are unaffected")

    # -- 7. summary ---------------------------------------------------------------------------------
    banner("summary")
    yes = lambda ok: "yes" if ok else "NO"  # noqa: E731
    print(f"target: energy estimator cost alone <= {TARGET_RATIO:.0%} of the dynamics terms cost: "
          f"measured {ratio:.0%} ({us['energy']:.2f} / {us['dyn']:.2f} µs) — reached: {yes(ratio <= TARGET_RATIO)}")
    print(f"target: streaming estimate() median <= {TARGET_STREAM_US:.0f} µs: measured {stream_med:.1f} µs "
          f"(p99 {stream_p99:.1f} µs) — reached: {yes(stream_med <= TARGET_STREAM_US)}")
    print(f"target: stream().step median, linearized <= {TARGET_STEP_LINEAR_US:.0f} µs: measured {step_linear:.1f} µs "
          f"— reached: {yes(step_linear <= TARGET_STEP_LINEAR_US)}; exact geometry <= {TARGET_STEP_EXACT_US:.0f} µs: "
          f"measured {step_exact:.1f} µs — reached: {yes(step_exact <= TARGET_STEP_EXACT_US)}")
    print(f"target: the fused step within {TARGET_FUSED_OVER_ENERGY}x the energy step: measured {step_fused:.1f} vs "
          f"{step_exact:.1f} µs ({step_fused / step_exact:.2f}x) — reached: "
          f"{yes(step_fused / step_exact <= TARGET_FUSED_OVER_ENERGY)}")
    ratio_x = step_exact / step_linear
    print(f"target: exact geometry is the default while its step is <= {TARGET_EXACT_OVER_LINEAR}x the linear one: "
          f"measured {ratio_x:.2f}x — reached: {yes(ratio_x <= TARGET_EXACT_OVER_LINEAR)}")
    if nlp_res is None:
        print(f"target: NLP >= {TARGET_NLP_SPEEDUP:.0f}x slower, agreeing to {TARGET_NLP_AGREEMENT:.0e}: not measured")
    else:
        ok = nlp_res["speedup"] >= TARGET_NLP_SPEEDUP and nlp_res["diff"] <= TARGET_NLP_AGREEMENT
        print(f"target: energy >= {TARGET_NLP_SPEEDUP:.0f}x faster than the NLP with max relative wrench difference <= "
              f"{TARGET_NLP_AGREEMENT:.0e}: measured {nlp_res['speedup']:,.0f}x, {nlp_res['diff']:.1e} — "
              f"reached: {yes(ok)}")
    import numba
    import pinocchio

    print(
        f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, {_cpu_name()}, "
        f"{os.cpu_count()} CPUs; Python {platform.python_version()}, numpy {np.__version__}, "
        f"numba {numba.__version__}, pinocchio {pinocchio.__version__}"
    )
    load = "/".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    print(f"load average (1/5/15 min) at the end: {load} (other processes on the machine disturb the timings)")
    print(f"peak RSS {maxrss_mb():,.0f} MB (at start {rss_start:,.0f} MB); "
          f"total runtime {time.perf_counter() - t_start:.1f} s")
    return 0


def _discard(_: object) -> None:
    """Drop a result at once (keeps the memory of the timing rounds down)."""
    return None


def _git_state() -> str:
    """Commit of the checkout and whether src/ has uncommitted changes (the figures depend on them)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "src"], cwd=root, capture_output=True,
                               text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "not a git checkout"
    return f"git {rev}" + (f" + uncommitted changes in {len(dirty.splitlines())} src file(s)" if dirty else "")


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())

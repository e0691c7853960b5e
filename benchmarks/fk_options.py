"""Cost of one exact-geometry forward-kinematics evaluation, per option (exo2d and the spatial biped).

Run with ``.venv/bin/python benchmarks/fk_options.py [--n 2000] [--repeats 7]``.

One evaluation = the contact displacement of ``_closure_gap``: ``q_m = q (+) u`` and
``[p_c(q_m) - p_c(q); log3(R_c(q_m) R_c(q)^T)]`` for every contact (u: deflection-sized).

(a) today: ``pin.integrate`` + ``pin.framesForwardKinematics`` + ``data.oMf`` + ``pin.log3``, from Python;
(b) ``pin.integrate`` + ``pin.forwardKinematics`` + ``pin.updateFramePlacement`` of the contact frames only;
(c) the compiled ``castigliano.estimators._kinematics``: called once per evaluation from Python
    (numba's argument unboxing included), and inside a compiled loop (what the kernel will pay);
    plus the compiled FK alone (``frame_placements``) in a compiled loop.

Figures: median over ``--repeats`` rounds of ``--n`` evaluations (time.perf_counter), after a warm-up.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

import castigliano as cg
from castigliano.estimators import _kinematics as K
from castigliano.kinematics import KinematicTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from biped import write_biped


@njit(cache=True)
def _fk_loop(tree, Q, frames_idx, pos, rot, oMi):  # pragma: no cover - compiled
    for s in range(Q.shape[0]):
        K.frame_placements(tree, Q[s], frames_idx, pos, rot, oMi)


def _median(fn: Callable[[], None], n: int, repeats: int) -> float:
    fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) / n)
    return float(np.median(runs)) * 1e9


def bench(model: cg.RobotModel, n: int, repeats: int) -> dict[str, float]:
    pm, data = model.pin, model.pin.createData()
    fids = [c.frame_id for c in model.contacts]
    rng = np.random.default_rng(0)
    pin.seed(0)
    Q = np.array([pin.randomConfiguration(pm, np.full(pm.nq, -1.0), np.full(pm.nq, 1.0)) for _ in range(n)])
    V = rng.normal(0.0, 0.05, (n, pm.nv))
    tree = KinematicTree.from_robot(model)
    k = len(fids)
    P, R = np.empty((n, k, 3)), np.empty((n, k, 3, 3))
    for s in range(n):
        P[s], R[s] = tree.frame_placements(Q[s])

    def a() -> None:
        for s in range(n):
            pin.framesForwardKinematics(pm, data, pin.integrate(pm, Q[s], V[s]))
            for c, f in enumerate(fids):
                M = data.oMf[f]
                np.concatenate([M.translation - P[s, c], pin.log3(M.rotation @ R[s, c].T)])

    def b() -> None:
        for s in range(n):
            pin.forwardKinematics(pm, data, pin.integrate(pm, Q[s], V[s]))
            for c, f in enumerate(fids):
                M = pin.updateFramePlacement(pm, data, f)
                np.concatenate([M.translation - P[s, c], pin.log3(M.rotation @ R[s, c].T)])

    arrays, idx, out = tree.arrays, np.arange(k, dtype=np.int64), np.empty((k, 6))
    qw, oMi = np.empty(pm.nq), tree.work()

    def c_python() -> None:
        for s in range(n):
            K.contact_displacement(arrays, Q[s], V[s], idx, P[s], R[s], out, qw, oMi)

    OUT = np.empty((n, k, 6))

    def c_loop() -> None:
        K.contact_displacement_batch(arrays, Q, V, idx, P, R, OUT, qw, oMi)

    pos, rot = np.empty((k, 3)), np.empty((k, 3, 3))

    def c_fk() -> None:
        _fk_loop(arrays, Q, idx, pos, rot, oMi)

    return {
        "(a) integrate+framesForwardKinematics+oMf+log3 (Python)": _median(a, n, repeats),
        "(b) integrate+forwardKinematics+updateFramePlacement (Python)": _median(b, n, repeats),
        "(c) numba contact_displacement, one call from Python": _median(c_python, n, repeats),
        "(c) numba contact_displacement, in a compiled loop": _median(c_loop, n, repeats),
        "(c) numba frame_placements (FK only), in a compiled loop": _median(c_fk, n, repeats),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=2000, help="evaluations per round")
    p.add_argument("--repeats", type=int, default=7, help="rounds (median)")
    a = p.parse_args(argv)
    models = {"exo2d": cg.load_model("exo2d"), "biped": cg.load_model(write_biped(Path(tempfile.mkdtemp())))}
    for name, m in models.items():
        tree = KinematicTree.from_robot(m)
        print(f"{name}: nq={m.nq} nv={m.nv}, {tree.n_joints} elementary joints, {tree.n_frames} contact frames")
        for label, ns in bench(m, a.n, a.repeats).items():
            print(f"  {label:<66} {ns / 1000:8.3f} us")


if __name__ == "__main__":
    main()

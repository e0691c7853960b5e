"""Self-calibration figures on bench logs (docs/calibration.md): a model file with deliberately
wrong SEA laws (offsets of 0.02 rad and stiffness errors of 15 %), calibrated offline and online
from each log; prints the error left per SEA.

    PYTHONPATH=src python benchmarks/calibration.py LOG [LOG ...]   (logs from `castigliano simulate`)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

import castigliano as cg
from castigliano import calibration as K

#: the deliberate errors: joint -> (offset [rad], stiffness scale [-])
ERRORS = {"left_hip": (0.02, 1.15), "right_knee": (-0.02, 1.15), "left_ankle": (0.02, 0.85)}


def main(paths: list[str]) -> None:
    true = cg.load_model("exo2d")
    laws = {e.joint: e.law for e in true.elements}
    wrong_laws = {j: K.corrected_law(laws[j], d, s) for j, (d, s) in ERRORS.items()}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "wrong.toml"
        K.write_model_file(true, wrong_laws, path, header="exo2d with deliberately wrong SEA laws")
        wrong = cg.load_model(path)
    for f in paths:
        t0 = time.perf_counter()
        data = K.calibration_data(pd.read_parquet(f), wrong)
        res = K.calibrate(data, wrong)
        print(f"== {f}: offline fit in {time.perf_counter() - t0:.1f} s (errors left: offset, scale)")
        for c in res.elements:
            d, s = ERRORS.get(c.joint, (0.0, 1.0))
            print(f"  {c.joint:12s} offset {(c.offset + d) * 1e3:+.2f} mrad  scale {(c.scale * s - 1) * 100:+.2f} %")
        online = K.SelfCalibration(wrong, rate=data.rate, joints=data.joints)
        trace = online.run(data)
        print("  online, at the end of the log:")
        for j in trace.joints:
            d, s = ERRORS.get(j, (0.0, 1.0))
            o, _, sc, _ = trace.final()[j]
            print(f"  {j:12s} offset {(o + d) * 1e3:+.2f} mrad  scale {(sc * s - 1) * 100:+.2f} %")


if __name__ == "__main__":
    main(sys.argv[1:])

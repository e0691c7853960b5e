"""rerun or viser for `castigliano view`: the measurements behind docs/view.md's choice.

    python benchmarks/view_backends.py [EST.parquet] [--model exo2d] [--repeats 5]

With no estimate table, a 30 s weight shift at 1 kHz is made and estimated (energy, pinv) first.
For each library: the import time (a fresh interpreter, CPU time user + sys and wall, medians of
interleaved runs: the machine is shared, CPU time is the robust figure), the weight of its
installed distributions beyond castigliano's own dependencies, and the time and file size to put
the same scene (:func:`castigliano.view.build_scene`: every body's pose, one arrow and one CoP per
source and contact, every row) into a recording: rerun ``send_columns`` into an ``.rrd``; viser's
recording at 50 frames/s (what ``castigliano view --save`` writes) and at every row.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CORE = ("numpy", "scipy", "pin", "numba", "typer", "rich", "pandas", "pyarrow")


def _requires(name: str) -> list[str]:
    from packaging.requirements import Requirement

    try:
        dist = md.distribution(name)
    except md.PackageNotFoundError:
        return []
    out = []
    for r in dist.requires or []:
        req = Requirement(r)
        if req.marker is None or req.marker.evaluate({"extra": ""}):
            out.append(req.name)
    return out


def _closure(names: tuple[str, ...] | list[str]) -> set[str]:
    seen: set[str] = set()
    todo = list(names)
    while todo:
        n = todo.pop().lower().replace("_", "-")
        if n not in seen:
            seen.add(n)
            todo += _requires(n)
    return seen


def _size(name: str) -> int:
    dist = md.distribution(name)
    total = 0
    for f in dist.files or []:
        try:
            total += os.path.getsize(dist.locate_file(f))
        except OSError:
            pass
    return total


def weight(lib: str) -> tuple[float, list[tuple[str, float]]]:
    """MB installed by ``lib`` and the distributions it pulls in beyond castigliano's core."""
    extra = sorted(_closure([lib]) - _closure(list(CORE)))
    rows = sorted(((n, _size(n) / 1e6) for n in extra), key=lambda r: -r[1])
    return sum(s for _, s in rows), rows


def import_times(libs: tuple[str, ...], repeats: int) -> dict[str, tuple[float, float]]:
    """Median (CPU, wall) seconds of ``python -c 'import lib'`` in fresh interpreters, interleaved."""
    cpu: dict[str, list[float]] = {lib: [] for lib in libs}
    wall: dict[str, list[float]] = {lib: [] for lib in libs}
    for _ in range(repeats):
        for lib in libs:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", f"import {lib}"], check=True)
            wall[lib].append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu[lib].append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return {lib: (statistics.median(cpu[lib]), statistics.median(wall[lib])) for lib in libs}


def rerun_recording(scene, path: Path) -> None:  # type: ignore[no-untyped-def]
    """The scene into an .rrd with rerun: static meshes, then every row's transforms, arrows and CoPs
    as columns (the fastest way rerun offers)."""
    import rerun as rr

    rec = rr.RecordingStream("castigliano_view")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    times = rr.TimeColumn("time", duration=scene.time)
    for b, body in enumerate(scene.bodies):
        rec.log(f"world/robot/{body.name}", rr.Mesh3D(vertex_positions=body.vertices, triangle_indices=body.faces,
                                                     albedo_factor=body.color), static=True)  # fmt: skip
        xyzw = scene.wxyz[:, b][:, [1, 2, 3, 0]]
        rec.send_columns(
            f"world/robot/{body.name}",
            indexes=[times],
            columns=rr.Transform3D.columns(translation=scene.position[:, b], quaternion=xyzw),
        )
    for t in scene.tracks:
        vec = np.nan_to_num(scene.force_scale * t.force)
        rec.send_columns(
            f"world/forces/{t.source}/{t.contact}",
            indexes=[times],
            columns=rr.Arrows3D.columns(origins=np.nan_to_num(t.tail), vectors=vec),
        )
        rec.send_columns(
            f"world/cop/{t.source}/{t.contact}",
            indexes=[times],
            columns=rr.Points3D.columns(positions=np.nan_to_num(t.cop + t.offset)),
        )
    rec.flush()
    rec.disconnect()


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(fn, *args) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    c0, t0 = _cpu(), time.perf_counter()
    fn(*args)
    return _cpu() - c0, time.perf_counter() - t0


def synthetic_table(model, seconds: float = 30.0, rate: float = 1000.0):  # type: ignore[no-untyped-def]
    """A weight shift in double stance (feet 0.3 m apart), estimated with energy and pinv."""
    import pandas as pd

    from castigliano import exo2d
    from castigliano.pipeline import estimate_log

    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(int(seconds * rate)) / rate
    px = 0.15 + 0.08 * np.sin(2 * np.pi * 0.25 * t)
    pz, pitch = np.full_like(t, 0.86), np.full_like(t, 0.02)
    ang = exo2d.stance_trajectory(g, t, px, pz, pitch, 0.0, 0.3)
    sea = [e.joint for e in model.elements if e.encoder]
    cols = {"time": t, **{f"q.{j}": ang[j] for j in sea}, "base.pitch": pitch}
    return estimate_log(pd.DataFrame(cols), model, "energy,pinv").table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("estimates", nargs="?", type=Path)
    ap.add_argument("--model", default="exo2d")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import castigliano as cg
    from castigliano.view import build_scene, read_view_table, show

    print(f"{'library':<10} {'import CPU [s]':>14} {'import wall [s]':>15} {'installed [MB]':>15}")
    times = import_times(("rerun", "viser"), args.repeats)
    for lib, dist in (("rerun", "rerun-sdk"), ("viser", "viser")):
        mb, rows = weight(dist)
        print(f"{lib:<10} {times[lib][0]:>14.2f} {times[lib][1]:>15.2f} {mb:>15.1f}   "
              + ", ".join(f"{n} {s:.1f}" for n, s in rows))  # fmt: skip
    model = cg.load_model(args.model)
    if args.estimates is None:
        t0 = time.perf_counter()
        table = synthetic_table(model)
        print(f"synthetic 30 s table estimated in {time.perf_counter() - t0:.1f} s")
    else:
        table = read_view_table(args.estimates, model)
    c, w = _timed(lambda: build_scene(model, table))
    scene = build_scene(model, table)
    span = scene.time[-1] - scene.time[0]
    print(f"scene: {len(scene.time)} rows ({span:.1f} s), {len(scene.bodies)} bodies, {len(scene.tracks)} force "
          f"tracks; build_scene {c:.2f} s CPU, {w:.2f} s wall")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for label, fn, out in (
            ("rerun .rrd, every row", rerun_recording, Path(tmp) / "view.rrd"),
            ("viser .html, 50 frames/s", lambda s, p: show(s, save=p, fps=50.0), Path(tmp) / "view.html"),
            ("viser .viser, 50 frames/s", lambda s, p: show(s, save=p, fps=50.0), Path(tmp) / "view.viser"),
            ("viser .viser, every row", lambda s, p: show(s, save=p, fps=1.0 / np.median(np.diff(s.time))),
             Path(tmp) / "all.viser"),
        ):  # fmt: skip
            c, w = _timed(fn, scene, out)
            print(f"{label:<28} {c:7.2f} s CPU {w:7.2f} s wall {out.stat().st_size / 1e6:8.1f} MB")


if __name__ == "__main__":
    main()

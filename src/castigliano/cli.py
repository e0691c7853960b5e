"""castigliano: ground reaction wrenches and SEA torques of compliant legged robots.

Examples:

\b
  castigliano demo                                   # the main job: simulate, estimate, validate, report to ./out
  castigliano simulate config2 -o log.parquet        # a force-plate bench run of the exo2d model (MuJoCo)
  castigliano estimate log.parquet --model exo2d -o est.parquet --method all
  castigliano validate est.parquet                   # RMSE, % body weight, max error, correlation per method
  castigliano report est.parquet -o report/          # HTML page with the seeds' figures
  castigliano sensitivity log.parquet -o sens/       # error growth with a deliberately wrong model
  castigliano calibrate log.parquet --model exo2d -o calibrated.toml   # SEA offsets and stiffness scales
  castigliano import-bag run_0/ -o log.parquet --model robot.toml          # a ROS 2 bag (MCAP, SQLite) as a log
  castigliano plates trial.c3d -e est.parquet -p plates.toml -o est-plates.parquet   # lab force plates as meas.*
  castigliano view est.parquet --model exo2d --save view.html          # 3D view: robot, forces, CoPs (viser)
  castigliano export est.parquet --opensim grf.mot --mcap est.mcap     # OpenSim external loads, Foxglove
  castigliano model exo2d                            # summary of a model (built-in name or model file)
  castigliano tour                                   # static stances printed as tables (no simulator)
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from castigliano._progress import progress_bar as _progress
from castigliano.errors import CastiglianoError, InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__, rich_markup_mode=None)

MODEL_HELP = "built-in model name (exo2d) or path of a model file (TOML)"


@app.callback()
def _root() -> None:
    """castigliano command-line interface."""


@app.command()
def demo(
    out: Path = typer.Option(Path("out"), "--output", "-o", help="output directory of logs, estimates and report"),
    scenarios: str = typer.Option("config1,config2,dynamic,step,walk", help="comma-separated bench scenarios"),
    duration: float | None = typer.Option(None, help="override each scenario's duration [s]"),
    seed: int = typer.Option(0, help="seed of the sensor noise"),
    model: str = typer.Option("exo2d", help=MODEL_HELP),
) -> None:
    """The main job: simulate the force-plate bench, estimate, validate and write the report.

    Example: castigliano demo -o out/
    """
    from castigliano.demo import run_main_job

    run_main_job(out, [s.strip() for s in scenarios.split(",") if s.strip()], model=model, duration=duration, seed=seed)


@app.command()
def tour() -> None:
    """Static double stances and a slow weight shift of exo2d, pinv vs energy, as tables."""
    from castigliano.tour import run_tour

    run_tour()


@app.command()
def simulate(
    scenario: str = typer.Argument(..., help="config1 | config2 | dynamic | step | step_prestress"),
    output: Path = typer.Option(..., "--output", "-o", help="log file (.parquet, .csv or .csv.gz)"),
    model: str = typer.Option("exo2d", help=MODEL_HELP),
    duration: float | None = typer.Option(
        None, help="motion time after the 5 s settling [s] (default: the scenario's, 20-25 s)"
    ),
    rate: float = typer.Option(
        1000.0, help="control and log rate [Hz]; must divide 4000 Hz; the controller needs >= ~200 Hz"
    ),
    noise: float = typer.Option(
        1.0, min=0.0, help="sensor noise scale (0: ideal sensors, 1: the default sensor model)"
    ),
    seed: int = typer.Option(0, help="seed of the sensor noise"),
) -> None:
    """Simulate a force-plate bench run (MuJoCo) and write its log: sensors + ground truth.

    Example: castigliano simulate config2 -o log.parquet --duration 10
    """
    from castigliano.demo import simulate_scenario
    from castigliano.io import check_table_path, write_table
    from castigliano.modelfile import load_model

    check_table_path(output)
    m = load_model(model)
    run = simulate_scenario(m, scenario, duration=duration, rate=rate, noise=noise, seed=seed)
    path = write_table(run.log, output)
    typer.echo(str(run.sanity))
    typer.echo(f"wrote {len(run.log)} rows to {path}")


@app.command()
def estimate(
    logs: list[Path] = typer.Argument(
        ...,
        metavar="LOG",
        help="log file (.parquet, .csv or .csv.gz), schema in docs/log-format.md; several logs or folders: "
        "one estimate each (docs/archive.md)",
    ),
    model: str = typer.Option("exo2d", "--model", "-m", help=MODEL_HELP),
    output: Path = typer.Option(
        ...,
        "--output",
        "-o",
        help="estimate table (.parquet, .csv or .csv.gz); with several logs or a folder: the output folder "
        "(<stem>-est.<ext> per log and summary.csv)",
    ),
    method: str = typer.Option(
        "all",
        help="energy (exact geometry) | energy_linear (linearized compatibility) | energy_exact (= energy) | "
        "fused (energy + the motor encoders, with uncertainty) | "
        "pinv | nlp | all (= energy,pinv), or a comma-separated list, e.g. energy,energy_linear,pinv",
    ),
    cutoff: float | None = typer.Option(None, help="low-pass cutoff of the encoder signals [Hz] (default: see docs)"),
    force: bool = typer.Option(False, "--force", help="allow the output to overwrite the input log"),
    units: str | None = typer.Option(
        None,
        "--units",
        help="units of log columns not in SI, converted on read, e.g. q=deg,base.x=mm,qd=deg/s "
        "(a column or a group; Parquet field metadata unit=... works too; docs/log-format.md)",
    ),
    odometry: bool = typer.Option(
        True,
        "--odometry/--no-odometry",
        help="rebuild the base with the estimated deflections of the compliant joints without encoder "
        "(a fixed point, 2-5 passes; docs/signals.md); --no-odometry takes them at zero",
    ),
    contacts: str = typer.Option(
        "check",
        "--contacts",
        help="contact flags: trust (as given) | check (as given, rows contradicting the evidence flagged "
        "CONTACT_MISMATCH, not ok) | detect (flags ignored: the most probable contact mode); docs/contact-modes.md",
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        min=1,
        help="several logs: local worker processes (default: the CPU count, at most 8; 1: in this process)",
    ),
    scheduler: str | None = typer.Option(
        None,
        "--scheduler",
        help="several logs: run them on this Dask cluster, e.g. tcp://10.0.0.5:8786 (extra: pip install "
        "'castigliano[dask]'; the workers must see the logs and the output folder at the same paths)",
    ),
    fmt: str | None = typer.Option(
        None, "--format", help="several logs: output format parquet | csv | csv.gz (default: each input's)"
    ),
    chunked: bool | None = typer.Option(
        None,
        "--chunked/--one-shot",
        help="process the log in 20 s blocks with bounded memory (default: for logs over 60 000 rows or "
        "CSV files over 100 MB; docs/long-logs.md) or all at once",
    ),
) -> None:
    """Estimate contact wrenches and spring loads for every row of a log, or of many logs.

    Several logs or a folder (its *.parquet, *.csv, *.csv.gz) write one OUTPUT/<stem>-est.<ext>
    each and OUTPUT/summary.csv; a file that fails is reported and skipped (exit code 1 once all
    others are done). On local processes by default, on a Dask cluster with --scheduler.

    Example: castigliano estimate log.parquet --model exo2d -o est.parquet --method all

    Example: castigliano estimate logs/ -o estimates/ --scheduler tcp://10.0.0.5:8786
    """
    from castigliano.modelfile import load_model
    from castigliano.pipeline import estimate_file, parse_methods
    from castigliano.signals import SignalOptions

    archive = len(logs) > 1 or any(p.is_dir() for p in logs) or output.is_dir()
    if not archive and (workers is not None or scheduler is not None or fmt is not None):
        raise InputError(
            "--workers, --scheduler and --format apply to several logs or a folder (one log: the output's "
            "extension says its format)",
            parameter="workers" if workers is not None else "scheduler" if scheduler is not None else "format",
        )
    m = load_model(model)
    meths = parse_methods(method)
    opts = SignalOptions() if cutoff is None else SignalOptions(cutoff_hz=cutoff)
    if archive:
        _estimate_many(
            logs,
            output,
            m,
            meths,
            options=opts,
            check_cutoff=cutoff is not None,
            odometry=odometry,
            contacts=contacts,
            units=units,
            overwrite_inputs=force,
            workers=workers,
            scheduler=scheduler,
            fmt=fmt,
        )
        return
    with _progress("estimating", 100.0) as update:
        res = estimate_file(
            logs[0],
            output,
            m,
            meths,
            options=opts,
            odometry=odometry,
            contacts=contacts,
            units=units,
            progress=lambda done, total: update(100.0 * done / max(total, 1.0)),
            overwrite_input=force,
            check_cutoff=cutoff is not None,
            chunk=chunked,
        )
    typer.echo(res.summary)
    typer.echo(f"wrote {res.rows} rows to {res.output}")


def _estimate_many(logs: list[Path], output: Path, m: object, meths: tuple[str, ...], **options: object) -> None:
    """``castigliano estimate`` on several logs or folders (castigliano.archive, docs/archive.md)."""
    from castigliano.archive import estimate_files, expand_inputs, import_dask, local_workers

    if options["scheduler"]:
        import_dask()  # a missing extra is said first
    files, _ = expand_inputs(logs)  # for the bar's total and label; estimate_files checks again
    n = min(local_workers(len(files), options["workers"]), len(files))  # type: ignore[arg-type]
    where = "on the Dask cluster" if options["scheduler"] else "in this process" if n == 1 else f"on {n} processes"
    with _progress(f"estimating {len(files)} logs {where}", len(files)) as update:
        res = estimate_files(logs, output, m, meths, progress=lambda done, total: update(done), **options)  # type: ignore[arg-type]
    typer.echo(res.summary())
    typer.echo(f"wrote {res.summary_path}")
    if res.failures:
        raise typer.Exit(code=1)


@app.command()
def validate(
    estimates: Path = typer.Argument(..., help="estimate table written by `castigliano estimate`"),
    reference: str = typer.Option("meas", help="reference columns: meas (plates, SEA encoders) or true (simulator)"),
    model: str | None = typer.Option(None, help="model whose weight scales '% BW' (default: from the table)"),
    by_phase: bool = typer.Option(False, "--by-phase", help="metrics per phase label"),
    all_rows: bool = typer.Option(
        False, "--all-rows", help="score every row (default: skip the bench's settle phase and the filter edge rows)"
    ),
    output: Path | None = typer.Option(None, "--output", "-o", help="also write the metrics as CSV"),
    reference_cutoff: float | None = typer.Option(
        None,
        "--reference-cutoff",
        help="low-pass the reference at this cutoff [Hz] first, e.g. 6 (the kinematics' default): scores in band, "
        "as gait labs filter plates and kinematics alike (docs/validation.md)",
    ),
) -> None:
    """Metrics of each method against the measured columns: RMSE, % body weight, max error, correlation.

    Example: castigliano validate est.parquet --reference meas
    """
    from castigliano.modelfile import load_model
    from castigliano.validation import scored_block, validate_file

    weight = load_model(model).weight if model else None
    v = validate_file(  # in row blocks: bounded memory whatever the table's length
        estimates,
        reference=reference,
        weight=weight,
        by_phase=by_phase,
        rows=None if all_rows else scored_block,  # = pipeline.scored_rows, block by block
        reference_cutoff_hz=reference_cutoff,
    )
    typer.echo(str(v))
    if output is not None:
        v.to_csv(output)
        typer.echo(f"wrote {output}")


@app.command()
def report(
    estimates: list[Path] = typer.Argument(..., help="one or more estimate tables (one report section each)"),
    output: Path = typer.Option(Path("report"), "--output", "-o", help="output directory"),
    reference: str = typer.Option("meas", help="reference columns: meas or true"),
    model: str | None = typer.Option(None, help="model whose weight scales '% BW' (default: from the tables)"),
    all_rows: bool = typer.Option(
        False, "--all-rows", help="score every row (default: skip the bench's settle phase and the filter edge rows)"
    ),
) -> None:
    """Write an HTML report with the seeds' figures: measured vs pseudo-inverse vs estimated.

    Example: castigliano report out/config1-estimates.parquet out/config2-estimates.parquet -o report/
    """
    from castigliano.errors import LogError
    from castigliano.modelfile import load_model
    from castigliano.report import plot_table, write_report
    from castigliano.validation import scored_block, validate_file

    weight = load_model(model).weight if model else None
    runs, vals, phases = {}, {}, {}
    for name, path in _run_labels(estimates).items():  # each table streamed: bounded memory whatever its length
        v = validate_file(path, reference=reference, weight=weight, rows=None if all_rows else scored_block)
        vals[name] = v
        try:  # the report's per-phase metrics: all rows
            phases[name] = validate_file(path, reference=v.reference, methods=v.methods, weight=v.weight, by_phase=True)
        except LogError:
            pass  # no phase column
        runs[name] = plot_table(path, v)  # the columns plotted, the rows the figures' decimation keeps
    index = write_report(runs, output, validation=vals, phase_validation=phases, reference=reference, weight=weight)
    typer.echo(f"wrote {index}")


@app.command()
def sensitivity(
    log: Path = typer.Argument(..., help="a log with validation columns (e.g. from `castigliano simulate`)"),
    model: str = typer.Option("exo2d", "--model", "-m", help="the true model: " + MODEL_HELP),
    output: Path = typer.Option(Path("sensitivity"), "--output", "-o", help="output directory (CSV + PNG)"),
    reference: str = typer.Option("meas", help="reference columns: meas or true"),
    seed: int = typer.Option(0, help="seed of the added encoder noise"),
) -> None:
    """Estimate a log with deliberately wrong models (masses, COMs, stiffnesses, noise); tabulate the error growth.

    Example: castigliano sensitivity out/config2-log.parquet -o out/sensitivity
    """
    from castigliano.demo import sensitivity_outputs
    from castigliano.io import read_log
    from castigliano.modelfile import load_model
    from castigliano.sensitivity import default_perturbations, run_sensitivity

    m = load_model(model)
    df = read_log(log)
    perts = default_perturbations(m)
    with _progress("sensitivity", len(perts)) as update:
        count = [0]

        def progress(_: str) -> None:
            update(count[0])
            count[0] += 1

        res = run_sensitivity(df, m, perts, reference=reference, seed=seed, progress=progress)
    typer.echo(sensitivity_outputs(res, output))


@app.command()
def calibrate(
    log: Path = typer.Argument(..., help="log with motor.<joint> columns and single-stance (or flight) phases"),
    model: str = typer.Option("exo2d", "--model", "-m", help=MODEL_HELP),
    output: Path = typer.Option(..., "--output", "-o", help="corrected model file (.toml)"),
    guard: float = typer.Option(0.05, help="samples this close to a contact change are not used [s]"),
    fit_mass: bool = typer.Option(
        False, "--fit-mass/--no-fit-mass", help="fit the per-SEA parameters jointly with a base-body mass error"
    ),
    online: bool = typer.Option(False, "--online", help="also run the online filter and print its final state"),
) -> None:
    """Calibrate every SEA's encoder offset and stiffness scale from the determinate samples of a log
    and write a model file with the corrected laws (docs/calibration.md).

    Example: castigliano calibrate log.parquet --model exo2d -o calibrated.toml
    """
    from castigliano.calibration import SelfCalibration, calibration_data, write_model_file
    from castigliano.calibration import calibrate as _calibrate
    from castigliano.io import read_log
    from castigliano.modelfile import load_model

    if output.suffix != ".toml":
        raise InputError(f"the output must be a .toml model file, got {str(output)!r}", parameter="output")
    m = load_model(model)
    data = calibration_data(read_log(log), m, guard=guard)
    res = _calibrate(data, m, fit_mass=fit_mass)
    typer.echo(res.table(m))
    if online:
        sc = SelfCalibration(m, rate=data.rate, joints=data.joints, guard=guard)
        sc.run(data)
        typer.echo("online (end of log): " + ", ".join(
            f"{j} {d * 1e3:+.2f}±{sd * 1e3:.2f} mrad|mm, scale {s:.4f}±{ss:.4f}"
            for j, d, sd, s, ss in zip(sc.joints, sc.offset, sc.offset_std, sc.scale, sc.scale_std)
        ))  # fmt: skip
    laws = res.corrected_laws(m)
    src = {
        c.joint: f"castigliano calibrate {log.name}: offset {c.offset:+.6g} ± {c.offset_std:.2g}, scale "
        f"{c.scale:.6g} ± {c.scale_std:.2g}, {c.samples} samples"
        for c in res.elements
        if c.joint in laws
    }
    weak = [c.joint for c in res.elements if c.joint not in laws]
    header = f"written by castigliano calibrate from {log.name} and {model}\n" + res.table(m)
    path = write_model_file(m, laws, output, header=header, sources=src)
    typer.echo(f"wrote {path} ({len(laws)} laws corrected" + (f"; kept: {', '.join(weak)}" if weak else "") + ")")


@app.command("import-bag")
def import_bag(
    bag: Path = typer.Argument(..., help="ROS 2 bag: a rosbag2 directory (metadata.yaml), a .mcap or a .db3 file"),
    output: Path = typer.Option(..., "--output", "-o", help="log file (.parquet, .csv or .csv.gz)"),
    model: str = typer.Option("exo2d", "--model", "-m", help=MODEL_HELP + "; its [log] table maps the topics"),
    mapping: Path | None = typer.Option(
        None, "--mapping", help="TOML mapping of topics and joint names to columns (overrides the model's [log])"
    ),
) -> None:
    """Convert a ROS 2 bag (JointState, Imu, WrenchStamped, Bool topics) into a log table on one timeline,
    the link JointState topic's stamps (docs/log-format.md, ROS 2 bags).

    Example: castigliano import-bag run_0/ -o log.parquet --model robot.toml --mapping bag.toml
    """
    import warnings

    import numpy as np

    from castigliano.io import check_table_path, write_table
    from castigliano.modelfile import load_model
    from castigliano.rosbag import BagWarning, read_bag

    check_table_path(output)
    m = load_model(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BagWarning)  # printed below, once
        df = read_bag(bag, m, mapping)
    for note in df.attrs.get("notes", []):
        typer.echo(f"note: {note}")
    t = df["time"].to_numpy()
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
    groups: dict[str, int] = {}
    for c in df.columns:
        groups[c.split(".")[0]] = groups.get(c.split(".")[0], 0) + 1
    path = write_table(df, output)
    typer.echo(
        f"wrote {len(df)} rows ({t[-1] - t[0]:.3f} s at {rate:.4g} Hz; columns: "
        + ", ".join(f"{g} {n}" for g, n in groups.items() if g not in ("time", "stamp_ns"))
        + f") to {path}"
    )


@app.command()
def plates(
    c3d: Path = typer.Argument(..., help="C3D file of the lab's force plates (FORCE_PLATFORM TYPE 2 or 4)"),
    estimates: Path = typer.Option(..., "--estimates", "-e", help="estimate table written by `castigliano estimate`"),
    setup: Path = typer.Option(
        ..., "--plates", "-p", help="plate setup (TOML): per plate its contact and pose lab -> world (docs/lab-data.md)"
    ),
    output: Path = typer.Option(..., "--output", "-o", help="the estimate table with the plates' meas.* columns"),
    reference: str = typer.Option(
        "auto", help="the robot's vertical force to align on: a method of the table (fused, energy, pinv...) or meas; "
        "auto: the first of fused, energy, energy_linear, pinv"
    ),
    signal: str = typer.Option(
        "total", help="total (the plated contacts' summed Fz) | contacts (each contact's Fz jointly: weight shifts)"
    ),
    offset: float | None = typer.Option(
        None, "--offset", help="declared offset [s], t_robot = t_c3d + offset: no search"
    ),
    max_offset: float | None = typer.Option(None, "--max-offset", help="search within this [s] of --offset-guess"),
    offset_guess: float = typer.Option(0.0, "--offset-guess", help="centre of the --max-offset search [s]"),
    min_correlation: float = typer.Option(0.9, "--min-correlation", help="refuse a weaker peak correlation"),
    cutoff: float = typer.Option(6.0, "--cutoff", help="low-pass of both forces before correlating [Hz]"),
    register: bool = typer.Option(
        False, "--register", help="move the plates (one translation) so that their surfaces are at the contact points' "
        "height and their CoPs on the reference method's on average: for a world the setup cannot know (odometry)"
    ),
    zero: bool = typer.Option(
        True, "--zero/--no-zero", help="subtract each plate channel's mean over the FORCE_PLATFORM:ZERO frames (the "
        "baseline; the default) or read the channels as stored"
    ),
    force: bool = typer.Option(False, "--force", help="allow the output to overwrite the estimate table"),
) -> None:
    """Lab force plates (C3D) into an estimate table, aligned in time, as its meas.* columns.

    Reads the plates (ezc3d: pip install 'castigliano[c3d]'; the FORCE_PLATFORM:ZERO baseline
    subtracted unless --no-zero, what was removed printed per plate), moves them into the robot's world by
    the setup's poses, finds the clock offset by cross-correlating the vertical forces (printed with
    its uncertainty and peak correlation; refused when weak or ambiguous) and writes each plate's
    wrench at its contact point, so that `castigliano validate OUTPUT` scores against the plates.

    Example: castigliano plates trial.c3d -e est.parquet -p plates.toml -o est-plates.parquet
    """
    from castigliano.c3d import attach_plates_file

    run = attach_plates_file(
        c3d, estimates, setup, output, overwrite_input=force, reference=reference, signal=signal, offset=offset,
        max_offset=max_offset, offset_guess=offset_guess, min_correlation=min_correlation, cutoff_hz=cutoff,
        register=register, zero=zero,
    )  # fmt: skip
    typer.echo(run.summary())
    typer.echo(f"wrote {len(run.table)} rows to {output}")


@app.command()
def view(
    estimates: Path = typer.Argument(..., help="estimate table written by `castigliano estimate`"),
    model: str = typer.Option("exo2d", "--model", "-m", help=MODEL_HELP),
    log: Path | None = typer.Option(
        None, "--log", help="the input log: rebuilds the configurations of a table without state.* columns"
    ),
    save: Path | None = typer.Option(
        None, "--save", help="write a recording: view.html (self-contained, opens offline in a browser) or view.viser"
    ),
    serve: bool | None = typer.Option(
        None, "--serve/--no-serve", help="a live viewer at http://HOST:PORT with a time slider (default: unless --save)"
    ),
    host: str = typer.Option("127.0.0.1", help="--serve: the address to listen on (0.0.0.0: the whole network)"),
    port: int = typer.Option(8080, help="--serve: the port (the next free one if taken)"),
    method: str | None = typer.Option(None, "--method", help="methods to draw, e.g. energy,fused (default: all)"),
    reference: str = typer.Option("meas", help="reference arrows: meas (plates) | true (simulator) | none"),
    force_scale: float = typer.Option(1e-3, "--force-scale", help="arrow length per newton [m/N]"),
    fps: float = typer.Option(50.0, help="--save: frames per second of log time in the recording"),
    start: float | None = typer.Option(None, help="--serve: the time shown first [s]"),
) -> None:
    """A 3D view: the robot moving, each method's contact forces beside the plates', the centres of
    pressure, scrubbable in time (viser; extra: pip install 'castigliano[view]'; docs/view.md).

    Example: castigliano view est.parquet --model exo2d --save view.html
    """
    from castigliano.io import read_log
    from castigliano.modelfile import load_model
    from castigliano.view import build_scene, import_viser, read_view_table, show

    import_viser()  # a missing extra is said first
    if reference not in ("meas", "true", "none"):
        raise InputError(f"must be meas, true or none, got {reference!r}", parameter="reference")
    m = load_model(model)
    table = read_view_table(estimates, m)
    meths = None if method is None else [s.strip() for s in method.split(",") if s.strip()]
    scene = build_scene(
        m,
        table,
        log=None if log is None else read_log(log, gravity=m.gravity),
        methods=meths,
        reference=None if reference == "none" else reference,
        force_scale=force_scale,
    )
    for note in scene.notes:
        typer.echo(f"note: {note}")
    live = save is None if serve is None else serve
    if save is not None:
        show(scene, save=save, fps=fps)
        typer.echo(f"wrote {save} ({len(scene.time)} rows, {', '.join(scene.sources)}; open it in a browser)")
    if live:
        server = show(scene, serve=True, host=host, port=port, block=False, start=start)
        typer.echo(f"serving the view at http://{host}:{server.get_port()} (Ctrl-C to stop)")
        try:
            import time

            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            server.stop()


@app.command("export")
def export_cmd(
    estimates: Path = typer.Argument(..., help="estimate table written by `castigliano estimate` (.parquet, .csv)"),
    opensim: Path | None = typer.Option(
        None, "--opensim", help="OpenSim external loads (.mot), with its ExternalLoads XML beside it (<stem>.xml)"
    ),
    mcap: Path | None = typer.Option(
        None, "--mcap", help="every column as MCAP for Foxglove (.mcap; extra: pip install 'castigliano[mcap]')"
    ),
    method: str | None = typer.Option(
        None, "--method", help="the estimate in the .mot (default: fused, else energy, ... the first the table holds)"
    ),
    bodies: str | None = typer.Option(
        None, "--bodies", help="OpenSim body of each contact (default: left=calcn_l,right=calcn_r)"
    ),
    xml: Path | None = typer.Option(None, "--xml", help="ExternalLoads XML path (default: the .mot's, .xml)"),
    topics: str | None = typer.Option(
        None,
        "--topics",
        help="MCAP: only the topics matching these globs, e.g. '/castigliano/fused/*,/castigliano/status'",
    ),
    ground_height: float | None = typer.Option(
        None, "--ground-height", help="the points of application's world z [m] (default: each contact point's own "
        "height, the table's point.<contact>.z; 0 for a table without them)"
    ),
    min_force: float = typer.Option(
        0.0, "--min-force", help="write rows with Fz below this [N] as zero force, e.g. 20 (gait labs' plate threshold)"
    ),
    lateral: str | None = typer.Option(
        None, "--lateral", help="planar tables: each contact's world y [m, left > 0], e.g. left=0.1,right=-0.1 "
        "(default: from --model, else 0 with a note)"
    ),
    model: str | None = typer.Option(
        None, "--model", "-m", help="planar tables: the model whose contacts give the lateral positions (built-in name "
        "or model file; --lateral overrides it per contact)"
    ),
) -> None:
    """Export an estimate table: OpenSim external loads (force at the CoP, free moment) and/or MCAP
    for Foxglove (docs/lab-data.md).

    Example: castigliano export est.parquet --opensim grf.mot --mcap est.mcap --method fused
    """
    from castigliano.export import export_mcap, export_opensim

    if opensim is None and mcap is None:
        raise InputError("nothing to write: give --opensim OUT.mot and/or --mcap OUT.mcap", parameter="opensim")
    if mcap is None and topics is not None:
        raise InputError("--topics applies to the MCAP export: give --mcap OUT.mcap", parameter="topics")
    if opensim is None:
        for name, value in (("method", method), ("bodies", bodies), ("xml", xml), ("lateral", lateral),
                            ("model", model)):  # fmt: skip
            if value is not None:
                raise InputError(f"--{name} applies to the OpenSim export: give --opensim OUT.mot", parameter=name)
    if opensim is not None:
        with _progress("writing the .mot", 100.0) as update:
            res = export_opensim(estimates, opensim, method=method, bodies=bodies, xml_path=xml,
                                 ground_height_m=ground_height, min_force_n=min_force, lateral=lateral, model=model,
                                 progress=lambda done, total: update(100.0 * done / max(total, 1)))  # fmt: skip
        typer.echo(res.summary())
        typer.echo(f"wrote {res.mot} and {res.xml}")
    if mcap is not None:
        with _progress("writing the MCAP file", 100.0) as update:
            out = export_mcap(estimates, mcap, topics=topics,
                              progress=lambda done, total: update(100.0 * done / max(total, 1)))  # fmt: skip
        typer.echo(out.summary())
        typer.echo(f"wrote {out.path}")


def _run_labels(paths: list[Path]) -> dict[str, Path]:
    """Report section names: the file stems, prefixed by the parent directory where stems repeat."""
    stems = [p.name.split(".")[0] for p in paths]
    labels = [f"{p.parent.name}/{s}" if stems.count(s) > 1 else s for p, s in zip(paths, stems)]
    if len(set(labels)) < len(labels):  # still ambiguous: number them
        labels = [f"{i + 1}:{lab}" for i, lab in enumerate(labels)]
    return dict(zip(labels, paths))


@app.command("model")
def model_cmd(name: str = typer.Argument("exo2d", help=MODEL_HELP)) -> None:
    """Print a summary of a model: base, mass, contacts, compliant elements and their laws."""
    from castigliano.modelfile import load_model

    typer.echo(load_model(name).describe())


def main() -> None:
    try:
        app()
    except CastiglianoError as exc:  # clear one-line message, no traceback
        typer.secho(f"error: {exc}", err=True, fg="red")
        sys.exit(2)

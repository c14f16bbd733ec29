"""The ``bpda-slam`` command line: a thin layer that parses, imports lazily and calls the
library functions in ``bpda_slam.app.run`` (STYLE.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from bpda_slam.core.types import Dataset

app = typer.Typer(
    help="BPDA-GMM semantic SLAM: Bayesian growing-map data association, run logs and a "
    "browser viewer.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

METRIC_ROWS = [
    ("ate_rmse", "ATE RMSE (m, converged, unaligned)"),
    ("ate_rmse_aligned", "ATE RMSE (m, SE(3)-aligned)"),
    ("rpe_trans_rmse", "RPE trans RMSE (m/frame)"),
    ("landmark_f1", "landmark F1"),
    ("landmark_precision", "landmark precision"),
    ("landmark_recall", "landmark recall"),
    ("num_landmarks", "landmarks (confirmed)"),
    ("num_gt_landmarks", "ground-truth landmarks"),
    ("duplicate_landmarks", "duplicates"),
    ("association_accuracy", "association accuracy"),
    ("ari", "ARI"),
    ("landmark_f1_aligned", "landmark F1 (map SE(3)-aligned)"),
    ("association_accuracy_aligned", "association accuracy (map aligned)"),
    ("frames", "frames"),
    ("detections", "detections"),
    ("skipped_detections", "skipped detections"),
    ("backend_recoveries", "back-end recoveries"),
    ("runtime_s", "runtime (s)"),
    ("frames_per_s", "frames/s"),
    ("confirmation_rule", "confirmation rule"),
    ("existence_p_detect", "detection probability P_D (learned)"),
    ("existence_clutter_per_frame", "clutter detections per frame (learned)"),
    ("existence_births_per_frame", "new landmarks per frame (learned)"),
    ("existence_tentative_at_end", "tentative landmarks at the end"),
    ("calibration_mode", "noise calibration"),
    ("calibration_switch_frame", "calibrated model from frame"),
    ("calibration_rotation_scale", "odometry rotation scale in use"),
    ("calibration_translation_scale", "odometry translation scale in use"),
    ("calibration_detection_scale", "detection scale in use"),
    ("nis_dim", "NIS expected (innovation dimension)"),
    ("nis_odometry_stated", "odometry NIS, stated model"),
    ("nis_odometry_calibrated", "odometry NIS, calibrated model"),
    ("nis_detection_stated", "detection NIS, stated model"),
    ("nis_detection_calibrated", "detection NIS, calibrated model"),
    ("frontend_ms_p95", "front-end ms p95"),
    ("backend_ms_p95", "back-end ms p95"),
]


def _fail(message: str, code: int = 2) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _stop_on_sigterm() -> None:
    """SIGTERM (``kill``, ``docker stop``) stops a server like Ctrl+C does: the viewer and
    the service then close their worker processes instead of leaving them behind."""
    import signal

    signal.signal(signal.SIGTERM, signal.default_int_handler)


def print_metrics(metrics: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    for key, label in METRIC_ROWS:
        if key in metrics:
            v = metrics[key]
            table.add_row(
                label, "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
            )
    console = Console(stderr=False)
    console.print(table)
    if metrics.get("calibration_summary"):
        console.print(f"noise calibration: {metrics['calibration_summary']}")


@app.command("datasets")
def datasets_cmd() -> None:
    """List every registered data set, one line each."""
    from bpda_slam.datasets.registry import list_datasets

    for info in list_datasets():
        gt = "gt" if info.has_ground_truth else "--"
        typer.echo(f"{info.name:<24} {gt}  {info.description}")


@app.command("simulate")
def simulate_cmd(
    preset: Annotated[
        str, typer.Argument(help="preset name, e.g. aliased or sim:office?landmarks=80")
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="scenario .mcap to write")],
    seed: Annotated[int | None, typer.Option(help="random seed")] = None,
) -> None:
    """Simulate a world and write it as a scenario file (DESIGN.md §6)."""
    from bpda_slam.datasets.registry import DatasetError, open_dataset
    from bpda_slam.datasets.scenario import write_scenario

    spec = preset if preset.startswith("sim:") else f"sim:{preset}"
    try:
        ds = open_dataset(spec, seed=seed)
    except DatasetError as exc:
        _fail(str(exc))
    write_scenario(ds, output)
    n_det = sum(len(f.detections) for f in ds)
    typer.echo(
        f"wrote {output}: {len(ds)} frames, {n_det} detections, {len(ds.class_names)} classes"
    )


@app.command("convert")
def convert_cmd(
    source: Annotated[
        str,
        typer.Argument(
            help="a registered data set (sim:office, victoria-park?odometry=file, rgbd:office), "
            "a scenario .mcap or a ROS 2 bag"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="the .mcap file to write")],
    odometry_scale: Annotated[
        float, typer.Option("--odometry-scale", help="factor on every odometry covariance")
    ] = 1.0,
    detection_scale: Annotated[
        float, typer.Option("--detection-scale", help="factor on every detection covariance")
    ] = 1.0,
    format_: Annotated[
        str, typer.Option("--format", help="scenario (DESIGN.md §6) or ros2 (a ROS 2 bag)")
    ] = "scenario",
) -> None:
    """Write a data set as a scenario file or ROS 2 bag with scaled covariances (a test input;
    docs/formats.md, "Converting and scaling"). Ground truth is kept when the source has it."""
    from bpda_slam.datasets.convert import ConvertError, convert
    from bpda_slam.datasets.registry import DatasetError

    try:
        report = convert(
            source,
            out,
            odometry_scale=odometry_scale,
            detection_scale=detection_scale,
            fmt=format_,
        )
    except (ConvertError, DatasetError, ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(report.summary())
    for note in report.notes:
        typer.secho(f"note: {note}", fg=typer.colors.YELLOW, err=True)


def _report_skips(ds: object) -> None:
    skipped = getattr(ds, "skipped_detections", 0)
    if skipped:
        typer.secho(f"skipped {skipped} malformed detection(s):", fg=typer.colors.YELLOW, err=True)
        for item in (getattr(ds, "extra", {}) or {}).get("skipped", [])[:20]:
            typer.echo(
                f"  frame {item.get('frame')} detection {item.get('index')}: "
                f"{item.get('field')}: {item.get('reason')}",
                err=True,
            )
    extra = getattr(ds, "extra", {}) or {}
    status = extra.get("status")
    if status is not None and not status.is_complete:
        where = extra.get("path", getattr(ds, "name", ""))
        typer.secho(f"warning: {where}: {status.headline()}", fg=typer.colors.YELLOW, err=True)


@app.command("run")
def run_cmd(
    dataset: Annotated[
        str, typer.Argument(help="sim:<preset>[?k=v], a registered name, or a scenario .mcap")
    ],
    strategy: Annotated[
        str | None, typer.Option(help="bpda-gmm | oracle | nn | jcbb | pda-fixed | maxmix-fixed")
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", help="YAML configuration file")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override, e.g. tempering.enabled=false")
    ] = None,
    export: Annotated[
        Path | None, typer.Option(help="write the result export (JSON, DESIGN.md §6)")
    ] = None,
    trajectory_tum: Annotated[
        Path | None, typer.Option("--trajectory-tum", help="write the trajectory in TUM format")
    ] = None,
    metrics_json: Annotated[
        str | None,
        typer.Option("--metrics-json", help="write metrics JSON to FILE or - for stdout"),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="seed of simulated worlds")] = None,
    ros2: Annotated[bool, typer.Option("--ros2", help="read DATASET as a ROS 2 bag")] = False,
    odom_topic: Annotated[str | None, typer.Option(help="ROS 2: nav_msgs/Odometry topic")] = None,
    detections_topic: Annotated[
        str | None, typer.Option(help="ROS 2: vision_msgs/Detection3DArray topic")
    ] = None,
    classes: Annotated[str | None, typer.Option(help="ROS 2: class names, comma-separated")] = None,
    log: Annotated[
        Path | None, typer.Option(help="write a run log (MCAP, opens in the viewer)")
    ] = None,
    no_dataset_settings: Annotated[
        bool,
        typer.Option(
            "--no-dataset-settings",
            help="ignore the settings a data set states about its own data (e.g. victoria-park's "
            "odometry units); by default they apply below --config and --set",
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option(help="no progress bar or table")] = False,
) -> None:
    """Run an association strategy over a data set and print its metrics.

    DATASET may also be a run log: its inputs are replayed with this run's configuration.
    A data set may state settings of its own data (docs/datasets.md, "Data set settings"):
    they apply below --config and --set, are printed on stderr and recorded in the resolved
    configuration.
    """
    from bpda_slam.app.run import (
        RunError,
        build_config,
        describe_dataset_settings,
        run,
        write_export,
        write_tum,
    )
    from bpda_slam.app.sinks import ProgressSink
    from bpda_slam.core.config import ConfigError
    from bpda_slam.datasets.registry import DatasetError, open_dataset

    try:
        ros2_opts = None
        if ros2 or odom_topic or detections_topic or classes:
            ros2_opts = {
                "odom_topic": odom_topic,
                "detections_topic": detections_topic,
                "classes": classes,
            }
        ds = open_dataset(dataset, seed=seed, ros2=ros2_opts)
        cfg = build_config(
            strategy=strategy,
            config_file=str(config) if config else None,
            overrides=set_ or [],
            seed=seed,
            dataset=ds,
            use_dataset_settings=not no_dataset_settings,
        )
    except (ConfigError, RunError, DatasetError, ValueError) as exc:
        _fail(str(exc))
    note = describe_dataset_settings(ds, cfg, enabled=not no_dataset_settings)
    if note and not quiet:
        typer.secho(note, fg=typer.colors.CYAN, err=True)
    sinks = [] if quiet else [ProgressSink(f"{cfg.strategy.value} on {ds.name}")]
    try:
        outcome = run(ds, cfg, sinks, log=log)
    except ValueError as exc:
        _fail(str(exc))
    if export:
        write_export(outcome.summary, export)
    if trajectory_tum:
        write_tum(outcome.summary, trajectory_tum)
    _report_skips(ds)
    if metrics_json == "-":
        sys.stdout.write(json.dumps(outcome.metrics, indent=2) + "\n")
    else:
        if metrics_json:
            Path(metrics_json).write_text(json.dumps(outcome.metrics, indent=2), encoding="utf-8")
        if not quiet:
            print_metrics(outcome.metrics, f"{cfg.strategy.value} on {ds.name}")


@app.command("evaluate")
def evaluate_cmd(
    result: Annotated[Path, typer.Argument(help="result export JSON written by run --export")],
    scenario: Annotated[
        str, typer.Option("--scenario", help="the scenario (.mcap or name) it ran on")
    ],
    metrics_json: Annotated[str | None, typer.Option("--metrics-json", help="FILE or -")] = None,
) -> None:
    """Compute the metrics of an exported result against a scenario's ground truth."""
    from bpda_slam.app.run import RunError, summary_from_export
    from bpda_slam.core.pipeline import run_metrics
    from bpda_slam.datasets.registry import DatasetError, open_dataset

    try:
        ds = open_dataset(scenario)
        summary, cfg = summary_from_export(result, ds)
        metrics = run_metrics(ds, summary, cfg)
    except (RunError, DatasetError, ValueError) as exc:
        _fail(str(exc))
    if metrics_json == "-":
        sys.stdout.write(json.dumps(metrics, indent=2) + "\n")
        return
    if metrics_json:
        Path(metrics_json).write_text(json.dumps(metrics, indent=2), encoding="utf-8")
    print_metrics(metrics, f"{result.name} on {ds.name}")


@app.command("inspect")
def inspect_cmd(
    path: Annotated[Path, typer.Argument(help="a run log, a scenario file or a ROS 2 bag")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Summarise a run log (frames, strategy, config, metrics, decisions, bytes per channel), or
    list the topics of a ROS 2 bag, or the contents of a scenario file."""
    from bpda_slam.datasets.ros2 import is_ros2_bag, list_topics

    if not path.exists():
        _fail(f"{path}: no such file or directory")
    if is_ros2_bag(path):
        topics = list_topics(path)
        if as_json:
            typer.echo(
                json.dumps([t._asdict() if hasattr(t, "_asdict") else vars(t) for t in topics])
            )
            return
        typer.echo(f"{path}: ROS 2 bag, {len(topics)} topics")
        for t in topics:
            typer.echo(f"  {t.name:<32} {t.type:<40} {t.count} messages")
        return
    from bpda_slam.datasets.runlog import RunLogError, summarize_log

    try:
        summary = summarize_log(path)
    except RunLogError:
        from bpda_slam.datasets.scenario import ScenarioError, read_scenario

        try:
            ds = read_scenario(path)
        except ScenarioError as exc:
            _fail(str(exc))
        n_det = sum(len(f.detections) for f in ds)
        info = {
            "scenario": str(path),
            "frames": len(ds),
            "detections": n_det,
            "classes": list(ds.class_names),
            "skipped_detections": ds.skipped_detections,
            "ground_truth": ds.ground_truth_landmarks is not None,
            "truncated": ds.extra.get("truncated"),
            "status": ds.extra["status"].as_dict(),
            "noise_calibration": _scenario_calibration(ds),
        }
        typer.echo(json.dumps(info, indent=None if as_json else 2))
        return
    if as_json:
        typer.echo(json.dumps(summary, default=str))
        return
    _print_log_summary(path, summary)


def _scenario_calibration(ds: Dataset) -> dict[str, object]:
    """What the noise calibration (DESIGN.md §2.9) says about a scenario's stated
    covariances, from its re-observation links and tracks alone (a run adds long pairs
    through its associations, so its numbers can differ): the sentence, the scales and the
    NIS of the stated and the calibrated model."""
    from bpda_slam.core.config import Config, apply_overrides
    from bpda_slam.core.estimator import Estimator

    cfg = apply_overrides(Config(), {"calibration.mode": "auto", "calibration.first_pass": True})
    res = Estimator(cfg, ds.class_names, ds.sensor).calibrate(iter(ds))
    d = res.as_dict()
    return {
        k: d[k]
        for k in (
            "summary",
            "rotation_scale",
            "translation_scale",
            "detection_scale",
            "links",
            "track_pairs",
            "nis",
        )
    }


def _print_log_summary(path: Path, s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"[bold]{path}[/bold]: run log")
    status = s.get("status") or {}
    if status:
        style = "green" if status.get("state") == "complete" else "bold yellow"
        con.print(f"  status: [{style}]{status.get('headline')}[/{style}]")
    for key in ("strategy", "dataset", "frames", "created"):
        if key in s and s[key] is not None:
            con.print(f"  {key}: {s[key]}")
    for key in ("decisions", "counts"):
        if isinstance(s.get(key), dict):
            con.print(f"  {key}: " + ", ".join(f"{k} {v}" for k, v in s[key].items()))
    if isinstance(s.get("metrics"), dict):
        print_metrics(s["metrics"], "metrics")
    sizes = s.get("bytes_per_topic") or s.get("channel_bytes") or {}
    if sizes:
        t = Table(title="bytes per channel")
        t.add_column("channel")
        t.add_column("bytes", justify="right")
        for k, v in sorted(sizes.items(), key=lambda kv: -kv[1]):
            t.add_row(k, f"{v:,}")
        con.print(t)
    if isinstance(s.get("config"), dict):
        con.print("  config: " + json.dumps(s["config"]))


@app.command("bench")
def bench_cmd(
    suite: Annotated[
        str | None,
        typer.Option(
            help="quick (minutes), full (hours), or custom (--datasets/--strategies/--seeds)"
        ),
    ] = None,
    out: Annotated[
        Path, typer.Option(help="output folder: report.md, results.json, PNG plots, journal")
    ] = Path("bench-out"),
    jobs: Annotated[int, typer.Option(help="local worker processes")] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(help="address of a running Dask scheduler to send the runs to"),
    ] = None,
    datasets: Annotated[
        str | None, typer.Option(help="custom suite: comma-separated data sets")
    ] = None,
    strategies: Annotated[
        str | None, typer.Option(help="custom suite: comma-separated strategies")
    ] = None,
    seeds: Annotated[str | None, typer.Option(help="custom suite: comma-separated seeds")] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Run a benchmark suite and write OUT/report.md, OUT/results.json and plots.

    Without --suite: the quick suite, or the custom comparison when --datasets, --strategies or
    --seeds is given (defaults of the custom comparison: four simulated data sets, every
    strategy, seeds 1-3). An interrupted suite resumes from OUT/journal.jsonl.
    """
    from bpda_slam.app.bench import (
        ALL_STRATEGIES,
        DEFAULT_DATASETS,
        BenchError,
        custom_suite,
        make_suite,
        run_suite,
    )

    custom_flags = any(x is not None for x in (datasets, strategies, seeds))
    name = suite or ("custom" if custom_flags else "quick")
    try:
        if name == "custom":
            chosen = custom_suite(
                [d for d in (datasets or ",".join(DEFAULT_DATASETS)).split(",") if d],
                [s for s in (strategies or ",".join(ALL_STRATEGIES)).split(",") if s],
                [int(x) for x in (seeds or "1,2,3").split(",") if x],
            )
        elif custom_flags:
            raise BenchError(
                f"--datasets/--strategies/--seeds make a custom suite; drop --suite {name}"
            )
        else:
            chosen = make_suite(name)
        path = run_suite(chosen, out, jobs, scheduler, progress=not quiet)
    except (BenchError, ValueError) as exc:
        _fail(str(exc))
    typer.echo(f"wrote {path}")


@app.command("bench-viewer")
def bench_viewer_cmd(
    log: Annotated[Path, typer.Argument(help="run log .mcap to open")],
    reps: Annotated[
        int, typer.Option(help="first-frame runs (a fresh view process and browser each)")
    ] = 5,
    scrubs: Annotated[int, typer.Option(help="scrubs to random frames (0: skip)")] = 200,
    reruns: Annotated[int, typer.Option(help="tempering re-runs to time (0: skip)")] = 1,
    chromium: Annotated[
        str | None, typer.Option(help="Chromium executable (default: /usr/bin/chromium)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="also write the result as JSON")] = None,
) -> None:
    """Time the viewer on LOG: first frame after `bpda-slam view` in headless Chromium,
    server-side scrub, re-run after a toggle (docs/viewer.md, "Performance")."""
    from bpda_slam.app.bench.viewer import (
        BenchViewerError,
        format_result,
        run_viewer_bench,
        write_result,
    )

    if not log.is_file():
        _fail(f"{log}: no such file")
    try:
        result = run_viewer_bench(
            log, reps=reps, scrubs=scrubs, rerun_reps=reruns, chromium=chromium
        )
    except BenchViewerError as exc:
        _fail(str(exc))
    typer.echo(format_result(result))
    if out is not None:
        write_result(result, out)
        typer.echo(f"wrote {out}")


@app.command("view")
def view_cmd(
    log: Annotated[Path, typer.Argument(help="run log .mcap (bpda-slam run ... --log)")],
    host: Annotated[str, typer.Option(help="address to bind")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="port (the next free one if taken)")] = 8080,
) -> None:
    """Open a run log in the browser viewer (prints the URL)."""
    from bpda_slam.viewer.server import announce, start_server

    if not log.is_file():
        _fail(f"{log}: cannot open: {'is a directory' if log.is_dir() else 'no such file'}")
    _stop_on_sigterm()
    # The server (viser only) starts before the estimator's modules are imported and the log
    # is indexed: a browser opening the URL loads the client meanwhile (docs/viewer.md).
    server = start_server(host, port, f"bpda-slam · {log.name}")
    announce(server, str(log))
    from bpda_slam.viewer.app import serve_log

    try:
        serve_log(log, server=server)
    except ValueError as exc:
        _fail(str(exc))


@app.command("demo")
def demo_cmd(
    dataset: Annotated[str, typer.Option(help="data set to run")] = "sim:office",
    host: Annotated[str, typer.Option(help="address to bind")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="port (the next free one if taken)")] = 8080,
    no_view: Annotated[
        bool, typer.Option("--no-view", help="headless: print metrics only")
    ] = False,
) -> None:
    """The main job on the built-in default: simulate the default world, run BPDA-GMM live in
    the browser viewer (URL printed), then leave the finished run open for scrubbing."""
    if no_view:
        from bpda_slam.app.run import build_config, run
        from bpda_slam.app.sinks import ProgressSink
        from bpda_slam.datasets.registry import open_dataset

        ds = open_dataset(dataset)
        outcome = run(ds, build_config(dataset=ds), [ProgressSink(f"bpda-gmm on {dataset}")])
        print_metrics(outcome.metrics, f"bpda-gmm on {dataset}")
        return
    from bpda_slam.viewer.app import serve_demo

    _stop_on_sigterm()
    handle = serve_demo(dataset, host=host, port=port, block=False)
    try:
        handle.wait_finished()
        if handle.model.metrics:
            print_metrics(handle.model.metrics, f"bpda-gmm on {dataset}")
        typer.echo(f"run finished; still serving {handle.url} (Ctrl+C to stop)")
        handle.wait()
    except KeyboardInterrupt:
        handle.stop()


@app.command("serve")
def serve_cmd(
    host: Annotated[str, typer.Option(help="address to bind (API and viewer)")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="port of the API and the index page")] = 8000,
    logs: Annotated[
        Path, typer.Option(help="logs directory: run logs and scenarios (created if missing)")
    ] = Path("logs"),
    viewer_port: Annotated[int, typer.Option(help="port of the browser viewer")] = 8080,
    max_runs: Annotated[
        int, typer.Option(min=1, help="runs at once; the others wait in a queue")
    ] = 1,
    max_upload_mb: Annotated[
        float, typer.Option(min=0.001, help="largest accepted upload (MiB)")
    ] = 512.0,
    open_latest: Annotated[
        bool, typer.Option(help="show the newest run log in the viewer at start")
    ] = True,
) -> None:
    """Serve the HTTP API (/api, documented at /docs), the index page (/) and the viewer."""
    from bpda_slam.app.service import serve

    serve(
        logs_dir=logs,
        host=host,
        port=port,
        viewer_port=viewer_port,
        max_runs=max_runs,
        max_upload_mb=max_upload_mb,
        open_latest=open_latest,
    )


def main() -> None:
    import warnings

    from bpda_slam.datasets.status import TruncatedWarning

    # The commands report a cut-short input once, from its FileStatus.
    warnings.simplefilter("ignore", TruncatedWarning)
    app()


if __name__ == "__main__":
    main()

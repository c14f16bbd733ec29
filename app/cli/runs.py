"""``run`` (the estimator over a data set) and ``evaluate`` (an export against ground truth)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from .common import (
    ConfigOpt,
    SetOpt,
    StrategyOpt,
    app,
    estimator_config,
    open_data,
    print_metrics,
    report_skips,
)
from .files import fail, one_out, output_path

NOT_WRITTEN = "not written"
ONE_TOPIC = "the bag's one topic of that type"


@app.command("run")
def run_cmd(
    dataset: Annotated[
        str,
        typer.Argument(
            metavar="DATASET",
            help="sim:<preset>[?k=v], a registered name, a scenario .mcap, a run log or a "
            "ROS 2 bag",
        ),
    ],
    strategy: StrategyOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="write the result export (JSON, DESIGN.md §6)",
            show_default=NOT_WRITTEN,
        ),
    ] = None,
    export: Annotated[Path | None, typer.Option("--export", hidden=True)] = None,
    trajectory_tum: Annotated[
        Path | None,
        typer.Option(
            "--trajectory-tum", help="write the trajectory in TUM format", show_default=NOT_WRITTEN
        ),
    ] = None,
    metrics_json: Annotated[
        str | None,
        typer.Option(
            "--metrics-json",
            help="write metrics JSON to FILE or - for stdout",
            show_default=NOT_WRITTEN,
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(help="seed of simulated worlds", show_default="the world's own seed"),
    ] = None,
    ros2: Annotated[
        bool, typer.Option("--ros2", help="read DATASET as a ROS 2 bag", show_default="off")
    ] = False,
    odom_topic: Annotated[
        str | None,
        typer.Option(help="ROS 2: nav_msgs/Odometry topic", show_default=ONE_TOPIC),
    ] = None,
    detections_topic: Annotated[
        str | None,
        typer.Option(help="ROS 2: vision_msgs/Detection3DArray topic", show_default=ONE_TOPIC),
    ] = None,
    classes: Annotated[
        str | None,
        typer.Option(
            help="ROS 2: class names, comma-separated",
            show_default="every class id on the detections topic",
        ),
    ] = None,
    log: Annotated[
        Path | None,
        typer.Option(help="write a run log (MCAP, opens in the viewer)", show_default=NOT_WRITTEN),
    ] = None,
    no_dataset_settings: Annotated[
        bool,
        typer.Option(
            "--no-dataset-settings",
            help="ignore the settings a data set states about its own data (e.g. victoria-park's "
            "odometry units); by default they apply below --config and --set",
            show_default="off",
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
    from bpda_slam.app.run import describe_dataset_settings, run, write_export, write_tum
    from bpda_slam.app.sinks import ProgressSink

    result_out = one_out(out, export, "--export") if (out or export) else None
    for path, what in (
        (result_out, "the result export"),
        (trajectory_tum, "the trajectory"),
        (Path(metrics_json) if metrics_json else None, "the metrics"),
        (log, "the run log"),
    ):
        output_path(path, what)
    ros2_opts = None
    if ros2 or odom_topic or detections_topic or classes:
        ros2_opts = {
            "odom_topic": odom_topic,
            "detections_topic": detections_topic,
            "classes": classes,
        }
    ds = open_data(dataset, seed=seed, ros2=ros2_opts)
    cfg = estimator_config(
        ds, strategy, config, set_, seed=seed, use_dataset_settings=not no_dataset_settings
    )
    note = describe_dataset_settings(ds, cfg, enabled=not no_dataset_settings)
    if note and not quiet:
        typer.secho(note, fg=typer.colors.CYAN, err=True)
    sinks = [] if quiet else [ProgressSink(f"{cfg.strategy.value} on {ds.name}")]
    try:
        outcome = run(ds, cfg, sinks, log=log)
    except ValueError as exc:
        fail(str(exc))
    if result_out:
        write_export(outcome.summary, result_out)
    if trajectory_tum:
        write_tum(outcome.summary, trajectory_tum)
    report_skips(ds)
    if metrics_json == "-":
        sys.stdout.write(json.dumps(outcome.metrics, indent=2) + "\n")
    else:
        if metrics_json:
            Path(metrics_json).write_text(json.dumps(outcome.metrics, indent=2), encoding="utf-8")
        if not quiet:
            print_metrics(outcome.metrics, f"{cfg.strategy.value} on {ds.name}")


@app.command("evaluate")
def evaluate_cmd(
    result: Annotated[
        Path,
        typer.Argument(metavar="RESULT", help="result export JSON written by run --out"),
    ],
    scenario: Annotated[
        str,
        typer.Option("--scenario", help="the scenario (.mcap or name) it ran on"),
    ],
    metrics_json: Annotated[
        str | None,
        typer.Option(
            "--metrics-json",
            help="write metrics JSON to FILE or - for stdout",
            show_default="not written; a table is printed",
        ),
    ] = None,
) -> None:
    """Compute the metrics of an exported result against a scenario's ground truth."""
    from bpda_slam.app.run import RunError, summary_from_export
    from bpda_slam.core.pipeline import run_metrics

    from .files import RESULT_EXPORT, Kind, require

    require(result, RESULT_EXPORT, frozenset({Kind.JSON}))
    output_path(Path(metrics_json) if metrics_json else None, "the metrics")
    ds = open_data(scenario)
    try:
        summary, cfg = summary_from_export(result, ds)
        metrics = run_metrics(ds, summary, cfg)
    except (RunError, ValueError) as exc:
        fail(str(exc))
    if metrics_json == "-":
        sys.stdout.write(json.dumps(metrics, indent=2) + "\n")
        return
    if metrics_json:
        Path(metrics_json).write_text(json.dumps(metrics, indent=2), encoding="utf-8")
    print_metrics(metrics, f"{result.name} on {ds.name}")

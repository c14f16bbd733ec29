"""The typer application every command registers on, the options every estimator command
shares, and the metrics table.

The convention (README, "The command line at a glance"): the data set or file a command acts
on is its positional argument; the file or folder it makes is ``--out``/``-o`` (outputs of
another kind than the command's main one keep their own names: ``--log``,
``--trajectory-tum``, ``--metrics-json``); every command that runs the estimator takes
``--strategy``, ``--config`` and ``--set``; every ``--help`` (or ``-h``) shows each option's
default.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .files import CONFIG_FILE, fail, file_kind, wrong_kind

if TYPE_CHECKING:
    from bpda_slam.core.config import Config
    from bpda_slam.core.types import Dataset

app = typer.Typer(
    help="BPDA-GMM semantic SLAM: Bayesian growing-map data association, run logs and a "
    "browser viewer.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

STRATEGIES = "bpda-gmm | oracle | nn | jcbb | pda-fixed | maxmix-fixed"

StrategyOpt = Annotated[
    str | None,
    typer.Option(
        "--strategy",
        help=STRATEGIES,
        show_default="bpda-gmm, or the strategy of --config",
    ),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="YAML configuration file", show_default="none"),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="override a configuration key, e.g. tempering.enabled=false (repeatable)",
        show_default="none",
    ),
]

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


def stop_on_sigterm() -> None:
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


def check_config_file(config: Path | None) -> None:
    """Exit when ``--config`` names a missing path, a directory or a binary file (the YAML
    reader reports what is wrong inside a text file)."""
    if config is None:
        return
    from .files import Kind

    kind = file_kind(config)
    if kind not in (Kind.TEXT, Kind.JSON):
        fail(wrong_kind(config, CONFIG_FILE, kind))


def estimator_config(
    dataset: Dataset | None,
    strategy: str | None,
    config: Path | None,
    overrides: list[str] | None,
    *,
    seed: int | None = None,
    use_dataset_settings: bool = True,
) -> Config:
    """The resolved configuration of ``--strategy``/``--config``/``--set`` over ``dataset``'s
    own settings (``app.run.build_config``), or exit with the reason."""
    from bpda_slam.app.run import RunError, build_config
    from bpda_slam.core.config import ConfigError

    check_config_file(config)
    try:
        return build_config(
            strategy=strategy,
            config_file=str(config) if config else None,
            overrides=overrides or [],
            seed=seed,
            dataset=dataset,
            use_dataset_settings=use_dataset_settings,
        )
    except (ConfigError, RunError, ValueError) as exc:
        fail(str(exc))


def open_data(spec: str, *, seed: int | None = None, ros2: dict | None = None) -> Dataset:
    """``open_dataset(spec)``, or exit naming ``spec`` and what was expected: a path must be
    a scenario file, a run log or a ROS 2 bag."""
    from bpda_slam.datasets.registry import DatasetError, open_dataset

    from .files import DATA_KINDS, DATA_SET, Kind, looks_like_path, named, require

    is_path = looks_like_path(spec)
    if is_path:
        accepted = DATA_KINDS | {Kind.DIRECTORY} if ros2 is not None else DATA_KINDS
        require(spec, DATA_SET, accepted)
    try:
        return open_dataset(spec, seed=seed, ros2=ros2)
    except (DatasetError, ValueError, OSError) as exc:
        fail(named(spec, exc) if is_path else str(exc))


def report_skips(ds: object) -> None:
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

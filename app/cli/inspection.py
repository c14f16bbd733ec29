"""``inspect``: what a run log, a scenario file or a ROS 2 bag holds, as text or as JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from .common import app, print_metrics
from .files import INSPECTABLE, Kind, fail, named, require

if TYPE_CHECKING:
    from bpda_slam.core.types import Dataset

KINDS = frozenset({Kind.RUN_LOG, Kind.SCENARIO, Kind.ROS2_BAG, Kind.OTHER_MCAP, Kind.MCAP})


@app.command("inspect")
def inspect_cmd(
    path: Annotated[
        Path,
        typer.Argument(metavar="FILE", help="a run log, a scenario file or a ROS 2 bag"),
    ],
    as_json: Annotated[
        bool,
        typer.Option("--json", help="print one JSON object instead of text", show_default="off"),
    ] = False,
) -> None:
    """Summarise a run log (frames, strategy, config, metrics, decisions, bytes per channel),
    the contents of a scenario file (frames, detections, classes, what the noise calibration
    says of its covariances) or the topics of a ROS 2 bag. Every kind prints text, or one
    JSON object with "kind" and "path" with --json."""
    kind = require(path, INSPECTABLE, KINDS)
    if kind is Kind.ROS2_BAG:
        info = _bag_info(path)
        if as_json:
            _echo_json(info)
            return
        typer.echo(f"{path}: ROS 2 bag, {len(info['topics'])} topics")
        for t in info["topics"]:
            typer.echo(f"  {t['name']:<32} {t['type']:<40} {t['count']} messages")
        return
    from bpda_slam.datasets.runlog import RunLogError, summarize_log

    summary = None
    if kind is not Kind.SCENARIO:
        try:
            summary = summarize_log(path)
        except RunLogError as log_error:
            if kind is Kind.RUN_LOG:
                fail(named(path, log_error))
    if summary is None:
        info = _scenario_info(path)
        if as_json:
            _echo_json(info)
        else:
            _print_scenario(path, info)
        return
    if as_json:
        _echo_json({"kind": "run log", "path": str(path), **summary})
        return
    _print_log_summary(path, summary)


def _echo_json(info: dict[str, Any]) -> None:
    """One line of strict JSON (NaN and infinities become null)."""
    typer.echo(json.dumps(_finite(info), default=str, allow_nan=False))


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _bag_info(path: Path) -> dict[str, Any]:
    from bpda_slam.datasets.ros2 import list_topics

    try:
        topics = list_topics(path)
    except ValueError as exc:
        fail(named(path, exc))
    return {
        "kind": "ROS 2 bag",
        "path": str(path),
        "topics": [t._asdict() if hasattr(t, "_asdict") else dict(vars(t)) for t in topics],
    }


def _scenario_info(path: Path) -> dict[str, Any]:
    from bpda_slam.datasets.scenario import ScenarioError, read_scenario

    try:
        ds = read_scenario(path)
    except (ScenarioError, ValueError, OSError) as exc:
        fail(named(path, exc))
    return {
        "kind": "scenario file",
        "path": str(path),
        "scenario": str(path),
        "frames": len(ds),
        "detections": sum(len(f.detections) for f in ds),
        "classes": list(ds.class_names),
        "skipped_detections": ds.skipped_detections,
        "ground_truth": ds.ground_truth_landmarks is not None,
        "truncated": ds.extra.get("truncated"),
        "status": ds.extra["status"].as_dict(),
        "noise_calibration": _scenario_calibration(ds),
    }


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


def _fmt(v: Any) -> str:
    return "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))


def _print_scenario(path: Path, info: dict[str, Any]) -> None:
    from rich.console import Console

    con = Console()
    con.print(f"[bold]{path}[/bold]: scenario file")
    status = info.get("status") or {}
    if status:
        style = "green" if status.get("state") == "complete" else "bold yellow"
        con.print(f"  status: [{style}]{status.get('headline')}[/{style}]")
    con.print(f"  frames: {info['frames']}, detections: {info['detections']}")
    if info["skipped_detections"]:
        con.print(f"  skipped detections: {info['skipped_detections']}")
    con.print(f"  classes ({len(info['classes'])}): " + ", ".join(info["classes"]))
    con.print(f"  ground truth: {'yes' if info['ground_truth'] else 'no'}")
    cal = info["noise_calibration"]
    con.print(f"  noise calibration: {cal['summary']}")
    con.print(
        f"    scales: odometry rotation x{_fmt(cal['rotation_scale'])}, odometry translation "
        f"x{_fmt(cal['translation_scale'])}, detection x{_fmt(cal['detection_scale'])}"
    )
    nis = cal.get("nis") or {}
    if nis:
        con.print(
            "    NIS: "
            + ", ".join(
                f"{k.replace('_', ' ')} {_fmt(nis[k])}"
                for k in (
                    "odometry_stated",
                    "odometry_calibrated",
                    "detection_stated",
                    "detection_calibrated",
                )
                if k in nis
            )
        )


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

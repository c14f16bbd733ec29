"""Commands that list, simulate and convert data sets (no estimator runs here)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import app, open_data
from .files import fail, one_out, output_path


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
        str,
        typer.Argument(
            metavar="PRESET", help="preset name, e.g. aliased or sim:office?landmarks=80"
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="write the scenario .mcap here (required)"),
    ] = None,
    output: Annotated[Path | None, typer.Option("--output", hidden=True)] = None,
    seed: Annotated[
        int | None,
        typer.Option(help="random seed", show_default="seed= of PRESET, else 1"),
    ] = None,
) -> None:
    """Simulate a world and write it as a scenario file (DESIGN.md §6)."""
    from bpda_slam.datasets.scenario import write_scenario

    target = one_out(out, output, "--output")
    output_path(target, "the scenario")
    spec = preset if preset.startswith("sim:") else f"sim:{preset}"
    ds = open_data(spec, seed=seed)
    write_scenario(ds, target)
    n_det = sum(len(f.detections) for f in ds)
    typer.echo(
        f"wrote {target}: {len(ds)} frames, {n_det} detections, {len(ds.class_names)} classes"
    )


@app.command("convert")
def convert_cmd(
    source: Annotated[
        str,
        typer.Argument(
            metavar="SOURCE",
            help="a registered data set (sim:office, victoria-park?odometry=file, rgbd:office), "
            "a scenario .mcap or a ROS 2 bag",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="write the .mcap file here")],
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

    from .files import DATA_KINDS, DATA_SET, looks_like_path, require

    if looks_like_path(source):
        require(source, DATA_SET, DATA_KINDS)
    try:
        report = convert(
            source,
            out,
            odometry_scale=odometry_scale,
            detection_scale=detection_scale,
            fmt=format_,
        )
    except (ConvertError, DatasetError, ValueError, OSError) as exc:
        fail(str(exc))
    typer.echo(report.summary())
    for note in report.notes:
        typer.secho(f"note: {note}", fg=typer.colors.YELLOW, err=True)

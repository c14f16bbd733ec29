"""``bench`` (a benchmark suite) and ``bench-viewer`` (the viewer's timings on one run log).

Neither takes ``--strategy`` or ``--set``: a suite fixes the strategies and settings it
compares (``--strategies`` picks those of a custom comparison), and ``bench-viewer`` times
the viewer's own re-runs of the log's settings.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import app
from .files import RUN_LOG, Kind, fail, output_folder, output_path, require


@app.command("bench")
def bench_cmd(
    suite: Annotated[
        str | None,
        typer.Option(
            help="quick (minutes), full (hours), or custom (--datasets/--strategies/--seeds)",
            show_default="quick, or custom when --datasets/--strategies/--seeds is given",
        ),
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            "-o",
            help="write the output folder: report.md, results.json, PNG plots, journal",
        ),
    ] = Path("bench-out"),
    jobs: Annotated[int, typer.Option(help="local worker processes")] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(
            help="address of a running Dask scheduler to send the runs to",
            show_default="none: local processes",
        ),
    ] = None,
    datasets: Annotated[
        str | None,
        typer.Option(
            help="custom suite: comma-separated data sets",
            show_default="four simulated data sets",
        ),
    ] = None,
    strategies: Annotated[
        str | None,
        typer.Option(help="custom suite: comma-separated strategies", show_default="every one"),
    ] = None,
    seeds: Annotated[
        str | None,
        typer.Option(help="custom suite: comma-separated seeds", show_default="1,2,3"),
    ] = None,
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

    output_folder(out, "the benchmark report")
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
        fail(str(exc))
    typer.echo(f"wrote {path}")


@app.command("bench-viewer")
def bench_viewer_cmd(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="run log .mcap to open")],
    reps: Annotated[
        int, typer.Option(help="first-frame runs (a fresh view process and browser each)")
    ] = 5,
    scrubs: Annotated[int, typer.Option(help="scrubs to random frames (0: skip)")] = 200,
    reruns: Annotated[int, typer.Option(help="tempering re-runs to time (0: skip)")] = 1,
    chromium: Annotated[
        str | None,
        typer.Option(help="Chromium executable", show_default="/usr/bin/chromium"),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", "-o", help="write the result as JSON too", show_default="not written"
        ),
    ] = None,
) -> None:
    """Time the viewer on LOG: first frame after `bpda-slam view` in headless Chromium,
    server-side scrub, re-run after a toggle (docs/viewer.md, "Performance")."""
    from bpda_slam.app.bench.viewer import (
        BenchViewerError,
        format_result,
        run_viewer_bench,
        write_result,
    )

    require(
        log,
        RUN_LOG,
        frozenset({Kind.RUN_LOG, Kind.MCAP}),
        "make one from a scenario file or bag with `bpda-slam run FILE --log LOG.mcap`",
    )
    output_path(out, "the result")
    try:
        result = run_viewer_bench(
            log, reps=reps, scrubs=scrubs, rerun_reps=reruns, chromium=chromium
        )
    except BenchViewerError as exc:
        fail(str(exc))
    typer.echo(format_result(result))
    if out is not None:
        write_result(result, out)
        typer.echo(f"wrote {out}")

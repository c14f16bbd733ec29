"""``view`` (one or two run logs, or a data set file run first), ``demo`` (a live run in the
viewer) and ``serve`` (the HTTP service)."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .common import (
    ConfigOpt,
    SetOpt,
    StrategyOpt,
    app,
    estimator_config,
    open_data,
    print_metrics,
    stop_on_sigterm,
)
from .files import INSPECTABLE, RUN_LOG, Kind, fail, output_folder, require

if TYPE_CHECKING:
    from bpda_slam.core.config import Config
    from bpda_slam.core.types import Dataset

HostOpt = Annotated[str, typer.Option(help="address to bind")]
PortOpt = Annotated[int, typer.Option(help="port (the next free one if taken)")]
VIEWABLE = frozenset({Kind.RUN_LOG, Kind.MCAP, Kind.SCENARIO, Kind.ROS2_BAG, Kind.OTHER_MCAP})
"""A run log opens as it is; a scenario file or a ROS 2 bag is run first (an undecided MCAP
file gets the run-log reader's own words)."""


@app.command("view")
def view_cmd(
    log: Annotated[
        Path,
        typer.Argument(
            metavar="FILE",
            help="run log .mcap (bpda-slam run ... --log), or a scenario file or ROS 2 bag, "
            "which is run first",
        ),
    ],
    other: Annotated[
        Path | None,
        typer.Argument(
            metavar="OTHER",
            help="a second run log of the same inputs: the two runs side by side",
            show_default="none: one run",
        ),
    ] = None,
    strategy: StrategyOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    host: HostOpt = "127.0.0.1",
    port: PortOpt = 8080,
) -> None:
    """Open a run log in the browser viewer (prints the URL), or two run logs of the same
    inputs side by side.

    FILE may be a scenario file or a ROS 2 bag: it is first run with the default settings
    (or --strategy, --config and --set) into a temporary run log, which is removed when the
    viewer stops; `bpda-slam run FILE --log LOG.mcap` keeps one. With --strategy, --config
    or --set, a run log's inputs are run again the same way.
    """
    if other is not None:
        if strategy or config or set_:
            fail("--strategy, --config and --set apply to one FILE; two logs are shown as they ran")
        _view_pair(log, other, host, port)
        return
    kind = require(log, INSPECTABLE, VIEWABLE)
    if kind in (Kind.RUN_LOG, Kind.MCAP) and not (strategy or config or set_):
        _view_log(log, host, port)
        return
    ds = open_data(str(log))
    cfg = estimator_config(ds, strategy, config, set_)
    stop_on_sigterm()  # a SIGTERM during the run, too, removes the temporary log
    tmp = Path(tempfile.mkdtemp(prefix="bpda-view-"))
    try:
        run_log = tmp / f"{log.stem}.{cfg.strategy.value}.mcap"
        what = (
            "a run log: running its inputs" if kind is Kind.RUN_LOG else "not a run log: running it"
        )
        typer.secho(
            f"{log} is {what} with {cfg.strategy.value} into the temporary run log "
            f"{run_log} (removed when the viewer stops; "
            f"`bpda-slam run {log} --log LOG.mcap` keeps one)",
            fg=typer.colors.CYAN,
            err=True,
        )
        _run_into(ds, cfg, run_log)
        _view_log(run_log, host, port)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run_into(ds: Dataset, cfg: Config, run_log: Path) -> None:
    from bpda_slam.app.run import run
    from bpda_slam.app.sinks import ProgressSink

    try:
        run(ds, cfg, [ProgressSink(f"{cfg.strategy.value} on {ds.name}")], log=run_log)
    except ValueError as exc:
        fail(str(exc))


def _view_log(log: Path, host: str, port: int) -> None:
    from bpda_slam.viewer.server import announce, start_server

    stop_on_sigterm()
    # The server (viser only) starts before the estimator's modules are imported and the log
    # is indexed: a browser opening the URL loads the client meanwhile (docs/viewer.md).
    server = start_server(host, port, f"bpda-slam · {log.name}")
    announce(server, str(log))
    from bpda_slam.viewer.app import serve_log

    try:
        serve_log(log, server=server)
    except ValueError as exc:
        fail(str(exc))


def _view_pair(a: Path, b: Path, host: str, port: int) -> None:
    """Both files must be run logs (checked before the server starts); the viewer's
    comparison refuses two logs of different inputs with a ValueError naming them."""
    hint = (
        "two files are compared as run logs; make one from a scenario file or bag with "
        "`bpda-slam run FILE --log LOG.mcap`"
    )
    for path in (a, b):
        require(path, RUN_LOG, frozenset({Kind.RUN_LOG, Kind.MCAP}), hint)
    from bpda_slam.viewer.compare import serve_pair

    stop_on_sigterm()
    try:  # compares the logs before it starts a server and prints the URL
        serve_pair(a, b, host=host, port=port)
    except ValueError as exc:
        fail(str(exc))


@app.command("demo")
def demo_cmd(
    dataset: Annotated[
        str, typer.Argument(metavar="DATASET", help="data set to run")
    ] = "sim:office",
    dataset_opt: Annotated[str | None, typer.Option("--dataset", hidden=True)] = None,
    strategy: StrategyOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    host: HostOpt = "127.0.0.1",
    port: PortOpt = 8080,
    no_view: Annotated[
        bool,
        typer.Option("--no-view", help="headless: print metrics only", show_default="off"),
    ] = False,
) -> None:
    """The main job on the built-in default: simulate the default world, run BPDA-GMM (or
    --strategy) live in the browser viewer (URL printed), then leave the finished run open
    for scrubbing."""
    if dataset_opt is not None:
        if dataset not in ("sim:office", dataset_opt):
            fail(f"DATASET {dataset} and --dataset {dataset_opt} name two data sets: give one")
        dataset = dataset_opt
    chosen = strategy is not None or config is not None or bool(set_)
    if no_view:
        from bpda_slam.app.run import run
        from bpda_slam.app.sinks import ProgressSink

        ds = open_data(dataset)
        cfg = estimator_config(ds, strategy, config, set_)
        title = f"{cfg.strategy.value} on {dataset}"
        _echo_settings(cfg, set_)
        outcome = run(ds, cfg, [ProgressSink(title)])
        print_metrics(outcome.metrics, title)
        return
    # Without a choice the viewer resolves the default configuration itself; with one, the
    # data set is opened here too, for its own settings (build_config) and to fail early.
    cfg = estimator_config(open_data(dataset), strategy, config, set_) if chosen else None
    if cfg is not None:
        _echo_settings(cfg, set_)
    from bpda_slam.viewer.app import serve_demo

    title = f"{cfg.strategy.value if cfg is not None else 'bpda-gmm'} on {dataset}"
    stop_on_sigterm()
    handle = serve_demo(dataset, host=host, port=port, block=False, config=cfg)
    try:
        handle.wait_finished()
        if handle.model.metrics:
            print_metrics(handle.model.metrics, title)
        typer.echo(f"run finished; still serving {handle.url} (Ctrl+C to stop)")
        handle.wait()
    except KeyboardInterrupt:
        handle.stop()


def _echo_settings(cfg: Config, overrides: list[str] | None) -> None:
    """One line on stderr with the strategy and the value each ``--set`` key has in the
    configuration the run uses."""
    from bpda_slam.core.config import override_pairs

    values = []
    for key in override_pairs(list(overrides or [])):
        node: object = cfg.model_dump(mode="json")
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        values.append(f"{key}={json.dumps(node)}")
    typer.secho(
        f"strategy {cfg.strategy.value}" + ("; " + ", ".join(values) if values else ""),
        fg=typer.colors.CYAN,
        err=True,
    )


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

    output_folder(logs, "run logs and scenarios")
    serve(
        logs_dir=logs,
        host=host,
        port=port,
        viewer_port=viewer_port,
        max_runs=max_runs,
        max_upload_mb=max_upload_mb,
        open_latest=open_latest,
    )

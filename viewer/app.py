"""The browser viewer: a viser application over a run model (docs/viewer.md).

Library entry points (the CLI's ``bpda-slam view`` and ``bpda-slam demo`` call them):

- :func:`serve_log` opens a run log (:class:`~bpda_slam.viewer.log_model.LogRun`);
- :func:`serve_demo` simulates a data set, runs the estimator live in a background thread and
  streams every step into the view (:class:`~bpda_slam.viewer.live_model.LiveRun`), then leaves the
  finished run open;
- :func:`serve_model` serves any :class:`~bpda_slam.viewer.views.RunModel`.

Each returns a :class:`ViewerHandle` (``.url``, ``.port``, ``.stop()``). The server binds
``127.0.0.1`` unless told otherwise.

Every browser gets its own :class:`~bpda_slam.viewer.session.ClientSession`; the demo's run
is driven by :func:`~bpda_slam.viewer.live_driver.run_live`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from bpda_slam.core.config import Config, apply_dataset_settings

from .estimator_runs import RerunService, Variant, config_key, resolve_config
from .live_driver import run_live
from .live_model import LiveRun
from .log_model import LogRun
from .panels import metrics_table_html as metrics_table_html
from .panels import pending_text as _pending_text  # noqa: F401 (imported from here)
from .server import announce as announce_url
from .server import server_url, show_notice, start_server
from .session import ClientSession
from .views import DatasetInputs, RunModel

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
READ_DEFER_S = 5.0
"""A long log's first frames are shown at once; the rest is read this long after the log was
opened when no browser has drawn a frame by then (else
:data:`~bpda_slam.viewer.session.READ_AFTER_FIRST_FRAME_S` after the first frame)."""

# ----------------------------------------------------------------------------- app


class ViewerApp:
    """A viser server showing one run (and its live variants) to any number of browsers."""

    session_class: type[ClientSession] = ClientSession
    """What each browser gets (the two-log view of :mod:`.compare` gives its own)."""

    def __init__(
        self,
        model: RunModel,
        *,
        source: str | None = None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        title: str | None = None,
        max_workers: int = 2,
        prewarm: bool = True,
        server: Any = None,
    ) -> None:
        self.model = model
        self.rerun: RerunService | None = None
        if source is not None:
            self.rerun = RerunService(
                source, model, model.inputs, max_workers=max_workers, prewarm=prewarm
            )
            self.base_variant = self.rerun.base
        else:
            cfg = resolve_config(model.config) if model.config else Config().resolved()
            self.base_variant = Variant(
                config_key(cfg), cfg, model, "finished" if model.finished else "running"
            )
            self.base_variant.pinned = True
        label = title or f"bpda-slam · {model.label}"
        if server is None:
            server = start_server(host, port, label)
        else:
            server.gui.set_panel_label(label)
        self.server = server
        self.sessions: dict[int, ClientSession] = {}
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.server.on_client_disconnect(self._disconnect)
        self.server.on_client_connect(self._connect)  # also runs for clients already here

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return server_url(self.server)

    def acquire(self, config: dict[str, Any] | None) -> Variant:
        """The variant for ``config`` (``None``: the base run)."""
        if config is None or self.rerun is None:
            if self.rerun is not None:
                return self.rerun.acquire(self.base_variant.config)
            self.base_variant.subscribers += 1
            return self.base_variant
        return self.rerun.acquire(config)

    def release(self, variant: Variant) -> None:
        if self.rerun is not None:
            self.rerun.release(variant)
        else:
            variant.subscribers = max(0, variant.subscribers - 1)

    def _connect(self, client: Any) -> None:
        session = self.session_class(self, client)
        with self._lock:
            self.sessions[client.client_id] = session

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def wait_for_clients(self, n: int = 1, timeout: float = 30.0) -> list[ClientSession]:
        """Block until ``n`` browsers are connected (tests)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if len(self.sessions) >= n:
                    return list(self.sessions.values())
            time.sleep(0.02)
        raise TimeoutError(f"{n} client(s) did not connect within {timeout} s")

    def stop(self) -> None:
        """Close every session, the re-run workers and the server (idempotent)."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        if self.rerun is not None:
            self.rerun.close()
        self.server.stop()
        close = getattr(self.model, "close", None)
        if callable(close):
            close()

    def wait(self) -> None:
        """Block until :meth:`stop` (or Ctrl+C, which stops the app)."""
        try:
            while not self._stopped.wait(0.5):
                pass
        except KeyboardInterrupt:
            self.stop()


class ViewerHandle:
    """A running viewer: ``url``, ``port``, :meth:`stop`, :meth:`wait`; ``model`` is the run
    shown first (for ``serve_demo``, :meth:`wait_finished` waits for the live run)."""

    def __init__(self, app: ViewerApp, thread: threading.Thread | None = None) -> None:
        self.app = app
        self._thread = thread

    @property
    def url(self) -> str:
        return self.app.url

    @property
    def port(self) -> int:
        return self.app.port

    @property
    def model(self) -> RunModel:
        return self.app.model

    def stop(self) -> None:
        self.app.stop()

    def wait(self) -> None:
        self.app.wait()

    def wait_finished(self, timeout: float | None = None) -> bool:
        """Wait for the live run of :func:`serve_demo` to finish (True if it did)."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return bool(self.app.model.finished)

    def __enter__(self) -> ViewerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_model(
    model: RunModel,
    *,
    source: str | None = None,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    announce: bool = True,
    prewarm: bool = True,
) -> ViewerHandle:
    """Serve any run model; ``source`` (a log path or data set spec) enables re-runs."""
    app = ViewerApp(model, source=source, host=host, port=port, prewarm=prewarm)
    handle = ViewerHandle(app)
    if announce:
        announce_url(app.server, model.label)
    if block:
        handle.wait()
    return handle


def serve_log(
    path: str | Path,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    *,
    announce: bool = True,
    prewarm: bool = True,
    server: Any = None,
) -> ViewerHandle:
    """Open the run log ``path`` in the viewer (``bpda-slam view LOG.mcap``). Raises
    ``RunLogError`` (a ``ValueError``) for a file that is not a run log.

    The server starts first (or is ``server``, from :func:`.server.start_server`) and the URL
    is announced before the log is opened: a browser loads the client while the log is
    indexed (docs/viewer.md, "Performance"). A log that fails to open stops the server."""
    if server is None:
        server = start_server(host, port, f"bpda-slam · {Path(path).name}")
        if announce:
            announce_url(server, str(path))
    notice = show_notice(server, f"opening {Path(path).name}…")
    try:
        model = LogRun(path, defer=READ_DEFER_S)
    except BaseException:
        server.stop()
        raise
    notice.remove()
    app = ViewerApp(model, source=str(path), prewarm=prewarm, server=server)

    def loaded() -> None:  # the whole log is in (LogRun reads it in the background)
        if model.finished and app.base_variant.status == "running":
            app.base_variant.status = "finished"

    model.listeners.append(loaded)
    loaded()
    handle = ViewerHandle(app)
    if block:
        handle.wait()
    return handle


def serve_demo(
    dataset: str = "sim:office",
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    *,
    config: Config | None = None,
    announce: bool = True,
    prewarm: bool = True,
) -> ViewerHandle:
    """Simulate ``dataset``, run the estimator live and stream every step into the viewer
    (``bpda-slam demo``); the finished run stays open for scrubbing and re-runs."""
    from bpda_slam.datasets.base import dataset_settings
    from bpda_slam.datasets.registry import open_dataset

    ds = open_dataset(dataset)
    cfg = (
        config
        if config is not None
        else apply_dataset_settings(Config(), dataset_settings(ds))  # docs/datasets.md
    )
    model = LiveRun(f"{cfg.strategy.value} on {ds.name}", DatasetInputs(ds))
    model.start(cfg.resolved(), len(ds), ds.class_names)
    app = ViewerApp(model, source=dataset, host=host, port=port, prewarm=prewarm)
    thread = threading.Thread(
        target=run_live, args=(ds, cfg, model, app), name="bpda-demo-run", daemon=True
    )
    handle = ViewerHandle(app, thread)
    if announce:
        announce_url(app.server, f"live run on {dataset}")
    thread.start()
    if block:
        handle.wait()
    return handle

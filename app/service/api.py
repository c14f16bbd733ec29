"""``bpda-slam serve``: an HTTP API over run logs and runs, an index page, and the browser viewer
beside it (the reference is ``docs/service.md``, the interactive one ``/docs``).

Everything is under ``/api`` and documented by the generated OpenAPI (``/openapi.json``):

- ``GET /api/health``, ``GET /api/datasets``, ``GET /api/strategies``;
- ``GET /api/logs``, ``POST /api/logs`` (upload), ``GET /api/logs/{name}``,
  ``GET /api/logs/{name}/frames/{frame}``, ``GET /api/logs/{name}/associations``,
  ``GET /api/logs/{name}/download``, ``POST /api/logs/{name}/open`` (show it in the viewer);
- ``POST /api/runs``, ``GET /api/runs``, ``GET /api/runs/{id}``, ``DELETE /api/runs/{id}``;
- ``GET /api/viewer``, ``POST /api/viewer/pair`` (two logs of the same inputs side by side).

The pieces are library objects of their own: :class:`~bpda_slam.app.service.logs.LogStore`
(the logs directory), :class:`~bpda_slam.app.service.runs.RunManager` (worker processes) and
:class:`~bpda_slam.app.service.viewer.ViewerManager` (the viewer process); this module only
maps HTTP onto them (bodies in :mod:`.models`, settings in :mod:`.settings`, connection
limits in :mod:`.protocol`). Errors are ``{"detail": "<what is wrong>"}`` with a 4xx status
(pydantic's 422 list for a malformed body).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, Final

from fastapi import APIRouter, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from .logs import (
    NAME_RULE,
    InvalidLogName,
    InvalidUpload,
    LogStore,
    LogStoreError,
    UploadTooLarge,
    validate_name,
)
from .models import (
    AssociationPage,
    DatasetOut,
    FrameStateOut,
    Health,
    LogDetail,
    LogInfo,
    PairRequest,
    RunRequest,
    RunStatus,
    ViewerStatus,
)
from .protocol import GuardedH11Protocol, guarded_protocol
from .runs import RunFinished, RunManager, RunNotFound, recover_stale_runs
from .settings import DEFAULT_MAX_UPLOAD_MB, ConnectionLimits, ServiceSettings
from .viewer import ViewerManager, ViewerStartError

STATIC: Final = Path(__file__).resolve().parent / "static"
MULTIPART_SLACK: Final = 64 * 1024
"""Bytes of multipart framing allowed beyond the upload limit."""
MAX_PAGE: Final = 1000
CLOSE: Final = {"Connection": "close"}
"""Headers of an answer given before the request body was read to its end: the connection is
closed after it (see :class:`GuardedH11Protocol`)."""


# ----------------------------------------------------------------------------- the service


class Service:
    """The log store, the run manager and the viewer manager of one server."""

    def __init__(self, settings: ServiceSettings) -> None:
        self.settings = settings
        self.store = LogStore(settings.logs_dir, settings.max_upload_bytes)
        self.runs = RunManager(self.store, settings.max_runs)
        self.viewer = ViewerManager(settings.viewer_host or settings.host, settings.viewer_port)

    def start(self) -> None:
        recovered = recover_stale_runs(self.store)
        if recovered:
            print(
                "bpda-slam serve: recovered the cut-short logs of runs an earlier server left: "
                + ", ".join(recovered)
            )
        self.store.remove_stale_parts()
        if self.settings.open_latest:
            threading.Thread(target=self._open_latest, name="bpda-open-latest", daemon=True).start()

    def _open_latest(self) -> None:
        logs = [i for i in self.store.listing() if i["kind"] == "runlog" and i["frames"]]
        if logs:
            with contextlib.suppress(LogStoreError, ViewerStartError, OSError):
                self.viewer.open(self.store.path(logs[0]["name"]), logs[0]["name"])

    def stop(self) -> None:
        self.runs.shutdown()
        self.viewer.stop()
        self.store.close()

    # -- validation of POST /api/runs --------------------------------------------------------

    def resolve_dataset(self, spec: str) -> str:
        """What the worker opens for ``spec``: the path of a log in the logs directory, or a
        registered data set spec (checked here, parameters of simulated worlds included).
        Never an arbitrary path. Raises ``HTTPException(422)`` naming what is unknown."""
        from bpda_slam.datasets.registry import list_datasets, parse_spec

        if spec.endswith(".mcap") or any(c in spec for c in "/\\") or spec.startswith("."):
            try:
                info = self.store.info(validate_name(spec))
            except InvalidLogName:
                raise _unprocessable(
                    f"unknown dataset {spec!r}: not a data set spec, and not a log name "
                    f"({NAME_RULE})"
                ) from None
            except LogStoreError:
                raise _unprocessable(f"unknown dataset {spec!r}: no log of that name") from None
            if info["kind"] == "invalid":
                raise _unprocessable(f"dataset {spec!r} is not readable: {info['error']}")
            return str(self.store.path(spec))
        family, name, params = parse_spec(spec)
        base = spec.split("?", 1)[0]
        infos = list_datasets()
        known = {i.name for i in infos}
        if base not in known and not (family == "sim" and name == ""):
            names = ", ".join(sorted(known))
            raise _unprocessable(
                f"unknown dataset {spec!r} (data sets: {names}; or the name of a log)"
            )
        if family == "sim":
            from bpda_slam.datasets.registry import DatasetError
            from bpda_slam.datasets.sim.presets import parse_params

            try:
                parse_params(name, params)
            except DatasetError as exc:
                raise _unprocessable(f"dataset {spec!r}: {exc}") from None
        return spec

    def check_config(self, strategy: str, overrides: dict[str, Any]) -> None:
        """Build the run's configuration as the worker will; 422 naming the bad strategy,
        key or value."""
        from bpda_slam.app.run import RunError, build_config
        from bpda_slam.core.config import ConfigError

        try:
            build_config(strategy=strategy, overrides=overrides)
        except (ConfigError, RunError) as exc:
            raise _unprocessable(str(exc)) from None


def _unprocessable(message: str) -> HTTPException:
    return HTTPException(status_code=422, detail=message)


def _http(exc: LogStoreError, close: bool = False) -> HTTPException:
    """The HTTP error of ``exc``; ``close``: the request body has not been read to its end,
    so the connection is closed after the answer (:data:`CLOSE`)."""
    return HTTPException(status_code=exc.status, detail=str(exc), headers=CLOSE if close else None)


def _viewer_status(
    service: Service, request: Request, status: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The viewer's status (``status``, else the current one) with its URL for ``request``."""
    status = service.viewer.status() if status is None else dict(status)
    if status["port"] is not None:
        host = request.url.hostname or "127.0.0.1"
        status["url"] = f"{request.url.scheme}://{host}:{status['port']}/"
    return status


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bpda-slam")
    except PackageNotFoundError:
        return "unknown"


class _BodyTooLarge(Exception):
    pass


class _LimitedBody:
    """An ASGI ``receive`` that raises :class:`_BodyTooLarge` past ``limit`` body bytes and
    remembers whether the body has been read to its end."""

    def __init__(self, receive: Callable[[], Awaitable[dict[str, Any]]], limit: int) -> None:
        self._receive = receive
        self.limit = limit
        self.seen = 0
        self.ended = False

    async def receive(self) -> dict[str, Any]:
        message = await self._receive()
        if message.get("type") == "http.request":
            self.seen += len(message.get("body", b""))
            self.ended = not message.get("more_body", False)
            if self.seen > self.limit:
                raise _BodyTooLarge
        else:
            self.ended = True
        return message


UPLOAD_DOC: Final[dict[str, Any]] = {
    "requestBody": {
        "required": True,
        "description": "the file, as multipart/form-data (field `file`, optional field `name`) "
        "or as the raw body (application/octet-stream, name in `?name=`)",
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "name": {"type": "string"},
                    },
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}

LogName = Annotated[str, PathParam(description=f"the log's file name; {NAME_RULE}")]


def create_app(settings: ServiceSettings) -> FastAPI:
    """The FastAPI application of ``bpda-slam serve``."""
    service = Service(settings)

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        service.start()
        try:
            yield
        finally:
            await run_in_threadpool(service.stop)

    app = FastAPI(
        title="bpda-slam",
        version=_version(),
        description="Runs and run logs of BPDA-GMM semantic SLAM over HTTP (docs/service.md).",
        lifespan=lifespan,
    )
    app.state.service = service
    api = APIRouter(prefix="/api")

    @api.get("/health", response_model=Health, tags=["service"])
    def health(request: Request) -> dict[str, Any]:
        """Liveness: the server answers, with counts of logs and runs and the viewer's state."""
        return {
            "status": "ok",
            "version": _version(),
            "logs": len(service.store.names()),
            "runs": service.runs.counts(),
            "max_runs": settings.max_runs,
            "viewer": _viewer_status(service, request),
            "frame_cache": service.store.cache_stats(),
        }

    @api.get("/datasets", response_model=list[DatasetOut], tags=["runs"])
    def datasets() -> list[dict[str, Any]]:
        """Every registered data set (``bpda-slam datasets``); simulated worlds take parameters,
        e.g. ``sim:office?frames=150&seed=2`` (docs/simulation.md)."""
        from bpda_slam.datasets.registry import list_datasets

        return [
            {"name": i.name, "description": i.description, "has_ground_truth": i.has_ground_truth}
            for i in list_datasets()
        ]

    @api.get("/strategies", response_model=list[str], tags=["runs"])
    def strategies() -> list[str]:
        """The association strategies (DESIGN.md §4)."""
        from bpda_slam.core.config import Strategy

        return [s.value for s in Strategy]

    # -- logs ------------------------------------------------------------------------------

    @api.get("/logs", response_model=list[LogInfo], tags=["logs"])
    def list_logs() -> list[dict[str, Any]]:
        """Every log and scenario in the logs directory, newest first."""
        return service.store.listing()

    @api.post(
        "/logs",
        status_code=201,
        response_model=LogInfo,
        tags=["logs"],
        openapi_extra=UPLOAD_DOC,
        responses={
            409: {"description": "a log of that name exists (never overwritten)"},
            413: {"description": "larger than the upload limit"},
            422: {"description": "not a run log nor a scenario, or a bad name"},
        },
    )
    async def upload_log(
        request: Request,
        name: Annotated[
            str | None, Query(description="the log's name (default: the uploaded file's name)")
        ] = None,
    ) -> dict[str, Any]:
        """Upload a run log or a scenario file. It is received into a hidden file, checked
        (it must open as a run log or a scenario with at least one frame) and only then given
        its name, which must not exist yet."""
        store = service.store
        limit = store.max_upload_bytes
        multipart = request.headers.get("content-type", "").startswith("multipart/form-data")
        slack = MULTIPART_SLACK if multipart else 0
        too_large = UploadTooLarge(f"the upload is larger than the limit of {limit} bytes")
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit + slack:
            raise _http(too_large, close=True)  # at once, without reading the body
        body = _LimitedBody(request.receive, limit + slack)
        if name is not None:
            try:
                _check_new_name(store, name)
            except HTTPException as exc:
                raise HTTPException(exc.status_code, exc.detail, headers=CLOSE) from None
        fd, part = store.new_part(".upload-")
        try:
            try:
                written, filename, form_name = await _receive_upload(
                    request, body, fd, limit, multipart
                )
            except _BodyTooLarge:
                raise _http(too_large, close=True) from None
            except ClientDisconnect:  # gone, or dropped for sending too slowly: no answer
                return Response(status_code=408)  # type: ignore[return-value]
            os.fsync(fd)
            os.close(fd)
            fd = -1
            target = name or form_name or filename
            if not target:
                raise _unprocessable(
                    "name the log: ?name=NAME.mcap, a form field 'name', or the file's name"
                )
            _check_new_name(store, target)
            if written == 0:
                raise _http(InvalidUpload(f"{target}: the upload is empty"))
            try:
                await run_in_threadpool(store.validate_file, part, target)
                store.publish(part, target)
            except LogStoreError as exc:
                raise _http(exc) from None
            return store.info(target)
        finally:
            if fd >= 0:
                os.close(fd)
            with contextlib.suppress(OSError):
                part.unlink()

    @api.get(
        "/logs/{name}",
        response_model=LogDetail,
        tags=["logs"],
        responses={404: {"description": "no such log"}, 422: {"description": "invalid name"}},
    )
    def get_log(name: LogName) -> dict[str, Any]:
        """One log's summary (what ``bpda-slam inspect`` shows) and its configuration."""
        try:
            return service.store.detail(name)
        except LogStoreError as exc:
            raise _http(exc) from None

    @api.get(
        "/logs/{name}/frames/{frame}",
        response_model=FrameStateOut,
        response_model_exclude_none=False,
        tags=["logs"],
        responses={
            404: {"description": "no such log or frame"},
            409: {"description": "the file is a scenario, not a run log"},
        },
    )
    def get_frame(
        name: LogName,
        frame: Annotated[int, PathParam(ge=0, description="frame index")],
        trajectory: Annotated[
            bool, Query(description="include the trajectory up to this frame")
        ] = True,
    ) -> Response:
        """What the estimator held at ``frame``: pose, trajectory so far, landmarks (tentative
        ones too), the frame's detections and their association records (DESIGN.md §2.8)."""
        try:
            body = service.store.frame_json(name, frame, trajectory)
        except LogStoreError as exc:
            raise _http(exc) from None
        return Response(content=body, media_type="application/json")

    @api.get(
        "/logs/{name}/associations",
        response_model=AssociationPage,
        tags=["logs"],
        responses={404: {"description": "no such log"}, 409: {"description": "not a run log"}},
    )
    def get_associations(
        name: LogName,
        ambiguous: Annotated[bool, Query(description="only ambiguous decisions")] = False,
        limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 100,
        offset: Annotated[int, Query(ge=0)] = 0,
    ) -> dict[str, Any]:
        """A page of the log's association records in frame order."""
        try:
            return service.store.associations(name, ambiguous, limit, offset)
        except LogStoreError as exc:
            raise _http(exc) from None

    @api.get(
        "/logs/{name}/download",
        tags=["logs"],
        response_class=FileResponse,
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    def download_log(name: LogName) -> FileResponse:
        """The log file itself (MCAP; opens in Foxglove)."""
        try:
            path = service.store.path(name)
        except LogStoreError as exc:
            raise _http(exc) from None
        return FileResponse(path, media_type="application/octet-stream", filename=name)

    @api.post(
        "/logs/{name}/open",
        response_model=ViewerStatus,
        tags=["viewer"],
        responses={409: {"description": "not a run log"}, 503: {"description": "viewer failed"}},
    )
    def open_log_in_viewer(name: LogName, request: Request) -> dict[str, Any]:
        """Show the run log in the browser viewer (replacing the log shown before); answers
        once the viewer serves it, with its address."""
        try:
            path = service.store.require_runlog(name)
            service.viewer.open(path, name)
        except LogStoreError as exc:
            raise _http(exc) from None
        except ViewerStartError as exc:
            raise HTTPException(status_code=503, detail=str(exc)) from None
        return _viewer_status(service, request)

    @api.post(
        "/viewer/pair",
        response_model=ViewerStatus,
        tags=["viewer"],
        responses={
            409: {"description": "not a run log, or the two are not runs of the same inputs"},
            503: {"description": "viewer failed"},
        },
    )
    def open_pair_in_viewer(body: PairRequest, request: Request) -> dict[str, Any]:
        """Show two run logs of the same inputs side by side in the viewer (docs/viewer.md
        "Two runs side by side"): ``a``'s map with ``b`` as the ghost, both metrics and the
        detections they associated differently. Refused (409, with the reason) when their
        inputs differ; the log shown before stays then."""
        from bpda_slam.viewer.compare_inputs import PairError, check_same_inputs, input_identity

        try:
            pa = service.store.require_runlog(body.a)
            pb = service.store.require_runlog(body.b)
            check_same_inputs(input_identity(pa), input_identity(pb))
            status = service.viewer.open(pa, body.a, (pb, body.b))
        except LogStoreError as exc:
            raise _http(exc) from None
        except PairError as exc:  # name the logs, not where the server keeps them
            text = str(exc).replace(str(pa), repr(body.a)).replace(str(pb), repr(body.b))
            raise HTTPException(status_code=409, detail=text) from None
        except ViewerStartError as exc:
            raise HTTPException(status_code=503, detail=str(exc)) from None
        return _viewer_status(service, request, status)

    @api.get("/viewer", response_model=ViewerStatus, tags=["viewer"])
    def viewer_status(request: Request) -> dict[str, Any]:
        """Which log the viewer shows, and where."""
        return _viewer_status(service, request)

    # -- runs ------------------------------------------------------------------------------

    @api.post(
        "/runs",
        status_code=202,
        response_model=RunStatus,
        tags=["runs"],
        responses={422: {"description": "unknown dataset, strategy or override key"}},
    )
    def start_run(body: RunRequest) -> dict[str, Any]:
        """Start a run in a worker process (queued while ``max_runs`` are running). It writes
        a run log into the logs directory, listed under ``log`` once the run is done."""
        source = service.resolve_dataset(body.dataset)
        service.check_config(body.strategy, body.overrides)
        job = service.runs.submit(body.dataset, source, body.strategy, body.overrides)
        return service.runs.get(job.id)

    @api.get("/runs", response_model=list[RunStatus], tags=["runs"])
    def list_runs() -> list[dict[str, Any]]:
        """Every run this server has started, newest first (runs are not kept across
        restarts; their logs are)."""
        return service.runs.list()

    @api.get(
        "/runs/{run_id}",
        response_model=RunStatus,
        tags=["runs"],
        responses={404: {"description": "no such run"}},
    )
    def get_run(run_id: str) -> dict[str, Any]:
        """A run's state, progress (frames done of total), metrics when done, error when it
        failed."""
        try:
            return service.runs.get(run_id)
        except RunNotFound as exc:
            raise HTTPException(status_code=404, detail=str(exc)) from None

    @api.delete(
        "/runs/{run_id}",
        response_model=RunStatus,
        tags=["runs"],
        responses={
            404: {"description": "no such run"},
            409: {"description": "the run has already finished"},
        },
    )
    def cancel_run(run_id: str) -> dict[str, Any]:
        """Cancel a run: a queued one at once; a running one stops before its next frame
        (``cancel_requested`` is true until its state is ``cancelled``)."""
        try:
            return service.runs.cancel(run_id)
        except RunNotFound as exc:
            raise HTTPException(status_code=404, detail=str(exc)) from None
        except RunFinished as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None

    app.include_router(api)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


def _check_new_name(store: LogStore, name: str) -> None:
    try:
        validate_name(name)
    except InvalidLogName as exc:
        raise _http(exc) from None
    if store.exists(name) or (store.root / name).is_symlink():
        raise HTTPException(status_code=409, detail=f"a log named {name!r} already exists")


async def _receive_upload(
    request: Request, body: _LimitedBody, fd: int, limit: int, multipart: bool
) -> tuple[int, str | None, str | None]:
    """Write the uploaded file into ``fd``; ``(bytes, file name, form field name)``."""
    receive = body.receive
    written = 0
    if not multipart:
        async for chunk in Request(request.scope, receive).stream():
            written += len(chunk)
            if written > limit:
                raise _BodyTooLarge
            os.write(fd, chunk)
        return written, None, None
    form = await Request(request.scope, receive).form(max_files=1, max_fields=10)
    try:
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise _unprocessable("the multipart body has no file field 'file'")
        while chunk := await upload.read(1 << 20):
            written += len(chunk)
            if written > limit:
                raise _BodyTooLarge
            os.write(fd, chunk)
        field = form.get("name")
        filename = Path(upload.filename).name if upload.filename else None
        return written, filename, field if isinstance(field, str) and field else None
    finally:
        await form.close()


def serve(
    *,
    logs_dir: str | os.PathLike[str],
    host: str = "127.0.0.1",
    port: int = 8000,
    viewer_port: int = 8080,
    max_runs: int = 1,
    max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
    open_latest: bool = True,
    limits: ConnectionLimits | None = None,
) -> None:
    """Run the service with uvicorn until interrupted (``bpda-slam serve``). ``limits``
    default to :meth:`ConnectionLimits.from_env`: the defaults, or ``BPDA_SLAM_*``
    variables of the environment."""
    import uvicorn

    limits = ConnectionLimits.from_env() if limits is None else limits
    settings = ServiceSettings(
        logs_dir=Path(logs_dir),
        host=host,
        port=port,
        viewer_port=viewer_port,
        max_runs=max_runs,
        max_upload_bytes=int(max_upload_mb * 1024 * 1024),
        open_latest=open_latest,
        limits=limits,
    )
    app = create_app(settings)
    print(
        f"bpda-slam service: http://{host}:{port}/ (API docs /docs; logs in "
        f"{app.state.service.store.root}; viewer port {viewer_port}; at most {max_runs} run(s) "
        "at once)",
        flush=True,
    )
    with _sigterm_as_interrupt():
        uvicorn.run(
            app,
            host=host,
            port=port,
            log_level="info",
            timeout_graceful_shutdown=5,
            timeout_keep_alive=limits.keep_alive_s,  # type: ignore[arg-type]
            http=guarded_protocol(limits),
        )


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Let SIGTERM (``kill``, ``docker stop``) end the server like Ctrl+C and return
    normally. uvicorn shuts down gracefully on either signal, then raises it again with the
    handler that was there before; left at its default, SIGTERM would then kill the process
    before its exit handlers run, and what they clean up (the named semaphores of the run
    workers' stop flags, ...) would be left behind."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        yield
    except KeyboardInterrupt:
        pass  # the graceful shutdown has run: stopping is what was asked
    finally:
        signal.signal(signal.SIGTERM, previous)


__all__ = [
    "ConnectionLimits",
    "GuardedH11Protocol",
    "Service",
    "ServiceSettings",
    "create_app",
    "guarded_protocol",
    "serve",
]

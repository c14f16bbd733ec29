"""``bpda-slam serve`` (``docs/service.md``): the HTTP API, the index page and the browser viewer
beside it.

The modules: :mod:`.settings` (what the server is started with), :mod:`.logs` (the logs
directory and a log's frames as JSON), :mod:`.runs` (runs in worker processes),
:mod:`.viewer` (the viewer process), :mod:`.models` (the API's bodies), :mod:`.protocol`
(per-connection time limits) and :mod:`.api` (the FastAPI application and :func:`serve`).

The names below are re-exported from those modules when first used, not when the package is
imported: the viewer process runs ``python -m bpda_slam.app.service.viewer``, which imports
this package first and must not pay for importing FastAPI and uvicorn.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .api import Service, create_app, serve
    from .logs import LogStore, LogStoreError
    from .models import FrameStateOut, RunRequest, RunStatus
    from .protocol import GuardedH11Protocol, guarded_protocol
    from .runs import RunManager
    from .settings import ConnectionLimits, ServiceSettings, SettingsError
    from .viewer import ViewerManager

_HOME: dict[str, str] = {
    "ConnectionLimits": "settings",
    "FrameStateOut": "models",
    "GuardedH11Protocol": "protocol",
    "LogStore": "logs",
    "LogStoreError": "logs",
    "RunManager": "runs",
    "RunRequest": "models",
    "RunStatus": "models",
    "Service": "api",
    "ServiceSettings": "settings",
    "SettingsError": "settings",
    "ViewerManager": "viewer",
    "create_app": "api",
    "guarded_protocol": "protocol",
    "serve": "api",
}

__all__ = [
    "ConnectionLimits",
    "FrameStateOut",
    "GuardedH11Protocol",
    "LogStore",
    "LogStoreError",
    "RunManager",
    "RunRequest",
    "RunStatus",
    "Service",
    "ServiceSettings",
    "SettingsError",
    "ViewerManager",
    "create_app",
    "guarded_protocol",
    "serve",
]


def __getattr__(name: str) -> Any:
    module = _HOME.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f".{module}", __name__), name)


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOME})

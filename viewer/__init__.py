"""The browser viewer (docs/viewer.md): a viser application over run logs and live runs.

``serve_log(path)`` opens a run log, ``serve_demo("sim:office")`` runs the estimator live and
streams it in; both return a handle with ``.url``, ``.port`` and ``.stop()``. The names are
imported lazily, so ``import bpda_slam.viewer`` does not import viser.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "LiveRun",
    "LogRun",
    "ViewerApp",
    "ViewerHandle",
    "serve_demo",
    "serve_log",
    "serve_model",
]

_HOME = {
    "LiveRun": "model",
    "LogRun": "model",
    "ViewerApp": "app",
    "ViewerHandle": "app",
    "serve_demo": "app",
    "serve_log": "app",
    "serve_model": "app",
}


def __getattr__(name: str) -> Any:
    if name in _HOME:
        from importlib import import_module

        return getattr(import_module(f"{__name__}.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

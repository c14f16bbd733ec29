"""The live run of ``bpda-slam demo`` (docs/viewer.md): the estimator over a data set with
the viewer's :class:`~bpda_slam.viewer.live_model.LiveRun` as its sink, then the run's metrics
(DESIGN.md §5), the app's base variant marked finished or failed.
"""

from __future__ import annotations

import time
import traceback
from typing import TYPE_CHECKING, Any

from bpda_slam.core.config import Config

from .live_model import LiveRun

if TYPE_CHECKING:
    from .app import ViewerApp


def run_live(ds: Any, cfg: Config, model: LiveRun, app: ViewerApp) -> None:
    """The demo's run: the pipeline with the live model as its sink, then the metrics."""
    from bpda_slam.core.pipeline import PipelineCancelled, run_estimator

    try:
        outcome = run_estimator(ds, cfg, [model], should_stop=app._stopped.is_set)
        model.set_metrics(outcome.metrics)
        app.base_variant.status = "finished"
        app.base_variant.done_at = time.perf_counter()
    except PipelineCancelled:
        model.fail("stopped")
    except Exception as exc:
        model.fail(f"{type(exc).__name__}: {exc}")
        app.base_variant.status = "failed"
        traceback.print_exc()

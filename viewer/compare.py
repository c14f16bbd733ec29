"""Two run logs of the same inputs in one viewer (``bpda-slam view A.mcap B.mcap``;
docs/viewer.md "Two runs side by side").

:func:`serve_pair` checks that the two logs are runs of the same inputs
(:mod:`.compare_inputs`: the same classes, frames, odometry and detections, read from the
logs' scenario channels), compares them (:mod:`.compare_build`: the landmark correspondence
and the detections associated differently, :mod:`.compare_diff`) and serves the pair:
run A is the shown run (its map, timeline, inspector), run B is drawn as the ghost at the
same frame, and every browser gets a :class:`~bpda_slam.viewer.compare_panel.PairSession`
with the Compare folder (both runs' metrics and their difference, the disagreement list,
both inspectors side by side). Re-runs are off in this view.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .app import DEFAULT_HOST, DEFAULT_PORT, READ_DEFER_S, ViewerApp, ViewerHandle
from .compare_build import Comparison, build_comparison
from .compare_diff import Correspondence, Disagreement, SortBy, correspondence, disagreeing
from .compare_inputs import InputIdentity, PairError, check_same_inputs, input_identity
from .compare_panel import PairSession
from .estimator_runs import Variant, config_key, resolve_config
from .log_model import LogRun
from .server import announce as announce_url
from .server import show_notice, start_server


class PairApp(ViewerApp):
    """A viewer of two runs of the same inputs: ``model`` (run A) is shown, ``model_b`` is
    the ghost of every session (:attr:`ghost_variant`); ``comparison`` is what differs."""

    session_class = PairSession

    def __init__(
        self, model: LogRun, model_b: LogRun, comparison: Comparison, *, server: Any
    ) -> None:
        self.model_b = model_b
        self.comparison = comparison
        cfg = resolve_config(model_b.config)
        self.ghost_variant = Variant(
            config_key(cfg), cfg, model_b, "finished" if model_b.finished else "running"
        )
        self.ghost_variant.pinned = True
        super().__init__(
            model,
            source=None,
            title=f"bpda-slam · {comparison.path_a.name} vs {comparison.path_b.name}",
            server=server,
        )

    def stop(self) -> None:
        stopped = self._stopped.is_set()
        super().stop()
        if not stopped:
            self.model_b.close()


def serve_pair(
    path_a: str | Path,
    path_b: str | Path,
    *,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    announce: bool = True,
    server: Any = None,
) -> ViewerHandle:
    """Open run logs ``path_a`` and ``path_b`` side by side (``bpda-slam view A.mcap
    B.mcap``): A's map with B as the ghost, one timeline, the metrics of both and the
    detections they associated differently.

    The two logs are compared first, so a pair that is refused never gets a server or a URL;
    then the server starts (or ``server``, from :func:`.server.start_server`, shows a notice
    while the comparison runs) and the URL is announced before the logs are indexed. Raises
    :class:`PairError` (a ``ValueError``) naming both files when they are not runs of the same
    inputs, or ``RunLogError`` (a ``ValueError``) for a file that is not a run log; a given
    ``server`` is stopped then."""
    pa, pb = Path(path_a), Path(path_b)
    comparison = None
    if server is None:
        comparison = build_comparison(pa, pb)
        server = start_server(host, port, f"bpda-slam · {pa.name} vs {pb.name}")
        if announce:
            announce_url(server, f"{pa} vs {pb}")
    notice = show_notice(server, f"comparing {pa.name} and {pb.name}…")
    model_a = model_b = None
    try:
        if comparison is None:
            comparison = build_comparison(pa, pb)
        model_a = LogRun(pa, defer=READ_DEFER_S)
        model_b = LogRun(pb, defer=READ_DEFER_S)
    except BaseException:
        for m in (model_a, model_b):
            if m is not None:
                m.close()
        server.stop()
        raise
    notice.remove()
    app = PairApp(model_a, model_b, comparison, server=server)

    def loaded() -> None:  # the whole logs are in (LogRun reads them in the background)
        for m, v in ((model_a, app.base_variant), (model_b, app.ghost_variant)):
            if m.finished and v.status == "running":
                v.status = "finished"

    model_a.listeners.append(loaded)
    model_b.listeners.append(loaded)
    loaded()
    handle = ViewerHandle(app)
    if block:
        handle.wait()
    return handle


__all__ = [
    "Comparison",
    "Correspondence",
    "Disagreement",
    "InputIdentity",
    "PairApp",
    "PairError",
    "SortBy",
    "build_comparison",
    "check_same_inputs",
    "correspondence",
    "disagreeing",
    "input_identity",
    "serve_pair",
]

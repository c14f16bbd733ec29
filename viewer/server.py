"""The viewer's HTTP/websocket server, started before anything heavy (docs/viewer.md).

``bpda-slam view LOG`` spends its first second importing the estimator's modules and
opening the log (its first frames; ``LogRun`` reads the rest later); a browser spends its
first seconds loading and starting viser's client bundle. :func:`start_server` imports only
viser and starts the server, so the URL is printed (and a browser can load the client) while
the log is still being opened: the two overlap instead of adding up. Clients that connect
before the run is ready see a one-line notice (:func:`show_notice`);
:class:`~bpda_slam.viewer.app.ViewerApp` registers its connect callback once the run is open,
and viser applies it to the clients already connected.

This module must stay light: viser (and numpy) only.
"""

from __future__ import annotations

import html
from typing import Any


def start_server(host: str, port: int, label: str) -> Any:
    """A running ``viser.ViserServer`` on ``host:port`` (the next free port if taken; ``0``
    for any), titled ``label``."""
    import viser

    return viser.ViserServer(host=host, port=port, label=label, verbose=False)


def show_notice(server: Any, text: str) -> Any:
    """A line shown to every browser (for example "opening run.mcap…") until the returned
    handle's ``remove()``."""
    return server.gui.add_html(
        f'<div id="bpda-opening" style="font-size:0.85em">{html.escape(text)}</div>'
    )


def server_url(server: Any) -> str:
    """The URL to open for ``server`` (loopback when bound to every interface)."""
    host = server.get_host()
    return f"http://{'127.0.0.1' if host in ('', '0.0.0.0') else host}:{int(server.get_port())}"


def announce(server: Any, what: str) -> None:
    """Print the line that tells the user where the viewer of ``what`` is."""
    print(f"bpda-slam viewer ({what}): {server_url(server)}  (Ctrl+C to stop)", flush=True)

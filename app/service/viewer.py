"""The viewer beside the service (``docs/service.md``): one browser-viewer process
(``bpda_slam.viewer.serve_log``, viser) on the viewer port, showing one run log at a time.

``POST /api/logs/{name}/open`` asks :class:`ViewerManager` to show a log, ``POST
/api/viewer/pair`` two logs of the same inputs side by side (``bpda_slam.viewer.serve_pair``,
docs/viewer.md "Two runs side by side"): when another log is shown, its viewer process is
stopped and a new one started on the same port, so a viewer tab that is already open
reconnects by itself (viser's client retries) and shows the new log. The viewer runs in its
own process so that its rendering never competes with the API for the GIL and a viewer
failure cannot take the server down.

The child (``python -m bpda_slam.app.service.viewer LOG HOST PORT [LOG_B]``) prints one JSON
line ``{"port": ..., "url": ...}`` once it serves, and stops when its standard input closes (the
service stops it that way, and a service that dies takes its viewer with it).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Final

START_TIMEOUT_S: Final = 90.0
STOP_TIMEOUT_S: Final = 10.0


class ViewerStartError(RuntimeError):
    """The viewer process did not come up (its output says why)."""


class ViewerManager:
    """Start, replace and stop the viewer process; thread-safe."""

    def __init__(self, host: str, port: int, *, start_timeout: float = START_TIMEOUT_S) -> None:
        self.host = host
        self.requested_port = int(port)
        self.start_timeout = float(start_timeout)
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self._log: str | None = None
        self._port: int | None = None
        self._path: Path | None = None
        self._compare: tuple[Path, str] | None = None
        self._tail: list[str] = []
        self._pump_thread: threading.Thread | None = None

    def status(self) -> dict[str, Any]:
        """``running``, the ``log`` shown (and the log it is ``compare``d with), the ``port`` it
        serves on (the requested one unless that was taken: viser then takes the next free
        one)."""
        with self._lock:
            return self._status_locked()

    def open(
        self, path: Path, name: str, compare: tuple[Path, str] | None = None
    ) -> dict[str, Any]:
        """Show run log ``path`` (named ``name``), or with ``compare`` (a path and name) the
        two side by side; returns :meth:`status`. Concurrent calls are served one after the
        other, and each answers with the viewer it started (or found already showing)."""
        with self._lock:
            alive = self._proc is not None and self._proc.poll() is None
            same = self._log == name and self._path == path and self._compare == compare
            if not (alive and same):
                self._stop_locked()
                self._start_locked(path, name, compare)
            return self._status_locked()

    def _status_locked(self) -> dict[str, Any]:
        alive = self._proc is not None and self._proc.poll() is None
        return {
            "running": alive,
            "log": self._log if alive else None,
            "compare": self._compare[1] if alive and self._compare else None,
            "port": self._port if alive else None,
            "requested_port": self.requested_port,
        }

    def stop(self) -> None:
        with self._lock:
            self._stop_locked()

    # -- internals -------------------------------------------------------------------------

    def _start_locked(self, path: Path, name: str, compare: tuple[Path, str] | None) -> None:
        cmd = [
            sys.executable,
            "-m",
            "bpda_slam.app.service.viewer",
            str(path),
            self.host,
            str(self.requested_port),
        ]
        what = name
        if compare is not None:
            cmd.append(str(compare[0]))
            what = f"{name} and {compare[1]}"
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,  # its own process group: stopped as a whole
        )
        self._tail = []
        ready: dict[str, Any] = {}
        got = threading.Event()
        pump = threading.Thread(
            target=self._pump, args=(proc.stdout, ready, got), name="bpda-viewer-out", daemon=True
        )
        pump.start()
        end = time.monotonic() + self.start_timeout
        while not got.wait(0.1):
            if proc.poll() is not None or time.monotonic() > end:
                why = "exited" if proc.poll() is not None else "did not start in time"
                _stop_process(proc, pump)
                raise ViewerStartError(
                    f"the viewer {why} for {what!r}: " + " | ".join(self._tail[-8:])
                )
        self._proc, self._log, self._path, self._port = proc, name, path, int(ready["port"])
        self._compare = compare
        self._pump_thread = pump

    def _pump(self, stream: IO[str] | None, ready: dict[str, Any], got: threading.Event) -> None:
        """Read the child's output: the ready line, then pass the rest on to our stderr."""
        if stream is None:
            return
        with contextlib.suppress(OSError, ValueError):  # closed by _stop_process
            for line in stream:
                text = line.rstrip("\n")
                if not got.is_set() and text.startswith("{"):
                    with contextlib.suppress(ValueError):
                        ready.update(json.loads(text))
                        got.set()
                        continue
                self._tail = [*self._tail[-19:], text]
                print(f"viewer: {text}", file=sys.stderr, flush=True)

    def _stop_locked(self) -> None:
        proc, self._proc, self._log, self._port, self._path = self._proc, None, None, None, None
        self._compare = None
        pump, self._pump_thread = self._pump_thread, None
        if proc is not None:
            _stop_process(proc, pump)


def _stop_process(proc: subprocess.Popen[str], pump: threading.Thread | None = None) -> None:
    """Close the child's stdin (it stops cleanly), then SIGTERM, then SIGKILL its group;
    then let ``pump`` read the rest of the child's output and close that pipe too (each
    restart of the viewer would otherwise leave an open file behind)."""
    if proc.stdin is not None:
        with contextlib.suppress(OSError):
            proc.stdin.close()
    try:
        proc.wait(STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, sig)
            try:
                proc.wait(3.0)
                break
            except subprocess.TimeoutExpired:
                continue
    if pump is not None:
        pump.join(STOP_TIMEOUT_S)  # the output ends when the child (and its group) has
        if pump.is_alive():  # a grandchild holds the pipe: closing would wait for the read
            return
    if proc.stdout is not None:
        with contextlib.suppress(OSError):
            proc.stdout.close()


# ----------------------------------------------------------------------------- the child


def main(argv: list[str] | None = None) -> int:
    """``python -m bpda_slam.app.service.viewer LOG HOST PORT [LOG_B]``: serve LOG (or LOG and
    LOG_B side by side) until stdin closes."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (3, 4):
        print(
            "usage: python -m bpda_slam.app.service.viewer LOG HOST PORT [LOG_B]", file=sys.stderr
        )
        return 2
    log, host, port = args[0], args[1], int(args[2])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if len(args) == 4:
        from bpda_slam.viewer.compare import serve_pair

        handle = serve_pair(log, args[3], host=host, port=port, block=False, announce=False)
    else:
        from bpda_slam.viewer.app import serve_log

        handle = serve_log(log, host=host, port=port, block=False, announce=False)
    print(json.dumps({"port": handle.port, "url": handle.url, "log": log}), flush=True)

    def watch_stdin() -> None:
        with contextlib.suppress(OSError, ValueError):
            while sys.stdin.read(4096):
                pass
        stop.set()

    threading.Thread(target=watch_stdin, name="bpda-viewer-stdin", daemon=True).start()
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    handle.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

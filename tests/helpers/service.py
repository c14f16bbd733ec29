"""Test helpers that drive a real ``bpda-slam serve`` process: free loopback ports and a server
subprocess that is started, waited for and stopped, with its standard error kept apart so that
a test can check it for tracebacks and warnings."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Final

PROBLEM_MARKERS: Final = (
    "Traceback",
    "ResourceWarning",
    "leaked semaphore",
    "Fatal Python error",
)
"""Text that must not appear on a healthy server's standard error."""
RUN_FAILURE_HEADER: Final = "bpda-slam serve: run "
"""How the server introduces the traceback of a run that failed in its worker (reported on
purpose: a run's failure is the run's, not the server's)."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1", timeout: float = 0.5) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout):
        return True
    return False


def stderr_problems(text: str) -> list[str]:
    """The lines of a server's standard error ``text`` that show a problem (a traceback, a
    warning of :data:`PROBLEM_MARKERS`), leaving out the tracebacks of failed runs that the
    server reports on purpose (a block that starts with :data:`RUN_FAILURE_HEADER` and ends
    with the exception's line)."""
    problems: list[str] = []
    in_run_failure = False
    for line in text.splitlines():
        if line.startswith(RUN_FAILURE_HEADER) and line.rstrip().endswith("failed:"):
            in_run_failure = True
            continue
        if in_run_failure:
            # a traceback's lines are "Traceback ...", indented lines, then "Error: message"
            if line.startswith(("Traceback", " ")) or not line.strip():
                continue
            in_run_failure = False
            continue  # the exception's own line
        if any(m in line for m in PROBLEM_MARKERS):
            problems.append(line)
    return problems


class ServiceProcess:
    """``bpda-slam serve`` in a subprocess on free loopback ports; its standard output goes to
    ``output_path`` and its standard error to ``stderr_path`` (both also in :meth:`output`).
    ``env`` is added to the environment (e.g. ``BPDA_SLAM_HEADER_TIMEOUT_S``); ``dev_mode``
    runs the server and its child processes with every warning shown (``-W always``, which
    shows an unclosed file's ``ResourceWarning``) and with ``faulthandler`` (a crash prints
    its stack), so that such problems reach standard error. Use as a context manager."""

    def __init__(
        self,
        logs_dir: str | os.PathLike[str],
        *,
        max_runs: int = 1,
        max_upload_mb: float | None = None,
        open_latest: bool = True,
        output_path: str | os.PathLike[str] | None = None,
        stderr_path: str | os.PathLike[str] | None = None,
        startup_timeout: float = 90.0,
        env: Mapping[str, str] | None = None,
        dev_mode: bool = True,
    ) -> None:
        self.logs_dir = Path(logs_dir)
        self.port = free_port()
        self.viewer_port = free_port()
        self.max_runs = max_runs
        self.max_upload_mb = max_upload_mb
        self.open_latest = open_latest
        self.output_path = Path(output_path or self.logs_dir.parent / "server-output.txt")
        self.stderr_path = Path(stderr_path or self.output_path.with_suffix(".stderr.txt"))
        self.startup_timeout = startup_timeout
        self.env = dict(env or {})
        self.dev_mode = dev_mode
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        flags = ["-X", "faulthandler", "-W", "always"] if self.dev_mode else []
        cmd = [
            sys.executable,
            *flags,
            "-m",
            "bpda_slam.app.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--viewer-port",
            str(self.viewer_port),
            "--logs",
            str(self.logs_dir),
            "--max-runs",
            str(self.max_runs),
            "--open-latest" if self.open_latest else "--no-open-latest",
        ]
        if self.max_upload_mb is not None:
            cmd += ["--max-upload-mb", str(self.max_upload_mb)]
        return cmd

    def start(self) -> ServiceProcess:
        import httpx

        env = {**os.environ, **self.env}
        if self.dev_mode:  # the workers and the viewer (fresh interpreters) show them too
            env["PYTHONWARNINGS"] = "always"
            env["PYTHONFAULTHANDLER"] = "1"
        with open(self.output_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(
                self.command(), stdout=out, stderr=err, env=env, start_new_session=True
            )
        end = time.monotonic() + self.startup_timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"bpda-slam serve exited early:\n{self.output()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/api/health", timeout=2.0).status_code == 200:
                    return self
            time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"bpda-slam serve did not answer in time:\n{self.output()}")

    def output(self, tail: int = 60) -> str:
        """The last ``tail`` lines of standard output and of standard error."""
        parts = []
        for label, path in (("stdout", self.output_path), ("stderr", self.stderr_path)):
            try:
                lines = path.read_text(errors="replace").splitlines()
            except OSError:
                lines = []
            parts.append(f"[{label}]\n" + "\n".join(lines[-tail:]))
        return "\n".join(parts)

    def stderr(self) -> str:
        """Everything the server wrote to standard error so far."""
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def problems(self) -> list[str]:
        """:func:`stderr_problems` of the server's standard error so far."""
        return stderr_problems(self.stderr())

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (uvicorn's graceful shutdown stops runs and the viewer), then SIGKILL the
        whole process group; the exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
        return proc.returncode

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def wait_run(self, client: Any, run_id: str, timeout: float = 120.0) -> dict[str, Any]:
        """Poll ``GET /api/runs/{id}`` until the run has finished; its last status."""
        end = time.monotonic() + timeout
        while True:
            status = client.get(f"/api/runs/{run_id}").json()
            if status["state"] in ("done", "failed", "cancelled"):
                return status
            if time.monotonic() > end:
                raise TimeoutError(f"run {run_id} still {status['state']} after {timeout} s")
            time.sleep(0.1)

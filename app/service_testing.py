"""Helpers for tests and scripts that drive a real ``bpda-slam serve`` process (the service's
counterpart of ``bpda_slam.viewer.testing``): free loopback ports and a server subprocess that
is started, waited for and stopped."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import Any


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1", timeout: float = 0.5) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=timeout):
        return True
    return False


class ServiceProcess:
    """``bpda-slam serve`` in a subprocess on free loopback ports; its output goes to
    ``output_path``. Use as a context manager."""

    def __init__(
        self,
        logs_dir: str | os.PathLike[str],
        *,
        max_runs: int = 1,
        max_upload_mb: float | None = None,
        open_latest: bool = True,
        output_path: str | os.PathLike[str] | None = None,
        startup_timeout: float = 90.0,
    ) -> None:
        self.logs_dir = Path(logs_dir)
        self.port = free_port()
        self.viewer_port = free_port()
        self.max_runs = max_runs
        self.max_upload_mb = max_upload_mb
        self.open_latest = open_latest
        self.output_path = Path(output_path or self.logs_dir.parent / "server-output.txt")
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        cmd = [
            sys.executable,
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

        out = open(self.output_path, "wb")  # noqa: SIM115 - handed to the child
        self.proc = subprocess.Popen(
            self.command(), stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
        out.close()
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
        try:
            lines = self.output_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-tail:])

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

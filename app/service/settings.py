"""What ``bpda-slam serve`` is started with (``docs/service.md``): the logs directory, the
addresses, the limits of runs and uploads, and the per-connection time limits."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Final

DEFAULT_MAX_UPLOAD_MB: Final = 512.0
ENV_PREFIX: Final = "BPDA_SLAM_"


class SettingsError(ValueError):
    """A service setting (a connection limit from the environment, ...) is not valid."""


@dataclass(frozen=True)
class ConnectionLimits:
    """How long the server waits for a client, per connection (``docs/service.md``, "Limits
    and timeouts"). Every duration is in seconds; each field can be set from the environment
    of ``bpda-slam serve`` as ``BPDA_SLAM_<FIELD NAME IN CAPITALS>``."""

    keep_alive_s: float = 5.0
    """An idle keep-alive connection (between requests) is closed after this."""
    header_timeout_s: float = 10.0
    """The request line and headers must have arrived this long after the connection opened
    (or after the previous answer on it); else 408 and the connection is closed."""
    body_grace_s: float = 10.0
    """The request body may start this late ..."""
    body_min_bytes_per_s: float = 64 * 1024.0
    """... and must then arrive at this average rate at least: a body of ``n`` bytes has
    ``body_grace_s + n / body_min_bytes_per_s`` in all; a slower one is answered 408 (while
    no answer has started) and its connection is closed."""
    linger_s: float = 2.0
    """After an answer given before the body was read to its end (413, 408, a refused
    name), the rest of the body is read and dropped for at most this long before the
    connection is closed, so that a client still sending reads the answer instead of a
    reset connection."""
    linger_bytes: int = 64 * 1024 * 1024
    """... and at most this many bytes of it."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise SettingsError(f"connection limit {f.name} must be > 0, got {value!r}")

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> ConnectionLimits:
        """The defaults, with every ``BPDA_SLAM_<FIELD>`` set in ``environ`` (default: the
        process's environment) taken instead."""
        env = os.environ if environ is None else environ
        limits = cls()
        changes: dict[str, Any] = {}
        for f in fields(cls):
            key = ENV_PREFIX + f.name.upper()
            if key in env:
                try:
                    value = float(env[key])
                except ValueError:
                    raise SettingsError(f"{key}={env[key]!r} is not a number") from None
                changes[f.name] = int(value) if f.type in ("int", int) else value
        return replace(limits, **changes)


@dataclass(frozen=True)
class ServiceSettings:
    """What ``bpda-slam serve`` is started with."""

    logs_dir: Path
    host: str = "127.0.0.1"
    port: int = 8000
    viewer_port: int = 8080
    viewer_host: str | None = None
    """``None``: the API's host."""
    max_runs: int = 1
    max_upload_bytes: int = int(DEFAULT_MAX_UPLOAD_MB * 1024 * 1024)
    open_latest: bool = True
    """Show the newest run log in the viewer when the server starts."""
    limits: ConnectionLimits = field(default_factory=ConnectionLimits)

"""The on-disk cache of the Gaussian and robust references (:func:`references`), keyed by the
recipe's version and the input file's size, modification time and SHA-256."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.datasets.loading import cache_dir, file_fingerprint, save_npz_atomic

from .parse import VictoriaParkLog
from .reference import Reference, solve_reference

REFERENCE_VERSION = 1
"""Bumped whenever :func:`~.reference.solve_reference` changes, so that old caches are
recomputed."""


@dataclass(frozen=True)
class References:
    """The Gaussian and robust references and where they came from (``source``: ``"cache"``,
    ``"computed"`` or ``"computed (not cached: <reason>)"``)."""

    gaussian: Reference
    robust: Reference
    source: str
    cache_path: Path


def _cache_key(fingerprint: dict[str, Any]) -> str:
    return f"v{REFERENCE_VERSION}:{fingerprint['size']}:{fingerprint['mtime_ns']}:" + str(
        fingerprint["sha256"]
    )


def _load_cached(path: Path, key: str) -> tuple[Reference, Reference] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            refs = tuple(
                Reference(
                    poses=z[f"{n}_poses"],
                    landmark_ids=z["landmark_ids"],
                    landmarks=z[f"{n}_landmarks"],
                    iterations=int(z[f"{n}_iterations"]),
                    error=float(z[f"{n}_error"]),
                )
                for n in ("gaussian", "robust")
            )
    except (OSError, KeyError, ValueError):
        return None
    return refs[0], refs[1]


def _save_cached(path: Path, key: str, gaussian: Reference, robust: Reference) -> str | None:
    """Write the cache atomically; the reason it failed, or ``None``."""
    arrays: dict[str, Any] = {"key": np.array(key), "landmark_ids": gaussian.landmark_ids}
    for n, ref in (("gaussian", gaussian), ("robust", robust)):
        arrays[f"{n}_poses"] = ref.poses
        arrays[f"{n}_landmarks"] = ref.landmarks
        arrays[f"{n}_iterations"] = np.array(ref.iterations)
        arrays[f"{n}_error"] = np.array(ref.error)
    return save_npz_atomic(path, arrays, compressed=False)


def references(log: VictoriaParkLog, use_cache: bool = True) -> References:
    """The Gaussian and robust batch solutions of the whole file, from the cache when its key
    (reference version, file size, mtime and SHA-256) matches, else computed and cached at
    ``cache_dir() / "victoria_park_reference.npz"``."""
    path = cache_dir() / "victoria_park_reference.npz"
    key = _cache_key(file_fingerprint(log.path))
    if use_cache:
        cached = _load_cached(path, key)
        if cached is not None:
            return References(cached[0], cached[1], "cache", path)
    gaussian = solve_reference(log)
    robust = solve_reference(log, robust=True, initial=gaussian)
    problem = _save_cached(path, key, gaussian, robust) if use_cache else "disabled"
    source = "computed" if problem is None else f"computed (not cached: {problem})"
    return References(gaussian, robust, source, path)

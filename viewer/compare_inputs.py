"""Whether two run logs are runs of the same inputs (docs/viewer.md "Two runs side by side").

A run log holds its inputs in the scenario channels (docs/runlog.md): it *is* a scenario, so
its inputs are read with the scenario reader (``iter_scenario``), not taken from what the run
says about itself. The identity of a log's inputs (:class:`InputIdentity`) is

- the class names (a detection's class evidence is indexed by them),
- the number of input frames,
- per frame, a SHA-256 digest of its stamp, its odometry (relative pose and covariance) and
  its detections (position, covariance, class probabilities, in order), full double
  precision as stored; the number of detections per frame is kept beside it to say where
  two logs differ.

Two logs are of the same inputs when all three are equal. The data set each run names
(``bpda.run``'s ``dataset``, e.g. ``sim:clutter?seed=1``) is reported but does not decide:
a scenario file of a simulated world and the world itself are the same inputs, and the same
spec under two versions of the simulator need not be.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class PairError(ValueError):
    """Two run logs cannot be shown as a pair (their inputs differ, or one is not a run log)."""


@dataclass(frozen=True)
class InputIdentity:
    """What identifies a run log's inputs (see the module docstring)."""

    path: Path
    dataset: str
    class_names: tuple[str, ...]
    detections_per_frame: tuple[int, ...]
    frame_digests: tuple[str, ...]

    @property
    def frames(self) -> int:
        return len(self.frame_digests)

    @property
    def digest(self) -> str:
        """One digest of all the inputs."""
        h = hashlib.sha256("\n".join(self.class_names).encode())
        for d in self.frame_digests:
            h.update(d.encode())
        return h.hexdigest()


def _frame_digest(frame: object) -> str:
    h = hashlib.sha256()
    h.update(np.float64(frame.stamp).tobytes())  # type: ignore[attr-defined]
    odo = frame.odometry  # type: ignore[attr-defined]
    if odo is not None:
        h.update(np.ascontiguousarray(odo.T_prev_curr, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(odo.covariance, dtype=np.float64).tobytes())
    for det in frame.detections:  # type: ignore[attr-defined]
        for arr in (det.position, det.covariance, det.class_probs):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()


def input_identity(path: str | Path) -> InputIdentity:
    """Read the inputs of run log ``path`` and identify them; raises :class:`PairError`
    naming the file when it is not a run log or cannot be read."""
    from bpda_slam.datasets.runlog import RunLogError, open_log
    from bpda_slam.datasets.scenario import iter_scenario

    p = Path(path)
    try:
        with open_log(p, max_frames=1) as log:
            dataset = log.dataset_name
    except RunLogError as exc:
        hint = ""
        if "not a bpda-slam run log" in str(exc):  # a scenario, most likely
            hint = f"; a pair is two run logs (`bpda-slam run {p.name} --log RUN.mcap` writes one)"
        raise PairError(f"{exc}{hint}") from exc
    try:
        counts: list[int] = []
        digests: list[str] = []
        with iter_scenario(p) as reader:
            names = tuple(reader.class_names)
            for frame in reader:
                counts.append(len(frame.detections))
                digests.append(_frame_digest(frame))
    except (OSError, ValueError) as exc:  # ScenarioError is a ValueError
        text = str(exc)
        raise PairError(text if str(p) in text else f"{p}: {text}") from exc
    return InputIdentity(p, dataset, names, tuple(counts), tuple(digests))


def check_same_inputs(a: InputIdentity, b: InputIdentity) -> None:
    """Raise :class:`PairError` naming both files and the first difference unless ``a`` and
    ``b`` are the same inputs."""
    names = " and ".join(f"{i.path} ({i.dataset or 'no data set named'})" for i in (a, b))
    why = None
    if a.class_names != b.class_names:
        why = f"their classes differ ({', '.join(a.class_names)} vs {', '.join(b.class_names)})"
    elif a.frames != b.frames:
        why = f"they have {a.frames} and {b.frames} input frames"
    else:
        for t, (da, db) in enumerate(zip(a.frame_digests, b.frame_digests, strict=True)):
            if da != db:
                na, nb = a.detections_per_frame[t], b.detections_per_frame[t]
                detail = (
                    f"{na} and {nb} detections" if na != nb else "different odometry or detections"
                )
                why = f"their inputs first differ at frame {t} ({detail})"
                break
    if why is not None:
        raise PairError(
            f"{names} are not runs of the same inputs: {why}; two logs are shown side by side "
            "only when they ran on the same frames, odometry and detections"
        )

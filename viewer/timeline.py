"""Timeline mechanics (docs/viewer.md "Timeline"): the newest-wins render worker, playback
timing, slider marks and jumps between ambiguous or tempered decisions.

Scrubbing never queues up: GUI callbacks only record the requested frame
(:meth:`RenderWorker.request`); one worker thread per client draws the newest request, so a
burst of slider messages costs one or two draws, not one each.
"""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

MAX_MARKS = 150
"""At most this many slider marks (dense decision frames are thinned evenly)."""
SPEEDS: tuple[str, ...] = ("2", "5", "10", "20", "30", "60")
"""Playback speeds offered, in frames per second."""


class RenderWorker:
    """One thread that runs posted jobs and draws the newest requested frame.

    ``draw(frame)`` is called for the newest frame requested since the last draw (or again
    after :meth:`invalidate`); ``tick()`` runs at least every ``idle_s`` seconds when nothing
    else happens, and ``wait_hint()`` may shorten the wait (playback). Exceptions in jobs,
    draws and ticks go to ``on_error`` and the worker keeps running.
    """

    def __init__(
        self,
        draw: Callable[[int], None],
        *,
        tick: Callable[[], None] | None = None,
        wait_hint: Callable[[], float | None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
        idle_s: float = 0.25,
        name: str = "bpda-render",
    ) -> None:
        self._draw = draw
        self._tick = tick
        self._wait_hint = wait_hint
        self._on_error = on_error
        self.idle_s = idle_s
        self._cond = threading.Condition()
        self._target: int | None = None
        self._drawn: int | None = None
        self._dirty = False
        self._jobs: deque[Callable[[], None]] = deque()
        self._stopped = False
        self.draws = 0
        self.requests = 0
        self._busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def target(self) -> int | None:
        return self._target

    @property
    def drawn(self) -> int | None:
        return self._drawn

    def request(self, frame: int) -> None:
        """Ask for ``frame`` to be drawn (replaces any request not drawn yet)."""
        with self._cond:
            self._target = int(frame)
            self.requests += 1
            self._cond.notify()

    def invalidate(self) -> None:
        """Draw the current target again (the run or the layers changed)."""
        with self._cond:
            self._dirty = True
            self._cond.notify()

    def post(self, job: Callable[[], None]) -> None:
        """Run ``job`` in the worker thread (before the next draw)."""
        with self._cond:
            self._jobs.append(job)
            self._cond.notify()

    def idle(self, timeout: float = 10.0) -> bool:
        """Wait until every request and job is done (tests); True if it became idle."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._cond:
                done = (
                    not self._jobs
                    and not self._dirty
                    and not self._busy
                    and (self._target is None or self._target == self._drawn)
                )
            if done:
                return True
            time.sleep(0.01)
        return False

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(2.0)

    def _pending(self) -> bool:
        return bool(
            self._stopped
            or self._jobs
            or self._dirty
            or (self._target is not None and self._target != self._drawn)
        )

    def _run(self) -> None:
        next_tick = time.monotonic() + self.idle_s
        while True:
            with self._cond:
                while not self._pending():
                    wait = max(0.0, next_tick - time.monotonic())
                    hint = self._wait_hint() if self._wait_hint is not None else None
                    if hint is not None:
                        wait = min(wait, max(0.0, hint))
                    if wait <= 0.0:
                        break
                    self._cond.wait(wait)
                if self._stopped:
                    return
                jobs = list(self._jobs)
                self._jobs.clear()
                target = self._target
                redraw = self._dirty or (target is not None and target != self._drawn)
                self._dirty = False
                self._busy = True
            try:
                for job in jobs:
                    self._guard(job)
                if redraw and target is not None:
                    self._guard(lambda t=target: self._draw(t))
                    self.draws += 1
                    with self._cond:
                        self._drawn = target
                now = time.monotonic()
                hint = self._wait_hint() if self._wait_hint is not None else None
                if now >= next_tick or (hint is not None and hint <= 0.0):
                    if self._tick is not None:
                        self._guard(self._tick)
                    next_tick = time.monotonic() + self.idle_s
            finally:
                with self._cond:
                    self._busy = False

    def _guard(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as exc:
            if self._on_error is not None:
                self._on_error(exc)


class PlayClock:
    """Playback timing: when playing at ``fps``, :meth:`due` says how many frames to advance."""

    def __init__(self, fps: float = 10.0) -> None:
        self.fps = float(fps)
        self.playing = False
        self._last = time.monotonic()

    def start(self) -> None:
        self.playing = True
        self._last = time.monotonic()

    def stop(self) -> None:
        self.playing = False

    def due(self) -> int:
        """Frames to advance now (0 if not playing or not yet time); resets the clock."""
        if not self.playing:
            return 0
        now = time.monotonic()
        n = int((now - self._last) * self.fps)
        if n > 0:
            self._last += n / self.fps
        return n

    def wait(self) -> float | None:
        """Seconds until the next frame is due (``None`` when paused)."""
        if not self.playing:
            return None
        return max(0.0, self._last + 1.0 / self.fps - time.monotonic())


def slider_marks(
    total: int,
    events: Sequence[int],
    max_marks: int = MAX_MARKS,
    labelled: Sequence[tuple[int, str]] = (),
) -> tuple[float | tuple[float, str], ...]:
    """Marks for a frame slider: labelled ends plus one mark per event frame (ambiguous or
    tempered decisions, loop-closure candidates), thinned evenly to at most ``max_marks``.
    ``labelled`` marks (accepted loop closures) are always kept, with their label."""
    last = max(total - 1, 0)
    named = {int(f): str(t) for f, t in labelled if 0 < int(f) < last}
    ev = sorted({int(e) for e in events if 0 <= int(e) <= last} - set(named))
    if len(ev) > max_marks:
        step = len(ev) / max_marks
        ev = [ev[int(i * step)] for i in range(max_marks)]
    marks: list[float | tuple[float, str]] = [(0, "0")]
    plain: list[float | tuple[float, str]] = [e for e in ev if e not in (0, last)]
    marks += sorted([*plain, *named.items()], key=lambda m: m[0] if isinstance(m, tuple) else m)
    if last > 0:
        marks.append((last, str(last)))
    return tuple(marks)


def next_event(events: Sequence[int], frame: int, forward: bool) -> int | None:
    """The first event frame after (``forward``) or before ``frame``, or ``None``."""
    ev = sorted(events)
    if forward:
        i = bisect.bisect_right(ev, frame)
        return ev[i] if i < len(ev) else None
    i = bisect.bisect_left(ev, frame)
    return ev[i - 1] if i > 0 else None

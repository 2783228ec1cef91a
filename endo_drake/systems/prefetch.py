"""Vision work started at capture, finished by release: the frames' segmentation and
localization run in a worker thread while the simulation (or the robot's loop) goes on.

A frame is captured at t and its measurement released at t + delay (the paper: 340 ms). The
vision stages need the frame's result only at release, so `FrameLatency` hands each captured
frame to `FramePrefetcher.submit`, and the segmenter and localizer take the result with `get`
when the frame reaches them, waiting only if it is not done yet. The work is the stages' own
pure functions of the frame: results are the same as computed in line, only earlier. torch
and OpenCV release the GIL, so on two cores the U-Net runs beside the plant and the renderer.

A frame's work has a wall-clock budget from its submission: a frame not done by then is
dropped (its `overrun` result, e.g. "no tips: over budget"), counted, and stays dropped for
every stage that asks; the worker finishes it in the background (a thread cannot be killed)
and the frames queued behind it are judged by the same clock.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["FramePrefetcher"]

T = TypeVar("T")


class FramePrefetcher(Generic[T]):
    """`work(frame) -> T` for frames keyed by (index, capture time), started by `submit`.

    Args:
        work: the stages' function of one frame; it must not raise (the stages turn their
            failures into statuses).
        workers: worker threads (1: frames are done in capture order).
        keep: results kept (the frames between capture and release, and a few more).
        budget_s: wall-clock seconds from submit within which a frame's result must be
            ready when asked for (None: no bound).
        overrun: `overrun(frame, waited_s) -> T`, the result of a frame dropped for its
            budget (required with budget_s).
    """

    def __init__(self, work: Callable[[object], T], workers: int = 1, keep: int = 16,
                 budget_s: float | None = None,
                 overrun: Callable[[object, float], T] | None = None) -> None:
        if budget_s is not None and not (budget_s > 0.0 and overrun is not None):
            raise ValueError(f"FramePrefetcher: budget_s must be > 0 s with an overrun "
                             f"result, got {budget_s} s and {overrun!r}")
        self.work, self.keep = work, int(keep)
        self.budget_s, self.overrun = budget_s, overrun
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix="vision")
        self._futures: OrderedDict[tuple, tuple[concurrent.futures.Future, float]] = \
            OrderedDict()
        self._fetched: OrderedDict[tuple, None] = OrderedDict()  # counted once per frame
        self._dropped: OrderedDict[tuple, T] = OrderedDict()
        self._lock = threading.Lock()
        self.counts = {"submitted": 0, "done in time": 0, "waited": 0, "computed in line": 0,
                       "over budget": 0}

    @staticmethod
    def key(frame) -> tuple:
        return (frame.index, frame.time)

    def submit(self, frame) -> None:
        """Start the work on a captured frame (again for the same frame: nothing)."""
        key = self.key(frame)
        with self._lock:
            if key in self._futures:
                return
            self._futures[key] = (self._pool.submit(self.work, frame), time.monotonic())
            self.counts["submitted"] += 1
            while len(self._futures) > self.keep:
                self._futures.popitem(last=False)

    def get(self, frame) -> T:
        """The frame's result: the prefetched one (waiting for it if needed), else computed
        here."""
        key = self.key(frame)
        with self._lock:
            if key in self._dropped:
                return self._dropped[key]
            future, started = self._futures.get(key, (None, 0.0))
            first = key not in self._fetched
            if first:
                self._fetched[key] = None
                while len(self._fetched) > self.keep:
                    self._fetched.popitem(last=False)
        if future is None:
            if first:
                self.counts["computed in line"] += 1
            return self.work(frame)
        if first:
            self.counts["done in time" if future.done() else "waited"] += 1
        if self.budget_s is None:
            return future.result()
        try:
            return future.result(timeout=max(0.0, started + self.budget_s - time.monotonic()))
        except concurrent.futures.TimeoutError:
            result = self.overrun(frame, time.monotonic() - started)
            with self._lock:
                self.counts["over budget"] += 1
                self._dropped[key] = result
                while len(self._dropped) > self.keep:
                    self._dropped.popitem(last=False)
            return result

    def close(self) -> None:
        """Stop the worker (pending work is dropped)."""
        self._pool.shutdown(wait=False, cancel_futures=True)

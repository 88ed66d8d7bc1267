"""Admission control of the runtime's inference threads: a running robot's step before anyone's episode start.

An episode start identifies the keypoints on the first frame (hundreds of milliseconds); a step
of a running episode tracks them and plans (a few to tens of milliseconds) and a robot waits
for its reply at ``robot.control_rate``. One first-come queue let 50 episode starts keep a
running robot without a reply for 17-27 s. Here:

- steps wait in their own queue and are always taken first;
- at most ``threads - 1`` episode starts run at once (all of them with one thread), so one
  thread stays free for steps;
- at most ``max_pending_starts`` episode starts wait; one more is refused at once with
  :class:`Overloaded` (the server sends its text and closes with 1013 "try again later")
  rather than leaving the client without an answer.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from dexknot.core.errors import DexKnotError


class Overloaded(DexKnotError, RuntimeError):
    """The runtime refuses work it cannot do in time (the text tells the client when to retry)."""


class InferenceScheduler:
    """``threads`` worker threads over two queues (steps first); see the module docstring."""

    def __init__(self, threads: int, max_pending_starts: int, name: str = "inference") -> None:
        if threads < 1 or max_pending_starts < 0:
            raise ValueError(f"scheduler: need threads >= 1 and max_pending_starts >= 0, got {threads}, "
                             f"{max_pending_starts}")
        self.start_slots = max(1, threads - 1)
        self.max_pending_starts = max_pending_starts
        self._cond = threading.Condition()
        self._steps: deque[tuple[Future, Callable[[], Any]]] = deque()
        self._starts: deque[tuple[Future, Callable[[], Any]]] = deque()
        self._running_starts = 0
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True) for i in range(threads)]
        for thread in self._threads:
            thread.start()

    def submit(self, work: Callable[[], Any], episode_start: bool) -> Future:
        """Queue ``work``; raises :class:`Overloaded` when ``max_pending_starts`` starts already wait."""
        future: Future = Future()
        with self._cond:
            if self._closed:
                raise Overloaded("the runtime is shutting down")
            if episode_start:
                if len(self._starts) >= self.max_pending_starts:
                    raise Overloaded(f"runtime busy: {len(self._starts)} episode starts already waiting "
                                     f"(deploy.server.max_pending_starts); retry the episode start in a second")
                self._starts.append((future, work))
            else:
                self._steps.append((future, work))
            self._cond.notify()
        return future

    def pending(self) -> dict[str, int]:
        with self._cond:
            return {"steps": len(self._steps), "episode_starts": len(self._starts),
                    "running_episode_starts": self._running_starts}

    def _next(self) -> tuple[Future, Callable[[], Any], bool] | None:
        with self._cond:
            while True:
                if self._steps:
                    return (*self._steps.popleft(), False)
                if self._starts and self._running_starts < self.start_slots:
                    self._running_starts += 1
                    return (*self._starts.popleft(), True)
                if self._closed:
                    return None
                self._cond.wait()

    def _work(self) -> None:
        while (item := self._next()) is not None:
            future, work, is_start = item
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(work())
                except BaseException as exc:  # handed to the waiting connection, which reports it
                    future.set_exception(exc)
            del future, work, item  # drop the session's observation before waiting for the next one
            if is_start:
                with self._cond:
                    self._running_starts -= 1
                    self._cond.notify_all()

    def shutdown(self) -> None:
        """Refuse new work, cancel what waits and let the threads end."""
        with self._cond:
            self._closed = True
            for future, _ in (*self._steps, *self._starts):
                future.cancel()
            self._steps.clear()
            self._starts.clear()
            self._cond.notify_all()

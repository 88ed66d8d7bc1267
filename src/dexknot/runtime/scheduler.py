"""Admission control of the runtime's inference threads: a running robot's step before anyone's episode start.

An episode start identifies the keypoints on the first frame (hundreds of milliseconds); a step
of a running episode tracks them and plans (a few to tens of milliseconds) and a robot waits
for its reply at ``robot.control_rate``. One first-come queue let 50 episode starts keep a
running robot without a reply for 17-27 s. Here:

- steps wait in their own queue and are always taken first;
- episode starts run only on the first ``threads // 2`` threads (the one thread when there is
  one), which take a waiting step before a start and run at a lower CPU priority (nice
  ``START_NICE``, where the system allows it), so the other threads stay free for steps and a
  start's computation yields the cores to them;
- at most ``max_pending_starts`` episode starts wait; one more is refused at once with
  :class:`Overloaded` (the server sends its text and closes with 1013 "try again later")
  rather than leaving the client without an answer.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from dexknot.core.errors import DexKnotError
from dexknot.core.parallel import lower_thread_priority

log = logging.getLogger(__name__)
START_NICE = 10  # CFS weight ~10x below a nice-0 step thread: a start yields the cores to the steps


class Overloaded(DexKnotError, RuntimeError):
    """The runtime refuses work it cannot do in time (the text tells the client when to retry)."""


class InferenceScheduler:
    """``threads`` worker threads over two queues (steps first); see the module docstring."""

    def __init__(self, threads: int, max_pending_starts: int, name: str = "inference") -> None:
        if threads < 1 or max_pending_starts < 0:
            raise ValueError(f"scheduler: need threads >= 1 and max_pending_starts >= 0, got {threads}, "
                             f"{max_pending_starts}")
        self.start_slots = max(1, threads // 2)
        self.max_pending_starts = max_pending_starts
        self._cond = threading.Condition()
        self._steps: deque[tuple[Future, Callable[[], Any]]] = deque()
        self._starts: deque[tuple[Future, Callable[[], Any]]] = deque()
        self._running_starts = 0
        self._closed = False
        self._threads = [threading.Thread(target=self._work, args=(i < self.start_slots and threads > 1,),
                                          name=f"{name}-{i}", daemon=True) for i in range(threads)]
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
            self._cond.notify_all()  # a step-only worker must not swallow the wake-up of a start
        return future

    def pending(self) -> dict[str, int]:
        with self._cond:
            return {"steps": len(self._steps), "episode_starts": len(self._starts),
                    "running_episode_starts": self._running_starts}

    def _next(self, takes_starts: bool) -> tuple[Future, Callable[[], Any], bool] | None:
        with self._cond:
            while True:
                if self._steps:
                    return (*self._steps.popleft(), False)
                if takes_starts and self._starts:
                    self._running_starts += 1
                    return (*self._starts.popleft(), True)
                if self._closed:
                    return None
                self._cond.wait()

    def _work(self, start_thread: bool) -> None:
        takes_starts = start_thread or len(self._threads) == 1
        if start_thread:
            lower_thread_priority(START_NICE)  # where refused, starts keep the normal priority
        while (item := self._next(takes_starts)) is not None:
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

    def shutdown(self) -> None:
        """Refuse new work, cancel what waits and let the threads end."""
        with self._cond:
            self._closed = True
            for future, _ in (*self._steps, *self._starts):
                future.cancel()
            self._steps.clear()
            self._starts.clear()
            self._cond.notify_all()

"""Real-time scheduling of the service's threads on its data path: its worker, and Zenoh's I/O threads.

On a loaded machine the normal scheduler lets a runnable thread wait milliseconds behind other processes
(docs/service.md, "Scheduling"). The worker runs under ``SCHED_FIFO`` at ``priority``; the threads of
Zenoh's runtime that bring its input and carry its Estimates out, one step below it (they call into
Python, so the worker's passes come first). Both low (10 and 9 by default): a robot's own real-time
threads (controllers at 50-90) still come first. Where the user may not (no ``rtprio`` limit) every
thread stays on the normal scheduler, and what each runs under says why. Never raises.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

log = logging.getLogger(__name__)

# The thread pools of zenoh-runtime (zenoh 1.x, the Python binding's Rust core): transmit, receive, network
# tasks, the application's and the link acceptor's; named "<pool>-<n>", created as links come up.
ZENOH_THREAD = re.compile(r"(rx|tx|net|app|acc)-\d+")


def realtime(priority: int, tid: int = 0) -> str:
    """Put thread ``tid`` (0: the calling one) under SCHED_FIFO at ``priority`` (0: leave it to the normal
    scheduler); returns what it runs under, with the reason when the one asked for was refused."""
    if priority <= 0:
        return "normal"
    try:
        # reset on fork: a child started from this thread (the batch solver, restarted) runs under the normal one
        os.sched_setscheduler(tid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as err:
        return f"normal (SCHED_FIFO {priority} refused: {err})"
    return f"SCHED_FIFO {priority}"


def worker_scheduling(priority: int) -> str:
    """``realtime`` for the calling thread, the worker, with a warning when it was refused."""
    said = realtime(priority)
    if said.startswith("normal ("):
        log.warning("worker thread left on the normal scheduler: %s", said[len("normal ("):-1])
    return said


def zenoh_priority(worker_priority: int) -> int:
    """The priority of Zenoh's threads for a worker at ``worker_priority``: one step below it (at least 1), or 0
    (the normal scheduler) when the worker has 0."""
    return max(worker_priority - 1, 1) if worker_priority > 0 else 0


class ZenohThreads:
    """Zenoh's runtime threads of this process under SCHED_FIFO ``priority`` (0: left alone).

    ``sweep`` takes the ones started since the last (a new link starts its own); the worker calls it
    about once a second. The threads are the process's, shared by every Zenoh session in it.
    """

    def __init__(self, priority: int, tasks: Path = Path("/proc/self/task")):
        self.priority, self._tasks = int(priority), tasks
        self._seen: set[int] = set()
        self.raised: list[str] = []  # names of the threads put under SCHED_FIFO
        self.refused: str | None = None  # why not, the first time it was refused

    def sweep(self) -> int:
        """Raise the Zenoh threads not seen before; returns how many were raised now."""
        if self.priority <= 0 or self.refused is not None:
            return 0
        try:
            tids = [int(t) for t in os.listdir(self._tasks)]
        except OSError:  # not Linux, or no /proc: nothing to find
            return 0
        raised = 0
        for tid in tids:
            if tid in self._seen:
                continue
            self._seen.add(tid)
            try:
                name = (self._tasks / str(tid) / "comm").read_text().strip()
            except OSError:  # ended meanwhile
                continue
            if not ZENOH_THREAD.fullmatch(name):
                continue
            said = realtime(self.priority, tid)
            if said.startswith("normal ("):
                self.refused = said
                log.warning("Zenoh's threads left on the normal scheduler: %s", said[len("normal ("):-1])
                return raised
            self.raised.append(name)
            raised += 1
        return raised

    def describe(self) -> str:
        """What Zenoh's threads run under: ``"SCHED_FIFO 9 (rx-0, tx-0, ...)"``, ``"normal"`` or why not."""
        if self.priority <= 0:
            return "normal"
        if self.refused is not None:
            return self.refused
        return f"SCHED_FIFO {self.priority} ({', '.join(sorted(self.raised)) or 'none found yet'})"

"""The batch solve in its own process: the live service's periodic relinearization.

GTSAM and numpy hold the GIL for a whole solve (shared/NOTES.md: Zenoh callbacks waited 642 ms), and a
batch solve of minutes of data takes seconds; in a process of its own it neither blocks ingest nor
shares a core with it. The child keeps an ``Estimator`` fed with every accepted message (the same
``Estimator.add`` as the batch command) and, when asked, solves everything it has and sends back the
Estimate with the line linearization the live updates start from (``service/incremental.py``), and
the line frames that came after the solve's snapshot already folded in at it (``Refolded``).
It runs niced (``nice``): when the machine is busy, the live updates come first.

Protocol over one ``multiprocessing`` pipe: the parent sends ``("data", [(topic, payload), ...])`` and
``("solve", None)``; the child answers
``("solved", n, estimate, anchor, seconds, refolded)`` or ``("failed", n, reason, seconds)``. The child exits when
the pipe closes, so it dies with its parent even after a ``kill -9``.
"""

from __future__ import annotations

import collections
import ctypes
import logging
import os
import pickle
import sys
import time
from multiprocessing.connection import Connection
from dataclasses import dataclass

from factors.errors import EyesyncError
from service.child_process import ChildProcess
from service.estimator import Estimator, EstimatorConfig
from service.incremental import Refolded, refold_at
from service.messages import LineDetection

log = logging.getLogger(__name__)


@dataclass
class Solved:
    n_messages: int  # forwarded messages included
    estimate: dict | None
    anchor: object | None  # service.incremental.LineAnchor or None
    seconds: float
    error: str | None = None
    refolded: Refolded | None = None  # (defined beside the live updater: this module runs as __main__)


def trim_heap() -> None:
    """Give the solve's freed working set back to the OS (glibc keeps it otherwise: RSS crept up by solves)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _child(conn: Connection, nice: int = 0) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if nice:
        os.nice(nice)
    kind, config = conn.recv()
    estimator = Estimator(config)
    received = 0
    # Line frames the next answer may have to fold in live, with their index in the stream (bounded: while
    # solves fail, nothing prunes it).
    recent: collections.deque[tuple[int, LineDetection]] = collections.deque(maxlen=20_000)

    def take(body) -> None:
        nonlocal received
        for topic, payload in body:
            if estimator.add(topic, payload) and topic == "camera/line":
                recent.append((received, estimator.lines[-1]))
            received += 1

    while True:
        try:
            kind, body = conn.recv()
        except (EOFError, OSError):
            return
        if kind == "data":
            take(body)
        elif kind == "solve":  # the pipe is ordered: every message forwarded before the request is in
            t0 = time.perf_counter()
            n = received
            try:
                est = estimator.solve()
                anchor = estimator.last_line_anchor
                seconds = time.perf_counter() - t0
                stop = _take_pending(conn, take)
                live = _refold(anchor, estimator, recent, n)
                for _ in range(3):  # and those that came meanwhile: the service is left with a few
                    if stop or live is None or not conn.poll(0):
                        break
                    stop = _take_pending(conn, take)
                    live = _refold(anchor, estimator, recent, n, live)
                conn.send(("solved", n, est, anchor, seconds, live))
                trim_heap()
                if stop:
                    return
            except EyesyncError as err:
                conn.send(("failed", n, str(err), time.perf_counter() - t0))
            except Exception as err:  # noqa: BLE001 - a solver bug must not end the service; it is reported
                log.exception("batch solve failed")
                conn.send(("failed", n, f"internal error in the batch solve: {err!r}", time.perf_counter() - t0))
        elif kind == "stop":
            return


def _take_pending(conn: Connection, take) -> bool:
    """Add the messages that arrived during a solve (the parent asks for no other solve meanwhile).

    Returns whether a stop request came with them.
    """
    while conn.poll(0):
        try:
            kind, body = conn.recv()
        except (EOFError, OSError):
            return True
        if kind == "data":
            take(body)
        elif kind == "stop":
            return True
    return False


def _refold(anchor, estimator: Estimator, recent: collections.deque, n: int,
            done: Refolded | None = None) -> Refolded | None:
    """The frames the solve of the first ``n`` messages did not use (and ``done`` has not folded yet),
    folded at its anchor: in this process, not the service's worker (at 5x real time ~200-400 frames
    after each solve, 30-80 ms of it)."""
    if anchor is None:
        recent.clear()
        return None
    while recent and recent[0][0] < n and recent[0][1].stamp <= anchor.stamp_limit:
        recent.popleft()  # in the solve (the frames come in stamp order, bar a few)
    seen = set(done.folded) if done is not None else set()
    frames = [f for f in recent if (f[0] >= n or f[1].stamp > anchor.stamp_limit) and f[0] not in seen]
    try:
        live, folded = refold_at(anchor, frames, (estimator.joints.stamps, estimator.joints.positions),
                                 done.live if done is not None else None)
    except EyesyncError as err:  # the service folds them itself
        log.warning("refold at the new anchor failed: %s", err)
        return None
    return Refolded(live, (done.folded if done is not None else []) + folded)


class Relinearizer:
    """Handle on the solver process. ``feed`` messages, ``request`` a solve, ``poll`` for its answer."""

    def __init__(self, config: EstimatorConfig, nice: int = 0):
        self._child = ChildProcess("service.relinearizer", [int(nice)], name="batch")
        self._child.send(("config", config))
        self.forwarded = 0
        self.busy = False  # a solve was requested and has not answered yet
        self.requested_n = 0

    def feed(self, messages: list[tuple[str, bytes]]) -> None:
        if messages:
            # Pickled now: while the child solves (seconds), what waits here is one compact bytes object per
            # batch, not a tuple and a bytes object per message (half the memory of a backlog).
            self._child.send(pickle.dumps(("data", messages), protocol=pickle.HIGHEST_PROTOCOL))
            self.forwarded += len(messages)

    def request(self) -> None:
        """Ask for a solve of everything forwarded so far (one at a time)."""
        if not self.busy:
            self._child.send(("solve", None))
            self.busy, self.requested_n = True, self.forwarded

    def poll(self, timeout: float = 0.0) -> Solved | None:
        if not self.busy or not self._child.poll(timeout):
            return None
        try:
            msg = self._child.recv()
        except (EOFError, OSError):
            self.busy = False
            return Solved(self.forwarded, None, None, 0.0, error="the batch solver process ended")
        except Exception as err:  # noqa: BLE001 - an answer that cannot be read is reported, not waited for
            self.busy = False
            return Solved(self.requested_n, None, None, 0.0, error=f"unreadable batch answer: {err!r}")
        self.busy = False
        if msg[0] == "solved":
            return Solved(msg[1], msg[2], msg[3], msg[4], refolded=msg[5])
        return Solved(msg[1], None, None, msg[3], error=msg[2])

    def wait(self, timeout: float) -> Solved | None:
        """Block until the pending solve answers (``None`` after ``timeout`` s)."""
        return self.poll(timeout)

    @property
    def pid(self) -> int | None:
        return self._child.pid

    def close(self) -> None:
        self._child.close(("stop", None))


if __name__ == "__main__":
    _child(Connection(int(sys.argv[1])), int(sys.argv[2]) if len(sys.argv) > 2 else 0)

"""The batch solve in its own process: the live service's periodic relinearization.

GTSAM and numpy hold the GIL for a whole solve (docs/stack.md: Zenoh callbacks waited 642 ms), and a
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

A child that dies (``kill -9``, a crash, the OOM killer) is replaced (``Relinearizer.poll``): the new one
is sent again every batch of messages the old one had (the parent keeps them, up to ``replay_bytes``);
when older ones were let go, it first reads the log files (``("replay", [path, ...])``: duplicates of the
batches sent again are dropped by seq and stamp), then ``("resume", n)`` numbers the stream on. A solve
that was under way is asked for again, so ``wait`` still gives the final answer.
"""

from __future__ import annotations

import collections
import ctypes
import gc
import logging
import os
import pickle
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.kernels import load_cached
from eyesync.service.child_process import ChildProcess
from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.service.frame_ledger import used_by_batch
from eyesync.service.incremental import Refolded, refold_at
from eyesync.service.log import LogError, read_log
from eyesync.service.messages import LineDetection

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


def freeze_heap() -> None:
    """``gc.freeze()`` after a full collection: what exists now (the imports' and numba's hundreds of
    thousands of objects, none of them garbage) is no longer scanned by each full collection, which had
    held the GIL 70-200 ms (the live worker's frames then came up to 200 ms late at 5x real time)."""
    gc.collect()
    gc.freeze()


# s the solver process spends folding frames into a new answer before sending it (at 5x real time ~200-400
# frames come during a solve, 30-80 ms of folding).
REFOLD_BUDGET_S = 0.15


def _child(conn: Connection, nice: int = 0) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if nice:
        os.nice(nice)
    kind, config = conn.recv()
    load_cached()  # the kernels' machine code now, not inside the first solve (at 5x: 4.3 s instead of 0.6)
    freeze_heap()
    try:
        conn.send(("ready",))  # its first word (imports and kernels took ~1.6 s: the service's status says it)
    except OSError:  # the service stopped meanwhile (a broken pipe): nothing to serve
        return
    estimator = Estimator(config)
    received = 0
    # Line frames the next answer may have to fold in live, with their index in the stream (bounded: while
    # solves fail, nothing prunes it).
    recent: collections.deque[tuple[int, LineDetection]] = collections.deque(maxlen=20_000)

    def take(body) -> None:
        nonlocal received

        def line_frame(i: int, topic: str, accepted: bool) -> None:
            if accepted and topic == "camera/line":
                recent.append((received + i, estimator.lines[-1]))

        estimator.add_all(body, line_frame)
        received += len(body)
        _bound_joints(estimator)

    while True:
        try:
            kind, body = conn.recv()
        except (EOFError, OSError):
            return
        if kind == "data":
            take(body)
        elif kind == "replay":  # a restarted child: the logs first (not numbered: before the stream)
            for path in body:
                try:
                    estimator.add_all((rec.topic, rec.data) for rec in read_log(path))
                except LogError as err:
                    log.warning("rebuilding the batch solver: %s", err)
            _bound_joints(estimator)
        elif kind == "resume":
            received = body
        elif kind == "solve":  # the pipe is ordered: every message forwarded before the request is in
            t0 = time.perf_counter()
            n = received
            try:
                est = estimator.solve()
                anchor = estimator.last_line_anchor
                seconds = time.perf_counter() - t0
                stop = _take_pending(conn, take)
                # Bounded: refolding thousands of frames into a first anchor made its answer 9 s late at 5x
                # real time; the service folds what is left, a few per pass.
                deadline = time.perf_counter() + REFOLD_BUDGET_S
                live = _refold(anchor, estimator, recent, n, deadline=deadline)
                for _ in range(3):  # and those that came meanwhile: the service is left with a few
                    if stop or live is None or not conn.poll(0) or time.perf_counter() >= deadline:
                        break
                    stop = _take_pending(conn, take)
                    live = _refold(anchor, estimator, recent, n, live, deadline=deadline)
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


# Without line frames, the batch needs only the joint states around camera stamps; the others are dropped
# once there are more than this many (a board-only run kept every state, 3.6 million an hour at 1 kHz).
_MAX_JOINTS_WITHOUT_LINES = 200_000
_JOINTS_RECENT_S = 10.0  # s of the newest joint states always kept: camera messages arrive after them


def _bound_joints(estimator: Estimator, max_joints: int = _MAX_JOINTS_WITHOUT_LINES) -> None:
    """Drop the joint states no camera message can use (only while there is no line frame: a line frame
    needs the joint states all along it, and ``max_line_frames`` bounds those)."""
    joints = estimator.joints
    if estimator.lines or len(joints) <= max_joints:
        return
    c = estimator.config
    margin = c.static_window + 2 * c.line.dt_prior_sigma + 0.1
    t = joints.stamps
    keep = t >= t[-1] - _JOINTS_RECENT_S - margin
    cams = np.sort([d.stamp for d in estimator.targets])
    if len(cams):  # the nearest camera stamp to each joint state
        i = np.clip(np.searchsorted(cams, t), 1, len(cams)) - 1
        near = np.minimum(np.abs(t - cams[i]), np.abs(t - cams[np.minimum(i + 1, len(cams) - 1)]))
        keep |= near <= margin
    dropped = joints.prune(keep)
    log.info("dropped %d joint states far from every camera stamp (no line frames)", dropped)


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
            done: Refolded | None = None, *, deadline: float = np.inf) -> Refolded | None:
    """The frames the solve of the first ``n`` messages did not use (and ``done`` has not folded yet),
    folded at its anchor: in this process, not the service's worker (at 5x real time ~200-400 frames
    after each solve, 30-80 ms of it)."""
    if anchor is None:
        recent.clear()
        return None

    def used(f: tuple[int, LineDetection]) -> bool:
        return used_by_batch(f[0], f[1].stamp, n_messages=n, stamp_limit=anchor.stamp_limit)

    while recent and used(recent[0]):
        recent.popleft()  # in the solve (the frames come in stamp order, bar a few)
    seen = set(done.folded) if done is not None else set()
    frames = [f for f in recent if not used(f) and f[0] not in seen]
    joints = (estimator.joints.stamps, estimator.joints.positions)
    try:
        live, folded = refold_at(anchor, frames, joints, done.live if done is not None else None, deadline=deadline)
        ids = set(seen) | set(folded)
        live, ids = _further_passes(live, [f for f in recent if f[0] in ids], joints, deadline=deadline)
    except EyesyncError as err:  # the service folds them itself
        log.warning("refold at the new anchor failed: %s", err)
        return None
    return Refolded(live, ids)


# ServiceConfig.diverge_sigma's default: the child takes the further passes the service would take first
DIVERGE_SIGMA = 3.0


def _further_passes(live, frames: list[tuple[int, LineDetection]], joints, *, deadline: float):
    """The further Gauss-Newton passes due (``IncrementalLine.relinearization_due``) over ``frames``, those folded
    into ``live``, until none is due or ``deadline``: a new anchor far from the frames since its snapshot (the
    first pass along the line) reaches the service converged, instead of the worker folding all of them again a
    few times (at 5x real time 200-400 frames). Returns the updater and the indices of the frames in it (a pass
    leaves out a frame it cannot fold; one cut short by the deadline, or failing, is not taken)."""
    ids = [f[0] for f in frames]
    while live.frames and time.perf_counter() < deadline:
        live.estimate({})
        if not live.relinearization_due(DIVERGE_SIGMA):
            break
        try:  # the frames folded already, as the service refolds them (ready at the last point's dt)
            again, kept = refold_at(live.anchor, frames, joints, live.relinearized(), deadline=deadline)
        except EyesyncError as err:  # as in the service: the pass is not taken
            log.info("further pass at the new anchor failed: %s", err)
            break
        if time.perf_counter() >= deadline:
            break
        live, ids = again, kept
        frames = [f for f in frames if f[0] in set(kept)]
    return live, ids


class Relinearizer:
    """Handle on the solver process. ``feed`` messages, ``request`` a solve, ``poll`` for its answer.

    ``poll`` also watches the process: one that died is replaced and given everything again (module
    docstring). ``log_paths``: the log files to rebuild from when the batches kept (``replay_bytes``) no
    longer reach back to the start. ``lost``: a reason when it could not be restored with all the data.
    """

    def __init__(self, config: EstimatorConfig, nice: int = 0, *, replay_bytes: int = 64 * 2**20,
                 log_paths: Callable[[], list[Path]] | None = None):
        self._config, self._nice = config, nice
        self.replay_bytes = replay_bytes
        self._log_paths = log_paths
        self._kept: collections.deque[tuple[int, bytes]] = collections.deque()  # (messages, pickled batch)
        self._kept_bytes = 0
        self._kept_from = 0  # index in the stream of the first message kept
        self.forwarded = 0
        self.busy = False  # a solve was requested and has not answered yet
        self.requested_n = 0
        self.restarts = 0
        self._failed_restarts = 0  # restarts since the last answer
        self.lost: str | None = None  # why its solves miss data, or why there are none any more
        self._gave_up = False
        self._child = self._spawn()

    def _spawn(self) -> ChildProcess:
        child = ChildProcess("eyesync.service.relinearizer", [int(self._nice)], name="batch")
        child.send(("config", self._config))
        self.ready = False  # until its first word: imports and cached kernels loaded
        return child

    def feed(self, messages: list[tuple[str, bytes]]) -> None:
        if messages:
            # Pickled now: while the child solves (seconds), what waits here is one compact bytes object per
            # batch, not a tuple and a bytes object per message (half the memory of a backlog).
            blob = pickle.dumps(("data", messages), protocol=pickle.HIGHEST_PROTOCOL)
            self._child.send(blob)
            self.forwarded += len(messages)
            self._kept.append((len(messages), blob))  # the same bytes object: kept at no extra cost until sent
            self._kept_bytes += len(blob)
            while self._kept_bytes > self.replay_bytes and len(self._kept) > 1:
                n, old = self._kept.popleft()
                self._kept_bytes -= len(old)
                self._kept_from += n

    @property
    def pending_bytes(self) -> int:
        """Bytes fed and not yet read by the child (it reads between solves)."""
        return self._child.pending_bytes

    def request(self) -> None:
        """Ask for a solve of everything forwarded so far (one at a time)."""
        if not self.busy and not self._gave_up:
            self._child.send(("solve", None))
            self.busy, self.requested_n = True, self.forwarded

    def poll(self, timeout: float = 0.0) -> Solved | None:
        if not self._gave_up and not self._child.alive:
            self._restart()
        if not self.ready:  # the child's first word comes before any answer
            try:
                if not self._child.poll(timeout if self.busy else 0.0):
                    return None
                self.ready = self._child.recv()[0] == "ready"
            except (EOFError, OSError):
                self._restart()
                return None
            timeout = 0.0
        if not self.busy or not self._child.poll(timeout):
            return None
        try:
            msg = self._child.recv()
        except (EOFError, OSError):  # it died while we waited: replaced, the solve asked for again
            self._restart()
            return None
        except Exception as err:  # noqa: BLE001 - an answer that cannot be read is reported, not waited for
            self.busy = False
            return Solved(self.requested_n, None, None, 0.0, error=f"unreadable batch answer: {err!r}")
        self.busy = False
        self._failed_restarts = 0
        if msg[0] == "solved":
            return Solved(msg[1], msg[2], msg[3], msg[4], refolded=msg[5])
        return Solved(msg[1], None, None, msg[3], error=msg[2])

    def _restart(self) -> None:
        """Replace a dead child: a new one, sent everything the old one had, and the pending solve."""
        status = self._child.returncode
        self._child.close(timeout=1.0)  # reaped: no zombie
        self._failed_restarts += 1
        if self._failed_restarts > _MAX_RESTARTS:
            self.lost = f"the batch solver process died {_MAX_RESTARTS} times in a row; not restarted"
            self.busy, self._gave_up = False, True
            log.error("%s", self.lost)
            return
        self._child = self._spawn()
        self.restarts += 1
        if self._kept_from > 0:  # the batches kept no longer reach back to the start: the logs first
            paths = self._log_paths() if self._log_paths is not None else []
            if paths:
                self._child.send(("replay", [str(p) for p in paths]))
            else:
                self.lost = (f"the batch solver process was restarted without the first {self._kept_from} messages "
                             f"(no log to rebuild from)")
            self._child.send(("resume", self._kept_from))
        for _, blob in self._kept:
            self._child.send(blob)
        if self.busy:
            self._child.send(("solve", None))
            self.requested_n = self.forwarded
        log.error("the batch solver process died (exit status %s); restarted (pid %s) with %d messages sent again",
                  status, self._child.pid, self.forwarded - self._kept_from)

    def wait(self, timeout: float) -> Solved | None:
        """Block until the pending solve answers (``None`` after ``timeout`` s), through restarts."""
        t_end = time.monotonic() + timeout
        while self.busy:
            got = self.poll(min(max(t_end - time.monotonic(), 0.0), 0.5))
            if got is not None or time.monotonic() >= t_end:
                return got
        return None

    @property
    def pid(self) -> int | None:
        """The solver process's pid (None once given up)."""
        return None if self._gave_up else self._child.pid

    def close(self) -> None:
        self._child.close(("stop", None))


_MAX_RESTARTS = 5  # a child that dies this often without answering is not started again


if __name__ == "__main__":
    _child(Connection(int(sys.argv[1])), int(sys.argv[2]) if len(sys.argv) > 2 else 0)

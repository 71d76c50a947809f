"""The life of each line frame in the live service, and the estimate each camera message first enters.

A line frame (``camera/line``) goes through these states (``Frame.state``)::

    WAITING  --joint states after its exposure arrived-->  READY  --taken to fold-->  FOLDING
    WAITING  --not placed within max_frame_wait-->  HELD
    FOLDING  --the live fold used it-->  LIVE
    FOLDING  --no live estimate, a fold error, or the fold could not use it-->  HELD
    READY    --the adopted batch or the solver process had it already-->  LIVE (no fold)
    LIVE / HELD  --refolded into a batch answer being adopted-->  LIVE (when the adoption ends)
    HELD     --a first batch answer switched in before it was refolded-->  READY

and leaves the ledger once a batch answer that used it (``used_by_batch``) has been adopted. ``HELD``
frames wait for a batch solve: the live estimate does not include them.

A batch answer is adopted in steps (``Adoption``): the frames since its snapshot that it did not use are
refolded into its anchor a few at a time while the old live estimate keeps publishing; frames folded
live meanwhile join the refold. A newer answer replaces one still being adopted.

Latency: ``published()`` gives the arrival times of the camera messages that the estimate being published
is the first to include, each message once. A frame the live fold could not use is not credited at the
next publish but when an estimate that includes it (a batch answer) is.

No I/O, no clock, no threads: the service calls it from its worker with the times it measured.
"""

from __future__ import annotations

import collections
import itertools
from dataclasses import dataclass, field

import numpy as np

WAITING, READY, FOLDING, LIVE, HELD = "waiting", "ready", "folding", "live", "held"


def used_by_batch(index: int, stamp: float, *, n_messages: int, stamp_limit: float) -> bool:
    """Whether the batch solve of the first ``n_messages`` forwarded messages used a line frame.

    ``index``: the frame's position in the stream forwarded to the batch solver; ``stamp`` (s): its camera
    stamp. The batch skips frames stamped past ``stamp_limit`` (their joint states had not all arrived).
    """
    return index < n_messages and stamp <= stamp_limit


@dataclass(frozen=True)
class BatchRef:
    """What the ledger needs of a batch answer: the messages it solved and its line stamp limit (s)."""

    n_messages: int
    stamp_limit: float = np.inf  # inf: no line anchor, every frame of the snapshot counts as used

    def used(self, f: "Frame") -> bool:
        return used_by_batch(f.index, f.stamp, n_messages=self.n_messages, stamp_limit=self.stamp_limit)


@dataclass(eq=False)
class Frame:
    """One line frame. ``det``: its detection (the ledger reads only ``stamp``)."""

    det: object
    stamp: float  # s, the camera stamp
    index: int  # position in the stream forwarded to the batch solver
    arrival_ns: int
    state: str = WAITING
    ready_ns: int = 0  # when its joint states were there (READY)
    held_ns: int = 0  # when it became HELD
    credited: bool = False  # its arrival-to-estimate time has been taken


@dataclass(eq=False)
class Adoption:
    """A batch answer being adopted: the frames still to refold into it. ``payload``: the service's
    (answer, live estimate), carried, not read."""

    batch: BatchRef
    payload: object
    redo: collections.deque
    done: set  # indices of the frames folded into it already by the solver process
    overlap: int = 0  # frames refolded that its Estimate counts already (the batch skipped them)
    into: set = field(default_factory=set)  # frames refolded whole (the fold used every one)


class FrameLedger:
    """Every line frame not yet used by the adopted batch answer, with its state (module docstring)."""

    def __init__(self):
        self.batch: BatchRef | None = None  # the adopted batch answer
        self.adoption: Adoption | None = None
        self.live_overlap = 0  # frames in the live estimate that the batch's Estimate counts already
        self.counts = {"folded": 0, "waiting_for_batch": 0, "not_placed": 0}
        self._waiting: collections.deque[Frame] = collections.deque()  # arrival order
        self._ready: list[Frame] = []
        self._unbatched: list[Frame] = []  # frames the adopted batch did not use (any state)
        self._in_live: set[int] = set()  # frames the solver process folded into the live estimate
        self._targets: list[tuple[int, int]] = []  # other camera messages: (index, arrival ns), for a batch
        self._due: list[tuple[int, Frame | None]] = []  # (arrival ns, frame): in the next estimate published

    # -- arrivals -------------------------------------------------------------------------------------

    def line_frame(self, det, stamp: float, index: int, arrival_ns: int) -> Frame:
        f = Frame(det, float(stamp), index, arrival_ns)
        self._waiting.append(f)
        self._unbatched.append(f)
        return f

    def other_camera(self, index: int, arrival_ns: int) -> None:
        """A camera message only a batch solve takes (a board view): credited when one that has it is adopted."""
        self._targets.append((index, arrival_ns))

    def replayed(self) -> None:
        """Everything so far came from old logs: it enters through the first batch solve, with no latency."""
        for f in itertools.chain(self._waiting, self._ready):
            f.state, f.credited = HELD, True
        self._waiting.clear()
        self._ready.clear()
        self._targets.clear()

    # -- placing and folding live ------------------------------------------------------------------

    @property
    def oldest_waiting_stamp(self) -> float:
        """The camera stamp (s) of the oldest frame waiting for joint states (inf: none)."""
        return self._waiting[0].stamp if self._waiting else np.inf

    @property
    def n_waiting(self) -> int:
        return len(self._waiting)

    @property
    def n_ready(self) -> int:
        return len(self._ready)

    @property
    def oldest_ready_ns(self) -> int | None:
        return self._ready[0].ready_ns if self._ready else None

    def place(self, joints_until: float, lag: float, now_ns: int, max_wait_s: float) -> None:
        """Frames whose joint states reach ``stamp + lag`` (``joints_until``: the last joint stamp, s) are
        READY; those waited for longer than ``max_wait_s`` are not placed: the batch solve places them."""
        while self._waiting:
            f = self._waiting[0]
            if f.stamp + lag <= joints_until:
                f.state, f.ready_ns = READY, now_ns
                self._ready.append(self._waiting.popleft())
            elif (now_ns - f.arrival_ns) * 1e-9 > max_wait_s:
                self._waiting.popleft()
                self.counts["not_placed"] += 1
                if not self._in_estimate(f):
                    self._hold(f, now_ns)
            else:
                break

    def take_ready(self, max_n: int) -> list[Frame]:
        """Up to ``max_n`` ready frames to fold into the live estimate (state FOLDING). Those the adopted
        batch used or the solver process folded already are in the estimate without a fold."""
        taken, self._ready = self._ready[:max_n], self._ready[max_n:]
        fold = []
        for f in taken:
            if self._in_estimate(f):
                self.counts["folded"] += f.index in self._in_live  # by the solver process
            else:
                f.state = FOLDING
                fold.append(f)
        return fold

    def _in_estimate(self, f: Frame) -> bool:
        """Whether the current estimate has ``f`` without a live fold (then it is due for credit)."""
        if (self.batch is not None and self.batch.used(f)) or f.index in self._in_live:
            f.state = LIVE
            self._due.append((f.arrival_ns, f))
            return True
        return False

    def folded(self, frames: list[Frame], *, kept, now_ns: int) -> None:
        """The live fold of ``frames`` (from ``take_ready``) used those at positions ``kept`` (a sequence of
        ints); the others wait for a batch solve. (It had said only how many: when it left one, all waited,
        credited a batch solve later, ~1-2 s: 16 frames are folded at once when catching up.)"""
        kept = set(kept)
        self.counts["folded"] += len(kept)
        self.counts["waiting_for_batch"] += len(frames) - len(kept)
        if self.batch is not None:  # of those now in the live estimate
            self.live_overlap += sum(frames[i].index < self.batch.n_messages for i in kept)
        for i, f in enumerate(frames):
            if i in kept:
                f.state = LIVE
                self._due.append((f.arrival_ns, f))
            else:
                self._hold(f, now_ns)
        self._join_adoption(frames)

    def not_folded(self, frames: list[Frame], now_ns: int) -> None:
        """No live estimate to fold ``frames`` into, or the fold failed: they wait for a batch solve."""
        for f in frames:
            self._hold(f, now_ns)
        self._join_adoption(frames)

    def _hold(self, f: Frame, now_ns: int) -> None:
        if f.state != HELD:
            f.state, f.held_ns = HELD, now_ns

    def _join_adoption(self, frames: list[Frame]) -> None:
        """Frames tried live while a batch answer is adopted are refolded into it too."""
        a = self.adoption
        if a is not None:
            a.redo.extend(f for f in frames if not a.batch.used(f) and f.index not in a.done)

    # -- adopting a batch answer -----------------------------------------------------------------------

    def begin_adoption(self, batch: BatchRef, *, done: set | frozenset = frozenset(), final: bool = False,
                       payload=None) -> Adoption:
        """Start adopting a batch answer (replaces one being adopted). ``done``: indices of the frames the
        solver process folded into it; ``final``: the last solve of everything, taken as it is (the frames
        of its snapshot that it skipped are not refolded, as ``eyesync solve`` of the log skips them)."""
        done = set(done)
        redo = collections.deque(
            f for f in self._unbatched
            if f.state not in (WAITING, READY) and not batch.used(f) and f.index not in done
            and not (final and f.index < batch.n_messages))
        self.adoption = Adoption(batch, payload, redo, done, overlap=sum(i < batch.n_messages for i in done))
        return self.adoption

    def next_refold(self, max_n: int) -> list[Frame]:
        """The next ``max_n`` frames to refold into the answer being adopted."""
        a = self.adoption
        chunk = [a.redo.popleft() for _ in range(min(max_n, len(a.redo)))]
        a.overlap += sum(f.index < a.batch.n_messages for f in chunk)
        return chunk

    def refolded(self, frames: list[Frame], *, kept) -> None:
        """The refold of ``frames`` (from ``next_refold``) into the answer being adopted used those at
        positions ``kept``."""
        self.adoption.into.update(frames[i].index for i in kept)

    def finish_adoption(self, now_ns: int, *, requeue: bool = False) -> Adoption:
        """The answer being adopted replaces the batch answer and the live estimate: its frames are due.

        ``requeue``: the frames still to refold into it are READY again (the live fold takes them, oldest
        first) instead of waiting for the next batch answer: a first answer switches in at once.
        """
        a, self.adoption = self.adoption, None
        left = set(a.redo) if requeue else set()
        requeued = []
        self.batch, self._in_live, self.live_overlap = a.batch, a.done, a.overlap
        keep = []
        for f in self._unbatched:
            if f.state in (WAITING, READY):  # resolved when taken (``take_ready``)
                if not a.batch.used(f):
                    keep.append(f)
                continue
            if a.batch.used(f):
                self._due.append((f.arrival_ns, f))
                continue
            keep.append(f)
            if f.index in a.into or f.index in a.done:
                f.state = LIVE
                self._due.append((f.arrival_ns, f))
            elif f in left:
                f.state, f.ready_ns = READY, now_ns
                requeued.append(f)
            else:
                self._hold(f, now_ns)  # not in the new live estimate: waits for the next batch
        self._unbatched = keep
        self._ready = sorted(requeued, key=lambda f: f.index) + self._ready
        targets = []
        for index, t in self._targets:
            if index < a.batch.n_messages:
                self._due.append((t, None))
            else:
                targets.append((index, t))
        self._targets = targets
        return a

    def reset_live(self, now_ns: int) -> None:
        """The live estimate is gone (a worker error): its frames wait for the next batch answer."""
        self.adoption, self._in_live, self.live_overlap = None, set(), 0
        for f in self._unbatched:
            if f.state in (LIVE, FOLDING):
                self._hold(f, now_ns)
        self._due = [(t, f) for t, f in self._due if f is None or (self.batch is not None and self.batch.used(f))]

    # -- publishing and status -------------------------------------------------------------------------

    @property
    def due(self) -> bool:
        """Camera messages are in the estimate that have not been published yet."""
        return bool(self._due)

    def published(self) -> list[int]:
        """The estimate built now is published: the arrival times (ns) of the messages it is the first to include."""
        out = []
        for t, f in self._due:
            if f is None:
                out.append(t)
            elif not f.credited:
                f.credited = True
                out.append(t)
        self._due = []
        return out

    def status(self, now_ns: int) -> dict:
        """Counts for the service's status: cumulative ones and the frames in each waiting state now."""
        held = [f.held_ns for f in self._unbatched if f.state == HELD and not f.credited]
        return dict(self.counts, waiting_for_joints=len(self._waiting), held_to_fold=len(self._ready),
                    # frames in no estimate yet, waiting for a batch solve, and how long the oldest has waited
                    held_for_batch=len(held),
                    held_for_batch_oldest_s=(now_ns - min(held)) * 1e-9 if held else None)

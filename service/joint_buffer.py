"""Joint states in robot-clock order, with interpolation at camera times.

Messages may arrive out of order, twice, or not at all; the buffer keeps them
sorted by stamp and remembers what it holds in ``seen`` (a ``SeqWindow``: the caller refuses
duplicates with ``messages.check_seq``, the one rule of every topic).
"""

from __future__ import annotations

import bisect
import collections
import operator

import numpy as np

from eyesync.service.messages import JointState


class JointBuffer:
    """Sorted joint states. ``stamps`` (M,) s, ``positions`` (M, n) rad (n from the first state)."""

    def __init__(self):
        self._stamps: list[float] = []
        self._seqs: list[int] = []
        self._positions: list[np.ndarray] = []
        self.seen = SeqWindow(None)  # the seqs and stamps held (rebuilt by ``prune``)
        self.out_of_order = 0
        self.added = 0  # states ever added, pruned ones too
        self._seq_range: tuple[int, int] | None = None  # lowest and highest seq ever added (``gaps``)
        self._cache = None

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, js: JointState) -> None:
        """Insert one state that ``seen`` has just accepted (``messages.check_seq``)."""
        i = bisect.bisect_right(self._stamps, js.stamp)
        if i < len(self._stamps):
            self.out_of_order += 1
        self._stamps.insert(i, js.stamp)
        self._seqs.insert(i, js.seq)
        self._positions.insert(i, js.position)
        self._counted(js.seq, js.seq, 1)
        self._cache = None

    def _counted(self, lo: int, hi: int, n: int) -> None:
        self.added += n
        self._seq_range = (lo, hi) if self._seq_range is None else (min(lo, self._seq_range[0]),
                                                                    max(hi, self._seq_range[1]))

    def add_batch(self, stamps: list[float], seqs: list[int], positions: np.ndarray) -> None:
        """``add`` of states [B] s, [B] seqs, (B, n) rad that ``seen.check_batch`` has just accepted."""
        t, positions = list(stamps), np.array(positions, dtype=float)  # a copy: rows of it are kept
        positions.flags.writeable = False
        if (not self._stamps or t[0] >= self._stamps[-1]) and rising(t):
            self._stamps.extend(t)
            self._seqs.extend(seqs)
            self._positions.extend(positions)
            self._counted(min(seqs), max(seqs), len(t))
            self._cache = None
            return
        for stamp, seq, q in zip(t, seqs, positions):
            self.add(JointState(stamp, seq, q))

    def prune(self, keep: np.ndarray) -> int:
        """Drop the states where ``keep`` (M,) bool is False (their seqs are forgotten too). Returns the count."""
        keep = np.asarray(keep, bool)
        self._stamps = [t for t, k in zip(self._stamps, keep) if k]
        self._positions = [q for q, k in zip(self._positions, keep) if k]
        self._seqs = [n for n, k in zip(self._seqs, keep) if k]
        self.seen = SeqWindow(None)
        for seq, stamp in zip(self._seqs, self._stamps):
            self.seen.check(seq, stamp)
        self._cache = None
        return int((~keep).sum())

    def _arrays(self):
        if self._cache is None:
            n = len(self._positions[0]) if self._positions else 0
            self._cache = (np.asarray(self._stamps), np.asarray(self._positions, dtype=float).reshape(len(self._positions), n))
        return self._cache

    @property
    def stamps(self) -> np.ndarray:
        return self._arrays()[0]

    @property
    def positions(self) -> np.ndarray:
        return self._arrays()[1]

    @property
    def gaps(self) -> int:
        """Joint states missing by ``seq`` between the lowest and the highest received (pruned ones count as
        received)."""
        if self._seq_range is None:
            return 0
        return max(0, self._seq_range[1] - self._seq_range[0] + 1 - self.added)

    def bracket(self, t: float, max_gap: float) -> int | None:
        """Index ``i`` with ``stamps[i] <= t <= stamps[i+1]`` and a gap ``<= max_gap`` s, else ``None``."""
        stamps = self.stamps
        i = int(np.searchsorted(stamps, t, side="right")) - 1
        if i < 0 or i + 1 >= len(stamps):
            if len(stamps) and i == len(stamps) - 1 and t == stamps[-1] and i > 0:
                i -= 1
            else:
                return None
        if stamps[i + 1] - stamps[i] > max_gap:
            return None
        return i

    def interpolate(self, t: float, max_gap: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Joint angles (n,) and rates (n,) rad/s at ``t``, linear between the states around it."""
        i = self.bracket(t, max_gap)
        if i is None:
            return None
        stamps, pos = self._arrays()
        h = stamps[i + 1] - stamps[i]
        s = (t - stamps[i]) / h if h > 0 else 0.0
        rate = (pos[i + 1] - pos[i]) / h if h > 0 else np.zeros(pos.shape[1])
        return pos[i] + s * (pos[i + 1] - pos[i]), rate


class JointWindow:
    """The most recent ``capacity`` joint states as sorted numpy arrays (the live service's bounded buffer).

    Appends are O(1) while states arrive in stamp order (a late one marks the window for one sort).
    When full, the older half is dropped: memory stays bounded however long the service runs.
    """

    def __init__(self, capacity: int = 60_000):
        self.capacity = capacity
        self._t = np.empty(capacity)
        self._q = np.empty((capacity, 0))  # widened to the robot's n joints by the first state
        self._n = 0
        self._sorted = True
        self._last = -np.inf  # the largest stamp (a Python float: read after every state at 5 kHz)
        self.dropped_old = 0  # states pushed out of the window

    def __len__(self) -> int:
        return self._n

    @property
    def n_joints(self) -> int | None:
        """The joints per state it holds (None: none yet)."""
        return self._q.shape[1] if self._n else None

    def add(self, stamp: float, position: np.ndarray) -> None:
        if self._q.shape[1] != len(position):
            if self._n:
                raise ValueError(f"joint window holds {self._q.shape[1]} joints, got {len(position)}")
            self._q = np.empty((self.capacity, len(position)))
        if self._n == self.capacity:
            keep = self.capacity // 2
            self._sort()
            self._t[:keep] = self._t[self._n - keep:self._n]
            self._q[:keep] = self._q[self._n - keep:self._n]
            self.dropped_old += self._n - keep
            self._n = keep
        if stamp < self._last:
            self._sorted = False
        else:
            self._last = float(stamp)
        self._t[self._n] = stamp
        self._q[self._n] = position
        self._n += 1

    def add_batch(self, stamps: list[float], positions: np.ndarray) -> None:
        """``add`` of states [B] s, (B, n) rad in arrival order (stamps a list: the live service takes 1-4 at a time)."""
        if self._n + len(stamps) > self.capacity or self._q.shape[1] != positions.shape[1]:
            for t, q in zip(stamps, positions):
                self.add(t, q)
            return
        a, b = self._n, self._n + len(stamps)
        self._t[a:b] = stamps
        self._q[a:b] = positions
        self._n = b
        if stamps[0] < self._last or not rising(stamps):
            self._sorted = False
        self._last = max(self._last, float(max(stamps)))

    def _sort(self) -> None:
        if not self._sorted:
            order = np.argsort(self._t[:self._n], kind="stable")
            self._t[:self._n] = self._t[:self._n][order]
            self._q[:self._n] = self._q[:self._n][order]
            self._sorted = True

    @property
    def last_stamp(self) -> float:
        return self._last

    @property
    def first_stamp(self) -> float:
        self._sort()
        return float(self._t[0]) if self._n else np.inf

    def around(self, t0: float, t1: float, margin: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Sorted states (copies) covering ``[t0, t1]`` plus ``margin`` samples either side."""
        self._sort()
        t = self._t[:self._n]
        a, b = np.searchsorted(t, t0), np.searchsorted(t, t1, side="right")
        a, b = max(a - margin, 0), min(b + margin, self._n)
        return t[a:b].copy(), self._q[a:b].copy()


def rising(xs: list, strictly: bool = False) -> bool:
    """Whether ``xs`` never falls (``strictly``: always rises); the loop in C (``map`` over ``operator``)."""
    return all(map(operator.lt if strictly else operator.le, xs, xs[1:]))


def publisher_restarted(seq: int, stamp: float | None, max_seq: int, newest_stamp: float) -> bool:
    """Whether a message numbered ``seq`` and stamped ``stamp`` (s) comes from a publisher that counts from 0 again.

    A seq not above the largest seen (``max_seq``) but stamped after everything seen (``newest_stamp``):
    a bridge that restarted (or a new one on the same key). Its messages are new, not duplicates.
    Zenoh's ``sample.source_info`` would name the publisher, but it is empty unless the publisher sets it
    (zenoh-python 1.10) and the log does not keep it; seq and stamp are in every message, live or logged.
    """
    return stamp is not None and seq <= max_seq and stamp > newest_stamp


class SeqWindow:
    """Duplicate detection over the last ``size`` messages of one topic, in bounded memory.

    A message is a duplicate when its ``seq`` and ``stamp`` were both seen (the same message twice). A
    publisher that restarted and counts from 0 again (``publisher_restarted``) starts a new window:
    its data is kept, not refused. Within a window a ``seq`` more than ``size`` below the largest seen
    cannot be checked: it is refused as ``stale``. ``size=None``: unbounded (the batch command).
    """

    def __init__(self, size: int | None = 100_000):
        self.size = size
        self._seen: set[tuple[int, float | None]] = set()
        self._order: collections.deque[tuple[int, float | None]] = collections.deque()
        self._max = -1  # the largest seq of the current window
        self._newest = -np.inf  # the newest stamp seen (s)
        self.restarts = 0  # publishers seen counting from 0 again

    def check(self, seq: int, stamp: float | None = None) -> str | None:
        """``None`` for a new message (remembered), else the reason: ``"duplicate"`` or ``"stale"``."""
        ident = (seq, stamp)
        if ident in self._seen:
            return "duplicate"
        if publisher_restarted(seq, stamp, self._max, self._newest):
            self._max = -1  # a new window; what was seen stays until it ages out (late copies are still found)
            self.restarts += 1
        elif self.size is not None and seq <= self._max - self.size:
            return "stale"
        self._max = max(self._max, seq)
        if stamp is not None:
            self._newest = max(self._newest, stamp)
        self._seen.add(ident)
        if self.size is not None:
            self._order.append(ident)
            if len(self._order) > self.size:
                self._seen.discard(self._order.popleft())
        return None

    def check_batch(self, seqs: list[int], stamps: list[float]) -> bool:
        """``check`` of many messages in order, when all are new: ``True`` (remembered), else ``False`` with
        nothing changed (the caller checks each, for its reason). The common case: seqs rising past the max."""
        seq_list, stamp_list = list(seqs), list(stamps)
        if seq_list[0] <= self._max or not rising(seq_list, strictly=True):
            return False
        idents = list(zip(seq_list, stamp_list))
        if not self._seen.isdisjoint(idents):
            return False
        self._max = seq_list[-1]
        self._newest = max(self._newest, max(stamp_list))
        self._seen.update(idents)
        if self.size is not None:
            self._order.extend(idents)
            while len(self._order) > self.size:
                self._seen.discard(self._order.popleft())
        return True

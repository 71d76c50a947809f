"""Joint states in robot-clock order, with interpolation at camera times.

Messages may arrive out of order, twice, or not at all; the buffer keeps them
sorted by stamp, drops duplicates (same ``seq``) and counts gaps in ``seq``.
"""

from __future__ import annotations

import bisect

import numpy as np

from service.messages import JointState


class JointBuffer:
    """Sorted joint states. ``stamps`` (M,) s, ``positions`` (M, 6) rad."""

    def __init__(self):
        self._stamps: list[float] = []
        self._seqs: list[int] = []
        self._positions: list[np.ndarray] = []
        self._seen: set[int] = set()
        self.duplicates = 0
        self.out_of_order = 0
        self._cache = None

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, js: JointState) -> bool:
        """Insert one state; ``False`` (and counted) for a duplicate ``seq``."""
        if js.seq in self._seen:
            self.duplicates += 1
            return False
        self._seen.add(js.seq)
        i = bisect.bisect_right(self._stamps, js.stamp)
        if i < len(self._stamps):
            self.out_of_order += 1
        self._stamps.insert(i, js.stamp)
        self._seqs.insert(i, js.seq)
        self._positions.insert(i, js.position)
        self._cache = None
        return True

    def _arrays(self):
        if self._cache is None:
            self._cache = (np.asarray(self._stamps), np.asarray(self._positions).reshape(-1, 6))
        return self._cache

    @property
    def stamps(self) -> np.ndarray:
        return self._arrays()[0]

    @property
    def positions(self) -> np.ndarray:
        return self._arrays()[1]

    @property
    def gaps(self) -> int:
        """Joint states missing by ``seq`` between the first and the last received."""
        if not self._seqs:
            return 0
        return max(self._seqs) - min(self._seqs) + 1 - len(self._seqs)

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
        """Joint angles (6,) and rates (6,) rad/s at ``t``, linear between the states around it."""
        i = self.bracket(t, max_gap)
        if i is None:
            return None
        stamps, pos = self._arrays()
        h = stamps[i + 1] - stamps[i]
        s = (t - stamps[i]) / h if h > 0 else 0.0
        rate = (pos[i + 1] - pos[i]) / h if h > 0 else np.zeros(6)
        return pos[i] + s * (pos[i + 1] - pos[i]), rate

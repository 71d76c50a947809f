"""Further Gauss-Newton passes of the live fold (``IncrementalLine.relinearization_due``) on a weak early anchor.

The example's first 14 line frames (test motion) give a batch whose dt is ~16 ms off what 10 frames more say (its
sigma 2.3 ms; the batch of the 10 more: 0.12 ms). One linear fold cannot follow that. With a pass taken only once
half as many frames again had come since the last, the live estimate was 6.6 (X) and 9.6 (dz) of the batch's
sigmas from the batch of the same data 6 and 12 frames on; with a pass whenever due, 1.3 and 0.8.
"""

from __future__ import annotations

import collections

import numpy as np
import pytest

from eyesync.factors.errors import EyesyncError
from eyesync.service.frame_ledger import used_by_batch
from eyesync.service.incremental import IncrementalLine, refold_at
from eyesync.service.messages import parse
from eyesync.service.relinearizer import _refold
from eyesync.service.server import ServiceConfig
from example_solves import sigma_distances, solved

def _watched_live(messages, cut: int, n: int):
    """The batch of the messages before line frame ``cut`` as the anchor; the messages up to the joint state that
    makes the ``n``-th frame after it ready, taken in order as the service at 1x takes them: each frame folded once
    its joint states have come (past ``stamp`` + the current linearization's dt: a frame waits while a pass has
    moved dt past the joint states there are), a further pass folded whenever ``relinearization_due``. Returns
    the live updater, its anchor's Estimate, and the batch Estimate of the same messages."""
    line_at = [i for i, (t, _) in enumerate(messages) if t == "camera/line"]
    est, anchor_est, _ = solved(messages[:line_at[cut]])
    anchor = est.last_line_anchor
    ready = parse(*messages[line_at[cut + n - 1]]).stamp + anchor.state.dt + 0.04  # joints_after at 250 Hz, and some
    m = next(i for i in range(line_at[cut + n - 1], len(messages))
             if messages[i][0] == "joint_states" and parse(*messages[i]).stamp >= ready) + 1
    same_est, same, lines = solved(messages[:m])
    frames = {i: f for i, f in lines if not used_by_batch(i, f.stamp, n_messages=line_at[cut],
                                                          stamp_limit=anchor.stamp_limit)}
    stamps, positions = same_est.joints.stamps, same_est.joints.positions
    joint_at = np.array([i for i, (t, _) in enumerate(messages[:m]) if t == "joint_states"])
    live, waiting, folded = IncrementalLine(anchor), [], []
    for i in range(m):
        if i in frames:
            waiting.append((i, frames[i]))
        if messages[i][0] != "joint_states" or not waiting:
            continue
        k = int(np.searchsorted(joint_at, i, side="right"))  # the joint states taken so far
        joints = (stamps[:k], positions[:k])
        while waiting:
            live, done = refold_at(live.anchor, waiting[:1], joints, live)
            if not done:
                break  # not ready at this linearization's dt: waits for more joint states
            folded.append(waiting.pop(0))
            live.estimate(anchor_est)
            if live.relinearization_due(ServiceConfig.diverge_sigma):
                try:  # all the frames folded so far, as the service refolds them
                    live, _ = refold_at(live.anchor, folded, joints, live.relinearized())
                except EyesyncError:  # as the service: the pass is not taken
                    pass
    return live, anchor_est, same


@pytest.mark.parametrize("n", [6, 12])
def test_passes_follow_a_weak_early_anchor_to_the_batch_of_the_same_data(example_messages, n):
    live, anchor_est, same = _watched_live(example_messages, 14, n)
    assert live.frames >= n and live.relinearized_frames > 0  # the frames are in, after further passes
    assert max(sigma_distances(anchor_est, same).values()) > 10  # the anchor is far from the same data's batch
    d = sigma_distances(live.estimate(anchor_est), same)
    assert max(d.values()) < 3.0, d
    assert live.refolded <= 5 * live.frames  # the passes' cost: a few folds a frame


def test_the_solver_process_takes_the_passes_due_before_it_answers(example_messages):
    # Its refold of the frames after the snapshot (at 5x real time 200-400): one linear fold on this anchor would
    # leave the service's worker to fold them all again a few times.
    line_at = [i for i, (t, _) in enumerate(example_messages) if t == "camera/line"]
    est, anchor_est, _ = solved(example_messages[:line_at[14]])
    ready = parse(*example_messages[line_at[14 + 11]]).stamp + est.last_line_anchor.state.dt + 0.04
    m = next(i for i in range(line_at[25], len(example_messages))
             if example_messages[i][0] == "joint_states" and parse(*example_messages[i]).stamp >= ready) + 1
    same_est, same, lines = solved(example_messages[:m])
    got = _refold(est.last_line_anchor, same_est, collections.deque(lines), line_at[14])
    assert got.live.relinearized_frames > 0 and len(got.folded) == got.live.frames >= 12
    d = sigma_distances(got.live.estimate(anchor_est), same)
    assert max(d.values()) < 3.0, d

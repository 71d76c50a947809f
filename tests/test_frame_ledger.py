"""The frame ledger alone: every transition of a line frame, and which published estimate credits it."""

import numpy as np

from eyesync.service.frame_ledger import FOLDING, HELD, LIVE, READY, WAITING, BatchRef, FrameLedger, used_by_batch

S = 1_000_000_000  # ns in a second
LAG = 0.01  # s of joint states a frame needs after its stamp


def _frames(ledger, stamps, first_index=0, arrival_ns=0):
    """Line frames at ``stamps`` (s), forwarded as messages first_index, first_index + 1, ..."""
    return [ledger.line_frame(f"det{i}", t, first_index + i, arrival_ns + i) for i, t in enumerate(stamps)]


def _fold_live(ledger, joints_until, now_ns=0, kept=None):
    """Place, take and fold (as the service does) everything ready, the fold using those at positions
    ``kept`` (default all); returns the frames folded."""
    ledger.place(joints_until, LAG, now_ns, max_wait_s=1.0)
    ready = ledger.take_ready(16)
    if ready:
        ledger.folded(ready, kept=range(len(ready)) if kept is None else kept, now_ns=now_ns)
    return ready


def _adopt(ledger, batch, done=(), final=False, refold_waiting=0, now_ns=0):
    """Adopt ``batch``: begin, refold everything (the fold leaving the last ``refold_waiting`` of each chunk), finish."""
    a = ledger.begin_adoption(batch, done=set(done), final=final)
    while a.redo:
        chunk = ledger.next_refold(12)
        ledger.refolded(chunk, kept=range(len(chunk) - refold_waiting))
    return ledger.finish_adoption(now_ns)


def test_the_predicate_is_index_before_the_snapshot_and_stamp_within_the_limit():
    assert used_by_batch(9, 1.0, n_messages=10, stamp_limit=1.0)
    assert not used_by_batch(10, 1.0, n_messages=10, stamp_limit=1.0)  # forwarded after the snapshot
    assert not used_by_batch(9, 1.0 + 1e-9, n_messages=10, stamp_limit=1.0)  # past its joint states
    assert not used_by_batch(0, 0.0, n_messages=10, stamp_limit=-np.inf)  # a board-only answer: no line frame
    assert BatchRef(10).used(FrameLedger().line_frame(None, 5.0, 9, 0))  # no anchor: the snapshot counts


def test_waiting_ready_folding_live_and_credited_once():
    ledger = FrameLedger()
    f, g = _frames(ledger, [1.0, 2.0], arrival_ns=7)
    assert (f.state, g.state) == (WAITING, WAITING) and ledger.oldest_waiting_stamp == 1.0
    ledger.place(1.0 + LAG - 1e-6, LAG, now_ns=5, max_wait_s=1.0)
    assert f.state == WAITING  # its joint states are not all there yet
    ledger.place(1.0 + LAG, LAG, now_ns=5, max_wait_s=1.0)
    assert (f.state, g.state) == (READY, WAITING) and ledger.oldest_ready_ns == 5 and ledger.n_ready == 1
    taken = ledger.take_ready(16)
    assert taken == [f] and f.state == FOLDING and not ledger.due  # not in an estimate before its fold
    ledger.folded(taken, kept=[0], now_ns=5)
    assert f.state == LIVE and ledger.due and ledger.counts["folded"] == 1
    assert ledger.published() == [7] and ledger.published() == []  # once
    assert ledger.status(10)["waiting_for_joints"] == 1 and ledger.status(10)["held_for_batch"] == 0


def test_a_frame_the_fold_left_is_held_and_credited_only_by_a_batch_that_used_it():
    ledger = FrameLedger()
    ledger.begin_adoption(BatchRef(0, -np.inf))  # a board-only anchor (no line frame in it)
    ledger.finish_adoption(0)
    fs = _frames(ledger, [1.0, 1.1], first_index=5, arrival_ns=100)
    _fold_live(ledger, 2.0, now_ns=3 * S, kept=[])  # past the board-only anchor's frame limit
    assert [f.state for f in fs] == [HELD, HELD]
    assert ledger.counts["waiting_for_batch"] == 2  # the service asks for a batch solve early on a change
    assert ledger.published() == []  # the next publish (of the live estimate) does not include them
    st = ledger.status(4 * S)
    assert st["held_for_batch"] == 2 and st["held_for_batch_oldest_s"] == 1.0
    _adopt(ledger, BatchRef(6, 5.0))  # has the first only (the second was forwarded after its snapshot)
    assert sorted(ledger.published()) == [100, 101]  # the first used by it, the second refolded whole into it
    assert fs[1].state == LIVE
    assert ledger.published() == [] and ledger.status(4 * S)["held_for_batch"] == 0


def test_a_partial_fold_credits_the_frames_it_used_and_holds_the_one_it_left():
    """The fold names the frames it used: they are credited at the next publish, the one it left waits for a
    batch answer (when the fold said only how many, all three waited: ~1-2 s for one frame off the curve)."""
    ledger = FrameLedger()
    fs = _frames(ledger, [1.0, 1.1, 1.2], arrival_ns=1)
    _fold_live(ledger, 2.0, kept=[0, 2])
    assert [f.state for f in fs] == [LIVE, HELD, LIVE]
    assert ledger.counts["folded"] == 2 and ledger.counts["waiting_for_batch"] == 1
    assert sorted(ledger.published()) == [1, 3] and ledger.status(0)["held_for_batch"] == 1


def test_not_placed_in_time_and_no_live_estimate_hold_the_frame():
    ledger = FrameLedger()
    late, early = _frames(ledger, [5.0, 0.5], arrival_ns=0)
    ledger.place(1.0, LAG, now_ns=2 * S, max_wait_s=1.0)  # 2 s on, the joint states reach 1.0 s only
    assert late.state == HELD and early.state == READY and ledger.counts["not_placed"] == 1
    ledger.not_folded(ledger.take_ready(16), now_ns=2 * S)  # no live estimate yet
    assert early.state == HELD and ledger.published() == [] and ledger.counts["waiting_for_batch"] == 0
    _adopt(ledger, BatchRef(2))
    assert sorted(ledger.published()) == [0, 1]


def test_a_first_answer_switched_in_at_once_gives_its_frames_back_to_the_live_fold():
    ledger = FrameLedger()
    held = _frames(ledger, [0.1, 0.2, 0.3], first_index=5, arrival_ns=0)
    ledger.place(1.0, LAG, now_ns=0, max_wait_s=1.0)
    ledger.not_folded(ledger.take_ready(16), now_ns=0)  # no live estimate yet: held
    newer = _frames(ledger, [0.4], first_index=8, arrival_ns=3)
    ledger.place(1.0, LAG, now_ns=1, max_wait_s=1.0)  # ready before the answer comes
    a = ledger.begin_adoption(BatchRef(5, 0.0), done={6})  # the solver process refolded one of them
    assert [f.index for f in a.redo] == [5, 7]
    ledger.finish_adoption(2, requeue=True)
    assert [f.state for f in held] == [READY, LIVE, READY] and ledger.published() == [1]
    taken = ledger.take_ready(16)
    assert taken == [held[0], held[2], newer[0]]  # the oldest first
    ledger.folded(taken, kept=range(3), now_ns=3)
    assert sorted(ledger.published()) == [0, 2, 3] and ledger.status(3)["held_for_batch"] == 0


def test_frames_waiting_for_joints_when_a_batch_arrives():
    ledger = FrameLedger()
    used, later = _frames(ledger, [1.0, 2.0], arrival_ns=10)  # both wait for their joint states
    _adopt(ledger, BatchRef(1, 1.5))  # used the first (the solver process had its joint states)
    assert ledger.published() == []  # neither is ready here: nothing credited yet
    assert ledger.n_waiting == 2 and [f.state for f in (used, later)] == [WAITING, WAITING]
    folded = _fold_live(ledger, 3.0)
    assert folded == [later]  # the one the batch used is in its estimate without a fold
    assert sorted(ledger.published()) == [10, 11] and used.state == LIVE


def test_frames_the_solver_process_folded_are_not_folded_again():
    ledger = FrameLedger()
    f, g = _frames(ledger, [1.0, 2.0], first_index=3, arrival_ns=0)
    _fold_live(ledger, 1.5)  # f folded live; g still waiting here
    ledger.published()
    a = _adopt(ledger, BatchRef(2), done={3, 4})  # the solver process refolded both at the new anchor
    assert a.overlap == 0 and ledger.published() == []  # f was credited already; g is not ready here
    assert _fold_live(ledger, 3.0) == [] and ledger.counts["folded"] == 2 and ledger.published() == [1]


def test_adoption_in_steps_with_frames_folded_live_meanwhile():
    ledger = FrameLedger()
    ledger.begin_adoption(BatchRef(0, -np.inf))
    ledger.finish_adoption(0)
    old = _frames(ledger, [1.0 + 0.01 * i for i in range(30)], first_index=10)
    _fold_live(ledger, 2.0)
    _fold_live(ledger, 2.0)
    assert ledger.take_ready(16) == [] and ledger.published() == list(range(30))
    a = ledger.begin_adoption(BatchRef(30, 1.105))  # used frames 10-20 (stamp <= 1.105); 19 are left
    assert [f.index for f in a.redo] == list(range(21, 40)) and a.overlap == 0
    chunk = ledger.next_refold(12)
    ledger.refolded(chunk, kept=range(12))
    assert a.overlap == 9  # frames 21-29 are in its snapshot (it counts them) though it skipped them
    new = _frames(ledger, [3.0, 3.1], first_index=40, arrival_ns=100)
    _fold_live(ledger, 4.0)  # into the old live estimate, and queued for the new one
    assert ledger.published() == [100, 101] and [f.index for f in a.redo][-2:] == [40, 41]
    chunk = ledger.next_refold(12)
    ledger.refolded(chunk, kept=range(len(chunk)))
    assert not a.redo
    ledger.finish_adoption(0)
    assert ledger.batch == BatchRef(30, 1.105) and ledger.live_overlap == 9
    assert all(f.state == LIVE for f in old[11:] + new) and ledger.published() == []  # credited before
    assert ledger.status(0)["held_for_batch"] == 0


def test_a_newer_answer_replaces_one_being_adopted():
    ledger = FrameLedger()
    fs = _frames(ledger, [1.0, 1.1, 1.2, 1.3], arrival_ns=0)
    ledger.place(2.0, LAG, 0, max_wait_s=1.0)
    ledger.not_folded(ledger.take_ready(16), 0)
    assert all(f.state == HELD for f in fs)
    first = ledger.begin_adoption(BatchRef(2, 2.0), payload="first")
    ledger.refolded(ledger.next_refold(1), kept=[0])  # frame 2 refolded into the first answer
    second = ledger.begin_adoption(BatchRef(3, 2.0), payload="second")
    assert ledger.adoption is second and [f.index for f in second.redo] == [3]  # from the frames, not the first
    ledger.refolded(ledger.next_refold(12), kept=[])  # the second cannot fold frame 3 live
    a = ledger.finish_adoption(0)
    assert a.payload == "second" and ledger.batch == BatchRef(3, 2.0) and first.payload == "first"
    assert sorted(ledger.published()) == [0, 1, 2] and fs[3].state == HELD  # 3 waits for the next batch
    assert ledger.status(0)["held_for_batch"] == 1
    _adopt(ledger, BatchRef(4, 2.0))
    assert ledger.published() == [3]


def test_the_final_solve_is_taken_as_it_is():
    ledger = FrameLedger()
    fs = _frames(ledger, [1.0, 1.5, 9.0], arrival_ns=0)
    _fold_live(ledger, 2.0)  # the first two; the third waits for joint states that never come
    ledger.published()
    ledger.place(2.0, LAG, now_ns=5 * S, max_wait_s=1.0)
    a = ledger.begin_adoption(BatchRef(3, 1.2), final=True)
    assert not a.redo  # frame 1 (skipped by it: stamp past its limit) is not refolded, as the log's solve skips it
    ledger.finish_adoption(0)
    assert fs[1].state == HELD and fs[2].state == HELD and ledger.published() == []  # never in an estimate
    assert ledger.status(0)["held_for_batch"] == 1  # the one credited live earlier is not counted again


def test_other_camera_messages_are_credited_with_the_batch_that_has_them():
    ledger = FrameLedger()
    ledger.other_camera(0, 50)
    ledger.other_camera(5, 60)
    _adopt(ledger, BatchRef(3))
    assert ledger.published() == [50]
    _adopt(ledger, BatchRef(6))
    assert ledger.published() == [60]


def test_replayed_messages_enter_with_the_first_batch_and_no_latency():
    ledger = FrameLedger()
    fs = _frames(ledger, [1.0, 1.1])
    ledger.other_camera(2, 0)
    ledger.replayed()
    assert ledger.n_waiting == 0 and all(f.state == HELD for f in fs) and ledger.status(0)["held_for_batch"] == 0
    a = ledger.begin_adoption(BatchRef(3, 1.05))
    assert list(a.redo) == [fs[1]]  # the one the first batch skipped is refolded into it
    ledger.refolded(ledger.next_refold(12), kept=[0])
    ledger.finish_adoption(0)
    assert ledger.published() == [] and fs[1].state == LIVE


def test_reset_live_holds_its_frames_and_keeps_what_the_batch_brings():
    ledger = FrameLedger()
    ledger.other_camera(0, 1)
    _adopt(ledger, BatchRef(1))
    f = _frames(ledger, [1.0], first_index=1, arrival_ns=9)[0]
    _fold_live(ledger, 2.0)
    ledger.begin_adoption(BatchRef(2), payload="being adopted")
    ledger.reset_live(0)  # a worker error: the live estimate and the answer being adopted are gone
    assert ledger.adoption is None and f.state == HELD
    assert ledger.published() == [1]  # the batch's message still comes with the next publish; the frame does not
    _adopt(ledger, BatchRef(2))
    assert ledger.published() == [9]

"""The live fold across the example's join (the following starts 40 cm from where the test motion saw the line).

The live updater continues the anchor's reference across the gap and along the new piece
(``IncrementalLine._continue_at``), so the following's frames fold at once. Folded on an anchor of the whole test
motion, the live estimate is the batch of the same frames but for one known term, the anchor's Gaussian's
(docs/benchmarks.md, "Live vs batch"; ``benchmarks/anchor_ridge.py``); and the batch of the same frames solved on
the live fold's continued reference gives the batch's own answer.
"""

from __future__ import annotations

import numpy as np

import eyesync.service.line_problem as line_problem
from eyesync.service.incremental import IncrementalLine, joint_step, joints_after, refold_at
from eyesync.service.messages import parse
from example_solves import live_cut, sigma_distances, solved

CUT = 130  # line frames before the anchor: the whole test motion; frame 130 is the following's first, 40 cm away
FRAMES = 30  # folded: the following determines da from ~frame 150 on


def test_the_live_fold_across_the_join_is_the_batch_but_the_anchors_bend(monkeypatch, example_messages):
    messages = example_messages
    joint_stamps = [parse(*m).stamp for m in messages if m[0] == "joint_states"]
    step = joint_step(np.asarray(joint_stamps))
    c = live_cut(messages, CUT, FRAMES, joints_after(step) * step)
    anchor, anchor_est, same, frames, joints, m = c.anchor, c.anchor_estimate, c.same, c.frames, c.joints, c.n_messages
    live = IncrementalLine(anchor)
    for f in frames:
        live, _ = refold_at(live.anchor, [f], joints, live)
    assert live.frames >= FRAMES - 2  # every frame folded at once, none waits for a batch solve
    assert anchor.system.curve.length < 0.15 < 0.4 < live.curve.length  # continued across the gap

    got = live.estimate(anchor_est)
    # The anchor's Gaussian: a test motion across the line fixes (1 + dz) cos(da - da*), so the anchor's frames'
    # best dz bends by -(1 + dz) t^2 / 2 when the following moves da by t; a Gaussian holds no such term, and the
    # live dz ends up to that much high (benchmarks/anchor_ridge.py: measured -1.04 x t^2 / 2). Nothing else may
    # be off: a fix of the anchor's Gaussian only shrinks what is left.
    t = same["rotation_error"]["value"] - anchor.state.da
    bend = (1.0 + anchor.state.dz) * t * t / 2.0
    assert abs(t) > 2e-2  # the following moved da by most of the anchor's sigma: the bend is 2-3 sigma
    dz = got["scale_error"]["value"] - same["scale_error"]["value"]
    assert -0.5 * same["scale_error"]["sigma"] < dz < bend + 0.5 * same["scale_error"]["sigma"], (dz, bend)
    d = sigma_distances(got | {"scale_error": same["scale_error"]}, same)
    assert max(d.values()) < 1.0, d  # X, dt and da as the batch

    class LiveReference:  # the batch's line block takes the live fold's curve as its reference
        @staticmethod
        def from_polyline(xy, knot_spacing):
            return live.curve

    monkeypatch.setattr(line_problem, "ReferenceCurve", LiveReference)
    _, on_live, _ = solved(messages[:m])
    d = sigma_distances(on_live, same)
    assert max(d.values()) < 0.5, d

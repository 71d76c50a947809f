"""Batch solves of the example three-phase log and their distances, shared by the live-vs-batch tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eyesync.service.estimator import Estimator
from eyesync.service.frame_ledger import used_by_batch
from eyesync.service.messages import parse


def solved(messages):
    """``Estimator`` of ``messages`` (topic, payload) solved, its Estimate, and its accepted line frames with their
    index in ``messages``."""
    est, lines = Estimator(), []

    def on_message(i, topic, accepted):
        if accepted and topic == "camera/line":
            lines.append((i, est.lines[-1]))

    est.add_all(messages, on_message)
    return est, est.solve(), lines


def sigma_distances(got: dict, batch: dict) -> dict:
    """|got - batch| in the batch's sigmas: X translation per axis, dt, dz, da (those both determine)."""
    d = {f"X_t{a}": abs(x - y) / s for a, x, y, s in zip("xyz", np.asarray(got["T_flange_camera"])[:3, 3],
                                                        np.asarray(batch["T_flange_camera"])[:3, 3],
                                                        batch["hand_eye_sigma"]["trans"])}
    for name in ("time_offset", "scale_error", "rotation_error"):
        if got[name]["value"] is not None and batch[name]["value"] is not None:
            d[name] = abs(got[name]["value"] - batch[name]["value"]) / batch[name]["sigma"]
    return d


@dataclass
class LiveCut:
    """The batch before line frame ``cut`` as the live anchor, and the batch of the same data as the live fold of
    the next frames: ``same`` is the Estimate of ``messages[:n_messages]``, which ends at the joint state that
    makes the last of them ready; ``frames`` (index, detection) are the line frames after the anchor's snapshot,
    ``joints`` (stamps, positions) the joint states of that batch."""

    anchor: object  # LineAnchor
    anchor_estimate: dict
    same: dict
    frames: list
    joints: tuple
    n_messages: int


def live_cut(messages, cut: int, n: int, after_s: float) -> LiveCut:
    """``LiveCut`` of line frames ``cut .. cut + n - 1``; their batch ends at the first joint state ``after_s``
    past the last one's exposure (stamp + the anchor's dt)."""
    line_at = [i for i, (t, _) in enumerate(messages) if t == "camera/line"]
    est, anchor_estimate, _ = solved(messages[:line_at[cut]])
    anchor = est.last_line_anchor
    ready = parse(*messages[line_at[cut + n - 1]]).stamp + anchor.state.dt + after_s
    m = next(i for i in range(line_at[cut + n - 1], len(messages))
             if messages[i][0] == "joint_states" and parse(*messages[i]).stamp >= ready) + 1
    same_est, same, lines = solved(messages[:m])
    frames = [f for f in lines if not used_by_batch(f[0], f[1].stamp, n_messages=line_at[cut],
                                                     stamp_limit=anchor.stamp_limit)]
    return LiveCut(anchor, anchor_estimate, same, frames, (same_est.joints.stamps, same_est.joints.positions), m)

"""Batch solves of the example three-phase log and their distances, shared by the live-vs-batch tests."""

from __future__ import annotations

import numpy as np

from eyesync.service.estimator import Estimator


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

"""Old line frames summarized into one Gaussian factor on the calibration variables (bounded memory).

The live service's batch solver keeps a window of the most recent line frames
(``EstimatorConfig.max_line_frames``). When the window overflows, the oldest
frames' normal equations at the last solution are reduced to the calibration
variables ``[X (6), dt, dz, da, c (m)]`` by a Schur complement over the curve
coefficients, and the frames and their joint states are dropped. The curve is
rebuilt at every solve, so its part of the information cannot carry over; the
frames' information on the curve is given up (conservative), what they said
about the calibration is kept.

The factor is ``0.5 |L^T d - L^-1 g|^2`` with ``d`` the local coordinates from
the linearization point and ``H = L L^T``, ``g`` the frames' gradient there:
the same quadratic as the frames' cost, to a constant. For X, ``d`` is
``X0.localCoordinates(X)`` with the Jacobian taken as identity: it moves by the
correction of the later data, microradians (its exact Jacobian differs from
identity at second order).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np

from service.graph import DA_KEY, DT_KEY, DZ_KEY, OFFSETS_KEY, X_KEY


@dataclass
class LineSummary:
    """``H`` (n, n) and gradient ``g`` (n,) of summarized frames at ``X0``, ``s0`` = [dt, dz, da, c]."""

    H: np.ndarray
    g: np.ndarray
    X0: np.ndarray  # (4, 4)
    s0: np.ndarray  # (3 + m,)
    frames: int
    lateral_points: int  # their points seen off the image centre column (the observability check counts them)

    @property
    def keys(self) -> list[int]:
        return [X_KEY, DT_KEY, DZ_KEY, DA_KEY] + ([OFFSETS_KEY] if len(self.s0) > 3 else [])

    def factor(self) -> gtsam.CustomFactor:
        n = len(self.g)
        w, V = np.linalg.eigh(0.5 * (self.H + self.H.T))
        keep = w > 1e-12 * max(w.max(), 1e-300)
        Lt = (V[:, keep] * np.sqrt(w[keep])).T  # (r, n): Lt^T Lt = H on its range
        rhs = (V[:, keep] / np.sqrt(w[keep])).T @ self.g  # L^-1 g on that range
        X0 = gtsam.Pose3(self.X0)
        s0 = self.s0
        dims = [6, 1, 1, 1] + ([len(s0) - 3] if len(s0) > 3 else [])
        cols = np.cumsum([0] + dims)

        def error(this, values, H):
            d = np.concatenate([X0.localCoordinates(values.atPose3(X_KEY)),
                                [values.atVector(DT_KEY)[0] - s0[0], values.atVector(DZ_KEY)[0] - s0[1],
                                 values.atVector(DA_KEY)[0] - s0[2]]]
                               + ([values.atVector(OFFSETS_KEY) - s0[3:]] if len(s0) > 3 else []))
            if H is not None:
                for i in range(len(dims)):
                    H[i] = np.asfortranarray(Lt[:, cols[i]:cols[i + 1]])
            return Lt @ d - rhs

        assert n == cols[-1]
        return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(int(keep.sum())), gtsam.KeyVector(self.keys), error)


def summarize_images(block, values: gtsam.Values, images_idx: np.ndarray, offset_prior_sigma: float,
                     lateral_points: int) -> LineSummary:
    """The summary of the block's images ``images_idx`` at ``values`` (the block's last solution)."""
    system = block.system
    sub = dataclasses.replace(system, images=system.images.subset(images_idx), freeze_weights=False)
    st = block.state(values)
    ln = sub.evaluate(st, jacobians=True)
    # The coefficients the frames saw are marginalized; the weak offset prior keeps the rest invertible.
    Hw = ln.H_w + np.eye(len(ln.H_w)) / offset_prior_sigma**2
    K = np.linalg.solve(Hw, ln.H_cal_w.T)  # (K, n)
    H = ln.H_cal - ln.H_cal_w @ K
    g = ln.eta_cal - K.T @ ln.eta_w
    s0 = np.concatenate([[st.dt, st.dz, st.da], st.c if st.c is not None else []])
    return LineSummary(0.5 * (H + H.T), g, st.X, s0, len(images_idx), lateral_points)

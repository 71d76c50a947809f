"""Cramer-Rao bound of the board calibration: the inverse Fisher information at the truth.

The graph's information matrix, linearized at the true values without robust
weights, is the Fisher information of the model eyesync solves (its priors
included, so this is the Bayesian bound of that model). Its marginal on X is
the smallest covariance any unbiased estimator of the same data can reach.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from eyesync.service.estimate import hand_eye_covariance_flange
from eyesync.service.solver import marginals
from eyesync.service.graph import (DT_KEY, INTRINSICS_KEY, OFFSETS_KEY, TARGET_KEY, X_KEY, BoardView, MovingView, ProblemSpec,
                           build_board_problem, flange_key)


def hand_eye_crb(spec: ProblemSpec, views: list[BoardView], T_flange_camera: np.ndarray, T_base_target: np.ndarray,
                 T_base_flange: list[np.ndarray], dh_corrections: np.ndarray | None = None,
                 theta: np.ndarray | None = None, moving: list[MovingView] = (),
                 joints: tuple[np.ndarray, np.ndarray] | None = None, time_offset: float = 0.0) -> np.ndarray:
    """Bound on the covariance of X (6, 6), flange frame, ``[rot (rad), trans (m)]``.

    Parameters
    ----------
    spec, views
        As for ``build_board_problem`` (the robust kernel is switched off here).
    T_flange_camera, T_base_target : ndarray, shape (4, 4)
        True hand-eye and board pose.
    T_base_flange : list of ndarray, shape (4, 4)
        True flange pose of each view.
    dh_corrections : ndarray, shape (24,), optional
        True DH corrections (true minus the Setup's DH), ``DH_PARAMS`` per link.
    theta : ndarray, optional
        True intrinsics when they are estimated.
    moving, joints, time_offset
        Board images taken in motion, the joint states, and the true dt.
    """
    problem = build_board_problem(dataclasses.replace(spec, robust="none"), views, moving, joints, time_offset)
    truth = gtsam.Values()
    truth.insert(X_KEY, gtsam.Pose3(T_flange_camera))
    truth.insert(TARGET_KEY, gtsam.Pose3(T_base_target))
    c = None
    if problem.values.exists(OFFSETS_KEY):
        c = np.zeros(len(problem.kinematic_params))
        if dh_corrections is not None:
            c = np.asarray(dh_corrections)[list(problem.kinematic_params)]
        truth.insert(OFFSETS_KEY, c)
    for i, xi in enumerate(problem.flanges.offsets_of(T_base_flange[:len(views)], c)):  # FK(q; c) Exp(xi) = truth
        truth.insert(flange_key(i), xi)
    if problem.values.exists(DT_KEY):
        truth.insert(DT_KEY, np.array([time_offset]))
    if problem.values.exists(INTRINSICS_KEY):
        truth.insert(INTRINSICS_KEY, spec.camera.theta if theta is None else np.asarray(theta))
    cov = marginals(problem.graph, truth).marginalCovariance(X_KEY)
    return hand_eye_covariance_flange(gtsam.Pose3(T_flange_camera), cov)


def expected_errors(cov_flange: np.ndarray) -> tuple[float, float]:
    """RMS Frobenius rotation error and RMS translation error (m) implied by a covariance of X.

    For a small rotation error ``w``, ``||R - R_hat||_F = sqrt(2) |w|``, so
    ``E||.||_F^2 = 2 tr(C_rot)``; likewise ``E|t - t_hat|^2 = tr(C_trans)``.
    """
    return float(np.sqrt(2.0 * np.trace(cov_flange[:3, :3]))), float(np.sqrt(np.trace(cov_flange[3:, 3:])))

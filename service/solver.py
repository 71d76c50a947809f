"""Batch nonlinear least squares over a GTSAM graph, driven from Python.

Why not ``gtsam.LevenbergMarquardtOptimizer``: with Python factors GTSAM's own
optimizers copy the whole ``Values`` on every factor call (shared/NOTES.md,
"hidden copy"); a Python loop over ``graph.linearize(values)`` holds the
``Values`` itself and avoids it. ``benchmarks/solver_choice.py`` measures both.
The loop is Levenberg-Marquardt with Marquardt's diagonal scaling.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

log = logging.getLogger(__name__)


@dataclass
class SolveInfo:
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    converged: bool


def key_dims(values: gtsam.Values) -> dict[int, int]:
    zero = values.zeroVectors()
    return {k: zero.at(k).size for k in values.keys()}


def hessian_diagonal(lin: gtsam.GaussianFactorGraph, dims: dict[int, int]) -> dict[int, np.ndarray]:
    """Diagonal of ``A^T A`` per variable (the pybind wrapper lacks ``hessianDiagonal``)."""
    diag = {k: np.zeros(d) for k, d in dims.items()}
    for i in range(lin.size()):
        f = lin.at(i)
        if f is None:
            continue
        A = f.jacobian()[0]
        col = 0
        for k in f.keys():
            d = dims[k]
            diag[k] += np.einsum("ij,ij->j", A[:, col:col + d], A[:, col:col + d])
            col += d
    return diag


def _damping_graph(lin: gtsam.GaussianFactorGraph, diag: dict[int, np.ndarray], lam: float) -> gtsam.GaussianFactorGraph:
    """``lin`` plus ``sqrt(lam diag(H))`` rows on every variable (Marquardt)."""
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(lin)
    for key, d in diag.items():
        n = len(d)
        damped.add(gtsam.JacobianFactor(key, np.diag(np.sqrt(lam * np.maximum(d, 1e-12))), np.zeros(n),
                                        gtsam.noiseModel.Unit.Create(n)))
    return damped


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 100,
                        rel_tol: float = 1e-10, lam0: float = 1e-5) -> tuple[gtsam.Values, SolveInfo]:
    """Minimize ``graph.error`` from ``values``; returns the solution and what it took."""
    t0 = time.perf_counter()
    err = err0 = graph.error(values)
    lam = lam0
    it = 0
    converged = False
    dims = key_dims(values)
    while it < max_iterations:
        it += 1
        lin = graph.linearize(values)
        diag = hessian_diagonal(lin, dims)
        while True:
            delta = _damping_graph(lin, diag, lam).optimize()
            candidate = values.retract(delta)
            new_err = graph.error(candidate)
            if np.isfinite(new_err) and new_err <= err:
                break
            lam *= 10.0
            if lam > 1e10:
                converged = True  # no descent direction left: at a minimum to working precision
                break
        if lam > 1e10:
            break
        decrease = err - new_err
        values, err = candidate, new_err
        lam = max(lam / 10.0, 1e-12)
        if decrease <= rel_tol * max(err, 1e-300) or err < 1e-20:
            converged = True
            break
    info = SolveInfo(it, err0, err, time.perf_counter() - t0, converged)
    log.debug("LM: %s", info)
    return values, info

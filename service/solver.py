"""Batch nonlinear least squares over a GTSAM graph, driven from Python.

Why not ``gtsam.LevenbergMarquardtOptimizer`` (nor ``gtsam.Marginals``): with Python factors GTSAM's own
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


def solve_qr(lin: gtsam.GaussianFactorGraph) -> gtsam.VectorValues:
    """Solve a linear graph by multifrontal QR.

    GTSAM's default Cholesky fails ("indeterminate system") on board problems whose
    flange poses are pinned by near-exact joint readings (information 1e12+ beside
    1e2 priors); QR works on the square roots and keeps the precision.
    """
    return bayes_tree(lin).optimize()


def bayes_tree(lin: gtsam.GaussianFactorGraph) -> gtsam.GaussianBayesTree:
    return lin.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(lin), gtsam.EliminateQR)


class DenseMarginals:
    """Marginal covariances by dense QR of the whole Jacobian: ``C = (R^T R)^-1``.

    ``gtsam.Marginals`` and ``GaussianBayesTree.marginalCovariance`` use Cholesky
    and fail on the same near-exact flange poses (see ``solve_qr``). Board
    problems have at most a few hundred unknowns, so dense is exact and cheap.
    """

    def __init__(self, lin: gtsam.GaussianFactorGraph, dims: dict[int, int]):
        keys = sorted(dims)
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        A = lin.jacobian(ordering)[0]
        R = np.linalg.qr(A, mode="r")
        Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
        self._cov = Rinv @ Rinv.T
        self._slices, col = {}, 0
        for k in keys:
            self._slices[k] = slice(col, col + dims[k])
            col += dims[k]

    def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (gtsam.Marginals' name)
        s = self._slices[key]
        return self._cov[s, s].copy()

    def jointCovariance(self, keys: list[int]) -> np.ndarray:  # noqa: N802
        idx = np.concatenate([np.arange(self._slices[k].start, self._slices[k].stop) for k in keys])
        return self._cov[np.ix_(idx, idx)].copy()


def marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> DenseMarginals:
    """Marginal covariances at ``values`` (a ``gtsam.Marginals`` look-alike, by QR)."""
    return DenseMarginals(graph.linearize(values), key_dims(values))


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
            delta = solve_qr(_damping_graph(lin, diag, lam))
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

"""Batch nonlinear least squares over a GTSAM graph: GTSAM's Levenberg-Marquardt, marginals by QR.

``levenberg_marquardt`` runs ``gtsam.LevenbergMarquardtOptimizer`` with multifrontal QR and Marquardt's
diagonal damping. GTSAM's own optimizers copy the whole ``Values`` on every call of a Python factor
(docs/stack.md, "the hidden copy"), which a Python loop over ``graph.linearize(values)`` avoids; but at
the board problems' size (a few hundred unknowns) the copy does not bite, and GTSAM's LM was 2-3x faster
than the Python loop it replaced (commit a8266fa). Marginals come from ``DenseMarginals``, not
``gtsam.Marginals``, whose Cholesky fails on near-exact flange poses. ``benchmarks/solve_time.py``
times the solve, the marginals and, on the same graphs, GTSAM's LM with its default Cholesky.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from eyesync.factors.gaussian import covariance_from_sqrt, log_det_from_sqrt, marginal_information_from_sqrt, sqrt_information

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


class DenseMarginals:
    """Marginal covariances by QR of the whole Jacobian: ``C = (R^T R)^-1`` (``factors/gaussian.py``).

    ``gtsam.Marginals`` and ``GaussianBayesTree.marginalCovariance`` use Cholesky
    and fail on the near-exact flange poses (``levenberg_marquardt``). Board
    problems have at most a few hundred unknowns, so a dense ``R`` and its inverse are exact and cheap
    (``R`` itself by GTSAM's sequential QR elimination: ``_sqrt_information``).
    """

    def __init__(self, lin: gtsam.GaussianFactorGraph, dims: dict[int, int]):
        keys = sorted(dims)
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        R = _sqrt_information(lin, ordering, sum(dims.values()))
        # log det of the information R^T R: the Laplace evidence of a model needs it (service/kinematic_model.py).
        self.log_det_information = log_det_from_sqrt(R)
        self._R = R
        self._C = None  # the covariance, computed when first asked for (model selection needs only log det)
        self._slices, col = {}, 0
        for k in keys:
            self._slices[k] = slice(col, col + dims[k])
            col += dims[k]

    @property
    def _cov(self) -> np.ndarray:
        if self._C is None:
            self._C = covariance_from_sqrt(self._R)
        return self._C

    def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (gtsam.Marginals' name)
        s = self._slices[key]
        return self._cov[s, s].copy()

    def _index(self, keys: list[int]) -> np.ndarray:
        return np.concatenate([np.arange(self._slices[k].start, self._slices[k].stop) for k in keys])

    def jointCovariance(self, keys: list[int]) -> np.ndarray:  # noqa: N802
        idx = self._index(keys)
        return self._cov[np.ix_(idx, idx)].copy()

    def conditional_shift(self, key: int, entries: np.ndarray, shift: np.ndarray) -> gtsam.VectorValues:
        """The tangent step that moves ``x[key][entries]`` by ``shift`` and every other unknown to its mean
        given that: ``dx = C_xd C_dd^-1 shift`` (the Gaussian's conditional mean, ``d`` the moved entries).

        Shapes: ``entries`` (d,) indices into ``key``'s tangent, ``shift`` (d,)."""
        cols = np.arange(self._slices[key].start, self._slices[key].stop)[np.asarray(entries, dtype=np.intp)]
        C_xd = self._cov[:, cols]
        step = C_xd @ np.linalg.solve(C_xd[cols], np.asarray(shift, dtype=float))
        out = gtsam.VectorValues()
        for k, s in self._slices.items():
            out.insert(k, step[s])
        return out

    def marginal_information(self, keys: list[int]) -> np.ndarray:
        """Information of ``keys`` (in that order), the other unknowns marginalized: from the square root
        ``R`` by QR with their columns last (never the inverse of their covariance block)."""
        return marginal_information_from_sqrt(self._R, self._index(keys))


def _sqrt_information(lin: gtsam.GaussianFactorGraph, ordering: gtsam.Ordering, n: int) -> np.ndarray:
    """``R`` (n, n), upper triangular in ``ordering``, with ``R^T R = A^T A`` of the whitened Jacobian ``A``.

    By GTSAM's sequential QR elimination (Householder per variable, no Cholesky): the keys sort the flange
    poses first, each touched by its own view's rows only, so this is the sparse QR of ``A``, ~1 ms where
    the dense QR of ``A`` (2000 x 150 for 20 views) took ~9 ms; covariances agree to ~1e-12 of the sigmas.
    A system the elimination cannot give a square ``R`` for falls back to the dense QR.
    """
    try:
        R = lin.eliminateSequential(ordering, gtsam.EliminateQR).matrix()[0]
        if R.shape == (n, n):
            return R
    except RuntimeError:
        pass
    return sqrt_information(lin.jacobian(ordering)[0])


def marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> DenseMarginals:
    """Marginal covariances at ``values`` (a ``gtsam.Marginals`` look-alike, by QR)."""
    return DenseMarginals(graph.linearize(values), key_dims(values))


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 100,
                        rel_tol: float = 1e-10) -> tuple[gtsam.Values, SolveInfo]:
    """GTSAM's Levenberg-Marquardt with multifrontal QR; returns the solution and what it took.

    QR, not GTSAM's default Cholesky: Cholesky declared the system indeterminate on 2 of 10
    five-view problems whose flange poses are pinned by near-exact joints (information 1e12+
    beside 1e2 priors). On board problems this was 2-3x faster than the Python loop over
    ``graph.linearize`` it replaced (docs/stack.md: GTSAM's Values copies do not bite at this size).
    """
    t0 = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    # Marquardt's damping (scaled by the Hessian's diagonal): the unknowns span pixels of focal length
    # to radians; GTSAM's default identity damping stopped early at 5 px noise (1.5x the CRB, against
    # 1.0x with this), and so did its default lambda ceiling of 1e5.
    params.setDiagonalDamping(True)
    params.setlambdaUpperBound(1e10)
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(1e-12)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    err0 = optimizer.error()  # the optimizer's own evaluations: each is a pass over every Python factor
    result = optimizer.optimize()
    it = optimizer.iterations()
    info = SolveInfo(it, err0, optimizer.error(), time.perf_counter() - t0, it < max_iterations)
    log.debug("LM: %s", info)
    return result, info

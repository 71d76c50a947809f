"""One Gaussian algebra: scaled Cholesky, solves, covariances, marginal information, the Gaussian prior.

Every dense normal-equation system of eyesync goes through here: the line solve's Levenberg-Marquardt
(``service/dense_solver.py``), the live updates (``service/incremental.py``), the summaries of old line
frames (``service/line_summary.py``) and the board marginals by QR (``service/solver.py``).

Why Jacobi scaling: the unknowns span flange poses pinned by near-exact joints (information 1e12 and
more) beside priors of 1e2, in units from pixels to radians. ``A = D As D`` with ``D = diag(sqrt(diag
A))`` puts ones on the diagonal of ``As``; its Cholesky factorization then fails only where the system
is singular to working precision, not where its units are far apart (van der Sluis: the Jacobi scaling
is within a factor n of the best diagonal scaling of an SPD matrix).

Why Schur complements: the information of a subset of the unknowns with the others marginalized is
``A_kk - A_ko A_oo^-1 A_ok``. Inverting the covariance block ``(A^-1)_kk`` gives the same matrix in exact
arithmetic, but it passes through the inverse of the whole ill-conditioned system and back.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from eyesync.factors.errors import EyesyncError

# An eigenvalue of the scaled matrix (unit diagonal) this small, relative to the largest, is a direction
# the system does not determine.
_SINGULAR_RTOL = 1e-12


class NotPositiveDefinite(EyesyncError, np.linalg.LinAlgError):
    """A system that is not positive definite; ``undetermined`` names the variables it leaves free."""

    def __init__(self, message: str, undetermined: tuple[str, ...]):
        super().__init__(message)
        self.undetermined = undetermined


def undetermined_variables(A: np.ndarray, names=None, rtol: float = _SINGULAR_RTOL) -> tuple[str, ...]:
    """The variables (names, or ``"x[i]"``) that take part in the null directions of the SPD-scaled ``A``.

    A direction is null when its eigenvalue of the Jacobi-scaled ``A`` is below ``rtol`` times the largest
    (or the smallest one when none is: Cholesky failed at rounding level); a variable takes part when its
    component in that unit eigenvector is at least 0.2.
    """
    A = np.asarray(A, dtype=float)
    n = len(A)
    names = [f"x[{i}]" for i in range(n)] if names is None else list(names)
    diag = np.diag(A)
    dead = [i for i in range(n) if not diag[i] > 0.0]
    d = np.sqrt(np.where(diag > 0.0, diag, 1.0))
    w, V = np.linalg.eigh(0.5 * (A + A.T) / np.outer(d, d))
    null = np.flatnonzero(w <= rtol * max(w.max(), 1e-300))
    if len(null) == 0 and not dead:
        null = np.array([int(np.argmin(w))])
    seen = set(dead) | {int(i) for j in null for i in np.flatnonzero(np.abs(V[:, j]) >= 0.2)}
    return tuple(names[i] for i in sorted(seen))


def _not_pd(A: np.ndarray, names, what: str, raw: np.ndarray | None = None) -> NotPositiveDefinite:
    """The error for ``A`` (scaled); ``raw``, the matrix before scaling, locates NaN and inf entries."""
    names = names() if callable(names) else names
    raw = A if raw is None else raw
    bad = np.flatnonzero(~np.all(np.isfinite(raw), axis=1))
    if len(bad):
        free = tuple(f"x[{i}]" if names is None else list(names)[i] for i in bad)
        return NotPositiveDefinite(f"{what}: the system has NaN or inf entries in the rows of: {', '.join(free)}", free)
    free = undetermined_variables(A, names)
    return NotPositiveDefinite(f"{what}: the system is not positive definite; undetermined: {', '.join(free)}", free)


@functools.cache
def _lapack_calls():
    """scipy's LAPACK routines ``(dpotrf, dpotrs, dtrtrs)``, called direct: scipy.linalg's wrappers cost ~10-15 us a
    call, 3-4x the factorization of the live system (n ~ 40-60) at every published estimate. Imported at
    the first call: a board log's solve (square roots by numpy's QR) then loads no scipy (~0.2 s)."""
    from scipy.linalg.lapack import dpotrf, dpotrs, dtrtrs

    return dpotrf, dpotrs, dtrtrs


def _lapack(result) -> np.ndarray:
    """The solution of a LAPACK triangular or Cholesky solve ``(x, info)``; ``info`` is nonzero only for a
    singular triangle, which a successful ``dpotrf`` never gives."""
    x, info = result
    if info != 0:
        raise EyesyncError(f"LAPACK solve failed (info {info})")
    return x


@dataclass(frozen=True)
class ScaledCholesky:
    """``A + damping D^2 = D L L^T D``, ``D = diag(d)``, ``d = sqrt(diag A)``.

    Attributes
    ----------
    L : ndarray, shape (n, n)
        Lower Cholesky factor of the scaled matrix ``A / outer(d, d) + damping I``.
    d : ndarray, shape (n,)
        The scale of each unknown (its information's square root).
    """

    L: np.ndarray
    d: np.ndarray

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``x`` with ``(A + damping D^2) x = b``; ``b`` (n,) or (n, m)."""
        d = self.d if np.ndim(b) == 1 else self.d[:, None]
        return _lapack(_lapack_calls()[1](self.L, b / d, lower=1)) / d

    def inverse(self) -> np.ndarray:
        """``(A + damping D^2)^-1`` (n, n): the covariance."""
        n = len(self.d)
        return _lapack(_lapack_calls()[1](self.L, np.eye(n), lower=1)) / np.outer(self.d, self.d)

    def leading_covariance(self, k: int) -> np.ndarray:
        """``(A^-1)[:k, :k]`` (k, k) by ``k`` triangular solves: ``Z^T Z``, ``Z = L^-1 [I_k; 0]``."""
        Z = _lapack(_lapack_calls()[2](self.L, np.eye(len(self.d), k), lower=1))
        return (Z.T @ Z) / np.outer(self.d[:k], self.d[:k])

    def log_det(self) -> float:
        """``log det (A + damping D^2)``."""
        return float(2.0 * np.sum(np.log(np.diag(self.L))) + 2.0 * np.sum(np.log(self.d)))


def scaled_cholesky(A: np.ndarray, *, damping: float = 0.0, names=None, what: str = "Cholesky") -> ScaledCholesky:
    """Jacobi-scaled Cholesky factorization of a symmetric ``A`` (n, n), with Marquardt's damping.

    Raises
    ------
    NotPositiveDefinite
        When ``A`` (damped) is not positive definite; the message names the undetermined variables
        (``names``: one per row, or a function that returns them, called only then; else ``x[i]``) and
        starts with ``what``.
    """
    A = np.asarray(A, dtype=float)
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    As = A / np.outer(d, d)
    if damping:
        As[np.diag_indices_from(As)] += damping
    L, info = _lapack_calls()[0](As, lower=1, clean=1)  # clean: the upper triangle zeroed
    if info != 0:  # > 0: the leading minor of that order is not positive definite
        raise _not_pd(As, names, what, A)
    if not math.isfinite(L.trace()):  # NaN or inf in A: LAPACK does not always say so
        raise _not_pd(As, names, what, A)
    return ScaledCholesky(L, d)


def solve(A: np.ndarray, b: np.ndarray, *, damping: float = 0.0, names=None) -> np.ndarray:
    """``x`` (n,) with ``(A + damping D^2) x = b`` (:func:`scaled_cholesky`)."""
    return scaled_cholesky(A, damping=damping, names=names, what="solve").solve(b)


def covariance(A: np.ndarray, *, names=None, pseudo: bool = False) -> np.ndarray:
    """``A^-1`` (n, n) by the scaled Cholesky.

    ``pseudo``: where ``A`` is singular, return instead the scaled pseudo-inverse with the null directions'
    eigenvalues raised to ``1e-12`` of the largest (variance ``1e12`` times the scale of the unknown): the
    caller reports those unknowns undetermined (``service/estimate.py``'s rule). Otherwise raise
    :class:`NotPositiveDefinite`.
    """
    try:
        return scaled_cholesky(A, names=names, what="covariance").inverse()
    except NotPositiveDefinite:
        if not pseudo:
            raise
    A = np.asarray(A, dtype=float)
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    w, V = np.linalg.eigh(A / np.outer(d, d))
    return ((V / np.maximum(w, 1e-12 * w.max())) @ V.T) / np.outer(d, d)


def others(keep, n: int) -> np.ndarray:
    """The indices of ``range(n)`` not in ``keep``, in order (np.setdiff1d loads numpy.ma: ~20 ms of a solve)."""
    kept = set(np.asarray(keep, dtype=int).ravel().tolist())
    return np.array([j for j in range(n) if j not in kept], dtype=np.intp)


def _index(keep, n: int) -> tuple[np.ndarray, np.ndarray]:
    keep = np.asarray(keep, dtype=int).ravel()
    # a set, not np.unique: that loads numpy.ma too
    if len(set(keep.tolist())) != len(keep) or (len(keep) and (keep.min() < 0 or keep.max() >= n)):
        raise EyesyncError(f"marginal: indices must be distinct and in [0, {n}), got {keep.tolist()}")
    return keep, others(keep, n)


def marginal_information(A: np.ndarray, keep, *, names=None) -> np.ndarray:
    """Information of the unknowns ``keep`` (indices into n) with every other one marginalized.

    The Schur complement ``A_kk - A_ko A_oo^-1 A_ok``, ``A_oo`` by the scaled Cholesky (it raises
    :class:`NotPositiveDefinite` naming the marginalized unknowns it cannot eliminate).
    """
    names = names() if callable(names) else names
    A = np.asarray(A, dtype=float)
    keep, other = _index(keep, len(A))
    M = A[np.ix_(keep, keep)]
    if len(other):
        A_ko = A[np.ix_(keep, other)]
        sub = None if names is None else [list(names)[i] for i in other]
        M = M - A_ko @ scaled_cholesky(A[np.ix_(other, other)], names=sub, what="marginal").solve(A_ko.T)
    return 0.5 * (M + M.T)


def marginal(A: np.ndarray, b: np.ndarray, keep, *, names=None) -> tuple[np.ndarray, np.ndarray]:
    """Marginal information and right-hand side ``(A_kk - A_ko A_oo^-1 A_ok, b_k - A_ko A_oo^-1 b_o)``.

    The quadratic ``0.5 x^T A x - b^T x`` minimized over the other unknowns: its solution in ``keep`` is
    that of the full system.
    """
    names = names() if callable(names) else names
    A, b = np.asarray(A, dtype=float), np.asarray(b, dtype=float)
    keep, other = _index(keep, len(A))
    M, r = A[np.ix_(keep, keep)], b[keep]
    if len(other):
        A_ko = A[np.ix_(keep, other)]
        sub = None if names is None else [list(names)[i] for i in other]
        K = scaled_cholesky(A[np.ix_(other, other)], names=sub, what="marginal").solve(np.column_stack([A_ko.T, b[other]]))
        M, r = M - A_ko @ K[:, :-1], r - A_ko @ K[:, -1]
    return 0.5 * (M + M.T), r


def information_from_covariance(C: np.ndarray, *, names=None, pseudo: bool = False) -> np.ndarray:
    """``C^-1`` (symmetrized): for a covariance that is all the caller has (a board solve's marginal).

    Prefer :func:`marginal_information` on the information itself where it exists. ``pseudo`` as for
    :func:`covariance` (a singular ``C``: its null directions get information ``1e-12`` of the largest).
    """
    C = np.asarray(C, dtype=float)
    inv = covariance(0.5 * (C + C.T), names=names, pseudo=pseudo)
    return 0.5 * (inv + inv.T)


def information_square_root(H: np.ndarray, g: np.ndarray, rtol: float = _SINGULAR_RTOL) -> tuple[np.ndarray, np.ndarray]:
    """``R`` (r, n) and ``R^-T g`` (r,) with ``R^T R = H`` on the range of a PSD ``H`` (possibly singular).

    ``0.5 |R d - R^-T g|^2 = 0.5 d^T H d - g^T d + const``: the whitened residual of a Gaussian given in
    information form. Eigen-decomposition, not Cholesky: ``H`` of summarized frames is singular along what
    they did not see; directions with eigenvalues below ``rtol`` of the largest are left out (rank r).
    """
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = w > rtol * max(w.max(), 1e-300)
    R = (V[:, keep] * np.sqrt(w[keep])).T
    return R, (V[:, keep] / np.sqrt(w[keep])).T @ g


# --- by square roots (QR of a whitened Jacobian): for the board problems, whose normal equations would
# square a condition number of 1e6 and more.

def sqrt_information(A: np.ndarray) -> np.ndarray:
    """``R`` (n, n), upper triangular, with ``R^T R = A^T A`` for a whitened Jacobian ``A`` (m, n)."""
    return np.linalg.qr(A, mode="r")


def covariance_from_sqrt(R: np.ndarray) -> np.ndarray:
    """``(R^T R)^-1`` (n, n) for an upper-triangular ``R``."""
    Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    return Rinv @ Rinv.T


def log_det_from_sqrt(R: np.ndarray) -> float:
    """``log det (R^T R)``."""
    return float(2.0 * np.sum(np.log(np.abs(np.diag(R)))))


def marginal_information_from_sqrt(R: np.ndarray, keep) -> np.ndarray:
    """Information of ``keep`` (indices) from a square root ``R`` (m, n): the trailing block of the QR of
    ``R`` with ``keep``'s columns last, ``R_kk^T R_kk`` (the Schur complement, never squared)."""
    keep, other = _index(keep, R.shape[1])
    R_kk = np.linalg.qr(R[:, np.concatenate([other, keep])], mode="r")[len(other):, len(other):]
    return R_kk.T @ R_kk


# --- the Gaussian prior

@dataclass(frozen=True)
class Block:
    """One variable of a Gaussian: its GTSAM key, a name for messages, its tangent dimension."""

    key: int
    name: str
    dim: int


@dataclass
class GaussianPrior:
    """A Gaussian in information form around a linearization point: ``0.5 d^T H d - g^T d`` (+ const).

    ``d`` (n,) stacks the local coordinates of ``blocks`` from ``x0`` in their order (a Pose3's
    ``x0.localCoordinates(x)``: rotation then translation; a vector's ``x - x0``). The mean is
    ``x0 (+) H^-1 g``; ``g = 0`` when ``x0`` is the optimum. This is what GTSAM's ``HessianFactor``
    over ``keys`` holds (``G = H``, ``g``) and a ``LinearContainerFactor`` with ``x0`` as its
    linearization point: a move to one is a matter of handing these arrays over.

    Attributes
    ----------
    blocks : tuple of Block
    H : ndarray, shape (n, n)
    g : ndarray, shape (n,)
    x0 : dict
        Per key: ndarray (4, 4) for a pose, (dim,) for a vector.
    """

    blocks: tuple
    H: np.ndarray
    g: np.ndarray
    x0: dict = field(default_factory=dict)

    def __post_init__(self):
        self.blocks = tuple(self.blocks)
        n = sum(b.dim for b in self.blocks)
        self.H, self.g = np.asarray(self.H, dtype=float), np.asarray(self.g, dtype=float)
        if self.H.shape != (n, n) or self.g.shape != (n,):
            raise EyesyncError(f"GaussianPrior: blocks of {n} dimensions, H {self.H.shape}, g {self.g.shape}")

    @property
    def keys(self) -> list[int]:
        return [b.key for b in self.blocks]

    @property
    def n(self) -> int:
        return len(self.g)

    def slices(self) -> dict[int, slice]:
        out, col = {}, 0
        for b in self.blocks:
            out[b.key] = slice(col, col + b.dim)
            col += b.dim
        return out

    def names(self) -> list[str]:
        """One name per scalar: ``"dt"``, ``"X[3]"``."""
        return [b.name if b.dim == 1 else f"{b.name}[{i}]" for b in self.blocks for i in range(b.dim)]

    def index(self, keys) -> np.ndarray:
        """Scalar indices of ``keys`` (in the order given)."""
        sl = self.slices()
        return np.concatenate([np.arange(sl[k].start, sl[k].stop) for k in keys]) if keys else np.zeros(0, int)

    def mean_offset(self) -> np.ndarray:
        """``H^-1 g`` (n,): the mean's local coordinates from ``x0``."""
        return solve(self.H, self.g, names=self.names())

    def covariance(self) -> np.ndarray:
        return covariance(self.H, names=self.names())

    def marginal(self, keys) -> "GaussianPrior":
        """The prior on ``keys`` (a subset of its blocks) with the other variables marginalized out."""
        by_key = {b.key: b for b in self.blocks}
        H, g = marginal(self.H, self.g, self.index(keys), names=self.names())
        return GaussianPrior(tuple(by_key[k] for k in keys), H, g, {k: self.x0[k] for k in keys if k in self.x0})

"""Small dense linear algebra written out for the kernels (numba's BLAS and LAPACK bindings cost
seconds of compile time each, far more than these loops ever run for 4x4 to 9x9 matrices)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def matmul(A, B):
    """``A @ B`` (m, k) x (k, n)."""
    m, k = A.shape
    n = B.shape[1]
    C = np.zeros((m, n))
    for i in range(m):
        for t in range(k):
            a = A[i, t]
            if a != 0.0:
                for j in range(n):
                    C[i, j] += a * B[t, j]
    return C


@njit(cache=True)
def matvec(A, x):
    """``A @ x`` (m, k) x (k,)."""
    m, k = A.shape
    y = np.zeros(m)
    for i in range(m):
        acc = 0.0
        for t in range(k):
            acc += A[i, t] * x[t]
        y[i] = acc
    return y


@njit(cache=True)
def cholesky(S):
    """Lower ``L`` with ``L L^T = S`` of a symmetric positive definite ``S`` (n, n)."""
    n = S.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        d = S[j, j]
        for t in range(j):
            d -= L[j, t] * L[j, t]
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = S[i, j]
            for t in range(j):
                acc -= L[i, t] * L[j, t]
            L[i, j] = acc / d
    return L


@njit(cache=True)
def cho_solve(L, B):
    """``X`` with ``L L^T X = B`` (n, r), from ``cholesky``'s ``L``."""
    n, r = B.shape
    X = B.copy()
    for c in range(r):
        for i in range(n):  # L y = b
            acc = X[i, c]
            for t in range(i):
                acc -= L[i, t] * X[t, c]
            X[i, c] = acc / L[i, i]
        for i in range(n - 1, -1, -1):  # L^T x = y
            acc = X[i, c]
            for t in range(i + 1, n):
                acc -= L[t, i] * X[t, c]
            X[i, c] = acc / L[i, i]
    return X


@njit(cache=True)
def spd_inverse(S):
    """``S^-1`` of a symmetric positive definite ``S`` (n, n) by Cholesky."""
    return cho_solve(cholesky(S), np.eye(S.shape[0]))


@njit(cache=True)
def adjoint(R, t):
    """GTSAM's ``Pose3.AdjointMap`` (6, 6) of ``[R (3, 3), t (3,)]`` for twists ``[w, v]``: ``[[R, 0], [t^ R, R]]``."""
    A = np.zeros((6, 6))
    for i in range(3):
        for j in range(3):
            A[i, j] = R[i, j]
            A[3 + i, 3 + j] = R[i, j]
    for j in range(3):  # t^ R: rows t x R[:, j]
        A[3, j] = t[1] * R[2, j] - t[2] * R[1, j]
        A[4, j] = t[2] * R[0, j] - t[0] * R[2, j]
        A[5, j] = t[0] * R[1, j] - t[1] * R[0, j]
    return A

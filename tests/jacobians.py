"""One numerical-Jacobian check for every GTSAM factor of the project."""

from __future__ import annotations

import gtsam
import numpy as np


def _zero_delta(values: gtsam.Values) -> dict[int, int]:
    zero = values.zeroVectors()
    return {k: zero.at(k).size for k in values.keys()}


def numerical_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6) -> np.ndarray:
    """Central differences of the unwhitened error along each key's tangent, (rows, sum of key dims)."""
    dims = _zero_delta(values)
    cols = []
    for key in factor.keys():
        for j in range(dims[key]):
            out = []
            for sign in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for k, d in dims.items():
                    v = np.zeros(d)
                    if k == key:
                        v[j] = sign * eps
                    delta.insert(k, v)
                out.append(factor.unwhitenedError(values.retract(delta)))
            cols.append((out[0] - out[1]) / (2 * eps))
    return np.column_stack(cols)


def assert_jacobians_match(factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6,
                           rtol: float = 1e-5, atol: float = 1e-6) -> None:
    """The factor's analytic (whitened) Jacobian equals the whitened numerical one."""
    A = factor.linearize(values).jacobian()[0]
    J = factor.noiseModel().Whiten(numerical_jacobians(factor, values, eps))
    scale = max(1.0, np.abs(J).max())
    np.testing.assert_allclose(A / scale, J / scale, rtol=rtol, atol=atol)

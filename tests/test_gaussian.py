"""factors/gaussian.py against numpy/scipy references: solves, covariances, Schur marginals, singular systems."""

import numpy as np
import pytest

from eyesync.factors.errors import EyesyncError
from eyesync.factors.gaussian import (Block, GaussianPrior, NotPositiveDefinite, covariance, information_from_covariance,
                                      information_square_root, marginal, marginal_information,
                                      marginal_information_from_sqrt, scaled_cholesky, solve, sqrt_information,
                                      undetermined_variables)


def _spd(rng, n: int, cond: float = 1e3, spread: float = 1.0) -> np.ndarray:
    """A random SPD (n, n) of condition ``cond``, its unknowns' scales ``10**U(-spread, spread)`` apart."""
    Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    A = (Q * np.geomspace(1.0, cond, n)) @ Q.T
    s = 10.0 ** rng.uniform(-spread, spread, n)
    return A * np.outer(s, s)


@pytest.mark.parametrize("seed", range(5))
def test_solve_and_covariance_match_the_dense_inverse(seed):
    rng = np.random.default_rng(seed)
    A = _spd(rng, 12)
    b = rng.normal(size=12)
    ref = np.linalg.inv(A)
    np.testing.assert_allclose(covariance(A), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    np.testing.assert_allclose(solve(A, b), ref @ b, rtol=1e-10, atol=1e-10 * np.abs(ref @ b).max())
    f = scaled_cholesky(A)
    np.testing.assert_allclose(f.leading_covariance(5), ref[:5, :5], rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    assert f.log_det() == pytest.approx(np.linalg.slogdet(A)[1], rel=1e-10)
    B = rng.normal(size=(12, 3))
    np.testing.assert_allclose(f.solve(B), ref @ B, rtol=1e-10, atol=1e-10 * np.abs(ref @ B).max())


def test_damping_is_marquardts_scaled_diagonal():
    rng = np.random.default_rng(7)
    A, b = _spd(rng, 8), rng.normal(size=8)
    lam = 1e-2
    ref = np.linalg.solve(A + lam * np.diag(np.diag(A)), b)
    np.testing.assert_allclose(solve(A, b, damping=lam), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("seed", range(5))
def test_schur_marginal_information_is_the_inverse_of_the_covariance_block(seed):
    rng = np.random.default_rng(10 + seed)
    A, b = _spd(rng, 14), rng.normal(size=14)
    keep = rng.permutation(14)[:5]
    C = np.linalg.inv(A)
    ref = np.linalg.inv(C[np.ix_(keep, keep)])
    np.testing.assert_allclose(marginal_information(A, keep), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    M, r = marginal(A, b, keep)
    np.testing.assert_allclose(M, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    # The marginal system's solution is the full solution's part in keep.
    np.testing.assert_allclose(np.linalg.solve(M, r), (C @ b)[keep], rtol=1e-9, atol=1e-12)
    R = sqrt_information(np.linalg.cholesky(A).T)  # a square root: A = R^T R
    np.testing.assert_allclose(marginal_information_from_sqrt(R, keep), ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
    np.testing.assert_allclose(information_from_covariance(C[np.ix_(keep, keep)]), ref, rtol=1e-9,
                               atol=1e-10 * np.abs(ref).max())


def test_schur_marginal_of_a_system_with_pinned_unknowns_matches_the_square_root_form():
    """Unknowns pinned at 1e12 beside weak ones at 1e-2 (a flange pose by near-exact joints, a weak prior),
    condition ~1e14: the Schur complement on the normal equations agrees with the QR of the whitened
    Jacobian (which never squares it), and stays positive definite."""
    rng = np.random.default_rng(3)
    n_pin, n_keep = 6, 4
    J = rng.normal(size=(40, n_pin + n_keep))
    W = np.concatenate([np.full(20, 1e6), np.full(20, 1e-1)])  # whitening: strong rows, weak rows
    J[:20, n_pin:] *= 1e-7  # the strong rows barely touch the kept unknowns
    A = (J * W[:, None] ** 2).T @ J
    assert np.linalg.cond(A) > 1e13
    keep = np.arange(n_pin, n_pin + n_keep)
    got = marginal_information(A, keep)
    ref = marginal_information_from_sqrt(sqrt_information(J * W[:, None]), keep)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    assert np.all(np.linalg.eigvalsh(got) > 0)


def test_a_singular_system_names_its_undetermined_variables():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(20, 5))
    J[:, 3] = 2.0 * J[:, 1]  # dz and X[1] act the same: only 2 X[1] + dz ... is determined
    A = J.T @ J
    names = ["dt", "X[1]", "da", "dz", "theta"]
    with pytest.raises(NotPositiveDefinite, match="undetermined: X\\[1\\], dz") as err:
        scaled_cholesky(A, names=names)
    assert err.value.undetermined == ("X[1]", "dz")
    assert isinstance(err.value, EyesyncError) and isinstance(err.value, np.linalg.LinAlgError)
    with pytest.raises(NotPositiveDefinite, match="x\\[1\\], x\\[3\\]"):
        covariance(A)
    A0 = A.copy()
    A0[4, :] = A0[:, 4] = 0.0  # a variable no factor touches
    assert "theta" in undetermined_variables(A0, names)
    An = np.eye(3)
    An[1, 1] = np.nan  # a NaN is named too, not an eigen-solver's failure
    with pytest.raises(NotPositiveDefinite, match="NaN or inf entries in the rows of: b$"):
        scaled_cholesky(An, names=["a", "b", "c"])
    # Marginalizing needs the eliminated block invertible: the error names it in the caller's names.
    with pytest.raises(NotPositiveDefinite, match="X\\[1\\], dz"):
        marginal_information(A, [0, 2, 4], names=names)


def test_a_near_singular_system_is_solved_and_its_pseudo_covariance_flags_the_free_direction():
    rng = np.random.default_rng(6)
    J = rng.normal(size=(20, 4))
    J[:, 2] = J[:, 0] + 1e-9 * rng.normal(size=20)  # nearly the same column: condition ~1e18 in the normal equations
    A = J.T @ J
    # Numerically singular for Cholesky or barely not: either the covariance is raised on with names, or
    # the pseudo-inverse is finite with the free direction's variance ~1e12 (reported undetermined).
    C = covariance(A, pseudo=True)
    assert np.all(np.isfinite(C)) and C[0, 0] > 1e8 and C[2, 2] > 1e8 and C[1, 1] < 10.0
    try:
        covariance(A, names=["a", "b", "c", "d"])
    except NotPositiveDefinite as e:
        assert set(e.undetermined) == {"a", "c"}
    # A well-determined system is not touched by the pseudo-inverse path.
    B = _spd(rng, 4)
    np.testing.assert_allclose(covariance(B, pseudo=True), np.linalg.inv(B), rtol=1e-10, atol=1e-12)


def test_information_square_root_is_the_quadratic_on_the_range():
    rng = np.random.default_rng(8)
    J = rng.normal(size=(6, 9))  # rank 6 of 9
    H = J.T @ J
    g = H @ rng.normal(size=9)  # in the range
    R, rhs = information_square_root(H, g)
    assert R.shape == (6, 9)
    np.testing.assert_allclose(R.T @ R, H, rtol=1e-10, atol=1e-10 * np.abs(H).max())
    np.testing.assert_allclose(R.T @ rhs, g, rtol=1e-9, atol=1e-10 * np.abs(g).max())


def test_gaussian_prior_marginal_and_mean():
    rng = np.random.default_rng(9)
    blocks = (Block(1, "X", 6), Block(2, "dt", 1), Block(3, "coefs", 5))
    H, g = _spd(rng, 12), rng.normal(size=12)
    p = GaussianPrior(blocks, H, g, {1: np.eye(4), 2: np.array([0.01]), 3: np.zeros(5)})
    assert p.names()[:7] == ["X[0]", "X[1]", "X[2]", "X[3]", "X[4]", "X[5]", "dt"]
    np.testing.assert_allclose(p.mean_offset(), np.linalg.solve(H, g), rtol=1e-10, atol=1e-12)
    m = p.marginal([2, 1])
    assert m.keys == [2, 1] and set(m.x0) == {1, 2}
    idx = np.r_[6, 0:6]
    C = np.linalg.inv(H)
    np.testing.assert_allclose(np.linalg.inv(m.H), C[np.ix_(idx, idx)], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m.mean_offset(), (C @ g)[idx], rtol=1e-9, atol=1e-12)
    with pytest.raises(EyesyncError, match="GaussianPrior"):
        GaussianPrior(blocks, H[:5, :5], g)


def _pose_chain():
    """A small GTSAM graph: a prior on pose 0, odometry to poses 1-3, one loop closure."""
    import gtsam

    rng = np.random.default_rng(11)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(0.3 * rng.normal(size=3)), rng.normal(size=3)) for _ in range(4)]
    graph.add(gtsam.PriorFactorPose3(0, poses[0], gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    for i in range(3):
        graph.add(gtsam.BetweenFactorPose3(i, i + 1, poses[i].between(poses[i + 1]),
                                           gtsam.noiseModel.Isotropic.Sigma(6, 0.01 * (i + 1))))
    graph.add(gtsam.BetweenFactorPose3(0, 3, poses[0].between(poses[3]), gtsam.noiseModel.Isotropic.Sigma(6, 0.02)))
    for i, p in enumerate(poses):
        values.insert(i, p.retract(1e-3 * rng.normal(size=6)))
    return graph, values


def test_board_marginals_give_marginal_information_from_their_square_root():
    from eyesync.service.solver import marginals

    graph, values = _pose_chain()
    m = marginals(graph, values)
    ref = np.linalg.inv(m.jointCovariance([3, 1]))
    np.testing.assert_allclose(m.marginal_information([3, 1]), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    H = np.array(graph.linearize(values).hessian(_ordering(values))[0])
    assert m.log_det_information == pytest.approx(np.linalg.slogdet(H)[1], rel=1e-10)


def test_conditional_shift_is_the_minimum_of_the_quadratic_with_some_entries_moved():
    """``DenseMarginals.conditional_shift``: moving entries of one key by ``shift``, the others go where the
    linearized cost is least given that, ``-H_ff^-1 H_fd shift`` (at an optimum, where the gradient is 0)."""
    from eyesync.service.solver import levenberg_marquardt, marginals

    graph, values = _pose_chain()
    values, _ = levenberg_marquardt(graph, values)
    m = marginals(graph, values)
    entries, shift = np.array([0, 4]), np.array([2e-3, -1e-3])
    step = m.conditional_shift(2, entries, shift)
    dx = np.concatenate([step.at(k) for k in range(4)])  # the ordering 0..3: the Hessian's below
    H = np.array(graph.linearize(values).hessian(_ordering(values))[0])
    held = 12 + entries
    free = np.setdiff1d(np.arange(24), held)
    np.testing.assert_allclose(dx[held], shift, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(dx[free], -np.linalg.solve(H[np.ix_(free, free)], H[np.ix_(free, held)] @ shift),
                               rtol=1e-7, atol=1e-12)


def test_dense_solve_result_marginal_information_is_the_schur_complement_of_its_hessian():
    from eyesync.service.dense_solver import levenberg_marquardt_dense

    graph, values = _pose_chain()
    res = levenberg_marquardt_dense(graph, values, [])
    H = np.array(graph.linearize(res.values).hessian(_ordering(res.values))[0])
    np.testing.assert_allclose(res.marginals.cov, np.linalg.inv(H), rtol=1e-10, atol=1e-10 * np.abs(res.marginals.cov).max())
    idx = res.marginals.layout.index([2])
    ref = np.linalg.inv(res.marginals.cov[np.ix_(idx, idx)])
    np.testing.assert_allclose(res.marginals.marginal_information([2]), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def _ordering(values):
    import gtsam

    o = gtsam.Ordering()
    for k in sorted(values.keys()):
        o.push_back(k)
    return o


def test_a_summary_over_three_keys_is_gtsams_linear_container_factor_with_the_custom_factors_error():
    """The mechanical move to GTSAM factors: with the calibration scalars in one vector key the summary has
    two keys, and the native LinearContainerFactor has the CustomFactor's error and linearization exactly."""
    import gtsam

    from eyesync.factors.gaussian import Block, GaussianPrior
    from eyesync.service.graph import X_KEY
    from eyesync.service.line_summary import LineSummary

    S = gtsam.symbol("s", 9)  # [dt, dz, da] as one key
    rng = np.random.default_rng(2)
    A = rng.normal(size=(12, 9))
    H, g = A.T @ A, rng.normal(size=9)
    X0 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 3.0), np.array([0.04, -0.01, -0.09]))
    v0 = np.array([0.01, 0.04, 0.005])
    native = LineSummary(GaussianPrior((Block(X_KEY, "X", 6), Block(S, "cal", 3)), H, g,
                                       {X_KEY: X0.matrix(), S: v0}), 1, 0).factor()
    assert isinstance(native, gtsam.LinearContainerFactor)
    # The same quadratic over four keys (X, and the three scalars apart): a CustomFactor.
    keys = [gtsam.symbol("s", i) for i in range(3)]
    custom = LineSummary(GaussianPrior((Block(X_KEY, "X", 6),) + tuple(Block(k, f"s{i}", 1) for i, k in enumerate(keys)),
                                       H, g, {X_KEY: X0.matrix(), **{k: v0[i:i + 1] for i, k in enumerate(keys)}}),
                         1, 0).factor()
    assert isinstance(custom, gtsam.CustomFactor)
    for _ in range(3):
        d = 1e-3 * rng.normal(size=9)
        v1, v2 = gtsam.Values(), gtsam.Values()
        v1.insert(X_KEY, X0.retract(d[:6]))
        v2.insert(X_KEY, X0.retract(d[:6]))
        v1.insert(S, v0 + d[6:])
        for i, k in enumerate(keys):
            v2.insert(k, v0[i:i + 1] + d[6 + i:7 + i])
        assert native.error(v1) == pytest.approx(custom.error(v2), rel=1e-12)
        a, b = native.linearize(v1).augmentedInformation(), custom.linearize(v2).augmentedInformation()
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * np.abs(b).max())

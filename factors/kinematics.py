"""Denavit-Hartenberg kinematics of an n-joint serial arm (contract conventions).

Standard DH (the default): link i is ``T_{i-1,i} = Rz(q_i + theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
Modified DH (Craig, e.g. the Franka Panda): ``T_{i-1,i} = Rx(alpha_i) Tx(a_i) Rz(q_i + theta_offset_i) Tz(d_i)``.
``T_base_flange(q) = T_01 T_12 ... T_{n-1,n} T_last_flange`` (the last factor fixed, identity by default).

Tangent-space convention is GTSAM's for ``Pose3``: a perturbation ``xi = [w, v]``
(rotation first, both in the body frame) acts on the right,
``T(q + dq) ~= T(q) Exp(J dq)``. ``flange_jacobian`` returns that body Jacobian.

A DH correction vector ``delta`` holds ``DH_PARAMS`` per link (4 n values):
``[theta_offset, d, a, alpha]`` of link 1, then link 2, ...
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eyesync.factors.errors import EyesyncError

CONVENTIONS = ("standard", "modified")

# Order of the DH parameters of one link in a correction vector.
DH_PARAMS = ("theta_offset", "d", "a", "alpha")


def _rz_tz_tx_rx(th, d, a, al):
    """Standard link (pixel-error paper eq. 5); scalars or (M,) arrays -> (..., 4, 4)."""
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
    A = np.zeros(np.shape(th) + (4, 4))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, d
    A[..., 3, 3] = 1.0
    return A


def _rx_tx_rz_tz(th, d, a, al):
    """Modified (Craig) link ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``; scalars or (M,) arrays -> (..., 4, 4)."""
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
    A = np.zeros(np.shape(th) + (4, 4))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 3] = ct, -st, a
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = st * ca, ct * ca, -sa, -sa * d
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = st * sa, ct * sa, ca, ca * d
    A[..., 3, 3] = 1.0
    return A


_LINK = {"standard": _rz_tz_tx_rx, "modified": _rx_tx_rz_tz}


@dataclass(frozen=True)
class DHLink:
    """One DH link. Lengths in m, angles in rad."""

    a: float
    alpha: float
    d: float
    theta_offset: float

    def transform(self, q: float, convention: str = "standard") -> np.ndarray:
        """``T_{i-1,i}`` for joint angle ``q`` (rad), shape (4, 4)."""
        return _LINK[convention](q + self.theta_offset, self.d, self.a, self.alpha)


@dataclass(frozen=True, eq=False)
class Robot:
    """A serial arm of n revolute joints in standard or modified DH.

    Attributes
    ----------
    links : tuple of DHLink
        One per joint, base to flange.
    convention : str
        "standard" or "modified" (Craig).
    T_last_flange : ndarray, shape (4, 4), or None
        Fixed pose of the flange in the last link's frame (``None``: identity).
    joint_names : tuple of str, or None
        Names of the joints in chain order, for joint states that carry names.
    """

    links: tuple[DHLink, ...]
    convention: str = "standard"
    T_last_flange: np.ndarray | None = field(default=None)
    joint_names: tuple[str, ...] | None = None

    def __post_init__(self):
        if not 1 <= len(self.links) <= MAX_JOINTS:
            raise EyesyncError(f"robot needs 1 to {MAX_JOINTS} DH links, got {len(self.links)}")
        if self.convention not in CONVENTIONS:
            raise EyesyncError(f"robot convention must be one of {CONVENTIONS}, got {self.convention!r}")
        if self.joint_names is not None and len(self.joint_names) != len(self.links):
            raise EyesyncError(f"robot has {len(self.links)} links but {len(self.joint_names)} joint names")
        if self.T_last_flange is not None:
            T = np.array(self.T_last_flange, dtype=float)
            T.flags.writeable = False
            object.__setattr__(self, "T_last_flange", T)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Robot):
            return NotImplemented
        same_flange = ((self.T_last_flange is None and other.T_last_flange is None) or
                       (self.T_last_flange is not None and other.T_last_flange is not None
                        and np.array_equal(self.T_last_flange, other.T_last_flange)))
        return (self.links == other.links and self.convention == other.convention and same_flange
                and self.joint_names == other.joint_names)

    __hash__ = None

    @property
    def n_joints(self) -> int:
        return len(self.links)

    @property
    def n_params(self) -> int:
        """Length of a DH correction vector: 4 per link."""
        return 4 * len(self.links)

    @property
    def modified(self) -> bool:
        return self.convention == "modified"

    @property
    def param_names(self) -> tuple[str, ...]:
        """Name of each entry of a correction vector: ``"theta_offset_1", "d_1", "a_1", "alpha_1", ...``."""
        return tuple(param_name(i) for i in range(self.n_params))

    @property
    def offset_indices(self) -> tuple[int, ...]:
        """Entry of each joint's zero-offset correction (the contract's ``joint_offsets``) in a correction vector."""
        return tuple(range(0, self.n_params, 4))

    @property
    def param_kinds(self) -> tuple[str, ...]:
        """Kind of each correction, the key of its prior sigma: "joint_offset" (theta_offset), "length" (d, a),
        "angle" (alpha)."""
        return ("joint_offset", "length", "length", "angle") * self.n_joints

    @property
    def param_joints(self) -> tuple[int, ...]:
        """Joint (0-based) of each correction."""
        return tuple(i // 4 for i in range(self.n_params))

    @classmethod
    def from_dh(cls, dh: list[dict], convention: str = "standard", T_last_flange=None,
                joint_names=None) -> "Robot":
        """From the contract's ``[{"a", "alpha", "d", "theta_offset"}, ...]``."""
        return cls(tuple(DHLink(float(l["a"]), float(l["alpha"]), float(l["d"]), float(l["theta_offset"]))
                         for l in dh), convention,
                   None if T_last_flange is None else np.asarray(T_last_flange, dtype=float),
                   None if joint_names is None else tuple(joint_names))

    def to_dh(self) -> list[dict]:
        return [{"a": l.a, "alpha": l.alpha, "d": l.d, "theta_offset": l.theta_offset} for l in self.links]

    def to_contract(self) -> dict:
        """The contract's ``robot`` object (version 2 fields only where they are not the defaults)."""
        out: dict = {"dh": self.to_dh(), "convention": self.convention}
        if self.T_last_flange is not None:
            out["T_last_flange"] = self.T_last_flange.tolist()
        if self.joint_names is not None:
            out["joint_names"] = list(self.joint_names)
        return out

    def _replace_links(self, links) -> "Robot":
        return Robot(tuple(links), self.convention, self.T_last_flange, self.joint_names)

    def with_joint_offsets(self, dtheta: np.ndarray) -> "Robot":
        """The robot with ``theta_offset + dtheta`` (rad, shape (n,))."""
        return self._replace_links(DHLink(l.a, l.alpha, l.d, l.theta_offset + float(o))
                                   for l, o in zip(self.links, dtheta))

    def with_dh_corrections(self, delta: np.ndarray) -> "Robot":
        """The robot with every DH parameter corrected: ``delta`` (4 n,) is ``DH_PARAMS`` per link."""
        d = np.asarray(delta, dtype=float).reshape(self.n_joints, 4)
        return self._replace_links(DHLink(l.a + c[2], l.alpha + c[3], l.d + c[1], l.theta_offset + c[0])
                                   for l, c in zip(self.links, d))

    def corrections_to(self, other: "Robot") -> np.ndarray:
        """``delta`` (4 n,) with ``self.with_dh_corrections(delta) == other`` (same layout)."""
        return np.array([[o.theta_offset - l.theta_offset, o.d - l.d, o.a - l.a, o.alpha - l.alpha]
                         for l, o in zip(self.links, other.links)]).ravel()

    # -- forward kinematics ---------------------------------------------------------------------

    def link_transforms(self, q: np.ndarray) -> list[np.ndarray]:
        """``[T_base_1, T_base_2, ..., T_base_n]`` (link frames, without ``T_last_flange``), each (4, 4)."""
        T = np.eye(4)
        out = []
        link = _LINK[self.convention]
        for l, qi in zip(self.links, np.asarray(q, dtype=float)):
            T = T @ link(qi + l.theta_offset, l.d, l.a, l.alpha)
            out.append(T)
        return out

    def _flange(self, T_last: np.ndarray) -> np.ndarray:
        return T_last if self.T_last_flange is None else T_last @ self.T_last_flange

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Flange pose ``T_base_flange`` for joint angles ``q`` (rad, shape (n,))."""
        return self._flange(self.link_transforms(q)[-1])

    def flange_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and its body Jacobian.

        Returns
        -------
        T_base_flange : ndarray, shape (4, 4)
        J : ndarray, shape (6, n)
            ``d xi / d q`` with ``xi = [w, v]`` in the flange frame, so that
            ``fk(q + dq) ~= T_base_flange @ Exp(J @ dq)``.
        """
        T_bf, J = self.dh_jacobian(q)
        return T_bf, np.ascontiguousarray(J[:, 0::4])  # theta_offset columns are the joint columns

    def dh_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and its body Jacobian w.r.t. every DH parameter.

        Returns
        -------
        T_base_flange : ndarray, shape (4, 4)
        J : ndarray, shape (6, 4 n)
            ``d xi / d delta`` for ``delta`` ordered ``DH_PARAMS`` per link,
            ``xi`` as in ``flange_jacobian``. The ``theta_offset`` columns equal the joint columns.
        """
        Ts = self.link_transforms(q)
        T_bf = self._flange(Ts[-1])
        R_bf, p_bf = T_bf[:3, :3], T_bf[:3, 3]
        n = self.n_joints
        W, V = np.zeros((3, 4 * n)), np.zeros((3, 4 * n))  # spatial twists (base frame) of each parameter
        for i in range(n):
            T_prev = Ts[i - 1] if i > 0 else _EYE4
            if self.modified:
                # Rx(alpha) Tx(a) act along x_{i-1} through o_{i-1}; Rz(theta) Tz(d) along z_i through o_i.
                x, o_x = T_prev[:3, 0], T_prev[:3, 3]
                z, o_z = Ts[i][:3, 2], Ts[i][:3, 3]
            else:
                # Rz(theta) Tz(d) act along z_{i-1} through o_{i-1}; Tx(a) Rx(alpha) along x_i through o_i.
                z, o_z = T_prev[:3, 2], T_prev[:3, 3]
                x, o_x = Ts[i][:3, 0], Ts[i][:3, 3]
            W[:, 4 * i] = z
            V[:, 4 * i] = _cross(z, p_bf - o_z)
            V[:, 4 * i + 1] = z
            V[:, 4 * i + 2] = x
            W[:, 4 * i + 3] = x
            V[:, 4 * i + 3] = _cross(x, p_bf - o_x)
        return T_bf, np.vstack([R_bf.T @ W, R_bf.T @ V])

    def link_transforms_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """``T_base_i`` for many joint vectors: ``q`` (M, n) rad -> (M, n, 4, 4) (link frames).

        ``delta`` (4 n,) are DH corrections (``DH_PARAMS`` per link) applied on the fly.
        """
        q = np.asarray(q, dtype=float)
        M, n = len(q), self.n_joints
        d = np.zeros((n, 4)) if delta is None else np.asarray(delta, dtype=float).reshape(n, 4)
        out = np.empty((M, n, 4, 4))
        T = np.broadcast_to(_EYE4, (M, 4, 4))
        link = _LINK[self.convention]
        for i, l in enumerate(self.links):
            T = T @ link(q[:, i] + l.theta_offset + d[i, 0], l.d + d[i, 1], l.a + d[i, 2], l.alpha + d[i, 3])
            out[:, i] = T
        return out

    def fk_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """``T_base_flange`` for many joint vectors: ``q`` (M, n) rad -> (M, 4, 4)."""
        return self._flange(self.link_transforms_batch(np.atleast_2d(q), delta)[:, -1])

    def dh_jacobian_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``dh_jacobian`` for many joint vectors: ``T`` (M, 4, 4) and ``J`` (M, 6, 4 n)."""
        if len(q) == 1:  # one live frame: the per-pose code is 3x faster than the batched one's overhead
            robot = self if delta is None or not np.any(delta) else self.with_dh_corrections(delta)
            T, J = robot.dh_jacobian(np.asarray(q, dtype=float)[0])
            return T[None], J[None]
        Ts = self.link_transforms_batch(q, delta)
        M, n = len(Ts), self.n_joints
        T_bf = self._flange(Ts[:, -1])
        R, p = T_bf[:, :3, :3], T_bf[:, :3, 3]
        W, V = np.zeros((M, 3, 4 * n)), np.zeros((M, 3, 4 * n))
        base_z = np.broadcast_to([0.0, 0.0, 1.0], (M, 3))
        base_x = np.broadcast_to([1.0, 0.0, 0.0], (M, 3))
        origin = np.zeros((M, 3))
        for i in range(n):
            if self.modified:
                x, o_x = (base_x, origin) if i == 0 else (Ts[:, i - 1, :3, 0], Ts[:, i - 1, :3, 3])
                z, o_z = Ts[:, i, :3, 2], Ts[:, i, :3, 3]
            else:
                z, o_z = (base_z, origin) if i == 0 else (Ts[:, i - 1, :3, 2], Ts[:, i - 1, :3, 3])
                x, o_x = Ts[:, i, :3, 0], Ts[:, i, :3, 3]
            W[:, :, 4 * i] = z
            V[:, :, 4 * i] = cross_rows(z, p - o_z)
            V[:, :, 4 * i + 1] = z
            V[:, :, 4 * i + 2] = x
            W[:, :, 4 * i + 3] = x
            V[:, :, 4 * i + 3] = cross_rows(x, p - o_x)
        Rt = np.swapaxes(R, 1, 2)
        return T_bf, np.concatenate([Rt @ W, Rt @ V], axis=1)

    def ik(self, T_base_flange: np.ndarray, q0: np.ndarray, *, tol: float = 1e-10,
           max_iter: int = 100) -> np.ndarray | None:
        """Inverse kinematics near ``q0`` (rad, shape (n,)): :func:`ik_batch` for one pose.

        Returns the joint angles (rad, shape (n,)) with the flange pose error ``|[w, v]|`` below ``tol``,
        or ``None`` when it does not converge.
        """
        q, ok = ik_batch(self, np.asarray(T_base_flange, dtype=float)[None], np.asarray(q0, dtype=float)[None],
                         tol=tol, max_iter=max_iter)
        return q[0] if ok[0] else None


def pose_error(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """Body-frame error ``[w, v]`` (N, 6) of poses ``T`` (N, 4, 4) from ``T_target`` (N, 4, 4).

    ``w = Log(R^T R_target)`` (scipy's rotation vector: sound up to pi), ``v = R^T (p_target - p)``, so that
    ``T @ Exp([w, v]) ~= T_target`` to first order: the Newton error of :func:`ik_batch`.
    """
    from scipy.spatial.transform import Rotation  # scipy.spatial costs ~0.3 s to import: only where used

    R = T[:, :3, :3]
    # R^T R_target is a rotation to rounding: assume_valid skips scipy's orthonormal fit (270 -> 40 us a call).
    w = Rotation.from_matrix(np.einsum("nji,njk->nik", R, T_target[:, :3, :3]), assume_valid=True).as_rotvec()
    v = np.einsum("nji,nj->ni", R, T_target[:, :3, 3] - T[:, :3, 3])
    return np.hstack([w, v])


def ik_batch(robot, T_target: np.ndarray, q_seed: np.ndarray, *, tol: float = 1e-10, max_iter: int = 100,
             max_step: float = 0.3, damping: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Newton inverse kinematics for many poses at once, each from a nearby seed (a local solver).

    Each step is the damped minimum-norm ``dq = J^T (J J^T + damping I)^-1 [w, v]`` (:func:`pose_error`;
    exact Newton for six joints, the smallest joint motion for more), scaled to at most ``max_step`` rad.
    Works for any robot with ``dh_jacobian_batch`` and ``offset_indices`` (DH or URDF).

    Parameters
    ----------
    T_target : ndarray, shape (N, 4, 4)
        Wanted flange poses in the base frame.
    q_seed : ndarray, shape (N, n)
        Seeds (rad), each close to its solution.

    Returns
    -------
    q : ndarray, shape (N, n)
    converged : ndarray of bool, shape (N,)
        Pose error ``|[w, v]|`` below ``tol``.
    """
    T_target = np.asarray(T_target, dtype=float)
    q = np.array(q_seed, dtype=float, copy=True).reshape(len(T_target), -1)
    columns = list(robot.offset_indices)  # the joint-offset columns are the joint columns
    converged = np.zeros(len(q), dtype=bool)
    todo = np.arange(len(q))
    for _ in range(max_iter + 1):
        T, J = robot.dh_jacobian_batch(q[todo])
        err = pose_error(T, T_target[todo])
        done = np.linalg.norm(err, axis=1) < tol
        converged[todo[done]] = True
        todo, J, err = todo[~done], J[~done][:, :, columns], err[~done]
        if todo.size == 0:
            break
        JJt = J @ np.swapaxes(J, 1, 2) + damping * np.eye(6)
        dq = np.einsum("nji,nj->ni", J, np.linalg.solve(JJt, err[:, :, None])[:, :, 0])
        step = np.linalg.norm(dq, axis=1, keepdims=True)
        q[todo] += dq * np.minimum(1.0, max_step / np.maximum(step, 1e-300))
    return q, converged


MAX_JOINTS = 16
_EYE4 = np.eye(4)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (``np.cross`` costs ~30 us on 3-vectors: it is on the factors' hot path)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (M, 3) arrays (``np.cross``'s axis handling costs ~80 us a call)."""
    out = np.empty_like(b)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def skew_matrix(a: np.ndarray) -> np.ndarray:
    """``[a]x`` of (..., 3) vectors, shape (..., 3, 3): ``skew_matrix(a) @ b`` is ``a x b``."""
    a = np.asarray(a)
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = a[..., 2], -a[..., 1], a[..., 0]
    return K


def adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` of (..., 4, 4) matrices: (..., 6, 6) for ``[w, v]``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = skew_matrix(t) @ R
    return A


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4): ``[R^T, -R^T t]`` (np.linalg.inv costs ~20 us per live frame)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def param_name(index: int) -> str:
    """``"theta_offset_3"`` etc. (joints 1-based) of a DH correction index."""
    return f"{DH_PARAMS[index % 4]}_{index // 4 + 1}"


def se3_log(T: np.ndarray) -> np.ndarray:
    """GTSAM ``Pose3.Logmap`` of a (4, 4) matrix: ``[w, v]``, shape (6,)."""
    import gtsam

    return gtsam.Pose3.Logmap(gtsam.Pose3(T))


def _deg(x: float) -> float:
    return np.deg2rad(x)


# KUKA KR6 R900 sixx, pixel-error paper eq. (6)-(11) and Table 2 (nominal columns).
KR6_R900_NOMINAL = Robot(
    (
        DHLink(0.025, _deg(90.0), 0.0, 0.0),
        DHLink(0.455, 0.0, 0.0, 0.0),
        DHLink(0.035, _deg(90.0), 0.0, _deg(-90.0)),
        DHLink(0.0, _deg(-90.0), -0.420, 0.0),
        DHLink(0.0, _deg(90.0), 0.0, 0.0),
        DHLink(0.0, 0.0, -0.080, 0.0),
    )
)

# The same robot with the identified offsets of Table 2 (the realistic "true" robot).
KR6_R900_TABLE2 = Robot(
    (
        DHLink(0.025 + 0.009e-3, _deg(90.0 - 0.013), 0.0, 0.0),
        DHLink(0.455 + 0.447e-3, _deg(0.0 + 0.005), 0.010e-3, _deg(0.005)),
        DHLink(0.035 + 0.172e-3, _deg(90.0 + 0.008), 0.0, _deg(-89.990)),
        DHLink(0.0 - 0.104e-3, _deg(-90.0 + 0.041), -0.420 - 0.341e-3, _deg(-0.083)),
        DHLink(0.0 + 0.081e-3, _deg(90.0 - 0.001), 0.056e-3, _deg(0.038)),
        DHLink(0.0, 0.0, -0.080, 0.0),
    )
)

ROBOTS = {"nominal": KR6_R900_NOMINAL, "table2": KR6_R900_TABLE2}

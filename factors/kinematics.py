"""Standard Denavit-Hartenberg kinematics of a 6-joint arm (contract convention).

Link i: ``T_{i-1,i} = Rz(q_i + theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` and
``T_base_flange(q) = T_01 T_12 ... T_56``.

Tangent-space convention is GTSAM's for ``Pose3``: a perturbation ``xi = [w, v]``
(rotation first, both in the body frame) acts on the right,
``T(q + dq) ~= T(q) Exp(J dq)``. ``flange_jacobian`` returns that body Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.errors import EyesyncError


@dataclass(frozen=True)
class DHLink:
    """One standard-DH link. Lengths in m, angles in rad."""

    a: float
    alpha: float
    d: float
    theta_offset: float

    def transform(self, q: float) -> np.ndarray:
        """``T_{i-1,i}`` for joint angle ``q`` (rad), shape (4, 4)."""
        th = q + self.theta_offset
        ct, st = np.cos(th), np.sin(th)
        ca, sa = np.cos(self.alpha), np.sin(self.alpha)
        # Pixel-error paper eq. (5).
        return np.array(
            [
                [ct, -st * ca, st * sa, self.a * ct],
                [st, ct * ca, -ct * sa, self.a * st],
                [0.0, sa, ca, self.d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )


@dataclass(frozen=True)
class Robot:
    """A serial arm of six revolute joints in standard DH."""

    links: tuple[DHLink, ...]

    def __post_init__(self):
        if len(self.links) != 6:
            raise EyesyncError(f"robot needs 6 DH links, got {len(self.links)}")

    @classmethod
    def from_dh(cls, dh: list[dict]) -> "Robot":
        """From the contract's ``[{"a", "alpha", "d", "theta_offset"}, ...]``."""
        return cls(tuple(DHLink(float(l["a"]), float(l["alpha"]), float(l["d"]), float(l["theta_offset"])) for l in dh))

    def to_dh(self) -> list[dict]:
        return [{"a": l.a, "alpha": l.alpha, "d": l.d, "theta_offset": l.theta_offset} for l in self.links]

    def with_joint_offsets(self, dtheta: np.ndarray) -> "Robot":
        """The robot with ``theta_offset + dtheta`` (rad, shape (6,))."""
        return Robot(tuple(DHLink(l.a, l.alpha, l.d, l.theta_offset + float(o)) for l, o in zip(self.links, dtheta)))

    def with_dh_corrections(self, delta: np.ndarray) -> "Robot":
        """The robot with every DH parameter corrected: ``delta`` (24,) is ``DH_PARAMS`` per link."""
        d = np.asarray(delta, dtype=float).reshape(6, 4)
        return Robot(tuple(DHLink(l.a + c[2], l.alpha + c[3], l.d + c[1], l.theta_offset + c[0])
                           for l, c in zip(self.links, d)))

    def link_transforms(self, q: np.ndarray) -> list[np.ndarray]:
        """``[T_base_1, T_base_2, ..., T_base_flange]``, each shape (4, 4)."""
        T = np.eye(4)
        out = []
        for link, qi in zip(self.links, np.asarray(q, dtype=float)):
            T = T @ link.transform(qi)
            out.append(T)
        return out

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Flange pose ``T_base_flange`` for joint angles ``q`` (rad, shape (6,))."""
        return self.link_transforms(q)[-1]

    def flange_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and its body Jacobian.

        Returns
        -------
        T_base_flange : ndarray, shape (4, 4)
        J : ndarray, shape (6, 6)
            ``d xi / d q`` with ``xi = [w, v]`` in the flange frame, so that
            ``fk(q + dq) ~= T_base_flange @ Exp(J @ dq)``.
        """
        Ts = self.link_transforms(q)
        T_bf = Ts[-1]
        R_bf, p_bf = T_bf[:3, :3], T_bf[:3, 3]
        W, V = np.empty((3, 6)), np.empty((3, 6))  # spatial twists (base frame) of each joint
        for i in range(6):
            # Joint i rotates about z of frame i-1 (the base for i = 0).
            T_prev = Ts[i - 1] if i > 0 else _EYE4
            W[:, i] = T_prev[:3, 2]
            V[:, i] = _cross(T_prev[:3, 2], p_bf - T_prev[:3, 3])
        # Moved into the flange frame.
        return T_bf, np.vstack([R_bf.T @ W, R_bf.T @ V])

    def dh_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and its body Jacobian w.r.t. every DH parameter.

        Returns
        -------
        T_base_flange : ndarray, shape (4, 4)
        J : ndarray, shape (6, 24)
            ``d xi / d delta`` for ``delta`` ordered ``DH_PARAMS`` per link
            (``[theta_offset, d, a, alpha]`` of link 1, then link 2, ...), ``xi`` as
            in ``flange_jacobian``. The ``theta_offset`` columns equal the joint columns.
        """
        Ts = self.link_transforms(q)
        R_bf, p_bf = Ts[-1][:3, :3], Ts[-1][:3, 3]
        J = np.empty((6, 24))
        W, V = np.zeros((3, 24)), np.zeros((3, 24))  # spatial twists (base frame) of each parameter
        for i in range(6):
            T_prev = Ts[i - 1] if i > 0 else _EYE4
            z, o_prev = T_prev[:3, 2], T_prev[:3, 3]
            x, o = Ts[i][:3, 0], Ts[i][:3, 3]  # Tx(a) and Rx(alpha) act along x of frame i
            W[:, 4 * i] = z  # theta: rotation about z_{i-1} ...
            V[:, 4 * i] = _cross(z, p_bf - o_prev)  # ... through o_{i-1}
            V[:, 4 * i + 1] = z  # d: translation along z_{i-1}
            V[:, 4 * i + 2] = x  # a: translation along x_i
            W[:, 4 * i + 3] = x  # alpha: rotation about x_i ...
            V[:, 4 * i + 3] = _cross(x, p_bf - o)  # ... through o_i
        J[:3] = R_bf.T @ W
        J[3:] = R_bf.T @ V
        return Ts[-1], J

    def link_transforms_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """``T_base_i`` for many joint vectors: ``q`` (M, 6) rad -> (M, 6, 4, 4).

        ``delta`` (24,) are DH corrections (``DH_PARAMS`` per link) applied on the fly.
        """
        q = np.asarray(q, dtype=float)
        M = len(q)
        d = np.zeros((6, 4)) if delta is None else np.asarray(delta, dtype=float).reshape(6, 4)
        out = np.empty((M, 6, 4, 4))
        T = np.broadcast_to(_EYE4, (M, 4, 4))
        for i, link in enumerate(self.links):
            th = q[:, i] + link.theta_offset + d[i, 0]
            dd, a, al = link.d + d[i, 1], link.a + d[i, 2], link.alpha + d[i, 3]
            ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
            A = np.zeros((M, 4, 4))
            A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = ct, -st * ca, st * sa, a * ct
            A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = st, ct * ca, -ct * sa, a * st
            A[:, 2, 1], A[:, 2, 2], A[:, 2, 3] = sa, ca, dd
            A[:, 3, 3] = 1.0
            T = T @ A
            out[:, i] = T
        return out

    def dh_jacobian_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``dh_jacobian`` for many joint vectors: ``T`` (M, 4, 4) and ``J`` (M, 6, 24)."""
        if len(q) == 1:  # one live frame: the per-pose code is 3x faster than the batched one's overhead
            robot = self if delta is None or not np.any(delta) else self.with_dh_corrections(delta)
            T, J = robot.dh_jacobian(np.asarray(q, dtype=float)[0])
            return T[None], J[None]
        Ts = self.link_transforms_batch(q, delta)
        M = len(Ts)
        R, p = Ts[:, 5, :3, :3], Ts[:, 5, :3, 3]
        W, V = np.zeros((M, 3, 24)), np.zeros((M, 3, 24))
        for i in range(6):
            if i == 0:
                z, o_prev = np.broadcast_to([0.0, 0.0, 1.0], (M, 3)), np.zeros((M, 3))
            else:
                z, o_prev = Ts[:, i - 1, :3, 2], Ts[:, i - 1, :3, 3]
            x, o = Ts[:, i, :3, 0], Ts[:, i, :3, 3]
            W[:, :, 4 * i] = z
            V[:, :, 4 * i] = cross_rows(z, p - o_prev)
            V[:, :, 4 * i + 1] = z
            V[:, :, 4 * i + 2] = x
            W[:, :, 4 * i + 3] = x
            V[:, :, 4 * i + 3] = cross_rows(x, p - o)
        Rt = np.swapaxes(R, 1, 2)
        return Ts[:, 5], np.concatenate([Rt @ W, Rt @ V], axis=1)

    def ik(self, T_base_flange: np.ndarray, q0: np.ndarray, tol: float = 1e-12, max_iter: int = 100) -> np.ndarray | None:
        """Numerical inverse kinematics near ``q0`` (damped Gauss-Newton on SE(3)).

        Returns the joint angles (rad, shape (6,)) or ``None`` when it does not converge.
        """
        q = np.array(q0, dtype=float)
        for _ in range(max_iter):
            T, J = self.flange_jacobian(q)
            err = se3_log(np.linalg.solve(T, T_base_flange))
            if err @ err < tol:
                return q
            lam = 1e-6
            dq = np.linalg.solve(J.T @ J + lam * np.eye(6), J.T @ err)
            step = np.linalg.norm(dq)
            if step > 0.3:
                dq *= 0.3 / step
            q = q + dq
        return None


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


# Order of the DH parameters of one link in a correction vector.
DH_PARAMS = ("theta_offset", "d", "a", "alpha")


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

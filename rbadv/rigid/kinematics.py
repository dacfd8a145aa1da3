"""Small rigid-body kinematics helpers shared by the rigid engines and the evaluation.

Conventions: quaternions are (w, x, y, z), unit, active rotations (``q ⊗ v ⊗ q*``);
rotation matrices act on column vectors (world = R @ body). Angles in radians.
Everything is float64 numpy; a NaN or a zero-length quaternion raises ValueError.
"""
from __future__ import annotations

import numpy as np

from rbadv.runtime.errors import check_finite


def _as_quat(q, name: str = "quat") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected shape (..., 4) (w, x, y, z), got {q.shape}")
    check_finite(name, q)
    return q


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion(s) (..., 4); raises ValueError on a zero-length quaternion."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("quat: zero-length quaternion (allowed: nonzero norm)")
    return q / n


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of (..., 4) quaternions (w, x, y, z): rotate by b, then by a."""
    a = _as_quat(a, "a")
    b = _as_quat(b, "b")
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), shape (..., 4)."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of quaternion(s) (..., 4); q is normalised first."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_continuous(q) -> np.ndarray:
    """Unit quaternion sequence (S, 4) with signs chosen so that consecutive samples have a
    non-negative dot product and the first has w >= 0 (same rotations, no sign jumps)."""
    q = quat_normalize(q).copy()
    if q.ndim != 2:
        raise ValueError(f"q: expected shape (S, 4), got {q.shape}")
    if q.shape[0] and q[0, 0] < 0:
        q[0] = -q[0]
    for i in range(1, q.shape[0]):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def quat_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (3, 3) (Shepperd's method).

    Raises ValueError if R is not a rotation (orthonormal to 1e-6, det +1).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R: expected shape (3, 3), got {R.shape}")
    check_finite("R", R)
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError("R: not a rotation matrix (allowed: orthonormal, det +1)")
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` [rad] about ``axis`` (3,) (normalised here)."""
    axis = np.asarray(axis, dtype=np.float64)
    if axis.shape != (3,):
        raise ValueError(f"axis: expected shape (3,), got {axis.shape}")
    check_finite("axis", axis)
    n = np.linalg.norm(axis)
    if n < 1e-12:
        raise ValueError("axis: zero-length axis (allowed: nonzero vector)")
    check_finite("angle", angle)
    return np.concatenate([[np.cos(0.5 * angle)], np.sin(0.5 * angle) * axis / n])


def quat_z_to(n) -> np.ndarray:
    """Quaternion (w, x, y, z) rotating +z onto the unit vector ``n`` (3,) (about x when n = -z)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, n))
    if c < -1 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.concatenate([[1.0 + c], np.cross(z, n)])
    return q / np.linalg.norm(q)


def quat_angle(a, b) -> np.ndarray:
    """Rotation angle [rad] in [0, π] between orientations a and b (..., 4) (sign-invariant)."""
    # 2·atan2(|vec(a* ⊗ b)|, |w|) is accurate for small angles, unlike 2·acos(|a·b|).
    rel = quat_multiply(quat_conjugate(quat_normalize(a)), quat_normalize(b))
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))


def rigid_from_moments(m0: float, m1, m2) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and inertia about the centre of mass from the ten moments.

    m0: mass ∫ρ dV [kg]; m1: (3,) ∫ρ x dV [kg m]; m2: (3, 3) ∫ρ x xᵀ dV [kg m²] (symmetric),
    all about the mesh-frame origin (DESIGN §6). Returns ``(mass [kg], com (3,) [m],
    inertia (3, 3) [kg m²] about the com in mesh-frame axes)`` with
    I_origin = tr(m2)·Id − m2 and the parallel-axis theorem
    I_com = I_origin − m0 (|c|² Id − c cᵀ).
    """
    m0 = float(m0)
    m1 = np.asarray(m1, dtype=np.float64)
    m2 = np.asarray(m2, dtype=np.float64)
    check_finite("m0", m0)
    check_finite("m1", m1)
    check_finite("m2", m2)
    if not m0 > 0:
        raise ValueError(f"m0: mass must be > 0 kg, got {m0}")
    if m1.shape != (3,):
        raise ValueError(f"m1: expected shape (3,), got {m1.shape}")
    if m2.shape != (3, 3):
        raise ValueError(f"m2: expected shape (3, 3), got {m2.shape}")
    if np.abs(m2 - m2.T).max() > 1e-12 * max(1.0, np.abs(m2).max()):
        raise ValueError("m2: must be symmetric")
    m2 = 0.5 * (m2 + m2.T)
    c = m1 / m0
    # Second moment about the com, then the inertia tensor of that (no cancellation
    # beyond what m2 - m0 c cᵀ itself carries).
    m2c = m2 - m0 * np.outer(c, c)
    inertia = np.trace(m2c) * np.eye(3) - m2c
    return m0, c, 0.5 * (inertia + inertia.T)


def principal_frame(inertia) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments (3,) ascending [kg m²] and axes R (3, 3), columns = axes, det R = +1.

    ``inertia == R @ diag(eigvals) @ R.T``. Raises ValueError if the tensor is not symmetric
    positive definite or violates the triangle inequality I_a + I_b >= I_c (not a physical body).
    """
    inertia = validate_inertia(inertia)
    w, R = np.linalg.eigh(inertia)
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    return w, R


def validate_inertia(inertia, name: str = "inertia") -> np.ndarray:
    """Check a (3, 3) inertia tensor [kg m²]: finite, symmetric, positive, triangle inequality."""
    inertia = np.asarray(inertia, dtype=np.float64)
    if inertia.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {inertia.shape}")
    check_finite(name, inertia)
    scale = np.abs(inertia).max()
    if not scale > 0:
        raise ValueError(f"{name}: all zero (allowed: positive definite)")
    if np.abs(inertia - inertia.T).max() > 1e-10 * scale:
        raise ValueError(f"{name}: must be symmetric")
    inertia = 0.5 * (inertia + inertia.T)
    w = np.linalg.eigvalsh(inertia)
    if w[0] <= 0:
        raise ValueError(f"{name}: principal moments {w} must all be > 0")
    if w[0] + w[1] < w[2] * (1 - 1e-9):
        raise ValueError(
            f"{name}: principal moments {w} violate the triangle inequality I1 + I2 >= I3"
        )
    return inertia

"""Rotations and planar frames: the small geometry the teleoperation modules share.

Conventions (the whole teleop package): right-handed frames, z up, metres, radians; quaternions
are (w, x, y, z) like MuJoCo's, rotating a device's local frame into the tracking frame. "Yaw"
is the heading of a frame's x axis projected on the ground plane, measured from +x towards +y.
"""

from __future__ import annotations

import numpy as np


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) wxyz → rotation matrices (..., 3, 3); normalises first."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) → unit quaternion (4,) wxyz with w ≥ 0 (Shepperd's method)."""
    m = np.asarray(mat, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rot_z(theta: float) -> np.ndarray:
    """Rotation (3, 3) by ``theta`` about +z."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_2d(theta: float) -> np.ndarray:
    """Planar rotation (2, 2) by ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def axis_angle_to_mat(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation (3, 3) of ``angle`` about the unit ``axis`` (3,) (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def mat_to_rotvec(mat: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) → rotation vector (3,) (axis × angle, angle in [0, π])."""
    m = np.asarray(mat, dtype=np.float64)
    cos = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-9:
        return np.zeros(3)
    if angle > np.pi - 1e-6:
        # Near π the antisymmetric part vanishes; read the axis off the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(m) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        signs = np.sign(m[i] + m[:, i])
        signs[i] = 1.0
        return axis * signs * angle
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return w / (2.0 * np.sin(angle)) * angle


def rotvec_to_mat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) → rotation (3, 3)."""
    v = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    return axis_angle_to_mat(v / angle, angle)


def yaw_of(mat: np.ndarray) -> float:
    """Heading (rad) of a rotation's x axis on the ground plane."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


def wrap_angle(theta):
    """Angle(s) wrapped into [-π, π)."""
    return (np.asarray(theta) + np.pi) % (2.0 * np.pi) - np.pi


def unwrap_to(theta: float, reference: float) -> float:
    """``theta`` shifted by a multiple of 2π to lie within π of ``reference``."""
    return float(reference + wrap_angle(theta - reference))

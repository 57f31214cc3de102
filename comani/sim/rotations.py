"""Small rotation helpers (MuJoCo's C routines, so they are fast enough for the step loop).

Without MuJoCo (a GPU training machine has no simulator) the same conventions are computed in
numpy, so training and inference code that converts rotations imports no simulator.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import mujoco
except ImportError:  # training / inference machines without the simulator
    mujoco = None

try:  # numpy may take arctan2 from SVML on AVX512 CPUs; elsewhere it is the C library's atan2
    from numpy.core._multiarray_umath import __cpu_features__ as _CPU_FEATURES

    _LIBM_ARCTAN2 = _CPU_FEATURES.get("AVX512_SKX") is False
except ImportError:
    _LIBM_ARCTAN2 = False


def arctan2(y: float, x: float) -> float:
    """``float(np.arctan2(y, x))`` bit for bit, without a ufunc call where that is the C
    library's ``atan2`` (as ``math.atan2``): the step loop calls it 25 times per control step."""
    if _LIBM_ARCTAN2:
        return math.atan2(y, x)
    return float(np.arctan2(y, x))


def norm(vector: np.ndarray) -> float:
    """``np.linalg.norm`` of a real vector bit for bit (the same ``dot``), without its wrapper."""
    flat = vector.ravel(order="K")
    return math.sqrt(flat.dot(flat))


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vector -> 3x3 rotation matrix."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = norm(rotvec)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    if angle > 1e-12:
        if mujoco is None:
            quat = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * rotvec / angle])
        else:
            mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    return quat_to_matrix(quat)


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    if mujoco is None:
        return _numpy_quat_to_matrix(np.asarray(quat_wxyz, dtype=float))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat_wxyz, dtype=float))
    return mat.reshape(3, 3)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z) with w >= 0."""
    if mujoco is None:
        quat = _numpy_matrix_to_quat(np.asarray(rot, dtype=float).reshape(3, 3))
    else:
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).reshape(-1))
    return quat if quat[0] >= 0 else -quat


def _numpy_quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """MuJoCo's mju_quat2Mat in numpy (same formula, so a non-unit quaternion gives the same)."""
    w, x, y, z = quat
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def _numpy_matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """MuJoCo's mju_mat2Quat in numpy (Shepperd's method, largest-diagonal branch)."""
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 0.5 / np.sqrt(trace + 1.0)
        quat = np.array([0.25 / s, (m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s,
                         (m[1, 0] - m[0, 1]) * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        quat = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s,
                         (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        quat = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s,
                         (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        quat = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s,
                         (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    return quat / np.linalg.norm(quat)


def quat_to_rotvec(quat_wxyz: np.ndarray) -> np.ndarray:
    quat = np.asarray(quat_wxyz, dtype=float)
    quat = quat / norm(quat)
    if quat[0] < 0:
        quat = -quat
    sin_half = norm(quat[1:])
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * arctan2(sin_half, float(quat[0]))
    return quat[1:] / sin_half * angle


def matrix_to_rotvec(rot: np.ndarray) -> np.ndarray:
    return quat_to_rotvec(matrix_to_quat(rot))


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion of a rotation by ``yaw`` about world +z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(quat_wxyz: np.ndarray) -> float:
    """Heading about +z of a rotation (the angle of its x axis in the xy plane)."""
    rot = quat_to_matrix(quat_wxyz)
    return float(np.arctan2(rot[1, 0], rot[0, 0]))

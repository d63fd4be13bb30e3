"""Franka Panda / FR3 kinematics shared by the robot bridge and the droid_kitchen experts.

    .venv/bin/python -c 'import panda; print(panda.panda_fk(panda.RESET_JOINTS_RAD))'

    from panda import RESET_JOINTS_RAD, panda_fk, panda_jacobian
    T = panda_fk(RESET_JOINTS_RAD, 0.1034)           # 4x4 tool pose in the robot base frame
    T, J = panda_jacobian(RESET_JOINTS_RAD, 0.1034)  # and the 6x7 geometric Jacobian (v; w), base frame

Modified DH parameters (Craig), joints 1-7 then the flange; the tool point lies tool_offset_m along
the flange z axis. Pure numpy, no robot, no sim.
"""
from __future__ import annotations

import math

import numpy as np

# DROID's reset pose
RESET_JOINTS_RAD = np.array([0, -math.pi / 5, 0, -4 * math.pi / 5, 0, 3 * math.pi / 5, 0])
# modified DH (a_{i-1} m, d_i m, alpha_{i-1} rad), joints 1-7 then the flange
PANDA_DH = [(0, 0.333, 0), (0, 0, -math.pi / 2), (0, 0.316, math.pi / 2), (0.0825, 0, math.pi / 2),
            (-0.0825, 0.384, -math.pi / 2), (0, 0, math.pi / 2), (0.088, 0, math.pi / 2), (0, 0.107, 0)]
PANDA_Q_MIN_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def _frames(q, tool_offset_m: float):
    """The 8 accumulated frames (joints 1-7 after their rotation, then the tool point)."""
    T, out = np.eye(4), []
    for i, (a, d, alpha) in enumerate(PANDA_DH):
        th = q[i] if i < 7 else 0.0
        d = d + tool_offset_m if i == 7 else d
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(th), math.sin(th)
        T = T @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d],
                          [0, 0, 0, 1]])
        out.append(T)
    return out


def panda_fk(q, tool_offset_m: float = 0.0) -> np.ndarray:
    """4x4 pose of the tool point (flange + tool_offset_m along its z) in the robot base frame."""
    return _frames(q, tool_offset_m)[-1]


def panda_jacobian(q, tool_offset_m: float = 0.0):
    """(4x4 tool pose, 6x7 geometric Jacobian): rows 0-2 tool-point velocity, rows 3-5 angular velocity,
    both in the base frame (joint i turns about the z axis of its modified-DH frame)."""
    fr = _frames(q, tool_offset_m)
    p = fr[-1][:3, 3]
    J = np.zeros((6, 7))
    for i in range(7):
        z, o = fr[i][:3, 2], fr[i][:3, 3]
        J[:3, i] = np.cross(z, p - o)
        J[3:, i] = z
    return fr[-1], J


def quat_wxyz(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z, w >= 0) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z]) / math.sqrt(w * w + x * x + y * y + z * z)
